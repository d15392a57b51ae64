#!/usr/bin/env python
"""The learning study's table (docs/learning.md): one row per variant and task count, over seeds.

Run folders are named `<variant>-k<tasks>-s<seed>` (or, inside an `iu sweep` folder,
`k<tasks>-<schedule>-s<seed>`, whose variant is the preset its agent's values are, "paper" or
"default", else the sweep folder's name, then its schedule unless that is "fixed" and no run of the
same variant under another schedule is in the table); the runs of
one variant and task count are its seeds. Per row, at a common budget (`--at`, default the largest step every run of the row
reached): the intentional task's test reward as the mean of each run's last three evaluations
up to the budget (mean over seeds, min-max), its fraction of the scripted pusher's level, the
curve's mean to the budget (the area under the test-reward curve from step 0 to the budget,
divided by the budget: of two runs at one level, the one that got there sooner has the larger),
the mean of every head's last evaluation, the critic's mean Q (replayed actions, every head) against
the value of the greedy policies' measured mean reward (`mean reward / (1 - gamma)`), and the
training rate (environment steps per second of wall time, evaluations included).

    .venv/bin/python scripts/learning_table.py results/learning/*/ [--at 100000] [--out table.md] [--plot curves.png]

`--plot` also draws the intentional task's test reward against steps, one curve per row (mean
over seeds, min-max band), with the scripted pusher's level as a dashed line.

`--tasks "T;T;..."` reports the mean test reward of those heads instead of the intentional one's
(for instance the one-block pad tasks, to compare behaviour schedules under which the intentional
task is not yet learned; `--label` names the column); the scripted level is then drawn only
where `--scripted` gives it.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np

WINDOW = 3


def load(run: Path) -> dict:
    config = json.loads((run / "config.json").read_text())
    rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines() if line.strip()]
    match = re.fullmatch(r"(.+)-k(\d+)-s(\d+)", run.name)
    swept = re.fullmatch(r"k(\d+)-([\w-]+)-s(\d+)", run.name)  # an `iu sweep` run: its sweep is the variant
    if swept:
        variant = _preset_of(config.get("agent", {})) or run.resolve().parent.name
        if swept[2] != "fixed":  # another behaviour schedule is another variant
            variant = f"{variant}, {swept[2]}"
        return {"variant": variant, "tasks": int(swept[1]), "seed": int(swept[3]), "config": config, "rows": rows,
                "path": run, "schedule": swept[2]}
    if not match:
        raise ValueError(f"{run}: run folders are named <variant>-k<tasks>-s<seed> (or an iu sweep's k<tasks>-<schedule>-s<seed>)")
    return {"variant": match[1], "tasks": int(match[2]), "seed": int(match[3]), "config": config, "rows": rows,
            "path": run}


def name_fixed_schedule(runs: list[dict]) -> None:
    """Names the fixed schedule in the variant of a sweep's runs when the same sweep's runs under
    another schedule are in the table too, so that every schedule's row says which it is."""
    scheduled = {run["variant"].rsplit(", ", 1)[0] for run in runs if run.get("schedule", "fixed") != "fixed"}
    for run in runs:
        if run.get("schedule") == "fixed" and run["variant"] in scheduled:
            run["variant"] = f"{run['variant']}, fixed"


def _preset_of(agent: dict) -> str | None:
    """The preset whose values a run's agent has ("paper", "default"), or None if every preset
    differs from it in some learning field (how it computes, its precision, device and learner,
    aside). Values decide, not the recorded preset: the paper preset with every field changed to
    the default agent's is the default agent."""
    import dataclasses

    from iu.agent.config import AGENT_PRESETS, agent_config, stored_agent_config

    stored = dataclasses.asdict(stored_agent_config(agent))
    free = {"precision", "device", "learner", "preset"}
    for name in [stored["preset"], *(n for n in AGENT_PRESETS if n != stored["preset"])]:
        preset = dataclasses.asdict(agent_config(name))
        if all(stored[k] == v for k, v in preset.items() if k not in free):
            return name
    return None


