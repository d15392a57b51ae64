"""iu.experiments.sweep with a fake train (fast): planning, skipping, resuming, errors, the CLI.

The fake writes what the real train writes (config.json, metrics.jsonl, progress.json, a
checkpoint) and logs every call to <sweep>/calls.log, so calls made in spawned worker
processes are counted too. Environment variables make chosen runs fail, crash or stop early.
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

import pytest
import torch

from iu.agent import AgentConfig, agent_config
from iu.experiments import sweep as sweep_module
from iu.experiments.sweep import SweepConfig, SweepFailed, plan, run_sweep


def fake_train(config, *, resume: bool = False, progress: bool = True) -> Path:
    """Stands in for iu.experiments.train.train: one metrics row per eval_every steps."""
    run_dir = Path(config.out)
    name = run_dir.name
    start = 0
    ckpt = run_dir / "checkpoint.pt"
    if resume and ckpt.exists():
        start = json.loads(ckpt.read_text())["step"]
    run_dir.mkdir(parents=True, exist_ok=True)
    with (run_dir.parent / "calls.log").open("a") as log:
        log.write(json.dumps({"run": name, "resume": resume, "start": start, "pid": os.getpid(),
                              "threads": config.threads}) + "\n")
    if name in os.environ.get("FAKE_FAIL", "").split(","):
        raise RuntimeError(f"boom in {name}")
    if name in os.environ.get("FAKE_CRASH", "").split(","):
        os._exit(3)
    stop = int(os.environ.get("FAKE_STOP_AT", "0")) if name in os.environ.get("FAKE_STOP", "").split(",") else 0
    k = config.tasks
    (run_dir / "config.json").write_text(json.dumps(
        {**config.to_dict(), "task_names": [f"task{i}" for i in range(k)], "intentional_index": 0}))
    metrics = run_dir / "metrics.jsonl"
    rows = [json.loads(line) for line in metrics.read_text().splitlines()] if metrics.exists() else []
    rows = [r for r in rows if r["step"] <= start]
    step = start
    while step < config.steps:
        step = min(step + config.eval_every, config.steps)
        rows.append({"step": step, "wall_s": 0.0, "train_reward": 0.0,
                     "test_reward": [0.001 * step + 0.01 * config.seed + i for i in range(k)],
                     "test_success": [float(config.seed % 2)] * k, "test_episodes": [1] * k})
        ckpt.write_text(json.dumps({"step": step}))
        if stop and step >= stop:
            break
    metrics.write_text("".join(json.dumps(r) + "\n" for r in rows))
    (run_dir / "progress.json").write_text(json.dumps({"step": step, "steps": config.steps}))
    return run_dir


def calls(out: Path) -> list[dict]:
    log = out / "calls.log"
    return [json.loads(line) for line in log.read_text().splitlines()] if log.exists() else []


def small(out: Path, **kw) -> SweepConfig:
    base = dict(experiment="fig3-left", seeds=2, steps=400, eval_every=200, eval_episodes=1,
                eval_episodes_intentional=1, workers=1, out=str(out), agent=AgentConfig(warmup=100))
    return SweepConfig(**{**base, **kw})


NAMES = [f"k{k}-fixed-s{s}" for s in range(2) for k in (1, 6, 18)]


def snapshot(out: Path, names) -> dict:
    return {n: ((out / n / "metrics.jsonl").stat().st_mtime_ns, (out / n / "metrics.jsonl").read_text())
            for n in names}


def test_plan(tmp_path: Path) -> None:
    runs = plan(SweepConfig(experiment="fig3-left", seeds=2, out=str(tmp_path), workers=2))
    assert [Path(r.out).name for r in runs] == NAMES  # seed-major
    assert all(Path(r.out).parent == tmp_path for r in runs)
    assert [(r.tasks, r.seed, r.schedule) for r in runs][:3] == [(1, 0, "fixed"), (6, 0, "fixed"), (18, 0, "fixed")]
    assert {r.threads for r in runs} == {max(1, (os.cpu_count() or 1) // 2)}
    assert all(r.steps == 20_000 and r.eval_episodes_intentional == 50 and r.eval_compose == 0 for r in runs)
    assert {r.eval_compose for r in plan(SweepConfig(experiment="fig3-left", seeds=1, eval_compose=10))} == {10}
    runs = plan(SweepConfig(experiment="fig5-left", seeds=1, tasks=[43], schedules=["fixed", "adaptive"]))
    assert [r.out for r in runs] == ["sweeps/fig5-left/k43-fixed-s0", "sweeps/fig5-left/k43-adaptive-s0"]
    assert SweepConfig().resolved().tasks == [1, 6, 18]
    assert SweepConfig().resolved().workers == os.cpu_count()


def test_plan_behaviour_tasks_and_action_repeat(tmp_path: Path) -> None:
    """--behaviour-tasks: each run follows the part of the list that its stream holds, in the
    list's order; --action-repeat goes to every run, and its episodes count decisions."""
    config = SweepConfig(experiment="fig5-left", seeds=1, schedules=["segment", "uniform"], out=str(tmp_path),
                         behaviour_tasks="near(red, pad); gather_to_pad", action_repeat=4, eval_every=150)
    runs = plan(config)
    assert [(r.tasks, r.schedule, r.behaviour_tasks) for r in runs] == [
        (1, "segment", "gather_to_pad"), (7, "segment", "near(red, pad);gather_to_pad"),
        (43, "segment", "near(red, pad);gather_to_pad"), (1, "uniform", "gather_to_pad"),
        (7, "uniform", "near(red, pad);gather_to_pad"), (43, "uniform", "near(red, pad);gather_to_pad")]
    assert {r.action_repeat for r in runs} == {4} and {r.eval_every for r in runs} == {150}
    assert {r.behaviour_tasks for r in plan(SweepConfig(experiment="fig5-left", seeds=1))} == {None}
    # the formula of a named compound finds it too
    runs = plan(SweepConfig(experiment="fig5-left", seeds=1, tasks=[1], schedules=["segment"],
                            behaviour_tasks="near(red,pad) & near(blue,pad) & near(green,pad)"))
    assert runs[0].behaviour_tasks == "near(red,pad) & near(blue,pad) & near(green,pad)"


