#!/usr/bin/env python
"""How much of a pad task a head has learned from its end backwards: test episodes that start
with some blocks already at the pad.

    .venv/bin/python scripts/pad_stages.py sweeps/learning/default-task-inputs-segment-fig5-left-k7-s0
    .venv/bin/python scripts/pad_stages.py RUN_DIR --task "near(red, pad) & near(blue, pad)" --episodes 30 --out stages.md

Loads the run's checkpoint and plays greedy test episodes (no exploration noise, as an
evaluation does) of one head (`--task`, default the intentional one) from scenes where j of the
blocks start at the pad, for j = 0 (a normal test scene) up to every block. Each episode draws a
normal scene, then moves j blocks (a random choice of which, the same for every head) onto fixed
spots at the pad, well inside near(block, pad)'s reach; the fist starts where the scene put it,
redrawn while it would touch a moved block. Per j: the mean per-step reward of the head's task,
the share of episodes that end with the task rewarded, the mean number of blocks at the pad at
the start and at the end, and for reference the mean reward of the same scenes with the fist
held still (what the scene gives without acting). A head that has learned only the last stage of gather_to_pad keeps
three blocks there (j = 3) or brings the last one (j = 2) but not more; a head that has learned
nothing scores only what the scene gives it. Reads the checkpoint only; writes nothing but `--out`.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

# Pad-relative spots of the blocks moved to the pad: at most 0.095 m from its centre (near: < 0.15 m)
# and 0.13 m or more apart (blocks are 0.12 m wide; a corner pad's centre sits 0.06 m inside the
# square the block centres may reach).
SPOTS = ((0.05, 0.05), (-0.08, 0.05), (0.05, -0.08))


def stage_rows(run_dir: Path, task: str | None, episodes: int, seed: int = 40_000) -> tuple[str, int, list[dict]]:
    """The head's task name, the checkpoint's step and one row per number of blocks started at the pad."""
    import torch

    from iu.experiments.run import load_run

    torch.set_num_threads(1)
    run = load_run(run_dir)
    if run.config.env is not None:
        raise ValueError(f"{run_dir}: pad_stages reads playroom runs only (this one trained on --env)")
    env = run.make_env()
    scene, config = env.unwrapped, env.unwrapped.config
    if not config.pad:
        raise ValueError(f"{run_dir}: its scene has no pad")
    head = run.intentional_index if task is None else run.head_index(task)
    colours = list(config.colours)
    pad = np.array(config.pad_xy)
    if len(colours) > len(SPOTS):
        raise ValueError(f"pad_stages places at most {len(SPOTS)} blocks at the pad; the scene has {len(colours)}")
    spots = [tuple(pad + np.array(s)) for s in SPOTS[:len(colours)]]
    zero = np.zeros(env.action_space.shape, dtype=env.action_space.dtype)
    reach = config.fist_radius + max(b.radius_xy for b in config.blocks) + 0.01

    def at_pad() -> int:
        pos = scene.positions()
        return sum(np.linalg.norm(pos[c][:2] - pad) < config.eps_near for c in colours)

    def play(layout: dict, act) -> tuple[int, list[float], int]:
        """One episode from `layout` with actions `act(obs)`: blocks at the pad at its start, the
        head's rewards, blocks at the pad at its end."""
        obs, _ = env.reset(seed=None, options=layout)
        first, rewards = at_pad(), []
        for _ in range(env.episode_steps):
            obs, _, terminated, truncated, info = env.step(act(obs))
            rewards.append(float(info["rewards"][head]))
            if terminated or truncated:
                break
        return first, rewards, at_pad()

    rows = []
    for j in range(len(colours) + 1):
        rng = np.random.default_rng(seed + j)
        reward, success, start, end, at_rest = [], [], [], [], []
        for episode in range(episodes):
            moved = rng.choice(len(colours), size=j, replace=False)
            options = {colours[m]: spots[k] for k, m in enumerate(moved)}
            for attempt in range(100):
                env.reset(seed=int(rng.integers(2**31)))
                fist = scene.positions()["fist"][:2]
                if all(np.linalg.norm(fist - np.array(p)) > reach for p in options.values()):
                    break
            else:
                raise ValueError("could not draw a fist position clear of the blocks at the pad")
            layout = {**{c: tuple(scene.positions()[c][:2]) for c in colours if c not in options}, **options,
                      "fist": tuple(fist)}
            first, rewards, last = play(layout, lambda obs: run.learner.act(obs[None], head)[0])
            start.append(first)
            reward.append(np.mean(rewards))
            success.append(rewards[-1] > 0)
            end.append(last)
            at_rest.append(np.mean(play(layout, lambda obs: zero)[1]))
        rows.append({"blocks started at the pad": j, "mean reward": float(np.mean(reward)),
                     "ends rewarded": float(np.mean(success)), "at the pad at the start": float(np.mean(start)),
                     "at the pad at the end": float(np.mean(end)), "fist at rest: mean reward": float(np.mean(at_rest))})
    return run.task_names[head], run.step, rows


def table(run_dir: Path, task: str, step: int, rows: list[dict], episodes: int) -> str:
    keys = list(rows[0])
    lines = [f"Greedy episodes of the {task} head of {run_dir} at step {step:,} ({episodes} per row) from scenes "
             "with some blocks already at the pad; the last column: the same scenes with the fist held still.", "", "| " + " | ".join(keys) + " |", "|" + "---:|" * len(keys)]
    for r in rows:
        lines.append(f"| {r[keys[0]]} | " + " | ".join(f"{r[k]:.2f}" for k in keys[1:]) + " |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("run", type=Path, metavar="RUN_DIR")
    p.add_argument("--task", help="the head to play (default: the run's intentional task)")
    p.add_argument("--episodes", type=int, default=30, help="episodes per number of blocks at the pad (default 30)")
    p.add_argument("--out", type=Path, help="also write the table to this file")
    args = p.parse_args(argv)
    if args.episodes < 1:
        p.error(f"--episodes must be at least 1, got {args.episodes}")
    try:
        task, step, rows = stage_rows(args.run, args.task, args.episodes)
    except (ValueError, FileNotFoundError) as e:
        print(f"pad_stages: {e}", file=sys.stderr)
        return 2
    from iu.experiments.files import print_table

    print_table(table(args.run, task, step, rows, args.episodes), args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