def reported_heads(run: dict, tasks: str | None) -> list[int]:
    """The heads whose test reward a run's row reports: the intentional one, or those `tasks`
    (separated by ';') names, each found as `find_task` finds it. ValueError for a task the run's
    stream does not have."""
    if tasks is None:
        return [run["config"]["intentional_index"]]
    from iu.experiments.train import behaviour_task_names
    from iu.tasks import find_task

    names = run["config"]["task_names"]
    heads = []
    for name in behaviour_task_names(tasks):
        try:
            heads.append(find_task(names, name))
        except ValueError:
            raise ValueError(f"--tasks names {name!r}, which is not a task of {run['path']}'s stream "
                             f"({'; '.join(names)})") from None
    if not heads:
        raise ValueError(f"--tasks names no task: {tasks!r}")
    return heads


def heads_of(run: dict) -> list[int]:
    """The run's reported heads: those main set from --tasks, else the intentional one."""
    return run.get("heads") or reported_heads(run, None)


def reported(run: dict, row: dict) -> float:
    """The reported test reward of one evaluation row: the mean over the run's reported heads."""
    return float(np.mean([row["test_reward"][k] for k in heads_of(run)]))


def summarise(runs: list[dict], at: int | None) -> dict:
    budget = min(r["rows"][-1]["step"] for r in runs) if at is None else at
    finals, areas, heads, q, value, rates, seeds = [], [], [], [], [], [], []
    for run in runs:
        rows = [row for row in run["rows"] if row["step"] <= budget]
        if not rows or rows[-1]["step"] < budget:
            continue
        gamma = run["config"]["agent"]["gamma"]
        curve = [reported(run, row) for row in rows]
        finals.append(np.mean(curve[-WINDOW:]))
        areas.append(curve_mean([row["step"] for row in rows], curve))
        every_head = np.mean(rows[-1]["test_reward"])
        heads.append(every_head)
        q.append(rows[-1].get("q_mean", np.nan))
        value.append(every_head / (1 - gamma))
        rates.append(rows[-1]["step"] / rows[-1]["wall_s"])
        seeds.append(run["seed"])
    return {"step": budget, "seeds": seeds, "final": np.array(finals), "area": np.array(areas), "heads": np.array(heads),
            "q": np.array(q), "value": np.array(value), "rate": np.array(rates)}


def curve_mean(steps: list[int], reward: list[float]) -> float:
    """A test-reward curve's mean over steps 0 to its last: the area under its evaluations
    (trapezoids between them), divided by the last step."""
    steps, reward = np.asarray(steps, dtype=float), np.asarray(reward, dtype=float)
    if len(steps) < 2 or steps[0] != 0:
        return float("nan")  # no curve from step 0 to measure
    return float(np.sum((reward[1:] + reward[:-1]) / 2 * np.diff(steps)) / steps[-1])


