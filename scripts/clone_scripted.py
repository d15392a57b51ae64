#!/usr/bin/env python
"""Can a head's actor represent the scripted pusher's policy? Fit it by regression to the pusher's
actions and play its greedy test episodes: what the network can do when it is told the answer.

    .venv/bin/python scripts/clone_scripted.py sweeps/learning/default-task-inputs-segment-fig5-left-k7-s0
    .venv/bin/python scripts/clone_scripted.py RUN_DIR --task gather_to_pad --steps 100000 --updates 40000

Plays `--steps` environment steps of the run's scene with the scripted pusher of the task (the
controller that reads the true positions, `iu eval --scripted`) plus the run's exploration noise,
labels every visited state with the pusher's own action there (noise-free: DAgger's labels on a
perturbed state distribution), and fits a fresh one-head actor of the run's architecture (its
input mask for the task and its frozen observation statistics, as `scripts/offline_head.py`
builds it) by mean squared error, the run's batch size and actor learning rate. Every
`--eval-every` updates it plays the task's test episodes (those of `iu eval`, greedy). No critic,
no reward: a test reward near the pusher's says the actor can hold the task, and a failure of the
RL update to find it is the critic's or the data's. It then reports how the run's own critic for
the task values the fitted actor's actions against the run's actor's at replayed states where
the task is not rewarded. Reads the run only; writes nothing but `--out`.
"""

from __future__ import annotations

import argparse
import runpy
import sys
from pathlib import Path

import numpy as np


