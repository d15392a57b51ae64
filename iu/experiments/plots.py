"""Figures and a summary table of a sweep (the paper's figures 3-5) or of one run (figure 4).

`plot_sweep(sweep_dir)` writes, into `<sweep_dir>/plots/` by default, each as PNG and PDF:

- `intentional-<schedule>`: the intentional task's test reward against environment steps, one
  curve per task count ("DDPG (1 task)", "IU, 6 tasks", ...), the mean over seeds with a band
  from the minimum to the maximum seed (SPEC section 4, the paper's figures 3 and 5);
- `schedules-k<K>`: when the sweep has several schedules, one curve per schedule at the largest
  task count that every schedule has;
- `heads-<run>`: every head's test reward of one run (figure 4), the intentional head in red,
  with its first evaluation dotted (the "initial level" each head should improve on);
- `heads.csv` and a table in `summary.md`: which heads of every run improved on their initial
  level at the summary's step (the paper's figure-4 claim; `improved_heads` says how);
- `summary.csv` and `summary.md`: per schedule and task count, the intentional task's final
  test reward (mean, min, max over seeds), its success, the seeds and the steps reached, and
  every head's mean test reward; where the groups end at different steps, also
  `summary-common.csv` (and a second table in summary.md): every group at the last step that
  every run of the folder has reached, so that task counts compare at equal budgets.

Runs of different lengths (an unfinished run) are aligned on their evaluation steps: at each
step the mean, min and max are over the seeds that have reached it; the curve is solid where
every seed has, dashed where some are missing, and the legend says from which step. The summary
reports the last step that every seed of a group has reached ("common final step").

Everything here reads only the run folders' config.json and metrics.jsonl (no torch), and every
file is written atomically.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import functools
import io
import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from iu.experiments import presets
from iu.experiments.files import CONFIG_NAME, atomic_write_bytes, check_run_config, read_text
from iu.experiments.metrics import METRICS_NAME, read_metrics_file

FORMATS = ("png", "pdf")
SUMMARY_FIELDS = ["experiment", "schedule", "tasks", "label", "seeds", "step", "max_step",
                  "reward_mean", "reward_min", "reward_max", "success_mean", "success_min",
                  "success_max", "initial_reward_mean", "all_heads_mean", "all_heads_initial_mean",
                  "recent_mean", "recent_min", "recent_max"]
HEADS_FIELDS = ["experiment", "schedule", "tasks", "seed", "step", "heads", "improved",
                "improved_heads", "not_improved_heads"]
INTENTIONAL_COLOUR = "tab:red"
IMPROVED_MARGIN = 0.1
IMPROVED_WINDOW = 3


@dataclass
class RunData:
    """One run folder's config and its evaluations (E rows, K heads)."""

    path: Path
    experiment: str  # the preset, or for an --env run the Gymnasium id
    tasks: int
    seed: int
    schedule: str
    steps: int
    task_names: list[str]
    intentional: int
    step: np.ndarray  # (E,)
    reward: np.ndarray  # (E, K)
    success: np.ndarray  # (E, K)
    scale: float | None = None  # the arena scale the run trained in (None: the preset's)
    env: bool = False  # an --env run (not the playroom: no scripted reference)
    composed: np.ndarray | None = None  # (E, K): composed_test_reward (--eval-compose), NaN where not tested
    action_repeat: int = 1  # control steps per decision (--action-repeat): its steps count decisions

    @property
    def name(self) -> str:
        return self.path.name

    @property
    def intentional_task(self) -> str:
        return self.task_names[self.intentional]

    def up_to(self, max_step: int) -> "RunData":
        """The evaluations at steps <= max_step only."""
        keep = self.step <= max_step
        return dataclasses.replace(self, step=self.step[keep], reward=self.reward[keep], success=self.success[keep],
                                   composed=None if self.composed is None else self.composed[keep])


def read_metrics_rows(run_dir: str | Path) -> list[dict]:
    """metrics.jsonl's rows; a half-written last line of a live run is left out."""
    return read_metrics_file(Path(run_dir) / METRICS_NAME)


