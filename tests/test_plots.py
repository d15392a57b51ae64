"""iu.experiments.plots on hand-written run folders (no training, no torch)."""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from iu.experiments import plots

TASKS = {1: ["near(red, blue)"],
         6: ["near(red, blue)", "far(red, blue)", "near(red, fist)", "far(red, fist)",
             "near(blue, fist)", "far(blue, fist)"]}


def reward(tasks: int, seed: int, step: int, head: int) -> float:
    return round(0.01 * tasks + 0.001 * seed + step / 10_000 + 0.01 * head, 6)


def write_run(folder: Path, *, tasks: int, seed: int, schedule: str = "fixed", steps: int = 600,
              reached: int | None = None, eval_every: int = 200, experiment: str = "fig3-left",
              half_line: bool = False) -> Path:
    names = TASKS[tasks]
    folder.mkdir(parents=True)
    (folder / "config.json").write_text(json.dumps({
        "experiment": experiment, "tasks": tasks, "seed": seed, "steps": steps, "out": str(folder),
        "schedule": schedule, "task_names": names, "intentional_index": 0,
    }))
    rows = []
    for step in range(eval_every, (steps if reached is None else reached) + 1, eval_every):
        rows.append({
            "step": step, "wall_s": 1.0, "train_reward": 0.0,
            "test_reward": [reward(tasks, seed, step, h) for h in range(len(names))],
            "test_success": [float((seed + step // eval_every) % 2) for _ in names],
            "test_episodes": [1] * len(names),
        })
    text = "".join(json.dumps(r) + "\n" for r in rows)
    if half_line:
        text += '{"step": 99999, "test_rew'
    (folder / "metrics.jsonl").write_text(text)
    return folder


@pytest.fixture
def sweep_dir(tmp_path: Path) -> Path:
    root = tmp_path / "sweep"
    for schedule in ("fixed", "adaptive"):
        for tasks in (1, 6):
            for seed in range(3):
                # seed 2 of k6-fixed is unfinished: it stopped at 400 of 600 steps
                reached = 400 if (schedule, tasks, seed) == ("fixed", 6, 2) else None
                write_run(root / f"k{tasks}-{schedule}-s{seed}", tasks=tasks, seed=seed,
                          schedule=schedule, reached=reached, half_line=reached is not None)
    (root / "errors").mkdir()  # not a run folder: ignored
    return root


def _rows(path: Path) -> list[dict]:
    with path.open() as handle:
        return list(csv.DictReader(handle))


def test_plot_sweep_writes_every_figure_and_summary(sweep_dir: Path) -> None:
    files = plots.plot_sweep(sweep_dir)
    names = {p.name for p in files}
    for stem in ("intentional-fixed", "intentional-adaptive", "schedules-k6", "heads-k6-fixed-s0"):
        assert {f"{stem}.png", f"{stem}.pdf"} <= names
    assert {"summary.csv", "summary.md"} <= names
    for path in files:
        assert path.parent == sweep_dir / "plots"
        assert path.stat().st_size > 0
    for path in files:
        if path.suffix == ".png":
            assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        elif path.suffix == ".pdf":
            assert path.read_bytes()[:5] == b"%PDF-"
    assert not [p for p in (sweep_dir / "plots").iterdir() if p.name.startswith(".")]  # no temp files


def test_summary_equals_metrics(sweep_dir: Path) -> None:
    plots.plot_sweep(sweep_dir)
    table = {(r["schedule"], int(r["tasks"])): r for r in _rows(sweep_dir / "plots" / "summary.csv")}
    assert set(table) == {(s, k) for s in ("fixed", "adaptive") for k in (1, 6)}
    for (schedule, tasks), row in table.items():
        # the common final step: 400 for k6-fixed (seed 2 stopped there), else 600
        step = 400 if (schedule, tasks) == ("fixed", 6) else 600
        finals, successes, all_heads, initial, recent = [], [], [], [], []
        for seed in range(3):
            lines = (sweep_dir / f"k{tasks}-{schedule}-s{seed}" / "metrics.jsonl").read_text().splitlines()
            rows = [json.loads(line) for line in lines if line.endswith("}")]
            (at,) = [r for r in rows if r["step"] == step]
            finals.append(at["test_reward"][0])
            recent.append(np.mean([r["test_reward"][0] for r in rows if step - 400 <= r["step"] <= step]))
            successes.append(at["test_success"][0])
            all_heads.append(np.mean(at["test_reward"]))
            initial.append(np.mean(rows[0]["test_reward"]))
        assert int(row["seeds"]) == 3
        assert int(row["step"]) == step
        assert int(row["max_step"]) == 600
        assert float(row["reward_mean"]) == pytest.approx(np.mean(finals), abs=1e-12)
        assert float(row["reward_min"]) == pytest.approx(min(finals), abs=1e-12)
        assert float(row["reward_max"]) == pytest.approx(max(finals), abs=1e-12)
        assert float(row["success_mean"]) == pytest.approx(np.mean(successes), abs=1e-12)
        assert float(row["all_heads_mean"]) == pytest.approx(np.mean(all_heads), abs=1e-12)
        assert float(row["all_heads_initial_mean"]) == pytest.approx(np.mean(initial), abs=1e-12)
        # the last 3 evaluations (every 200 steps) up to the step
        assert float(row["recent_mean"]) == pytest.approx(np.mean(recent), abs=1e-12)
        assert float(row["recent_min"]) == pytest.approx(min(recent), abs=1e-12)
        assert row["label"] == ("DDPG (1 task)" if tasks == 1 else "IU, 6 tasks")
    md = (sweep_dir / "plots" / "summary.md").read_text()
    assert "| fixed | IU, 6 tasks | 3 | 400 (max 600) |" in md
    assert "DDPG (1 task)" in md


def test_aggregate_aligns_unfinished_runs(sweep_dir: Path) -> None:
    runs = [plots.load_run_data(sweep_dir / f"k6-fixed-s{s}") for s in range(3)]
    assert runs[2].step.tolist() == [200, 400]  # the half-written line is left out
    curve = plots.aggregate(runs)
    assert curve.step.tolist() == [200, 400, 600]
    assert curve.count.tolist() == [3, 3, 2]
    assert curve.partial_from == 600
    at600 = [reward(6, s, 600, 0) for s in (0, 1)]
    assert curve.mean[2] == pytest.approx(np.mean(at600))
    assert curve.low[2] == min(at600) and curve.high[2] == max(at600)
    full = plots.aggregate([plots.load_run_data(sweep_dir / f"k1-fixed-s{s}") for s in range(3)])
    assert full.partial_from is None


def test_a_run_that_holds_its_actions_longer_is_plotted_against_decisions(tmp_path: Path, monkeypatch) -> None:
    """--action-repeat 4: its steps are decisions of 0.2 s, and its per-head figure says so."""
    import matplotlib.figure

    run = write_run(tmp_path / "k6-segment-s0", tasks=6, seed=0)
    config = json.loads((run / "config.json").read_text())
    (run / "config.json").write_text(json.dumps({**config, "action_repeat": 4}))
    labels, supxlabel = [], matplotlib.figure.Figure.supxlabel
    monkeypatch.setattr(matplotlib.figure.Figure, "supxlabel",
                        lambda self, text, **kw: (labels.append(text), supxlabel(self, text, **kw))[1])
    assert plots.load_run_data(run).action_repeat == 4
    plots.plot_run(run)
    assert labels == ["decisions (each held 4 x 0.05 s)"]
    assert plots.load_run_data(write_run(tmp_path / "k1-fixed-s0", tasks=1, seed=0)).action_repeat == 1
    assert plots.steps_label(1) == "environment steps"
    for bad in (None, 0, "4", True):  # a mangled config.json: a clear error, not a TypeError
        (run / "config.json").write_text(json.dumps({**config, "action_repeat": bad}))
        with pytest.raises(ValueError, match="action_repeat must be a whole number >= 1"):
            plots.load_run_data(run)
    (run / "config.json").write_text(json.dumps({**config, "action_repeat": 3}))
    with pytest.raises(ValueError, match="divides the episode's 200 control steps, got 3"):
        plots.load_run_data(run)
    (run / "config.json").write_text(json.dumps({**config, "action_repeat": 4}))
    assert plots.steps_label(4, 4) == "decisions (each held 4 x 0.05 s)"
    assert plots.steps_label(1, 4) == "decisions (environment steps of the agent)"  # one update a step
    assert plots.steps_label() == "environment steps"  # no runs: nothing held longer
    # the intentional-task figure over the run's seeds says decisions too
    import matplotlib.axes

    xlabels, set_xlabel = [], matplotlib.axes.Axes.set_xlabel
    monkeypatch.setattr(matplotlib.axes.Axes, "set_xlabel",
                        lambda self, text, **kw: (xlabels.append(text), set_xlabel(self, text, **kw))[1])
    data = plots.load_run_data(run)
    plots.plot_intentional([data], tmp_path / "figs", data.schedule)
    assert xlabels == ["decisions (each held 4 x 0.05 s)"]


def test_plot_run_and_chosen_run(sweep_dir: Path, tmp_path: Path) -> None:
    files = plots.plot_run(sweep_dir / "k6-adaptive-s1")
    assert sorted(p.name for p in files) == ["heads-k6-adaptive-s1.pdf", "heads-k6-adaptive-s1.png"]
    assert all(p.parent == sweep_dir / "k6-adaptive-s1" and p.stat().st_size > 0 for p in files)
    out = tmp_path / "figs"
    files = plots.plot_sweep(sweep_dir, out, run=sweep_dir / "k1-fixed-s2")
    assert (out / "heads-k1-fixed-s2.png").stat().st_size > 0
    assert not (out / "heads-k6-fixed-s0.png").exists()


def test_intentional_figures_carry_the_scripted_level(sweep_dir: Path, tmp_path: Path, monkeypatch) -> None:
    """Both intentional-task figures (per schedule, and the schedules compared) draw the scripted
    pusher's level as a dashed horizontal line at its reward, labelled with it."""
    from iu.experiments.scripted import ScriptedLevel

    level = ScriptedLevel("fig3-left", "near(red, blue)", 0.862, 0.9, 50, 0)
    drawn = {}

    def keep(fig, out_dir, stem):
        ax = fig.axes[0]
        drawn[stem] = [(line.get_ydata()[0], line.get_linestyle(), line.get_label()) for line in ax.get_lines()
                       if len(set(line.get_ydata())) == 1 and line.get_linestyle() == "--"]
        return []

    monkeypatch.setattr(plots, "_save", keep)
    runs = plots.load_sweep(sweep_dir)
    plots.plot_intentional(runs, tmp_path, "fixed", level)
    plots.plot_schedules(runs, tmp_path, level)
    assert set(drawn) == {"intentional-fixed", "schedules-k6"}
    for lines in drawn.values():
        assert [(y, label) for y, _, label in lines] == [(0.862, "scripted pusher (0.862, 50 episodes)")]
    plots.plot_schedules(runs, tmp_path)  # no reference: no line
    assert drawn["schedules-k6"] == []
    coarse = ScriptedLevel("fig3-left", "near(red, blue)", 0.047, 0.9, 50, 0, action_repeat=4)
    plots.plot_intentional(runs, tmp_path, "fixed", coarse)
    assert [label for _, _, label in drawn["intentional-fixed"]] == \
        ["scripted pusher (0.047, 50 episodes, deciding every 4 x 0.05 s)"]
    # a run that decides every 0.2 s is compared with the pusher deciding as often
    asked = []
    monkeypatch.setattr(plots, "_scripted_reference", lambda *a: asked.append(a))
    plots.scripted_reference(dataclasses.replace(runs[0], action_repeat=4))
    assert asked == [("fig3-left", "near(red, blue)", None, 4)]


def test_single_schedule_sweep_has_no_comparison(tmp_path: Path) -> None:
    for seed in range(2):
        write_run(tmp_path / f"k1-fixed-s{seed}", tasks=1, seed=seed)
    names = {p.name for p in plots.plot_sweep(tmp_path)}
    assert "intentional-fixed.png" in names and not any(n.startswith("schedules") for n in names)
    assert "heads-k1-fixed-s0.png" in names


def test_cli(sweep_dir: Path, capsys) -> None:
    parser = argparse.ArgumentParser(prog="iu")
    sub = parser.add_subparsers(dest="command")
    plots.add_parser(sub)
    out = sweep_dir / "cli"
    assert plots.main(parser.parse_args(["plot", str(sweep_dir), "--out", str(out)])) == 0
    printed = capsys.readouterr().out.split()
    assert str(out / "summary.csv") in printed and all(Path(p).exists() for p in printed)
    assert plots.main(parser.parse_args(["plot", str(sweep_dir / "k1-fixed-s0")])) == 0
    assert str(sweep_dir / "k1-fixed-s0" / "heads-k1-fixed-s0.png") in capsys.readouterr().out
    help_text = sub.choices["plot"].format_help()
    assert "SWEEP_DIR" in help_text and "--run" in help_text


def test_errors(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="no run folders"):
        plots.plot_sweep(tmp_path)
    with pytest.raises(ValueError, match="not a folder"):
        plots.plot_sweep(tmp_path / "missing")
    write_run(tmp_path / "k1-fixed-s0", tasks=1, seed=0, reached=0)  # no evaluations yet
    with pytest.raises(ValueError, match="evaluations"):
        plots.plot_sweep(tmp_path)
    with pytest.raises(ValueError, match="not a run folder"):
        plots.plot_run(tmp_path)


def test_a_step_evaluated_twice_keeps_its_last_row(tmp_path: Path) -> None:
    """A metrics file with a repeated step (an evaluation redone on resume) reads as one row per
    step, the later one; the half-written last line of a live run is still dropped."""
    from iu.experiments.metrics import read_metrics_file

    run = write_run(tmp_path / "run", tasks=1, seed=0, half_line=True)
    lines = (run / "metrics.jsonl").read_text().splitlines(keepends=True)
    redo = json.loads(lines[0])
    redo["test_reward"] = [0.75]
    (run / "metrics.jsonl").write_text(lines[0] + json.dumps(redo) + "\n" + "".join(lines[1:]))
    rows = read_metrics_file(run / "metrics.jsonl")
    assert [r["step"] for r in rows] == [200, 400, 600]
    assert rows[0]["test_reward"] == [0.75]
    data = plots.load_run_data(run)
    assert data.step.tolist() == [200, 400, 600] and data.reward[0, 0] == 0.75


@pytest.mark.parametrize("values,unit,top", [
    ([0.0, 1e-17, 0.0], False, plots.MIN_REWARD_SPAN),  # rounding noise is not blown up
    ([0.0, 0.0015], True, 1.0),  # a per-head panel: the whole reward range
    ([0.02, 0.12], False, 0.12),  # an intentional curve: up to its data
    ([0.2, 1.4], True, 1.4),  # rewards above 1 are not cut off
])
def test_reward_axis_range(values, unit, top) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots()
    ax.plot(range(len(values)), values)
    plots.reward_ylim(ax, unit=unit)
    low, high = ax.get_ylim()
    plt.close(fig)
    assert low < 0.0 <= min(values)
    assert high == pytest.approx(top * 1.03, rel=1e-6)


def test_summary_compares_groups_at_the_step_every_run_reached(sweep_dir: Path) -> None:
    """k6-fixed seed 2 stopped at 400: summary-common.csv has every group at step 400, read
    from the metrics at that step."""
    plots.plot_sweep(sweep_dir)
    rows = _rows(sweep_dir / "plots" / "summary-common.csv")
    assert {(r["schedule"], int(r["tasks"])) for r in rows} == {(s, k) for s in ("fixed", "adaptive") for k in (1, 6)}
    for row in rows:
        assert int(row["step"]) == 400
        tasks = int(row["tasks"])
        want = np.mean([reward(tasks, seed, 400, 0) for seed in range(3)])
        assert float(row["reward_mean"]) == pytest.approx(want, abs=1e-12)
    assert "Every group at step 400" in (sweep_dir / "plots" / "summary.md").read_text()


def test_no_common_table_when_every_group_ends_at_the_same_step(tmp_path: Path) -> None:
    for tasks in (1, 6):
        write_run(tmp_path / f"k{tasks}-fixed-s0", tasks=tasks, seed=0)
    plots.plot_sweep(tmp_path)
    assert not (tmp_path / "plots" / "summary-common.csv").exists()
    assert "Every group at step" not in (tmp_path / "plots" / "summary.md").read_text()


def test_max_step_cuts_every_run_to_one_budget(sweep_dir: Path, tmp_path: Path) -> None:
    out = tmp_path / "cut"
    plots.plot_sweep(sweep_dir, out, max_step=400)
    rows = _rows(out / "summary.csv")
    assert {int(r["step"]) for r in rows} == {400} and {int(r["max_step"]) for r in rows} == {400}
    assert not (out / "summary-common.csv").exists()  # every group now ends at 400
    with pytest.raises(ValueError, match="max_step"):
        plots.plot_sweep(sweep_dir, out, max_step=-1)
    with pytest.raises(ValueError, match="no evaluations"):
        plots.plot_run(sweep_dir / "k1-fixed-s0", out, max_step=100)


def _write_heads_run(folder: Path, seed: int, rewards: list[list[float]]) -> None:
    """A 6-task run whose evaluations at steps 0, 200, ... have the given head rewards."""
    folder.mkdir(parents=True)
    (folder / "config.json").write_text(json.dumps({
        "experiment": "fig3-left", "tasks": 6, "seed": seed, "steps": 200 * (len(rewards) - 1),
        "out": str(folder), "schedule": "fixed", "task_names": TASKS[6], "intentional_index": 0}))
    (folder / "metrics.jsonl").write_text("".join(json.dumps({
        "step": 200 * i, "wall_s": 1.0, "train_reward": 0.0, "test_reward": r,
        "test_success": [0.0] * 6, "test_episodes": [10] * 6}) + "\n" for i, r in enumerate(rewards)))


def test_improved_heads_average_the_last_evaluations(tmp_path: Path) -> None:
    # head 0 rises by 0.3; head 1 by only 0.05; head 2 has one lucky evaluation (0.25 once:
    # 0.083 over the last three); head 3 rose and fell back; head 4 rose early and stayed;
    # head 5 is 0.15 above its start in all three last evaluations.
    rewards = [[0.0, 0.5, 0.0, 0.0, 0.2, 0.1],
               [0.1, 0.5, 0.0, 0.25, 0.9, 0.25],
               [0.2, 0.55, 0.0, 0.25, 0.9, 0.25],
               [0.3, 0.55, 0.0, 0.0, 0.9, 0.25],
               [0.3, 0.55, 0.25, 0.0, 0.9, 0.25]]
    _write_heads_run(tmp_path / "sweep" / "k6-fixed-s0", 0, rewards)
    run = plots.load_run_data(tmp_path / "sweep" / "k6-fixed-s0")
    assert plots.improved_heads(run, 800).tolist() == [True, False, False, False, True, True]
    # up to step 400 the last evaluations are those at 200 and 400: head 3 counts there, and
    # head 0 (0.15 above its start)
    assert plots.improved_heads(run, 400).tolist() == [True, False, False, True, True, True]
    assert not plots.improved_heads(run, 0).any()  # the initial evaluation alone


def test_heads_table_in_summary(tmp_path: Path) -> None:
    root = tmp_path / "sweep"
    base = [0.0] * 6
    _write_heads_run(root / "k6-fixed-s0", 0, [base, [0.5, 0.5, 0.5, 0.0, 0.0, 0.0]])
    _write_heads_run(root / "k6-fixed-s1", 1, [base, [0.5, 0.0, 0.5, 0.5, 0.0, 0.0]])
    plots.plot_sweep(root)
    rows = _rows(root / "plots" / "heads.csv")
    assert [(r["seed"], r["improved"], r["heads"], r["step"]) for r in rows] == [("0", "3", "6", "200"), ("1", "3", "6", "200")]
    assert rows[0]["improved_heads"] == "near(red, blue); far(red, blue); near(red, fist)"
    assert rows[1]["not_improved_heads"] == "far(red, blue); near(blue, fist); far(blue, fist)"
    md = (root / "plots" / "summary.md").read_text()
    # in every seed: near(red, blue), near(red, fist); in none: near(blue, fist), far(blue, fist)
    assert "| fixed | IU, 6 tasks | 200 | 3, 3 of 6 | 2 | near(blue, fist); far(blue, fist) |" in md


def test_an_out_that_is_a_file_is_a_clear_error(sweep_dir: Path, tmp_path: Path, capsys) -> None:
    from iu.cli import main

    (tmp_path / "notes.txt").write_text("mine")
    for out, message in ((tmp_path / "notes.txt", "is a file"), (tmp_path / "notes.txt" / "x", "cannot make")):
        assert main(["plot", str(sweep_dir), "--out", str(out), "--no-scripted"]) == 2
        assert message in capsys.readouterr().err
    assert (tmp_path / "notes.txt").read_text() == "mine"


def test_composed_rewards_are_read_where_evaluated_and_drawn_in_the_heads_figure(tmp_path: Path, monkeypatch) -> None:
    """Rows from before --eval-compose read as NaN; the heads figure draws the composed curve
    (a dashed line per head) only where it was tested; a malformed row is a clear error."""
    run = write_run(tmp_path / "k6-fixed-s0", tasks=6, seed=0, steps=800)
    lines = (run / "metrics.jsonl").read_text().splitlines()
    rows = [json.loads(l) for l in lines]
    for row in rows[2:]:
        row["composed_test_reward"] = [0.5 + 0.01 * h for h in range(6)]
    (run / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    data = plots.load_run_data(run)
    assert np.isnan(data.composed[:2]).all() and data.composed[3, 2] == pytest.approx(0.52)
    assert data.up_to(600).composed.shape == (3, 6)
    import matplotlib.pyplot as plt

    drawn = []

    def lines_drawn(fig, out_dir, stem):
        drawn.append([[(line.get_linestyle(), list(line.get_xdata())) for line in ax.lines]
                      for ax in fig.axes if ax.get_visible()])
        plt.close(fig)
        return []

    monkeypatch.setattr(plots, "_save", lines_drawn)
    plots.plot_heads(data, tmp_path)
    plots.plot_heads(plots.load_run_data(write_run(tmp_path / "k6-fixed-s1", tasks=6, seed=1)), tmp_path)
    composed, plain = drawn
    for head, lines in enumerate(composed):  # curve, first-evaluation line, and the composed curve where tested
        assert len(lines) == 3 and lines[2] == ("--", [600, 800]), head
        assert lines[0] == ("-", [200, 400, 600, 800])
    assert all(len(lines) == 2 for lines in plain)
    rows[3]["composed_test_reward"] = [0.5]
    (run / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    with pytest.raises(ValueError, match="composed_test_reward"):
        plots.load_run_data(run)