@pytest.mark.parametrize("fields, message", [
    ({"behaviour_tasks": "gather_to_pad"}, "goes with the uniform, segment, composed schedules, not fixed"),
    ({"behaviour_tasks": " ; ", "schedules": ["segment"]}, "must not be empty"),
    ({"behaviour_tasks": "near(red, blue)", "schedules": ["segment"], "tasks": [1, 7]},
     "none of the compared streams has"),
    ({"behaviour_tasks": "near(red, pad)", "schedules": ["segment"], "tasks": [1, 7]},
     "the 1-task stream holds none of"),
    ({"behaviour_tasks": "near(red,", "schedules": ["segment"]}, "is not a task"),
    ({"behaviour_tasks": "gather_to_pad;gather_to_pad", "schedules": ["segment"]}, "twice"),
    ({"behaviour_tasks": "gather_to_pad; near(red,pad)&near(blue,pad)&near(green,pad)", "schedules": ["segment"]},
     "twice"),  # a named compound and its formula: one head
    ({"behaviour_tasks": ["gather_to_pad"], "schedules": ["segment"]}, "separated by ';'"),
    ({"action_repeat": 3}, "divides the episode's 200 control steps"),
    ({"action_repeat": 0}, "action_repeat"),
    ({"action_repeat": 4, "eval_every": 175}, r"multiple of the episode length \(50\)"),
])
def test_bad_behaviour_or_repeat(tmp_path: Path, fields: dict, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        run_sweep(small(tmp_path, **{"experiment": "fig5-left", **fields}), progress=False, train_fn=fake_train)
    assert not calls(tmp_path)


@pytest.mark.parametrize("native", [True, False])
def test_a_sweep_resolves_one_precision_for_all_its_runs(tmp_path: Path, monkeypatch, native: bool) -> None:
    """precision "auto": the precision of the sweep's largest task count for every run (K = 1
    too, so that the streams compare under one precision), unless its runs already started."""
    from iu.agent import config as config_module

    monkeypatch.setattr(config_module, "native_bf16_matmul", lambda: native)
    chosen = "bfloat16" if native else "float32"
    assert [r.agent.precision for r in plan(small(tmp_path, seeds=1))] == [chosen] * 3
    assert [r.agent.precision for r in plan(small(tmp_path / "ddpg", seeds=1, tasks=[1]))] == ["float32"]
    named = plan(small(tmp_path, seeds=1, agent=AgentConfig(precision="float32", warmup=100)))
    assert {r.agent.precision for r in named} == {"float32"}
    other = "float32" if native else "bfloat16"
    (tmp_path / "k6-fixed-s0").mkdir()
    (tmp_path / "k6-fixed-s0" / "config.json").write_text(json.dumps({"agent": {"precision": other}}))
    assert {r.agent.precision for r in plan(small(tmp_path, seeds=2))} == {other}  # rerun: continues


@pytest.mark.parametrize("fields, message", [
    ({"experiment": "fig9"}, "unknown experiment"),
    ({"seeds": 0}, "seeds"),
    ({"tasks": [5]}, r"compares \[1, 6, 18\]"),
    ({"tasks": []}, "at least one task count"),
    ({"tasks": [6, 6]}, "twice"),
    ({"schedules": ["sometimes"]}, "unknown schedule 'sometimes'"),
    ({"schedules": []}, "at least one schedule"),
    ({"steps": 0}, "steps"),
    ({"eval_every": 150}, "multiple of the episode length"),
    ({"eval_episodes": 0}, "eval_episodes"),
    ({"eval_compose": -1}, "eval_compose"),
    ({"workers": 0}, "workers"),
    ({"ray": ""}, "ray"),
    pytest.param({"agent": AgentConfig(device="cuda", warmup=100)}, "--device: device 'cuda' is not available here",
                 marks=pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has CUDA")),
])
def test_bad_config(tmp_path: Path, fields: dict, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        run_sweep(small(tmp_path, **fields), progress=False, train_fn=fake_train)
    assert not calls(tmp_path)


def test_sweep_skips_finished_runs(tmp_path: Path) -> None:
    out = run_sweep(small(tmp_path), progress=True, train_fn=fake_train)
    assert out == tmp_path
    assert sorted(c["run"] for c in calls(tmp_path)) == sorted(NAMES)
    assert all(c["resume"] for c in calls(tmp_path))
    manifest = json.loads((tmp_path / "sweep.json").read_text())
    assert manifest["runs"] == NAMES
    assert manifest["config"]["seeds"] == 2 and manifest["config"]["tasks"] == [1, 6, 18]
    assert set(manifest["status"].values()) == {"done"} and manifest["finished"]
    before = snapshot(tmp_path, NAMES)
    run_sweep(small(tmp_path), progress=False, train_fn=fake_train)
    assert len(calls(tmp_path)) == len(NAMES)  # no call for a finished run
    assert snapshot(tmp_path, NAMES) == before


def test_manifest_keeps_every_call(tmp_path: Path) -> None:
    """A second call with other arguments (here one more task count) describes itself in
    sweep.json and keeps the first call's config and runs under `earlier_calls`."""
    run_sweep(small(tmp_path, tasks=[1, 6]), progress=False, train_fn=fake_train)
    first = json.loads((tmp_path / "sweep.json").read_text())
    assert first["earlier_calls"] == []
    run_sweep(small(tmp_path), progress=False, train_fn=fake_train)
    manifest = json.loads((tmp_path / "sweep.json").read_text())
    assert manifest["runs"] == NAMES and manifest["config"]["tasks"] == [1, 6, 18]
    assert [c["config"]["tasks"] for c in manifest["earlier_calls"]] == [[1, 6]]
    assert manifest["earlier_calls"][0]["runs"] == first["runs"]
    assert manifest["earlier_calls"][0]["started"] == first["started"]
    assert manifest["earlier_calls"][0]["finished"] == first["finished"]
    (tmp_path / "sweep.json").write_text("{not json")  # an unreadable manifest is replaced
    run_sweep(small(tmp_path), progress=False, train_fn=fake_train)
    assert json.loads((tmp_path / "sweep.json").read_text())["earlier_calls"] == []


def test_monkeypatched_train_is_counted(tmp_path: Path, monkeypatch) -> None:
    import iu.experiments.train as train_module

    seen = []

    def counting(config, *, resume=False, progress=True):
        seen.append((Path(config.out).name, resume, progress))
        return fake_train(config, resume=resume, progress=progress)

    monkeypatch.setattr(train_module, "train", counting)
    run_sweep(small(tmp_path, tasks=[1, 6]), progress=False)
    assert sorted(seen) == sorted((f"k{k}-fixed-s{s}", True, False) for k in (1, 6) for s in range(2))
    seen.clear()
    run_sweep(small(tmp_path, tasks=[1, 6, 18]), progress=False)  # only the new task count runs
    assert sorted(seen) == [("k18-fixed-s0", True, False), ("k18-fixed-s1", True, False)]


def test_unfinished_run_is_resumed(tmp_path: Path, monkeypatch) -> None:
    monkeypatch.setenv("FAKE_STOP", "k6-fixed-s1")
    monkeypatch.setenv("FAKE_STOP_AT", "200")
    with pytest.raises(SweepFailed, match="k6-fixed-s1") as info:
        run_sweep(small(tmp_path), progress=False, train_fn=fake_train)
    assert list(info.value.failures) == [tmp_path / "k6-fixed-s1"]
    assert "step 200 of 400" in info.value.failures[tmp_path / "k6-fixed-s1"]
    first_row = (tmp_path / "k6-fixed-s1" / "metrics.jsonl").read_text()
    finished = [n for n in NAMES if n != "k6-fixed-s1"]
    before = snapshot(tmp_path, finished)
    monkeypatch.delenv("FAKE_STOP")
    run_sweep(small(tmp_path), progress=False, train_fn=fake_train)
    again = calls(tmp_path)[len(NAMES):]
    assert again == [{**again[0], "run": "k6-fixed-s1", "resume": True, "start": 200}]
    metrics = (tmp_path / "k6-fixed-s1" / "metrics.jsonl").read_text()
    assert metrics.startswith(first_row) and [json.loads(r)["step"] for r in metrics.splitlines()] == [200, 400]
    assert snapshot(tmp_path, finished) == before
    assert not (tmp_path / "errors" / "k6-fixed-s1.txt").exists()
    # a longer budget extends every run from its checkpoint
    run_sweep(small(tmp_path, steps=600), progress=False, train_fn=fake_train)
    assert {c["start"] for c in calls(tmp_path)[len(NAMES) + 1:]} == {400}


def test_resumed_run_progress_starts_at_its_checkpoint(tmp_path: Path) -> None:
    """progress.json runs ahead of the last checkpoint (the last evaluation row); a sweep that
    resumes the run sets it back first, so its progress display never runs backwards."""
    config = small(tmp_path)
    run = plan(config.resolved())[0]
    folder = Path(run.out)
    folder.mkdir(parents=True)
    (folder / "config.json").write_text(json.dumps(run.to_dict()))
    (folder / "metrics.jsonl").write_text('{"step": 0}\n{"step": 200}\n')
    (folder / "progress.json").write_text(json.dumps({"step": 300, "steps": 400, "test_reward": 0.5}))
    (folder / "checkpoint.pt").write_bytes(b"")
    sweep = sweep_module._Sweep(config.resolved(), [run], progress=False)
    assert sweep.status[folder.name] == "resume"
    assert json.loads((folder / "progress.json").read_text()) == {"step": 200, "steps": 400, "test_reward": 0.5}
    assert sweep.display.done_steps() == 200


def test_worker_processes_isolate_failures(tmp_path: Path, monkeypatch) -> None:
    names = [f"k{k}-fixed-s{s}" for s in range(2) for k in (1, 6)]
    monkeypatch.setenv("FAKE_FAIL", "k6-fixed-s1")
    monkeypatch.setenv("FAKE_CRASH", "k1-fixed-s0")
    with pytest.raises(SweepFailed) as info:
        run_sweep(small(tmp_path, tasks=[1, 6], workers=2), progress=False, train_fn=fake_train)
    failures = info.value.failures
    assert set(failures) == {tmp_path / "k6-fixed-s1", tmp_path / "k1-fixed-s0"}
    assert "RuntimeError: boom in k6-fixed-s1" in failures[tmp_path / "k6-fixed-s1"]
    assert "exit code 3" in failures[tmp_path / "k1-fixed-s0"]
    assert "boom in k6-fixed-s1" in (tmp_path / "errors" / "k6-fixed-s1.txt").read_text()
    log = calls(tmp_path)
    assert sorted(c["run"] for c in log) == sorted(names)
    assert len({c["pid"] for c in log}) == len(names) and os.getpid() not in {c["pid"] for c in log}
    assert {c["threads"] for c in log} == {max(1, (os.cpu_count() or 1) // 2)}
    status = json.loads((tmp_path / "sweep.json").read_text())["status"]
    assert status == {"k1-fixed-s0": "failed", "k6-fixed-s0": "done",
                      "k1-fixed-s1": "done", "k6-fixed-s1": "failed"}
    before = snapshot(tmp_path, ["k6-fixed-s0", "k1-fixed-s1"])
    monkeypatch.delenv("FAKE_FAIL")
    monkeypatch.delenv("FAKE_CRASH")
    run_sweep(small(tmp_path, tasks=[1, 6]), progress=False, train_fn=fake_train)  # in this process
    assert sorted(c["run"] for c in calls(tmp_path)[len(names):]) == ["k1-fixed-s0", "k6-fixed-s1"]
    assert snapshot(tmp_path, ["k6-fixed-s0", "k1-fixed-s1"]) == before
    assert not list((tmp_path / "errors").iterdir())


def test_other_configuration_in_folder_is_refused(tmp_path: Path) -> None:
    run_sweep(small(tmp_path, tasks=[1], seeds=1), progress=False, train_fn=fake_train)
    with pytest.raises(ValueError, match=r"k1-fixed-s0 was trained with eval_every=200 \(asked: 400\)"):
        run_sweep(small(tmp_path, tasks=[1], seeds=1, eval_every=400), progress=False, train_fn=fake_train)
    with pytest.raises(ValueError) as error:  # the agent: only the fields that differ
        run_sweep(small(tmp_path, tasks=[1], seeds=1, agent=AgentConfig(warmup=100, tau=0.01)),
                  progress=False, train_fn=fake_train)
    assert "agent.tau=0.005 (asked: 0.01)" in str(error.value) and "gamma" not in str(error.value)
    with pytest.raises(ValueError, match=r"agent.n_step=5 \(asked: 1\).*\(--agent default continues it\)"):
        run_sweep(small(tmp_path, tasks=[1], seeds=1, agent=agent_config("paper", warmup=100)),
                  progress=False, train_fn=fake_train)
    # How a run is tested is not what it learns: a composed evaluation may be added to it.
    run_sweep(small(tmp_path, tasks=[1], seeds=1, eval_compose=10), progress=False, train_fn=fake_train)
    assert len(calls(tmp_path)) == 1


def test_a_run_written_before_agent_presets_continues_as_the_paper_agent(tmp_path: Path) -> None:
    """Its config.json has no preset and lacks the fields added since: the paper agent's sweep
    command continues it, the default agent's is refused with the flag that continues it."""
    run_sweep(small(tmp_path, tasks=[1], seeds=1, agent=agent_config("paper", warmup=100)), progress=False,
              train_fn=fake_train)
    path = tmp_path / "k1-fixed-s0" / "config.json"
    stored = json.loads(path.read_text())
    for name in ("preset", "n_step", "target_clip", "obs_norm", "learner"):
        del stored["agent"][name]
    path.write_text(json.dumps(stored))
    with pytest.raises(ValueError, match=r"\(--agent paper continues it\)"):
        run_sweep(small(tmp_path, tasks=[1], seeds=1, steps=800), progress=False, train_fn=fake_train)
    run_sweep(small(tmp_path, tasks=[1], seeds=1, steps=800, agent=agent_config("paper", warmup=100)),
              progress=False, train_fn=fake_train)
    assert len(calls(tmp_path)) == 2


def test_a_run_with_the_default_agents_values_under_another_preset_is_the_same_run(tmp_path: Path) -> None:
    """The paper preset with every field set to the default agent's values trains the default
    agent: the default agent's sweep continues such a run (the values decide, not the name)."""
    import dataclasses

    as_paper = dataclasses.replace(agent_config("default", warmup=100), preset="paper")
    run_sweep(small(tmp_path, tasks=[1], seeds=1, agent=as_paper), progress=False, train_fn=fake_train)
    run_sweep(small(tmp_path, tasks=[1], seeds=1, steps=800, agent=agent_config("default", warmup=100)),
              progress=False, train_fn=fake_train)
    assert [c["start"] for c in calls(tmp_path)] == [0, 400]


def parser() -> tuple[argparse.ArgumentParser, argparse._SubParsersAction]:
    p = argparse.ArgumentParser(prog="iu")
    sub = p.add_subparsers(dest="command")
    sweep_module.add_parser(sub)
    return p, sub


def test_cli_arguments(tmp_path: Path) -> None:
    p, sub = parser()
    args = p.parse_args(["sweep", "--experiment", "fig5-left", "--seeds", "4", "--tasks", "1,43",
                         "--schedule", "fixed,adaptive", "--steps", "1000", "--eval-every", "400",
                         "--eval-episodes", "3", "--eval-compose", "10", "--workers", "5", "--ray", "--out", str(tmp_path),
                         "--warmup", "10", "--batch-size", "8"])
    config = sweep_module.config_from_args(args)
    assert (config.experiment, config.seeds, config.tasks, config.schedules) == ("fig5-left", 4, [1, 43], ["fixed", "adaptive"])
    assert (config.steps, config.eval_every, config.eval_episodes, config.workers) == (1000, 400, 3, 5)
    assert config.eval_compose == 10
    assert config.ray == "local" and config.out == str(tmp_path)
    assert config.agent.warmup == 10 and config.agent.batch_size == 8
    assert (config.behaviour_tasks, config.action_repeat) == (None, 1)
    config = sweep_module.config_from_args(p.parse_args(
        ["sweep", "--experiment", "fig5-left", "--schedule", "segment", "--action-repeat", "4",
         "--behaviour-tasks", "near(red, pad);gather_to_pad"]))
    assert (config.behaviour_tasks, config.action_repeat) == ("near(red, pad);gather_to_pad", 4)
    config = sweep_module.config_from_args(p.parse_args(["sweep", "--full", "--ray", "auto"]))
    assert config.steps == 1_000_000 and config.ray == "auto" and config.agent is None
    assert config.tasks is None and config.schedules == ["fixed"] and config.seeds == 3 and config.eval_compose == 0
    for argv, message in [
        (["--tasks", "1,x"], "--tasks: expected task counts"),
        (["--tasks", "7"], "compares"),
        (["--schedule", "fixed,nope"], "unknown schedule 'nope'"),
        (["--full", "--steps", "5"], "either --full or --steps"),
        (["--experiment", "figX"], "unknown experiment 'figX'"),
        (["--seeds", "0"], "seeds"),
        (["--eval-every", "300"], "multiple of the episode length"),
    ]:
        with pytest.raises(ValueError, match=message):
            sweep_module.main(p.parse_args(["sweep", *argv, "--out", str(tmp_path)]))
    help_text = sub.choices["sweep"].format_help()
    for flag in ("--experiment", "--seeds", "--tasks", "--schedule", "--steps", "--full", "--workers",
                 "--ray", "--out", "--eval-every", "--eval-episodes", "--warmup", "iu plot",
                 "--behaviour-tasks", "--action-repeat"):
        assert flag in help_text


def test_cli_main_exit_codes(tmp_path: Path, monkeypatch, capsys) -> None:
    import iu.experiments.train as train_module

    monkeypatch.setattr(train_module, "train", fake_train)
    p, _ = parser()
    argv = ["sweep", "--seeds", "1", "--tasks", "1,6", "--steps", "400", "--eval-every", "200",
            "--warmup", "100", "--workers", "1", "--quiet", "--out", str(tmp_path)]
    monkeypatch.setenv("FAKE_FAIL", "k6-fixed-s0")
    assert sweep_module.main(p.parse_args(argv)) == 1
    err = capsys.readouterr().err
    assert "k6-fixed-s0" in err and "boom" in err
    monkeypatch.delenv("FAKE_FAIL")
    assert sweep_module.main(p.parse_args(argv)) == 0
    out = capsys.readouterr().out
    assert f"sweep folder: {tmp_path}" in out
    assert "2 runs (2 task counts x 1 schedule x 1 seed, 400 steps each)" in out and "on this process" in out
    assert (sweep_module._count(1, "worker process"), sweep_module._count(2, "worker process")) == \
        ("1 worker process", "2 worker processes")
    assert [c["run"] for c in calls(tmp_path)] == ["k1-fixed-s0", "k6-fixed-s0", "k6-fixed-s0"]


class _RecordingBoard:
    """Stands in for the Ray progress actor, keeping every report."""

    def __init__(self) -> None:
        self.reports: list[tuple[str, int]] = []
        board = self

        class report:  # noqa: N801 - mimics `board.report.remote(...)`
            @staticmethod
            def remote(name: str, step: int) -> None:
                board.reports.append((name, step))

        self.report = report


def test_ray_task_reports_its_steps_while_it_trains(tmp_path: Path, monkeypatch) -> None:
    """Under Ray the driver cannot read the node's run folder: the task reports the run's step
    to the board while it trains, and the driver's bar counts those steps, so the bar moves
    before the run ends."""
    import threading
    import time

    monkeypatch.setattr(sweep_module, "POLL_S", 0.02)
    halfway, go_on = threading.Event(), threading.Event()

    def slow_train(config, *, resume=False, progress=True):
        run_dir = Path(config.out)
        run_dir.mkdir(parents=True, exist_ok=True)
        (run_dir / "progress.json").write_text(json.dumps({"step": 200, "steps": config.steps}))
        halfway.set()
        go_on.wait(10)
        return fake_train(config, resume=resume, progress=progress)

    (remote,) = plan(small(tmp_path / "node", seeds=1, tasks=[6]))
    board = _RecordingBoard()
    task = threading.Thread(target=sweep_module._ray_task, args=(remote, 0, slow_train, board))
    task.start()
    assert halfway.wait(10)
    deadline = time.monotonic() + 10
    while ("k6-fixed-s0", 200) not in board.reports and time.monotonic() < deadline:
        time.sleep(0.01)
    go_on.set()
    task.join(10)
    assert ("k6-fixed-s0", 200) in board.reports  # reported while the run was at step 200

    display = sweep_module._Display([remote], enabled=False)
    display.extra.update({"k6-fixed-s0": 200})  # what _run_ray takes from the board's snapshot
    assert display.done_steps() == 200


def test_ray_task_returns_the_small_files_for_the_driver(tmp_path: Path) -> None:
    """A cluster without a shared disk: the task's folder is on the node, the driver writes the
    files it returns into its own sweep folder (the checkpoint stays on the node)."""
    import dataclasses

    (remote,) = plan(small(tmp_path / "node", seeds=1, tasks=[6]))
    result = sweep_module._ray_task(remote, 0, fake_train, _RecordingBoard())
    assert set(result["files"]) == {"config.json", "metrics.jsonl", "progress.json"}
    local = dataclasses.replace(remote, out=str(tmp_path / "driver" / "k6-fixed-s0"))
    sweep_module.apply_result(local, result)
    for name, text in result["files"].items():
        assert (Path(local.out) / name).read_text() == text == (Path(remote.out) / name).read_text()
    assert not (Path(local.out) / "checkpoint.pt").exists()
    assert sweep_module.run_status(local) == "done"
    mtime = (Path(local.out) / "metrics.jsonl").stat().st_mtime_ns
    sweep_module.apply_result(local, result)  # the same content is not rewritten
    assert (Path(local.out) / "metrics.jsonl").stat().st_mtime_ns == mtime


def test_a_second_sweep_on_the_same_folder_is_refused(tmp_path: Path) -> None:
    """While one sweep holds the folder, the same command again fails at once, naming it, and
    trains nothing; once the first has ended the folder is free again."""
    from iu.experiments.files import LOCK_NAME, exclusive_lock

    tmp_path.mkdir(exist_ok=True)
    with exclusive_lock(tmp_path / LOCK_NAME, "held"):
        with pytest.raises(ValueError, match=f"sweep folder {tmp_path} is in use by another process"):
            run_sweep(small(tmp_path), progress=False, train_fn=fake_train)
        assert calls(tmp_path) == []
    run_sweep(small(tmp_path), progress=False, train_fn=fake_train)
    assert len(calls(tmp_path)) == len(NAMES)


def test_a_ray_address_where_nothing_answers_is_refused_at_once(tmp_path: Path) -> None:
    import socket
    import time

    with socket.socket() as probe:  # a loopback port that nothing listens on once closed
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    start = time.perf_counter()
    for address in (f"127.0.0.1:{port}", f"ray://127.0.0.1:{port}"):
        with pytest.raises(ValueError, match=f"nothing answers at 127.0.0.1:{port}"):
            run_sweep(small(tmp_path / "sweep", ray=address), progress=False, train_fn=fake_train)
    assert time.perf_counter() - start < 15
    assert not (tmp_path / "sweep").exists()
    sweep_module.check_ray_address("auto")  # left to Ray


def test_a_run_from_before_the_learning_options_is_the_same_run(tmp_path: Path) -> None:
    """A run folder whose config.json predates the agent's newer fields (n_step, learner, ...)
    was trained with their defaults: the sweep continues it instead of refusing it."""
    run_sweep(small(tmp_path, tasks=[1], seeds=1, steps=400), progress=False, train_fn=fake_train)
    path = tmp_path / "k1-fixed-s0" / "config.json"
    config = json.loads(path.read_text())
    for field in ("n_step", "target_clip", "twin_critics", "obs_norm", "exploration", "epsilon", "learner"):
        config["agent"].pop(field, None)
    for field in ("action_repeat", "behaviour_tasks", "observe"):  # run fields that came later
        config.pop(field)
    path.write_text(json.dumps(config))
    run_sweep(small(tmp_path, tasks=[1], seeds=1, steps=600), progress=False, train_fn=fake_train)
    assert [c["run"] for c in calls(tmp_path)] == ["k1-fixed-s0", "k1-fixed-s0"]
