"""The `iu` command line: its commands, its outputs, and its errors."""

from __future__ import annotations

import json
import re
import subprocess
import sys

import numpy as np
import pytest
import torch

from iu.cli import main


def run_cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "iu.cli", *args], capture_output=True, text=True)


def test_tasks_prints_the_suites(capsys):
    assert main(["tasks", "--blocks", "3", "--pad"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert len(lines) == 43
    assert lines[0] == "north(fist, red)" and lines[-1] == "gather_to_pad"
    assert main(["tasks", "--blocks", "2"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert len(lines) == 18 and lines[-1] == "far(red, blue)"


def test_the_installed_entry_point_runs():
    result = run_cli("--help")
    assert result.returncode == 0, result.stderr
    assert "usage: iu" in result.stdout and "python -m bench" in result.stdout


def test_a_reader_that_goes_away_is_no_error():
    """`iu tasks | head -1`: the closed pipe ends the command quietly, no traceback."""
    process = subprocess.Popen([sys.executable, "-m", "iu.cli", "tasks", "--blocks", "3", "--pad"], stdout=subprocess.PIPE,
                               stderr=subprocess.PIPE)
    process.stdout.close()
    assert process.wait(timeout=60) == 0
    assert process.stderr.read() == b""


@pytest.mark.parametrize("command", [[], ["train"], ["eval"], ["video"], ["tasks"]])
def test_every_command_has_help(command, capsys):
    with pytest.raises(SystemExit) as exit_info:
        main([*command, "--help"])
    assert exit_info.value.code == 0
    assert "usage: iu" in capsys.readouterr().out


def test_train_help_lists_hyperparameters(capsys):
    with pytest.raises(SystemExit):
        main(["train", "--help"])
    out = capsys.readouterr().out
    for flag in ("--experiment", "--tasks", "--seed", "--steps", "--out", "--resume", "--agent", "--critic-l2",
                 "--tau"):
        assert flag in out


@pytest.mark.parametrize(
    "args, message",
    [
        (["train", "--tasks", "5"], "compares|choose one of"),
        (["train", "--experiment", "fig9"], "unknown experiment"),
        (["train", "--tau", "-1"], "tau"),
        (["train", "--steps", "10", "--full"], "either --full or --steps"),
        (["eval", "no/such/run"], "not a run folder"),
        (["tasks", "--blocks", "2", "--kind", "triples"], "kind"),
        (["tasks", "--blocks", "3", "--kind", "pad"], "add --pad"),
        (["train", "--steps", "700"], "multiple of the episode length"),
        (["train", "--steps", "1000"], "warm-up"),
        (["train", "--seed", "-1"], "seed must be"),
        (["train", "--intentional", ""], "--intentional must not be empty"),
        (["train", "--learner", "fast", "--twin-critics", "true"], "autograd"),
        pytest.param(["train", "--device", "cuda"], "--device: device 'cuda' is not available here",
                     marks=pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has CUDA")),
    ],
)
def test_bad_arguments_give_one_clear_line(args, message, tmp_path, capsys):
    code = main([*args, "--out", str(tmp_path / "run")] if args[0] == "train" else args)
    assert code == 2
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1, captured.err
    assert lines[0].startswith(f"iu {args[0]}: error:")
    assert re.search(message, lines[0]), lines[0]
    assert not (tmp_path / "run").exists()


def test_errors_reach_the_shell_as_one_line_and_exit_2(tmp_path):
    result = run_cli("train", "--experiment", "fig9", "--out", str(tmp_path / "run"))
    assert result.returncode == 2
    assert result.stderr.strip() == "iu train: error: unknown experiment 'fig9'; choose one of fig3-left, fig3-right, fig5-left, fig5-right"
    result = run_cli("train", "--seed", "abc")
    assert result.returncode == 2 and "invalid int value" in result.stderr


@pytest.fixture(scope="module")
def trained_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("cli") / "run"
    code = main([
        "train", "--tasks", "6", "--steps", "400", "--eval-every", "200", "--eval-episodes", "1",
        "--eval-episodes-intentional", "1", "--warmup", "100", "--replay-size", "1000",
        "--out", str(out), "--quiet", "--threads", "1",
    ])
    assert code == 0
    return out


def test_eval_prints_one_row_per_head_in_column_order(trained_run, capsys):
    assert main(["eval", str(trained_run), "--episodes", "1", "--intentional-episodes", "2"]) == 0
    lines = [l for l in capsys.readouterr().out.splitlines() if not l.startswith("#")]
    header, rows = lines[0].split(), lines[1:]
    assert header == ["task", "test_reward", "success"]
    assert len(rows) == 6
    names = json.loads((trained_run / "config.json").read_text())["task_names"]
    for name, row in zip(names, rows):
        assert row.startswith(name)
        reward, success = map(float, row[len(name):].strip("* ").split())
        assert 0.0 <= reward <= 1.0 and 0.0 <= success <= 1.0


def test_eval_json(trained_run, capsys):
    assert main(["eval", str(trained_run), "--episodes", "1", "--intentional-episodes", "1", "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert data["step"] == 400 and len(data["heads"]) == 6
    assert sum(h["intentional"] for h in data["heads"]) == 1


def test_the_run_records_its_agent_and_agent_paper_is_the_paper_s(trained_run, tmp_path, capsys):
    """Both presets' values land in config.json, as does a flag given beside a preset."""
    import dataclasses

    from iu.agent import agent_config

    default = json.loads((trained_run / "config.json").read_text())["agent"]
    assert default["preset"] == "default" and (default["n_step"], default["obs_norm"], default["tau"]) == (5, True, 5e-3)
    out = tmp_path / "paper"
    assert main(["train", "--agent", "paper", "--tau", "0.002", "--tasks", "1", "--steps", "400",
                 "--eval-every", "400", "--eval-episodes", "1", "--eval-episodes-intentional", "1",
                 "--warmup", "100", "--replay-size", "1000", "--out", str(out), "--quiet", "--threads", "1"]) == 0
    paper = json.loads((out / "config.json").read_text())["agent"]
    expected = dataclasses.asdict(agent_config("paper", tau=0.002, warmup=100, replay_size=1000))
    assert {k: v for k, v in paper.items() if k not in ("precision", "learner")} == \
        {k: v for k, v in expected.items() if k not in ("precision", "learner")}


def test_resume_extends_a_run(trained_run, capsys):
    assert main(["train", "--resume", str(trained_run), "--steps", "600", "--quiet"]) == 0
    rows = [json.loads(l) for l in (trained_run / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows] == [0, 200, 400, 600]
    assert main(["train", "--resume", str(trained_run), "--seed", "3"]) == 2
    assert "only --steps" in capsys.readouterr().err
    assert main(["train", "--resume", str(trained_run), "--steps", "800", "--agent", "paper"]) == 2
    assert "only --steps" in capsys.readouterr().err
    assert main(["train", "--resume", str(trained_run), "--steps", "600"]) == 2  # already there
    assert "already at step 600" in capsys.readouterr().err
    # --threads is how a run executes, not what it learns: it may change on resume.
    assert main(["train", "--resume", str(trained_run), "--steps", "800", "--threads", "2", "--quiet"]) == 0


def test_eval_compose_plays_every_head_composed_and_resume_can_add_it_to_evaluations(trained_run, tmp_path, capsys,
                                                                                      monkeypatch):
    import shutil

    from iu.agent.learner import Learner

    asked = []
    real_choice = Learner.critic_choice
    monkeypatch.setattr(Learner, "critic_choice", lambda self, obs, heads, others_only=False:
                        asked.append(len(heads)) or real_choice(self, obs, heads, others_only))
    assert main(["eval", str(trained_run), "--episodes", "1", "--intentional-episodes", "1", "--compose", "5",
                 "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["compose"] == 5 and len(out["heads"]) == 6
    assert asked == [6] * (200 // 5)  # every 5 steps, for the six heads' episodes at once
    monkeypatch.setattr(Learner, "critic_choice", real_choice)
    assert all(0 <= h["test_reward"] <= 1 for h in out["heads"])
    for bad, message in ((["--compose", "0"], "STEPS >= 1"), (["--scripted", "--compose", "3"], "no heads|has none")):
        assert main(["eval", str(trained_run), *bad]) == 2
        assert re.search(message, capsys.readouterr().err)
    run = tmp_path / "run"
    shutil.copytree(trained_run, run)
    step = json.loads((run / "metrics.jsonl").read_text().splitlines()[-1])["step"]
    assert main(["train", "--resume", str(run), "--steps", str(step + 200), "--eval-compose", "5", "--quiet"]) == 0
    rows = [json.loads(l) for l in (run / "metrics.jsonl").read_text().splitlines()]
    assert "composed_test_reward" not in rows[-2] and len(rows[-1]["composed_test_reward"]) == 6
    choices = np.array(rows[-1]["composed_choices"])  # (own head, chosen head): one episode a head
    assert choices.shape == (6, 6) and choices.sum(1).tolist() == [200 // 5] * 6  # a choice every 5 of 200 steps
    assert json.loads((run / "config.json").read_text())["eval_compose"] == 5
    assert main(["train", "--resume", str(run), "--steps", str(step + 400), "--quiet"]) == 0  # kept without the flag
    assert "composed_test_reward" in json.loads((run / "metrics.jsonl").read_text().splitlines()[-1])


@pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has CUDA")
def test_a_gpu_run_is_evaluated_on_the_cpu_of_a_machine_without_one(trained_run, tmp_path, capsys):
    import shutil

    run = tmp_path / "gpu-run"
    shutil.copytree(trained_run, run)
    config = json.loads((run / "config.json").read_text())
    config["agent"]["device"] = "cuda"  # as `iu train --device cuda` on a GPU machine writes it
    (run / "config.json").write_text(json.dumps(config))
    assert main(["eval", str(run), "--episodes", "1", "--intentional-episodes", "1", "--json"]) == 0
    assert len(json.loads(capsys.readouterr().out)["heads"]) == 6
    assert main(["train", "--resume", str(run), "--steps", "800", "--quiet"]) == 2  # training there: refused
    assert "device 'cuda' is not available" in capsys.readouterr().err


def test_video_and_strip(trained_run, tmp_path):
    import imageio.v3 as iio

    mp4 = tmp_path / "v.mp4"
    assert main(["video", str(trained_run), "--task", "near(red,blue)", "--out", str(mp4)]) == 0
    frames = iio.imread(mp4)
    assert frames.shape[0] == 201 and frames.shape[-1] == 3 and frames.std() > 1
    png = tmp_path / "s.png"
    assert main(["video", str(trained_run), "--task", "far(fist, red)", "--strip", "--out", str(png)]) == 0
    image = iio.imread(png)
    assert image.ndim == 3 and image.shape[1] > image.shape[0] and image.std() > 1


def test_a_composed_strip_holds_each_acting_head_for_its_steps(trained_run, tmp_path, capsys):
    import imageio.v3 as iio

    from iu.experiments.run import load_run
    from iu.experiments.video import rollout

    run = load_run(trained_run)
    *_, acting = rollout(run, 0, seed=4, render=False, compose=7)
    assert len(acting) == 200 and all(acting[t] == acting[t - t % 7] for t in range(200))
    obs, _ = run.make_env().reset(seed=4)
    assert acting[0] == run.learner.critic_choice(obs[None], [0])[0]
    *_, own = rollout(run, 0, seed=4, render=False)
    assert own == [0] * 200
    png = tmp_path / "c.png"
    assert main(["video", str(trained_run), "--strip", "--compose", "7", "--out", str(png)]) == 0
    assert iio.imread(png).std() > 1
    assert main(["video", str(trained_run), "--compose", "0"]) == 2
    assert "STEPS >= 1" in capsys.readouterr().err


def test_video_of_an_unknown_task_is_a_clear_error(trained_run, capsys):
    assert main(["video", str(trained_run), "--task", "near(fist, green)"]) == 2
    err = capsys.readouterr().err
    assert "not one of this run's 6 tasks" in err or "green" in err
    for flag in ("--task", "--out"):
        assert main(["video", str(trained_run), flag, " "]) == 2
        assert f"{flag} must not be empty" in capsys.readouterr().err


def test_every_spelling_of_a_task_names_one_video_file(trained_run, tmp_path, monkeypatch):
    import iu.experiments.video as video

    written = []
    monkeypatch.setattr(video, "write_strip", lambda run, task, out, seed, **kw: written.append((task, out)) or out)
    for spelling in ("near(red,blue)", "near(red, blue)", " near( red , blue ) "):
        assert main(["video", str(trained_run), "--task", spelling, "--strip"]) == 0
    assert len({out for _, out in written}) == 1 and written[0][0] == "near(red, blue)"


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc for the worker processes")
def test_a_terminated_sweep_stops_its_workers(tmp_path):
    """`kill` (SIGTERM) on a sweep started in the background (SIGINT ignored, as `&` in a script
    leaves it) interrupts it like Ctrl-C: its worker processes end too, none trains on alone."""
    import signal
    import time
    from pathlib import Path

    out = tmp_path / "sweep"
    proc = subprocess.Popen(
        [sys.executable, "-m", "iu.cli", "sweep", "--experiment", "fig3-left", "--tasks", "1",
         "--seeds", "2", "--steps", "100000", "--eval-every", "10000", "--workers", "2", "--out", str(out)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_IGN))
    try:
        deadline = time.time() + 180
        while time.time() < deadline and not all(
                (out / f"k1-fixed-s{s}" / "config.json").exists() for s in (0, 1)):
            time.sleep(0.5)
        children_file = Path(f"/proc/{proc.pid}/task/{proc.pid}/children")
        children = [int(p) for p in children_file.read_text().split()]
        assert len(children) >= 2  # the two workers (and multiprocessing's resource tracker)
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, err
    assert "interrupted" in err
    assert set(json.loads((out / "sweep.json").read_text())["status"].values()) == {"interrupted"}

    def alive(pid: int) -> bool:
        try:
            return Path(f"/proc/{pid}/stat").read_text().split(")")[-1].split()[0] != "Z"
        except OSError:
            return False

    deadline = time.time() + 20
    while time.time() < deadline and any(alive(p) for p in children):
        time.sleep(0.2)
    assert not any(alive(p) for p in children)
