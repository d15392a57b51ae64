"""Sweeps that really train (tiny budgets: 400 steps, an evaluation every 200, one test episode,
small networks and replay): local worker processes, Ray, and a resumed unfinished run."""

from __future__ import annotations

import csv
import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from iu.agent import AgentConfig
from iu.experiments import plots
from iu.experiments.sweep import SweepConfig, plan, run_sweep

AGENT = AgentConfig(actor_hidden=32, critic_hidden=32, batch_size=16, replay_size=1_000, warmup=100)
NAMES = [f"k{k}-fixed-s{s}" for s in range(2) for k in (1, 6, 18)]


def tiny(out: Path, **kw) -> SweepConfig:
    base = dict(experiment="fig3-left", seeds=2, steps=400, eval_every=200, eval_episodes=1,
                eval_episodes_intentional=1, workers=2, out=str(out), agent=AGENT)
    return SweepConfig(**{**base, **kw})


def metrics(run_dir: Path) -> list[dict]:
    return [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]


def check_runs(out: Path, names: list[str]) -> None:
    for name in names:
        rows = metrics(out / name)
        assert [r["step"] for r in rows if r["step"] > 0] == [200, 400], name
        config = json.loads((out / name / "config.json").read_text())
        assert len(config["task_names"]) == int(name[1:].split("-")[0])
        assert config["task_names"][config["intentional_index"]] == "near(red, blue)"
        assert json.loads((out / name / "progress.json").read_text())["step"] == 400


def check_plots(out: Path, names: list[str]) -> None:
    files = plots.plot_sweep(out)
    assert {p.name for p in files} >= {"intentional-fixed.png", "intentional-fixed.pdf",
                                       f"heads-k{max(int(n[1:].split('-')[0]) for n in names)}-fixed-s0.png",
                                       "summary.csv", "summary.md"}
    assert all(p.stat().st_size > 0 for p in files)
    with (out / "plots" / "summary.csv").open() as handle:
        table = {int(r["tasks"]): r for r in csv.DictReader(handle)}
    for tasks, row in table.items():
        finals = []
        for name in (n for n in names if n.startswith(f"k{tasks}-")):
            config = json.loads((out / name / "config.json").read_text())
            (last,) = [r for r in metrics(out / name) if r["step"] == 400]
            finals.append(last["test_reward"][config["intentional_index"]])
        assert int(row["seeds"]) == len(finals) == 2 and int(row["step"]) == 400
        assert float(row["reward_mean"]) == pytest.approx(np.mean(finals), abs=1e-12)
        assert float(row["reward_min"]) == pytest.approx(min(finals), abs=1e-12)
        assert float(row["reward_max"]) == pytest.approx(max(finals), abs=1e-12)


def files_state(out: Path, names: list[str]) -> dict:
    state = {}
    for name in names:
        for file in ("metrics.jsonl", "config.json", "checkpoint.pt"):
            path = out / name / file
            state[name, file] = (path.stat().st_mtime_ns, path.read_bytes())
    return state


def test_local_sweep_trains_plots_and_skips_finished(tmp_path: Path) -> None:
    out = tmp_path / "sweep"
    assert run_sweep(tiny(out), progress=False) == out
    check_runs(out, NAMES)
    manifest = json.loads((out / "sweep.json").read_text())
    assert manifest["runs"] == NAMES and set(manifest["status"].values()) == {"done"}
    before = files_state(out, NAMES)
    run_sweep(tiny(out), progress=False)  # the same arguments again: nothing is retrained
    assert files_state(out, NAMES) == before
    check_plots(out, NAMES)


def test_unfinished_run_is_resumed_from_its_checkpoint(tmp_path: Path) -> None:
    from iu.experiments.train import train

    out = tmp_path / "sweep"
    # workers=2: the one run goes to a worker process with cores // 2 torch threads (1 here; two
    # threads on tiny networks and two busy cores are ten times slower)
    config = tiny(out, seeds=1, tasks=[1], workers=2)
    (run,) = plan(config)
    import torch

    threads = torch.get_num_threads()
    try:  # "interrupted" at step 200 of 400 (train sets this process's torch threads)
        train(dataclasses.replace(run, steps=200), progress=False)
    finally:
        torch.set_num_threads(threads)
    run_dir = Path(run.out)
    rows = metrics(run_dir)
    assert rows[-1]["step"] == 200
    rows[-1]["train_reward"] = 12345.0  # a restart would rewrite this row, a resume keeps it
    (run_dir / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    run_sweep(config, progress=False)
    resumed = metrics(run_dir)
    assert [r["step"] for r in resumed] == [r["step"] for r in rows] + [400]
    assert resumed[:-1] == rows
    assert json.loads((run_dir / "progress.json").read_text())["step"] == 400


def test_ray_local_sweep(tmp_path: Path) -> None:
    pytest.importorskip("ray")
    out = tmp_path / "sweep"
    names = [n for n in NAMES if not n.startswith("k18-")]
    assert run_sweep(tiny(out, tasks=[1, 6], ray="local"), progress=False) == out
    check_runs(out, names)
    check_plots(out, names)
    before = files_state(out, names)
    run_sweep(tiny(out, tasks=[1, 6], ray="local"), progress=False)  # finished: Ray is not even started
    assert files_state(out, names) == before