def load_run_data(run_dir: str | Path) -> RunData:
    """A run folder's config.json and metrics.jsonl; ValueError if it is not a run folder."""
    run_dir = Path(run_dir)
    if not (run_dir / CONFIG_NAME).is_file():
        raise ValueError(f"{run_dir} is not a run folder (no {CONFIG_NAME})")
    try:
        config = json.loads(read_text(run_dir / CONFIG_NAME))
    except json.JSONDecodeError as exc:
        raise ValueError(f"{run_dir / CONFIG_NAME} is not valid JSON: {exc}") from None
    config = check_run_config(config, run_dir / CONFIG_NAME)
    for key in ("experiment", "tasks", "seed", "steps"):
        if key not in config:
            raise ValueError(f"{run_dir / CONFIG_NAME} has no {key}")
    rows = read_metrics_rows(run_dir)
    k = len(config["task_names"])
    try:
        reward = np.array([r["test_reward"] for r in rows], dtype=float).reshape(len(rows), k)
        success = np.array([r["test_success"] for r in rows], dtype=float).reshape(len(rows), k)
    except (KeyError, TypeError, ValueError):
        raise ValueError(f"{run_dir / METRICS_NAME}: a row has no test_reward and test_success for "
                         f"the run's {k} tasks") from None
    composed = None
    if any("composed_test_reward" in r for r in rows):
        try:
            composed = np.array([r.get("composed_test_reward") or [np.nan] * k for r in rows], dtype=float)
            composed = composed.reshape(len(rows), k)
        except (TypeError, ValueError):
            raise ValueError(f"{run_dir / METRICS_NAME}: a row's composed_test_reward is not one value for each "
                             f"of the run's {k} tasks") from None
    scale = config.get("scale")
    if scale is not None and (isinstance(scale, bool) or not isinstance(scale, (int, float))):
        raise ValueError(f"{run_dir / CONFIG_NAME}: scale must be a number, got {scale!r}")
    repeat = config.get("action_repeat", 1)  # absent: a run from before --action-repeat, which held none
    try:
        presets.decisions_per_episode(repeat)  # what train accepts
    except ValueError as e:
        raise ValueError(f"{run_dir / CONFIG_NAME}: {e}") from None
    return RunData(
        path=run_dir,
        experiment=config.get("env") or config["experiment"],
        tasks=int(config["tasks"]),
        seed=int(config["seed"]),
        schedule=config.get("schedule", "fixed"),
        steps=int(config["steps"]),
        task_names=list(config["task_names"]),
        intentional=int(config["intentional_index"]),
        step=_nominal_steps(np.array([r["step"] for r in rows], dtype=np.int64), config),
        reward=reward,
        success=success,
        scale=scale,
        env=config.get("env") is not None,
        composed=composed,
        action_repeat=repeat,
    )


