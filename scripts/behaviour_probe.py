#!/usr/bin/env python
"""How well each behaviour schedule explores, with one trained run's heads.

    .venv/bin/python scripts/behaviour_probe.py sweeps/default/fig5-left/k43-fixed-s0
    .venv/bin/python scripts/behaviour_probe.py RUN_DIR --schedules fixed uniform --episodes 40 --out probe.md

Loads the run's checkpoint and acts as the training loop does (the followed head's greedy
action plus the run's exploration noise, the head chosen by each `--schedules` entry) for
`--episodes` fresh scenes per schedule, without learning (`--greedy`: without the noise, as in
a test episode). Per schedule: the share of steps with the fist out of the blocks' reach
(between the outer wall and the farthest a block can be, where it touches none), the blocks
moved per episode (by more than 2 cm), and the share of steps rewarded for the intentional
task and (averaged over each group's tasks) for the pairwise near(block, block) and the
one-block pad tasks that the run has, with the number of episodes in which any of them was
(a block left on the pad is rewarded at every later step of its episode). A behaviour that
keeps the fist out of reach writes nothing to the replay for the block tasks to learn from.
Each schedule starts from a fresh
generator (not the run's checkpointed one), and the observation statistics stay as the
checkpoint has them. Reads the checkpoint only; writes nothing but `--out`.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np


def probe(run_dir: Path, schedules: list[str], episodes: int, seed: int = 30_000, greedy: bool = False) -> list[dict]:
    """One row per schedule (see the module's docstring); `greedy`: without exploration noise,
    as in a test episode."""
    import torch

    from iu.agent.behaviour import make_exploration, make_schedule
    from iu.experiments.run import load_run
    from iu.experiments.train import schedule_timing

    torch.set_num_threads(1)
    run = load_run(run_dir)
    if run.config.env is not None:
        raise ValueError(f"{run_dir}: behaviour_probe reads playroom runs only (this one trained on --env)")
    env = run.make_env()
    scene, config = env.unwrapped, env.unwrapped.config
    # The farthest a fist centre can be from the centre and still touch a block: a block pushed
    # against the border, plus the fist's radius. Past it (to the outer wall) it touches none.
    reach = config.block_limit + max(b.half for b in config.blocks) + config.fist_radius
    names, K = run.task_names, len(run.task_names)
    blocks = [n for n in scene.positions() if n not in ("fist", "pad")]
    groups = {
        "intentional": [run.intentional_index],
        "near(block, block)": [i for i, n in enumerate(names)
                               if any(n == f"near({a}, {b})" for a in blocks for b in blocks if a != b)],
        "near(block, pad)": [i for i, n in enumerate(names) if any(n == f"near({a}, pad)" for a in blocks)],
    }
    rows = []
    for name in schedules:
        noise = make_exploration(run.config.agent, env.action_space.shape[0], 0)
        schedule = make_schedule(name, K, run.intentional_index, np.random.default_rng(0),
                                 **schedule_timing(name, run.config.action_repeat))
        out_of_reach, moved, rewards, episode_of = [], [], [], []
        for episode in range(episodes):
            obs, _ = env.reset(seed=seed + episode)
            noise.reset()
            head = schedule.start_episode(obs, run.learner)
            start = scene.positions()
            for _ in range(env.episode_steps):
                action = run.learner.act(obs[None], head)[0]
                obs, _, terminated, truncated, info = env.step(action if greedy else noise(action))
                head = schedule.step(info["rewards"], obs, run.learner)
                rewards.append(info["rewards"] > 0)
                episode_of.append(episode)
                fist = scene.positions()["fist"]
                out_of_reach.append(max(abs(fist[0]), abs(fist[1])) > reach)
                if terminated or truncated:
                    break
            end = scene.positions()
            moved.append(sum(np.linalg.norm(end[b][:2] - start[b][:2]) > 0.02 for b in blocks))
        rewarded, episode_of = np.array(rewards), np.array(episode_of)
        rows.append({"schedule": name, "fist out of reach": float(np.mean(out_of_reach)),
                     "blocks moved per episode": float(np.mean(moved)),
                     **{g: None if not idx else (float(rewarded[:, idx].mean()),
                                                 len(set(episode_of[rewarded[:, idx].any(axis=1)])))
                        for g, idx in groups.items()}})
    return rows


def table(run_dir: Path, rows: list[dict], episodes: int, greedy: bool = False) -> str:
    head = list(rows[0])
    lines = [f"Behaviour schedules with the heads of {run_dir} ({episodes} episodes each"
             f"{', greedy: no exploration noise' if greedy else ''}); the last three columns: the "
             "share of steps rewarded (a group's: averaged over its tasks), and in how many episodes "
             "any of them was.", "",
             "| " + " | ".join(head) + " |", "|---|" + "---:|" * (len(head) - 1)]
    for r in rows:
        cells = [r["schedule"]] + ["-" if r[k] is None else f"{r[k]:.2f}" if k.startswith(("fist", "blocks"))
                                   else f"{100 * r[k][0]:.2f}% ({r[k][1]} ep.)" for k in head[1:]]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    from iu.agent.behaviour import SCHEDULES

    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("run", type=Path, metavar="RUN_DIR")
    p.add_argument("--schedules", nargs="+", default=list(SCHEDULES), choices=list(SCHEDULES),
                   help="behaviour schedules to probe (default: all)")
    p.add_argument("--episodes", type=int, default=20, help="episodes per schedule (default 20)")
    p.add_argument("--greedy", action="store_true", help="act without exploration noise, as a test episode does")
    p.add_argument("--out", type=Path, help="also write the table to this file")
    args = p.parse_args(argv)
    if args.episodes < 1:
        p.error(f"--episodes must be at least 1, got {args.episodes}")
    try:
        text = table(args.run, probe(args.run, args.schedules, args.episodes, greedy=args.greedy), args.episodes,
                     args.greedy)
    except (ValueError, FileNotFoundError) as e:
        print(f"behaviour_probe: {e}", file=sys.stderr)
        return 2
    from iu.experiments.files import print_table

    print_table(text, args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
