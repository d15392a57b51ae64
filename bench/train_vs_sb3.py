"""End-to-end training throughput at K = 1 against Stable-Baselines3's DDPG, in one run.

Both train on `iu/Playroom-v0` (2 blocks, the single task near(red, blue)) with the same network
sizes (actor 3 x 200 tanh, critic 400 -> 400 tanh), batch 64, one update per environment step
after the same warm-up, Ornstein-Uhlenbeck noise, one thread each. The figure is environment
steps per second including the updates; the setup (building networks, importing) is excluded.
The two alternate for `rounds` rounds (iu, SB3, iu, SB3, ...) and each side's rate is its median
over rounds, so that a noisy spell on this shared machine does not fall on one side only.

    python -m bench.train_vs_sb3 [--steps 3000] [--rounds 3]
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time

import numpy as np
import torch

WARMUP = 100


def iu_steps_per_s(steps: int) -> float:
    from iu.agent import agent_config
    from iu.experiments.run import read_metrics
    from iu.experiments.train import TrainConfig, train

    with tempfile.TemporaryDirectory() as tmp:
        config = TrainConfig(
            experiment="fig3-left", tasks=1, steps=steps, out=f"{tmp}/run",
            eval_every=200 * (steps // 200 + 1), eval_episodes=1, eval_episodes_intentional=1,
            save_replay=False, threads=torch.get_num_threads(), agent=agent_config("paper", warmup=WARMUP),
        )
        train(config, progress=False)
        # wall_s counts the training loop only (and one test episode at the end).
        return steps / read_metrics(f"{tmp}/run")[-1]["wall_s"]


def sb3_steps_per_s(steps: int) -> float:
    import gymnasium
    from stable_baselines3 import DDPG
    from stable_baselines3.common.noise import OrnsteinUhlenbeckActionNoise

    import iu  # noqa: F401  (registers the environment)

    env = gymnasium.make("iu/Playroom-v0", blocks=2, tasks=["near(red, blue)"])
    model = DDPG(
        "MlpPolicy", env, learning_rate=1e-4, buffer_size=max(steps, 1000), learning_starts=WARMUP,
        batch_size=64, tau=1e-3, gamma=0.99, train_freq=1, gradient_steps=1,
        action_noise=OrnsteinUhlenbeckActionNoise(np.zeros(2), 0.2 * np.ones(2), theta=0.15),
        policy_kwargs=dict(net_arch=dict(pi=[200, 200, 200], qf=[400, 400]), activation_fn=torch.nn.Tanh),
        seed=0, device="cpu", verbose=0,
    )
    start = time.perf_counter()
    model.learn(total_timesteps=steps, progress_bar=False)
    return steps / (time.perf_counter() - start)


def measure(steps: int = 3000, rounds: int = 3, threads: int = 1) -> dict:
    """Steps per second of iu and SB3 DDPG at K = 1, `threads` torch threads each, in
    alternating rounds (the median of each side's rounds)."""
    previous = torch.get_num_threads()
    torch.set_num_threads(threads)
    iu_rates, sb3_rates = [], []
    try:
        for _ in range(rounds):
            iu_rates.append(iu_steps_per_s(steps))
            sb3_rates.append(sb3_steps_per_s(steps))
    finally:
        torch.set_num_threads(previous)
    iu_rate, sb3_rate = statistics.median(iu_rates), statistics.median(sb3_rates)
    return {"steps": steps, "rounds": rounds, "threads": threads, "iu_steps_per_s": iu_rate,
            "sb3_steps_per_s": sb3_rate, "ratio": iu_rate / sb3_rate,
            "iu_rounds": iu_rates, "sb3_rounds": sb3_rates}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--steps", type=int, default=3000, help="environment steps per side and round")
    parser.add_argument("--rounds", type=int, default=3, help="alternating rounds per side (median)")
    parser.add_argument("--threads", type=int, default=1, help="torch threads of each side")
    args = parser.parse_args()
    if args.steps < WARMUP + 1 or args.rounds < 1:
        parser.error(f"--steps must be more than {WARMUP} and --rounds at least 1")
    result = measure(args.steps, args.rounds, args.threads)
    print(f"iu   DDPG (K=1): {result['iu_steps_per_s']:8.1f} steps/s")
    print(f"SB3  DDPG      : {result['sb3_steps_per_s']:8.1f} steps/s")
    print(f"ratio iu / SB3 : {result['ratio']:8.2f}x  (target >= 2x)")
    print("rounds (steps/s): iu " + ", ".join(f"{r:.0f}" for r in result["iu_rounds"])
          + "; SB3 " + ", ".join(f"{r:.0f}" for r in result["sb3_rounds"]))


if __name__ == "__main__":
    main()