def _nominal_steps(steps: np.ndarray, config: dict) -> np.ndarray:
    """The steps an --env run's evaluations stand for: the multiple of eval_every each followed
    (its episodes may end past it), the last one the budget; so that seeds line up. The
    playroom's evaluations are at those steps already."""
    every, budget = config.get("eval_every"), config.get("steps")
    if config.get("env") is None or not isinstance(every, int) or not isinstance(budget, int) or every < 1:
        return steps
    nominal = (steps // every) * every
    return np.where(steps >= budget, budget, nominal)


def load_sweep(sweep_dir: str | Path) -> list[RunData]:
    """Every run folder directly inside `sweep_dir` (those with a config.json), by name."""
    sweep_dir = Path(sweep_dir)
    if not sweep_dir.is_dir():
        raise ValueError(f"{sweep_dir} is not a folder")
    runs = [load_run_data(d) for d in sorted(sweep_dir.iterdir()) if (d / CONFIG_NAME).is_file()]
    if not runs:
        raise ValueError(f"{sweep_dir} holds no run folders (folders with a {CONFIG_NAME})")
    return runs


def curve_label(tasks: int) -> str:
    """The paper's legend: "DDPG (1 task)" or "IU, K tasks"."""
    return "DDPG (1 task)" if tasks == 1 else f"IU, {tasks} tasks"


@dataclass
class Curve:
    """The intentional head's test reward of a group of seeds, aligned on evaluation steps."""

    step: np.ndarray  # (S,) every step some seed has reached
    mean: np.ndarray
    low: np.ndarray
    high: np.ndarray
    count: np.ndarray  # seeds that have reached each step
    seeds: int

    @property
    def partial_from(self) -> int | None:
        """The first step that not every seed has reached (None if all have all steps)."""
        missing = np.nonzero(self.count < self.seeds)[0]
        return int(self.step[missing[0]]) if missing.size else None


def aggregate(runs: list[RunData], *, head: int | None = None, field: str = "reward") -> Curve:
    """Mean, min and max over `runs` (seeds) of one head's `field` at every evaluation step."""
    runs = [r for r in runs if r.step.size]
    steps = np.unique(np.concatenate([r.step for r in runs])) if runs else np.zeros(0, np.int64)
    values = np.full((len(runs), steps.size), np.nan)
    for i, run in enumerate(runs):
        h = run.intentional if head is None else head
        column = getattr(run, field)[:, h]
        values[i, np.searchsorted(steps, run.step)] = column
    count = np.sum(~np.isnan(values), axis=0)
    # every step has at least one seed, so no all-NaN column reaches nanmean/nanmin/nanmax
    mean = np.nanmean(values, axis=0) if runs else np.zeros(0)
    low = np.nanmin(values, axis=0) if runs else np.zeros(0)
    high = np.nanmax(values, axis=0) if runs else np.zeros(0)
    return Curve(steps, mean, low, high, count, len(runs))


def _group(runs: list[RunData]) -> dict[tuple[str, int], list[RunData]]:
    groups: dict[tuple[str, int], list[RunData]] = {}
    for run in sorted(runs, key=lambda r: (r.schedule, r.tasks, r.seed)):
        groups.setdefault((run.schedule, run.tasks), []).append(run)
    return groups


def _schedules(runs: list[RunData]) -> list[str]:
    seen: list[str] = []
    for run in runs:
        if run.schedule not in seen:
            seen.append(run.schedule)
    return sorted(seen, key=lambda s: (s != "fixed", s))


# --- figures -----------------------------------------------------------------------------------


def _figure(width: float, height: float):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, height), layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def _steps_formatter():
    from matplotlib.ticker import FuncFormatter

    def fmt(x: float, _pos=None) -> str:
        if x == 0:
            return "0"
        if abs(x) >= 1e6:
            return f"{x / 1e6:g}M"
        if abs(x) >= 1e3:
            return f"{x / 1e3:g}k"
        return f"{x:g}"

    return FuncFormatter(fmt)


def _save(fig, out_dir: Path, stem: str) -> list[Path]:
    paths = []
    for fmt in FORMATS:
        buf = io.BytesIO()
        fig.savefig(buf, format=fmt, dpi=150, bbox_inches="tight", pad_inches=0.08)
        path = out_dir / f"{stem}.{fmt}"
        atomic_write_bytes(path, buf.getvalue())
        paths.append(path)
    return paths


def _draw_curve(ax, curve: Curve, label: str, colour) -> bool:
    """Mean line (solid where every seed has the step, dashed where some do not) and the
    min-max band; returns whether some seeds are missing at some steps."""
    if not curve.step.size:
        return False
    partial = curve.partial_from
    label += f", {curve.seeds} seed" + ("s" if curve.seeds != 1 else "")
    if partial is not None:
        fewer = int(curve.count[np.searchsorted(curve.step, partial)])
        label += f" ({fewer} from step {_steps_formatter()(partial)})"
    ax.fill_between(curve.step, curve.low, curve.high, color=colour, alpha=0.2, linewidth=0)
    full = np.where(curve.count == curve.seeds, curve.mean, np.nan)
    if partial is not None:
        ax.plot(curve.step, curve.mean, color=colour, linestyle="--", linewidth=1.2)
    ax.plot(curve.step, full, color=colour, linewidth=1.8, label=label,
            marker="o" if curve.step.size == 1 or np.sum(curve.count == curve.seeds) == 1 else None,
            markersize=3)
    return partial is not None


MIN_REWARD_SPAN = 0.05
"""The smallest y range a reward axis shows: rounding noise (1e-17) or a reward of 0.001 is not
blown up to fill a panel."""


