#!/usr/bin/env python
"""What the heads of a run attain when composed: each task played by its own actor, by the heads
its critic picks, and by heads picked at random.

    .venv/bin/python scripts/composition.py sweeps/learning/default-task-inputs-segment-fig5-left-k7-s0
    .venv/bin/python scripts/composition.py RUN_DIR... --steps 5,10,20,40 --out composition.md

Loads each run's checkpoint and plays the test episodes of `iu eval` (the same scenes: `--seed`,
`--episodes`, `--intentional-episodes`) three ways: each head's own greedy actor (`iu eval`);
composed by its critic, every STEPS steps the head whose action it values most,
`argmax_j Q_i(s, mu_j(s))`, acting until the next choice (`iu eval --compose STEPS`); the same
among the other heads only (j != i: a head's critic values its own actor too well where that
actor has not learned the task); and, as the baselines that tell the critic's choice from
composition alone, a head drawn uniformly every STEPS steps (the segment schedule's choice,
greedy), from every head and from the other heads. Per head and way: the mean per-step test
reward (and the share of episodes that end rewarded). Reads the checkpoints only; writes nothing
but `--out`.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def measure(run_dir: Path, steps: list[int], episodes: int, intentional_episodes: int, seed: int) -> dict:
    """{"names", "step", "intentional", "columns": {label: (reward, success)}} for one run."""
    import torch

    from iu.experiments.evaluate import ComposedPolicy, Evaluator, random_choice
    from iu.experiments.run import load_run

    torch.set_num_threads(1)
    run = load_run(run_dir)
    learner, K = run.learner, len(run.task_names)
    evaluator = Evaluator(run.make_env, K, run.intentional_index, episodes, intentional_episodes)
    policies = {"own actor": learner.act}
    for c in steps:
        policies[f"critic, {c}"] = ComposedPolicy(learner, c)
    for c in steps:
        policies[f"critic, others, {c}"] = ComposedPolicy(learner, c, others_only=True)
    for c in steps:
        policies[f"random, {c}"] = ComposedPolicy(learner, c, choose=random_choice(K, seed))
    for c in steps:
        policies[f"random, others, {c}"] = ComposedPolicy(learner, c, choose=random_choice(K, seed, others_only=True))
    columns = {}
    for label, policy in policies.items():
        result = evaluator.run(policy, seed=seed)
        columns[label] = (result.reward, result.success)
    return {"names": run.task_names, "step": run.step, "intentional": run.intentional_index, "columns": columns}


def table(run_dir: Path, m: dict, episodes: int, intentional_episodes: int) -> str:
    labels = list(m["columns"])
    lines = [f"{run_dir} at step {m['step']:,}: mean test reward per step (share of episodes ending rewarded); "
             f"{intentional_episodes} episodes of the intentional head (*), {episodes} of each other. "
             "Columns: the head's own actor; composed by its critic, a choice every N steps; the same among "
             "the other heads; a random head every N steps; a random other head every N steps.", "",
             "| task | " + " | ".join(labels) + " |", "|---|" + "---:|" * len(labels)]
    for i, name in enumerate(m["names"]):
        mark = "*" if i == m["intentional"] else ""
        cells = [f"{m['columns'][label][0][i]:.3f} ({m['columns'][label][1][i]:.2f})" for label in labels]
        lines.append(f"| {name}{mark} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("runs", type=Path, nargs="+", metavar="RUN_DIR")
    p.add_argument("--steps", default="10", metavar="N,N,...",
                   help="steps each choice is held, separated by commas (default 10)")
    p.add_argument("--episodes", type=int, default=10, help="test episodes per head (default 10)")
    p.add_argument("--intentional-episodes", type=int, default=50,
                   help="test episodes of the intentional head (default 50)")
    p.add_argument("--seed", type=int, default=12345, help="seed of the test scenes (default: iu eval's)")
    p.add_argument("--out", type=Path, help="also write the tables to this file")
    args = p.parse_args(argv)
    try:
        steps = [int(s) for s in args.steps.split(",")]
    except ValueError:
        p.error(f"--steps must be whole numbers separated by commas, got {args.steps!r}")
    if min(steps) < 1 or min(args.episodes, args.intentional_episodes) < 1:
        p.error("--steps, --episodes and --intentional-episodes must be at least 1")
    from iu.experiments.files import print_table

    texts = []
    for run_dir in args.runs:
        try:
            m = measure(run_dir, steps, args.episodes, args.intentional_episodes, args.seed)
        except (ValueError, FileNotFoundError) as e:
            print(f"composition: {e}", file=sys.stderr)
            return 2
        texts.append(table(run_dir, m, args.episodes, args.intentional_episodes))
    print_table("\n".join(texts), args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
