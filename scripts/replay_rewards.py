#!/usr/bin/env python
"""How often the behaviour reached each task's reward: the replay buffer in a run's checkpoint.

    .venv/bin/python scripts/replay_rewards.py sweeps/fig3-left/k*-s0          # a table, stdout
    .venv/bin/python scripts/replay_rewards.py sweeps/fig3-left/* --out results/paper/fig3-left/replay-rewards.md

For every run folder with a checkpoint (saved with its replay, `save_replay`): the share of
stored transitions whose reward for the intentional task is positive, over the whole buffer and
per window of `--window` transitions in the order they were collected (the buffer holds every
transition until it is full). A task the behaviour never reaches cannot be learned from replay;
one it reaches often but does not learn points at the learner instead. With `--all-tasks`,
one row per task. Reads checkpoints only; writes nothing but `--out`.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from iu.agent.replay import ReplayBuffer
from iu.experiments.checkpoint import CHECKPOINT_NAME, load_checkpoint, read_json
from iu.experiments.files import print_table
from iu.experiments.files import CONFIG_NAME


def replay_rewards(run_dir: Path) -> tuple[dict, list[str], np.ndarray]:
    """(config, task names, rewards (N, K) in collection order) of a run's checkpoint."""
    config = read_json(run_dir / CONFIG_NAME)
    replay = load_checkpoint(run_dir / CHECKPOINT_NAME).get("replay")
    if replay is None:
        raise ValueError(f"{run_dir / CHECKPOINT_NAME} holds no replay (trained with save_replay off)")
    return config, list(config["task_names"]), ReplayBuffer.stored_rewards(replay)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("runs", nargs="+", type=Path, metavar="RUN_DIR")
    p.add_argument("--window", type=int, default=50_000, help="transitions per window (default 50000)")
    p.add_argument("--all-tasks", action="store_true", help="a row per task, not only the intentional one")
    p.add_argument("--out", type=Path, help="write the table to this file (markdown) as well")
    args = p.parse_args(argv)
    if args.window < 1:
        p.error("--window must be positive")
    lines = [f"Share of replayed transitions with a positive reward (%), whole buffer and per "
             f"{args.window} transitions in collection order.", "",
             "| run | task | transitions | rewarded | per window |", "|---|---|---:|---:|---|"]
    found = 0
    for run in args.runs:
        if not (run / CHECKPOINT_NAME).is_file() or not (run / CONFIG_NAME).is_file():
            continue
        try:
            config, names, rewards = replay_rewards(run)
        except ValueError as exc:
            print(f"skipped: {exc}", file=sys.stderr)
            continue
        if not len(rewards):  # a checkpoint from before the first step
            print(f"skipped: {run} has an empty replay", file=sys.stderr)
            continue
        found += 1
        heads = range(len(names)) if args.all_tasks else [int(config["intentional_index"])]
        for i in heads:
            hit = rewards[:, i] > 0
            windows = " ".join(f"{100 * hit[s:s + args.window].mean():.2f}"
                               for s in range(0, len(hit), args.window))
            lines.append(f"| {run.name} | {names[i]} | {len(hit)} | {100 * hit.mean():.2f} | {windows} |")
    if not found:
        print("no run folder with a checkpoint holding a non-empty replay among the arguments", file=sys.stderr)
        return 1
    text = "\n".join(lines) + "\n"
    print_table(text, args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