def reward_ylim(ax, *, unit: bool = False) -> None:
    """From 0 (or below, for negative rewards) to the data's top, at least MIN_REWARD_SPAN;
    `unit`: [0, 1] when the data lies in it (the per-head panels, so they compare at a glance)."""
    lo, hi = ax.dataLim.intervaly
    if not (np.isfinite(lo) and np.isfinite(hi)):
        return
    bottom = min(0.0, lo)
    top = max(hi, bottom + MIN_REWARD_SPAN)
    if unit and bottom >= 0.0 and top <= 1.0:
        top = 1.0
    pad = 0.03 * (top - bottom)
    ax.set_ylim(bottom - pad, top + pad)


def steps_label(*action_repeats: int) -> str:
    """The x axis of curves over training steps of runs that hold each action these numbers of
    control steps: decisions where an action is held longer."""
    repeats = set(action_repeats)
    if repeats <= {1}:
        return "environment steps"
    if len(repeats) == 1:
        return f"decisions (each held {repeats.pop()} x 0.05 s)"
    return "decisions (environment steps of the agent)"  # one step of every run is one update


def _finish_axes(ax, any_partial: bool, fig, runs: list[RunData]) -> None:
    ax.set_xlabel(steps_label(*(run.action_repeat for run in runs)))
    ax.set_ylabel("test reward (mean per step)")
    ax.xaxis.set_major_formatter(_steps_formatter())
    reward_ylim(ax)
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best", fontsize=8, frameon=False)
    note = "mean over seeds; band: min to max over seeds"
    if any_partial:
        note += "; dashed: not every seed has reached these steps (unfinished runs)"
    fig.text(0.5, -0.01, note, ha="center", va="top", fontsize=7, color="0.35")


def scripted_reference(run: RunData):
    """The scripted pusher's level (`iu.experiments.scripted`) on a run's intentional task in
    its scene, deciding as often as the run does (its --action-repeat), or None where the pusher
    does not solve that task (or the run is not the playroom's)."""
    if run.env:
        return None
    return _scripted_reference(run.experiment, run.intentional_task, run.scale, run.action_repeat)


@functools.lru_cache(maxsize=32)
def _scripted_reference(experiment: str, task: str, scale: float | None, action_repeat: int = 1):
    from iu.experiments.scripted import scripted_level

    try:
        return scripted_level(experiment, task, scale=scale, action_repeat=action_repeat)
    except ValueError:
        return None


def plot_intentional(runs: list[RunData], out_dir: Path, schedule: str, reference=None) -> list[Path]:
    """Figures 3/5: the intentional task's test reward, one curve per task count; `reference`
    (a `ScriptedLevel`) is drawn as a dashed line, what a scripted pusher attains."""
    groups = {k: v for k, v in _group(runs).items() if k[0] == schedule}
    first = next(iter(groups.values()))[0]
    fig = _figure(6.4, 4.2)
    ax = fig.add_subplot()
    any_partial = False
    for i, ((_, tasks), group) in enumerate(sorted(groups.items(), key=lambda kv: kv[0][1])):
        any_partial |= _draw_curve(ax, aggregate(group), curve_label(tasks), f"C{i}")
    _draw_reference(ax, reference)
    title = f"{first.experiment}: {first.intentional_task}"
    if schedule != "fixed":
        title += f" (schedule {schedule})"
    ax.set_title(title)
    _finish_axes(ax, any_partial, fig, [run for group in groups.values() for run in group])
    return _save(fig, out_dir, f"intentional-{schedule}")


def _draw_reference(ax, reference) -> None:
    """The scripted pusher's level (a `ScriptedLevel`, or None: nothing) as a dashed line, labelled
    with 3 significant digits (fig5-right's 0.047 is not 0.05)."""
    if reference is not None:
        every = "" if reference.action_repeat == 1 else f", deciding every {reference.action_repeat} x 0.05 s"
        ax.axhline(reference.reward, color="0.3", linestyle="--", linewidth=1.0,
                   label=f"scripted pusher ({reference.reward:.3g}, {reference.episodes} episodes{every})")