def band(x: np.ndarray, digits: int = 3) -> str:
    if not len(x):
        return "-"
    if len(x) == 1:
        return f"{x[0]:.{digits}f}"
    return f"{x.mean():.{digits}f} ({x.min():.{digits}f}-{x.max():.{digits}f})"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("runs", nargs="+", type=Path, help="run folders <variant>-k<tasks>-s<seed>")
    p.add_argument("--at", type=int, help="the budget in environment steps (default: the largest every run reached)")
    p.add_argument("--scripted", type=float, default=None,
                   help="the scripted pusher's level (default: iu eval --scripted on the runs' experiment, deciding as often as the runs do)")
    p.add_argument("--out", type=Path, help="also write the table to this file")
    p.add_argument("--plot", type=Path, help="also draw the learning curves into this PNG (and a PDF beside it)")
    p.add_argument("--tasks", metavar="T;T;...",
                   help="report the mean test reward of these tasks' heads, separated by ';' (default: the intentional task's)")
    p.add_argument("--label", help="the reported column's name in the table and the curves' title (default: the tasks)")
    args = p.parse_args(argv)
    missing = [str(r) for r in args.runs if not r.exists()]
    if missing:  # a folder without config.json is skipped (a glob's plots/), one that is not there is a typo
        print(f"learning_table: no such run folder: {', '.join(missing)}", file=sys.stderr)
        return 2
    try:
        runs = [load(r) for r in args.runs if (r / "config.json").is_file()]
        name_fixed_schedule(runs)
        for run in runs:
            run["heads"] = reported_heads(run, args.tasks)
    except (OSError, ValueError) as exc:
        print(f"learning_table: {exc}", file=sys.stderr)
        return 2
    if not runs:
        print("learning_table: no run folders given", file=sys.stderr)
        return 2
    scripted = args.scripted
    if scripted is None and args.tasks is None:
        from iu.experiments.scripted import scripted_level

        first = runs[0]["config"]  # the pusher deciding as often as the runs do
        repeats = sorted({run["config"].get("action_repeat", 1) for run in runs})
        if len(repeats) > 1:
            print(f"learning_table: the runs hold each action for {', '.join(map(str, repeats))} control steps; "
                  f"give the scripted pusher's level with --scripted", file=sys.stderr)
            return 2
        scripted = scripted_level(first["experiment"], first["task_names"][first["intentional_index"]],
                                  scale=first.get("scale"), action_repeat=repeats[0]).reward
    groups = defaultdict(list)
    for run in runs:
        groups[(run["variant"], run["tasks"])].append(run)
    what = args.label or "intentional"
    if args.tasks is not None and not args.label:
        from iu.experiments.train import behaviour_task_names

        what = "; ".join(behaviour_task_names(args.tasks))
    lines = [f"| variant | tasks | seeds | step | {what}, last {WINDOW} evaluations | of scripted "
             f"({'-' if scripted is None else f'{scripted:.3f}'}) | curve's mean to the step | every head | mean Q | greedy value | steps/s |",
             "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for (variant, tasks), group in sorted(groups.items()):
        s = summarise(group, args.at)
        lines.append(f"| {variant} | {tasks} | {len(s['seeds'])} | {s['step']:,} | {band(s['final'])} | "
                     f"{'-' if scripted is None else band(s['final'] / scripted, 2)} | {band(s['area'])} | {band(s['heads'])} | {band(s['q'], 1)} | "
                     f"{band(s['value'], 1)} | {band(s['rate'], 0)} |")
    text = "\n".join(lines) + "\n"
    from iu.experiments.files import print_table

    print_table(text, args.out)
    if args.plot:
        plot(groups, scripted, args.plot, args.at, args.label)
    return 0


def plot(groups: dict, scripted: float | None, path: Path, at: int | None, label: str | None = None) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig = curves_figure(groups, scripted, at, label)
    fig.savefig(path)
    fig.savefig(path.with_suffix(".pdf"))
    plt.close(fig)


def curves_figure(groups: dict, scripted: float | None, at: int | None, label: str | None = None):
    """The reported test reward (the intentional task's, or the mean of the `--tasks` heads') of
    each (variant, tasks) group: the mean over seeds, a min-max band, and the scripted pusher's
    level where there is one."""
    import matplotlib.pyplot as plt

    from iu.experiments import plots

    fig, ax = plt.subplots(figsize=(7.0, 4.4), dpi=150)
    for n, ((variant, tasks), group) in enumerate(sorted(groups.items())):
        if at is not None:  # as in the table: only the runs that reached the budget
            group = [run for run in group if run["rows"][-1]["step"] >= at]
            if not group:
                continue
        steps = sorted(set.intersection(*({row["step"] for row in run["rows"]} for run in group)))
        if at is not None:
            steps = [s for s in steps if s <= at]
        curves = np.array([[next(reported(run, row) for row in run["rows"] if row["step"] == s) for s in steps]
                           for run in group])
        style = "-" if tasks > 1 else ":"
        ax.plot(steps, curves.mean(0), style, color=f"C{n}", label=f"{variant}, {tasks} task{'s' if tasks != 1 else ''} ({len(group)} seed{'s' if len(group) != 1 else ''})")
        if len(group) > 1:
            ax.fill_between(steps, curves.min(0), curves.max(0), color=f"C{n}", alpha=0.15, linewidth=0)
    if scripted is not None:
        ax.axhline(scripted, color="0.3", linestyle="--", linewidth=1.0, label=f"scripted pusher ({scripted:.3g})")
    first = next(iter(groups.values()))[0]
    names = [first["config"]["task_names"][k] for k in heads_of(first)]
    what = label or (names[0] if len(names) == 1 else "mean of " + "; ".join(names))
    ax.set_title(f"{first['config']['experiment']}: {what}", fontsize=10 if len(what) < 60 else 8)
    ax.set_xlabel(plots.steps_label(*(run["config"].get("action_repeat", 1)
                                      for group in groups.values() for run in group)))
    ax.set_ylabel("test reward (mean per step)")
    plots.reward_ylim(ax)  # from a little below 0: a run that stays at 0 shows above the axis
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=7, frameon=False, loc="best")
    fig.tight_layout()
    return fig


if __name__ == "__main__":
    sys.exit(main())
