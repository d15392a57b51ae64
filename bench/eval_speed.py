"""Evaluation cost: all 43 heads x 10 greedy test episodes, run side by side (one batched actor
forward per control step, the environments stepped in as many threads as torch has) against
the same 430 episodes run one after another (one forward per episode step), in one run, on
the same learner.

    python -m bench.eval_speed [--episodes 10]
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch


def _setup(episodes: int):
    from iu.agent import AgentConfig, Learner
    from iu.experiments.evaluate import Evaluator
    from iu.playroom import PlayroomEnv

    def make_env():
        return PlayroomEnv(blocks=3, pad=True, intentional="gather_to_pad")

    env = make_env()
    heads = len(env.task_names)
    learner = Learner(AgentConfig(), env.observation_space.shape[0], env.action_space.shape[0], heads, seed=0)
    evaluator = Evaluator(make_env, heads, env.intentional_index, episodes, episodes,
                          threads=torch.get_num_threads())
    return env, learner, evaluator


def sequential(env, learner, slot_heads: np.ndarray, seeds: np.ndarray) -> float:
    """The same episodes one at a time: seconds taken."""
    start = time.perf_counter()
    for head, seed in zip(slot_heads, seeds):
        obs, _ = env.reset(seed=int(seed))
        for _ in range(env.config.episode_steps):
            obs, _, _, _, _ = env.step(learner.act(obs[None], head)[0])
    return time.perf_counter() - start


def measure(episodes: int = 10) -> dict:
    """Seconds to evaluate every head for `episodes` episodes, batched and sequential."""
    env, learner, evaluator = _setup(episodes)
    start = time.perf_counter()
    evaluator.run(learner.act, seed=0)
    batched = time.perf_counter() - start
    seeds = np.random.SeedSequence(0).generate_state(len(evaluator.slot_heads))
    seq = sequential(env, learner, evaluator.slot_heads, seeds)
    return {"heads": len(env.task_names), "episodes": episodes, "batched_s": batched,
            "sequential_s": seq, "ratio": seq / batched, "threads": evaluator.threads}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--episodes", type=int, default=10, help="test episodes per head")
    r = measure(parser.parse_args().episodes)
    print(f"{r['heads']} heads x {r['episodes']} episodes: batched ({r['threads']} threads) {r['batched_s']:.2f} s, "
          f"sequential {r['sequential_s']:.2f} s, ratio {r['ratio']:.1f}x (target >= 10x)")


if __name__ == "__main__":
    main()