def plot_schedules(runs: list[RunData], out_dir: Path, reference=None) -> list[Path]:
    """Schedules compared at the largest task count that every schedule has (empty if < 2), with
    the scripted pusher's level as in `plot_intentional`."""
    schedules = _schedules(runs)
    if len(schedules) < 2:
        return []
    common = set.intersection(*({r.tasks for r in runs if r.schedule == s} for s in schedules))
    if not common:
        return []
    tasks = max(common)
    fig = _figure(6.4, 4.2)
    ax = fig.add_subplot()
    any_partial = False
    for i, schedule in enumerate(schedules):
        group = [r for r in runs if r.schedule == schedule and r.tasks == tasks]
        any_partial |= _draw_curve(ax, aggregate(group), schedule, f"C{i}")
    _draw_reference(ax, reference)
    ax.set_title(f"{runs[0].experiment}: {runs[0].intentional_task}, "
                 f"{curve_label(tasks)}: behaviour schedules")
    _finish_axes(ax, any_partial, fig, [r for r in runs if r.tasks == tasks])
    return _save(fig, out_dir, f"schedules-k{tasks}")


def plot_heads(run: RunData, out_dir: Path) -> list[Path]:
    """Figure 4: every head's test reward of one run in a grid of small panels."""
    k = len(run.task_names)
    cols = min(k, max(1, math.ceil(math.sqrt(k))))
    rows = math.ceil(k / cols)
    fig = _figure(max(4.0, 2.3 * cols), max(2.6, 1.75 * rows + 0.6))
    axes = fig.subplots(rows, cols, sharex=True, squeeze=False)
    for i in range(rows * cols):
        ax = axes[i // cols][i % cols]
        if i >= k:
            ax.set_visible(False)
            continue
        intentional = i == run.intentional
        colour = INTENTIONAL_COLOUR if intentional else "tab:blue"
        if run.step.size:
            ax.plot(run.step, run.reward[:, i], color=colour, linewidth=2.0 if intentional else 1.2,
                    marker="o" if run.step.size == 1 else None, markersize=3)
            ax.axhline(run.reward[0, i], color="0.5", linestyle=":", linewidth=0.8)
            if run.composed is not None and np.isfinite(run.composed[:, i]).any():
                tested = np.isfinite(run.composed[:, i])
                ax.plot(run.step[tested], run.composed[tested, i], color=colour, linestyle="--", linewidth=1.0,
                        alpha=0.8, marker="o" if tested.sum() == 1 else None, markersize=3)
            reward_ylim(ax, unit=True)
        if i + cols >= k:  # the lowest panel of its column carries the step labels
            ax.xaxis.set_tick_params(labelbottom=True)
        ax.set_title(run.task_names[i] + (" (intentional)" if intentional else ""), fontsize=7,
                     color=colour if intentional else "black",
                     fontweight="bold" if intentional else "normal")
        ax.tick_params(labelsize=6)
        ax.xaxis.set_major_formatter(_steps_formatter())
        ax.grid(True, alpha=0.3)
        if intentional:
            for spine in ax.spines.values():
                spine.set_edgecolor(INTENTIONAL_COLOUR)
                spine.set_linewidth(1.5)
    fig.supxlabel(steps_label(run.action_repeat), fontsize=9)
    fig.supylabel("test reward (mean per step)", fontsize=9)
    composed = "; dashed: played composed by the head's critic" if run.composed is not None else ""
    fig.suptitle(f"{run.experiment}, {run.name}: the {k} heads' test rewards (intentional head in "
                 f"red; dotted: first evaluation{composed})", fontsize=10)
    return _save(fig, out_dir, f"heads-{run.name}")


# --- the summary table ---------------------------------------------------------------------------


def common_step(runs: list[RunData]) -> int | None:
    """The last evaluation step that every run has reached (None if they share none)."""
    steps = [set(r.step.tolist()) for r in runs if r.step.size]
    common = set.intersection(*steps) if steps else set()
    return int(max(common)) if common else None


def summarise(runs: list[RunData], at_step: int | None = None) -> list[dict]:
    """Per schedule and task count: the intentional head at the common final step (the last
    evaluation step every seed with metrics has reached), over seeds. With `at_step`, every
    group at that step instead (`common_step(runs)`: task counts compared at equal budgets)."""
    table = []
    order = {s: i for i, s in enumerate(_schedules(runs))}
    for (schedule, tasks), group in sorted(_group(runs).items(), key=lambda kv: (order[kv[0][0]], kv[0][1])):
        group = [r for r in group if r.step.size]
        if not group:
            continue
        step = common_step(group)
        if at_step is not None:
            if not all(at_step in r.step for r in group):
                continue
            step = at_step
        finals, successes, all_heads, recent = [], [], [], []
        for run in group:
            idx = run.step.tolist().index(step) if step is not None else run.step.size - 1
            finals.append(run.reward[idx, run.intentional])
            recent.append(np.mean(run.reward[max(idx + 1 - IMPROVED_WINDOW, 0):idx + 1, run.intentional]))
            successes.append(run.success[idx, run.intentional])
            all_heads.append(np.mean(run.reward[idx]))
        table.append({
            "experiment": group[0].experiment,
            "schedule": schedule,
            "tasks": tasks,
            "label": curve_label(tasks),
            "seeds": len(group),
            "step": step if step is not None else int(min(r.step[-1] for r in group)),
            "max_step": int(max(r.step[-1] for r in group)),
            "reward_mean": float(np.mean(finals)),
            "reward_min": float(np.min(finals)),
            "reward_max": float(np.max(finals)),
            "success_mean": float(np.mean(successes)),
            "success_min": float(np.min(successes)),
            "success_max": float(np.max(successes)),
            "initial_reward_mean": float(np.mean([r.reward[0, r.intentional] for r in group])),
            # every head's test reward, averaged over heads then seeds: how much of the whole
            # task stream the run has learned (the schedules differ in this, too)
            "all_heads_mean": float(np.mean(all_heads)),
            "all_heads_initial_mean": float(np.mean([np.mean(r.reward[0]) for r in group])),
            # each seed's mean over its last evaluations up to the step (one evaluation is 50
            # test episodes of one policy snapshot; the policy still moves between them)
            "recent_mean": float(np.mean(recent)),
            "recent_min": float(np.min(recent)),
            "recent_max": float(np.max(recent)),
        })
    return table


def improved_heads(run: RunData, step: int, window: int = IMPROVED_WINDOW,
                   margin: float = IMPROVED_MARGIN) -> np.ndarray:
    """(K,) bool: head i's test reward, averaged over the last `window` evaluations up to
    `step` (its first evaluation, the initial level, left out), exceeds the initial level by
    more than `margin`. The average keeps one lucky evaluation (10 test episodes a head) from
    counting; with the first evaluation only, no head has improved."""
    later = (run.step <= step) & (run.step > run.step[0])
    if not later.any():
        return np.zeros(run.reward.shape[1], dtype=bool)
    recent = run.reward[later][-window:].mean(axis=0)
    return recent > run.reward[0] + margin


def heads_table(runs: list[RunData], summary: list[dict]) -> list[dict]:
    """One row per run: its improved heads at its group's step in `summary` (`summarise`);
    `improved_heads` and `not_improved_heads` are lists of task names (joined by "; " in heads.csv)."""
    steps = {(row["schedule"], row["tasks"]): row["step"] for row in summary}
    rows = []
    for (schedule, tasks), group in _group(runs).items():
        if (schedule, tasks) not in steps:
            continue
        for run in group:
            better = improved_heads(run, steps[schedule, tasks])
            rows.append({
                "experiment": run.experiment, "schedule": schedule, "tasks": tasks, "seed": run.seed,
                "step": steps[schedule, tasks], "heads": len(better), "improved": int(better.sum()),
                "improved_heads": [n for n, b in zip(run.task_names, better) if b],
                "not_improved_heads": [n for n, b in zip(run.task_names, better) if not b],
            })
    return rows


def _heads_md(rows: list[dict]) -> list[str]:
    lines = [f"Heads that improved on their initial level (figure 4): the mean of a head's test "
             f"reward over its last {IMPROVED_WINDOW} evaluations up to the step above exceeds "
             f"its first evaluation by more than {IMPROVED_MARGIN}.", "",
             "| schedule | tasks | step | improved, per seed | in every seed | in no seed |",
             "|---|---|---:|---|---:|---|"]
    groups: dict[tuple[str, int], list[dict]] = {}
    for row in rows:
        groups.setdefault((row["schedule"], row["tasks"]), []).append(row)
    for (schedule, tasks), group in groups.items():
        sets = [set(r["improved_heads"]) for r in group]
        every = set.intersection(*sets)
        # in task order: a head no seed improved is among the first seed's not-improved heads
        never = [n for n in group[0]["not_improved_heads"] if not any(n in s for s in sets)]
        per_seed = ", ".join(str(r["improved"]) for r in group)
        lines.append(f"| {schedule} | {curve_label(tasks)} | {group[0]['step']} | {per_seed} of "
                     f"{group[0]['heads']} | {len(every)} | {'; '.join(never) or '-'} |")
    return lines


def _csv(table: list[dict], path: Path, fields: list[str] = SUMMARY_FIELDS) -> Path:
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=fields, lineterminator="\n")
    writer.writeheader()
    for row in table:
        writer.writerow({k: repr(v) if isinstance(v, float) else "; ".join(v) if isinstance(v, list) else v
                         for k, v in row.items()})
    atomic_write_bytes(path, buf.getvalue().encode())
    return path


