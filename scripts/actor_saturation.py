#!/usr/bin/env python
"""How far the actor's heads sit in tanh's flat ends, and whether the critic would turn them back.

    .venv/bin/python scripts/actor_saturation.py sweeps/default/fig3-right/k12-fixed-s0 sweeps/default/fig3-left/k1-fixed-s0
    .venv/bin/python scripts/actor_saturation.py RUN_DIR... --states 4000 --out saturation.md

Loads each run's checkpoint and, at `--states` observations drawn from its replay (it needs a
checkpoint saved with its replay), computes every head's pre-tanh outputs `u_i(s)` (`mu_i =
tanh(u_i)`) and its critic's gradient `dQ_i/da` at `mu_i(s)`. Per run, for the intentional head
and for every head: the median |u|, the share of outputs with |u| > 3 (where tanh' < 0.01: the
critic's gradient reaches the actor scaled by less than a hundredth), the mean tanh'(u), the
median |dQ/da|, and the share of the saturated outputs whose critic gradient points back
towards 0 (the critic would turn that action around; the saturation keeps it from doing so).
Reads the checkpoints only; writes nothing but `--out`.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np


def measure(run_dir: Path, states: int, seed: int = 0) -> dict:
    """One row for `run_dir` (see the module's docstring)."""
    import torch

    from iu.experiments.checkpoint import load_replay
    from iu.experiments.run import load_run

    torch.set_num_threads(1)
    run = load_run(run_dir)
    replay = load_replay(run_dir)
    learner = run.learner
    saturated_at = learner.SATURATED  # the metrics rows' actor_saturation threshold
    stored = np.asarray(replay["data"])[:int(replay["size"]), :learner.obs_dim]
    rows = np.random.default_rng(seed).choice(len(stored), min(states, len(stored)), replace=False)
    x = torch.from_numpy(learner._obs_array(stored[rows]))
    with torch.no_grad():
        u = learner.state.actor.preactivations(x)  # (B, K, A)
    action = torch.tanh(u).requires_grad_(True)
    (grad,) = torch.autograd.grad(learner.state.critic(x, action).sum(), action)
    saturated = u.abs() > saturated_at
    inward = saturated & (torch.sign(grad) != torch.sign(u))

    def stats(sel) -> dict:
        s, n = saturated[:, sel], saturated[:, sel].sum().item()
        return {"median abs u": u[:, sel].abs().median().item(), "abs u > 3": s.float().mean().item(),
                "mean tanh'": (1 - action[:, sel].detach() ** 2).mean().item(),
                "median abs dQ/da": grad[:, sel].abs().median().item(),
                "saturated, critic points back": inward[:, sel].sum().item() / n if n else float("nan")}

    i = run.intentional_index
    return {"run": str(run_dir), "step": run.step, "heads": len(run.task_names),
            "intentional": stats(slice(i, i + 1)), "every head": stats(slice(None))}


def table(rows: list[dict], states: int) -> str:
    keys = list(rows[0]["intentional"])
    lines = [f"The actor's pre-tanh outputs u and the critic's action gradient at {states} replayed states per run "
             f"(intentional head / every head).", "",
             "| run | step | heads | " + " | ".join(keys) + " |", "|---|---:|---:|" + "---:|" * len(keys)]
    for r in rows:
        cells = [f"{r['intentional'][k]:.2f} / {r['every head'][k]:.2f}" for k in keys]
        lines.append(f"| {r['run']} | {r['step']:,} | {r['heads']} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("runs", type=Path, nargs="+", metavar="RUN_DIR")
    p.add_argument("--states", type=int, default=4000, help="replayed observations per run (default 4000)")
    p.add_argument("--out", type=Path, help="also write the table to this file")
    args = p.parse_args(argv)
    if args.states < 1:
        p.error(f"--states must be at least 1, got {args.states}")
    try:
        text = table([measure(r, args.states) for r in args.runs], args.states)
    except (ValueError, FileNotFoundError) as e:
        print(f"actor_saturation: {e}", file=sys.stderr)
        return 2
    from iu.experiments.files import print_table

    print_table(text, args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