def scripted_data(run, task: int, steps: int, seed: int = 0, progress: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """(obs (N, obs_dim), the scripted pusher's action at each (N, A)) over `steps` steps of the
    run's scene played by the pusher plus the run's exploration noise."""
    from tqdm import tqdm

    from iu.agent.behaviour import make_exploration
    from iu.playroom.scripted import ScriptedPusher

    env = run.make_env()
    pusher = ScriptedPusher(run.task_names[task], env.config)
    noise = make_exploration(run.learner.config, run.learner.action_dim, seed)
    obs_rows, labels, episode = [], [], 0
    bar = tqdm(total=steps, desc="scripted steps", disable=not progress, mininterval=5)
    while len(obs_rows) < steps:
        obs, _ = env.reset(seed=int(np.random.SeedSequence([seed, episode]).generate_state(1)[0]))
        noise.reset()
        for _ in range(env.episode_steps):
            label = pusher.act(env.positions())
            obs_rows.append(obs)
            labels.append(label)
            obs, _, terminated, truncated, _ = env.step(noise(label))
            bar.update(1)
            if terminated or truncated or len(obs_rows) >= steps:
                break
        episode += 1
    bar.close()
    return np.asarray(obs_rows, dtype=np.float32), np.asarray(labels, dtype=np.float32)


def measure(run_dir: Path, task: str | None, steps: int, updates: int, eval_every: int, episodes: int,
            seed: int = 0, eval_seed: int = 12345, progress: bool = True, save: Path | None = None) -> dict:
    import torch
    from tqdm import tqdm

    from iu.experiments.evaluate import Evaluator
    from iu.experiments.run import load_run

    torch.set_num_threads(1)
    torch.manual_seed(seed)
    offline = runpy.run_path(str(Path(__file__).with_name("offline_head.py")))
    run = load_run(run_dir)
    head = run.intentional_index if task is None else run.head_index(task)
    learner = offline["offline_learner"](run, head, {}, "fresh", seed)
    obs, labels = scripted_data(run, head, steps, seed, progress)
    x, y = learner._obs(obs), torch.from_numpy(labels)
    actor, K = learner.state.actor, run.learner.num_heads
    optimiser = torch.optim.Adam(actor.parameters(), lr=learner.config.actor_lr)
    evaluator = Evaluator(run.make_env, K, head, 1, episodes, heads=[head])

    def act(o: np.ndarray, heads: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            return actor(learner._obs(o))[:, 0].cpu().numpy()

    rows, losses = [], []
    gen = torch.Generator().manual_seed(seed)

    def evaluate(done: int) -> None:
        result = evaluator.run(act, seed=eval_seed)
        rows.append({"updates": done, "reward": float(result.reward[head]), "success": float(result.success[head]),
                     "loss": float(np.mean(losses)) if losses else float("nan")})
        losses.clear()

    evaluate(0)
    bar = tqdm(range(1, updates + 1), desc=f"clone {run.task_names[head]}", disable=not progress, mininterval=5)
    for n in bar:
        idx = torch.randint(0, len(x), (learner.config.batch_size,), generator=gen)
        loss = (actor(x[idx])[:, 0] - y[idx]).pow(2).mean()
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
        losses.append(loss.item())
        if n % eval_every == 0 or n == updates:
            evaluate(n)
            bar.set_postfix_str(f"test reward {rows[-1]['reward']:.3f}")
    if save:
        torch.save(actor.state_dict(), save)
    from iu.experiments.scripted import scripted_level

    level = scripted_level(run.config.experiment, run.task_names[head], episodes, seed=eval_seed,
                           scale=run.config.scale)
    return {"name": run.task_names[head], "rows": rows, "steps": len(x), "scripted": level.reward,
            "values": critic_values(run, head, actor, learner)}


def critic_values(run, head: int, actor, learner, states: int = 2000) -> dict | None:
    """The run's critic for the task at replayed states where the task is not rewarded: its mean
    value of the fitted actor's actions, of the run's own actor's, and of the replayed actions;
    None without a replay in the checkpoint or without such states."""
    import torch

    from iu.agent.replay import ReplayBuffer
    from iu.experiments.checkpoint import CHECKPOINT_NAME, load_checkpoint

    state = load_checkpoint(run.path / CHECKPOINT_NAME).get("replay")
    if not state or not int(state["size"]):
        return None
    stored = ReplayBuffer.stored_transitions(state)
    rows = np.flatnonzero(stored["rewards"][:, head] <= 0)
    if not len(rows):
        return None
    rows = rows[np.random.default_rng(0).integers(len(rows), size=min(states, len(rows)))]
    x = learner._obs(stored["obs"][rows])
    critic = run.learner.state.critic
    with torch.no_grad():
        fitted = critic(x, actor(x)[:, 0])[:, head]
        own = critic(x, run.learner.state.actor(x)[:, head])[:, head]
        replayed = critic(x, torch.from_numpy(stored["action"][rows]))[:, head]
    return {"fitted": float(fitted.mean()), "own": float(own.mean()), "replayed": float(replayed.mean()),
            "fitted_above_own": float((fitted > own).float().mean()), "states": len(rows)}


def table(run_dir: Path, m: dict, episodes: int) -> str:
    lines = [f"{m['name']}: a fresh one-head actor of {run_dir}'s architecture fitted to the scripted pusher's actions "
             f"at {m['steps']:,} states that the pusher, with the run's exploration noise, visited; {episodes} greedy "
             f"test episodes per evaluation (the scripted pusher itself: {m['scripted']:.3f}).", "",
             "| updates | test reward | ends rewarded | regression loss |", "|---:|---:|---:|---:|"]
    for r in m["rows"]:
        lines.append(f"| {r['updates']} | {r['reward']:.3f} | {r['success']:.2f} | {r['loss']:.4f} |")
    v = m["values"]
    if v:
        lines += ["", f"The run's {m['name']} critic at {v['states']} replayed states where the task is not rewarded: "
                  f"{v['fitted']:.1f} for the fitted actor's actions, {v['own']:.1f} for the run's own actor's, "
                  f"{v['replayed']:.1f} for the replayed actions; the fitted actor's valued above the run's at "
                  f"{100 * v['fitted_above_own']:.0f}% of them."]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("run", type=Path, metavar="RUN_DIR")
    p.add_argument("--task", help="the task (default: the run's intentional task)")
    p.add_argument("--steps", type=int, default=100_000, help="scripted environment steps to label (default 100000)")
    p.add_argument("--updates", type=int, default=40_000, help="regression updates (default 40000)")
    p.add_argument("--eval-every", type=int, default=10_000, help="updates between test evaluations (default 10000)")
    p.add_argument("--episodes", type=int, default=50, help="test episodes per evaluation (default 50)")
    p.add_argument("--seed", type=int, default=0, help="seed of the data, the actor and its batches (default 0)")
    p.add_argument("--save", type=Path, help="write the fitted actor's state_dict here (offline_head.py --actor-state)")
    p.add_argument("--out", type=Path, help="also write the table to this file")
    args = p.parse_args(argv)
    if min(args.steps, args.updates, args.eval_every, args.episodes) < 1:
        p.error("--steps, --updates, --eval-every and --episodes must be at least 1")
    from iu.experiments.files import print_table

    try:
        m = measure(args.run, args.task, args.steps, args.updates, args.eval_every, args.episodes, seed=args.seed,
                    save=args.save)
    except (ValueError, FileNotFoundError) as e:
        print(f"clone_scripted: {e}", file=sys.stderr)
        return 2
    print_table(table(args.run, m, args.episodes), args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