def _md_rows(table: list[dict]) -> list[str]:
    lines = ["| schedule | tasks | seeds | step | test reward mean | min | max | success | initial "
             f"| last {IMPROVED_WINDOW} evaluations: mean (min-max) | all heads | all heads initial |",
             "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for row in table:
        step = f"{row['step']}" + (f" (max {row['max_step']})" if row["max_step"] != row["step"] else "")
        lines.append(
            f"| {row['schedule']} | {row['label']} | {row['seeds']} | {step} | "
            f"{row['reward_mean']:.3f} | {row['reward_min']:.3f} | {row['reward_max']:.3f} | "
            f"{row['success_mean']:.2f} | {row['initial_reward_mean']:.3f} | "
            f"{row['recent_mean']:.3f} ({row['recent_min']:.3f}-{row['recent_max']:.3f}) | "
            f"{row['all_heads_mean']:.3f} | {row['all_heads_initial_mean']:.3f} |"
        )
    return lines


def write_summary(table: list[dict], out_dir: Path, title: str,
                  common: list[dict] | None = None, heads: list[dict] | None = None) -> list[Path]:
    """summary.csv and summary.md from `summarise(runs)`; with `common` (`summarise(runs,
    at_step=common_step(runs))`) also summary-common.csv and a second table in summary.md;
    with `heads` (`heads_table`) also heads.csv and its table in summary.md."""
    written = [_csv(table, out_dir / "summary.csv")]
    lines = [f"# {title}", "",
             "Intentional task's test reward (mean per step) at the common final step (the last "
             "evaluation every seed has reached), over seeds; success at the episode's last step. "
             f"Last {IMPROVED_WINDOW} evaluations: each seed's mean over its last {IMPROVED_WINDOW} evaluations up to that "
             "step, then over seeds. "
             "All heads: every head's test reward at that step, averaged over heads and seeds "
             "(initial: at step 0).",
             "", *_md_rows(table)]
    if common:
        written.append(_csv(common, out_dir / "summary-common.csv"))
        lines += ["", f"Every group at step {common[0]['step']}, the last evaluation that every run "
                  "of this folder has reached (equal budgets):", "", *_md_rows(common)]
    if heads:
        written.append(_csv(heads, out_dir / "heads.csv", HEADS_FIELDS))
        lines += ["", *_heads_md(heads)]
    md_path = out_dir / "summary.md"
    atomic_write_bytes(md_path, ("\n".join(lines) + "\n").encode())
    return [*written, md_path]


# --- entry points ------------------------------------------------------------------------------


def _make_folder(out: Path) -> None:
    """`out` as a folder to write into; a ValueError naming it if it cannot be one."""
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {out} is a file, not a folder")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ValueError(f"cannot make the folder {out}: {exc.strerror or exc}") from None


def plot_run(run_dir: str | Path, out_dir: str | Path | None = None,
             max_step: int | None = None) -> list[Path]:
    """Figure 4 of one run (every head's test reward) into `out_dir` (default the run folder),
    with `max_step`: its evaluations up to that step only."""
    run = load_run_data(run_dir)
    if max_step is not None:
        run = run.up_to(max_step)
    if not run.step.size:
        raise ValueError(f"{run_dir} has no evaluations yet (empty {METRICS_NAME})")
    out = Path(out_dir) if out_dir is not None else Path(run_dir)
    _make_folder(out)
    return plot_heads(run, out)


def plot_sweep(sweep_dir: str | Path, out_dir: str | Path | None = None,
               run: str | Path | None = None, max_step: int | None = None,
               scripted: bool = True) -> list[Path]:
    """Every figure and the summary of a sweep folder; returns the files written.

    `out_dir` defaults to `<sweep_dir>/plots`; `run` picks the run of the per-head figure
    (default: the largest task count, seed 0, of the first schedule); `max_step` leaves out
    the evaluations after that step (every run cut to one budget); `scripted`: draw the
    scripted pusher's level in the intentional-task figures (50 test episodes, a few seconds)."""
    sweep_dir = Path(sweep_dir)
    if max_step is not None and (isinstance(max_step, bool) or not isinstance(max_step, int) or max_step < 0):
        raise ValueError(f"max_step must be a non-negative integer, got {max_step!r}")
    runs = load_sweep(sweep_dir)
    if max_step is not None:
        runs = [r.up_to(max_step) for r in runs]
    runs = [r for r in runs if r.step.size]
    if not runs:
        raise ValueError(f"no run in {sweep_dir} has evaluations yet")
    out = Path(out_dir) if out_dir is not None else sweep_dir / "plots"
    _make_folder(out)
    written: list[Path] = []
    reference = scripted_reference(runs[0]) if scripted else None
    for schedule in _schedules(runs):
        written += plot_intentional(runs, out, schedule, reference)
    written += plot_schedules(runs, out, reference)
    if run is not None:
        written += plot_run(run, out, max_step)
    else:
        schedule = _schedules(runs)[0]
        candidates = sorted((r for r in runs if r.schedule == schedule), key=lambda r: (-r.tasks, r.seed))
        written += plot_heads(candidates[0], out)
    title = f"{runs[0].experiment}: {runs[0].intentional_task} ({sweep_dir})"
    table = summarise(runs)
    step = common_step(runs)
    # The second table only where the groups' final steps differ (else it repeats the first).
    common = summarise(runs, at_step=step) if step is not None and any(
        row["step"] != step for row in table) else None
    written += write_summary(table, out, title, common, heads_table(runs, table))
    return written


def add_parser(subparsers) -> argparse.ArgumentParser:
    """Add `iu plot` to the `iu` command line's subparsers; returns its parser."""
    p = subparsers.add_parser(
        "plot", help="figures (PNG and PDF) and a summary table of a sweep or a run",
        description="Plot a sweep folder written by `iu sweep`: the intentional task's test "
        "reward per task count (mean over seeds, min-max band; the paper's figures 3 and 5), "
        "schedules compared when there are several, every head of one run (figure 4), and "
        "summary.csv/summary.md. Given a run folder instead, plot its heads only.",
    )
    p.add_argument("sweep", metavar="SWEEP_DIR", help="sweep folder (or a single run folder)")
    p.add_argument("--out", metavar="DIR", help="where to write (default SWEEP_DIR/plots; for a "
                   "run folder, the run folder)")
    p.add_argument("--run", metavar="RUN_DIR", help="run of the per-head figure (default the "
                   "largest task count, seed 0)")
    p.add_argument("--max-step", type=int, metavar="S", help="leave out evaluations after step S "
                   "(compare every run at one budget)")
    p.add_argument("--no-scripted", dest="scripted", action="store_false",
                   help="leave out the scripted pusher's reference line (it runs 50 test episodes)")
    return p


def main(args: argparse.Namespace) -> int:
    """`iu plot`: print the files written, one a line."""
    target = Path(args.sweep)
    if (target / CONFIG_NAME).is_file():
        files = plot_run(target, args.out, args.max_step)
    else:
        files = plot_sweep(target, args.out, args.run, args.max_step, scripted=args.scripted)
    for path in files:
        print(path)
    return 0
