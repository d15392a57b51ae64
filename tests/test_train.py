"""The training loop: determinism, resume, outputs, and its errors."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from iu.agent import AgentConfig, ReplayBuffer
from iu.experiments.run import load_run, read_metrics
from iu.experiments.train import TrainConfig, make_env_factory, train


def tiny(out: Path, **kw) -> TrainConfig:
    """A run of a few episodes: small enough for a unit test, long enough to update the agent."""
    base = dict(
        experiment="fig3-left", tasks=6, steps=800, out=str(out), eval_every=400, eval_episodes=1,
        eval_episodes_intentional=2, threads=1, agent=AgentConfig(warmup=100, replay_size=5_000),
    )
    base.update(kw)
    return TrainConfig(**base)


def comparable(rows: list[dict]) -> list[dict]:
    """Metrics rows without the wall-clock column, which no two runs share."""
    return [{k: v for k, v in row.items() if k != "wall_s"} for row in rows]


def test_run_folder_holds_config_metrics_tensorboard_and_checkpoint(tmp_path, monkeypatch):
    from iu.agent.learner import Learner

    acted = []  # the head of each training step's action (test episodes act for many rows at once)
    act = Learner.act

    def recording_act(self, obs, heads):
        if np.ndim(heads) == 0:
            acted.append(int(heads))
        return act(self, obs, heads)

    monkeypatch.setattr(Learner, "act", recording_act)
    run = train(tiny(tmp_path / "run", schedule="uniform"), progress=False)
    assert {"config.json", "metrics.jsonl", "checkpoint.pt", "progress.json", "tb"} <= {p.name for p in run.iterdir()}
    config = json.loads((run / "config.json").read_text())
    assert config["task_names"][config["intentional_index"]] == "near(red, blue)"
    assert len(config["task_names"]) == 6
    rows = read_metrics(run)
    assert [r["step"] for r in rows] == [0, 400, 800]  # an initial evaluation, then every 400
    for row in rows:
        assert len(row["test_reward"]) == len(row["test_success"]) == 6
        assert all(0.0 <= r <= 1.0 for r in row["test_reward"])
    assert rows[0]["test_episodes"][config["intentional_index"]] == 2
    assert "critic_loss" in rows[1] and "actor_loss" in rows[1]
    assert rows[0]["actor_saturation"] is None and all(0.0 <= r["actor_saturation"] <= 1.0 for r in rows[1:])
    # `followed`: the share of the training steps since the last row that acted with each head.
    assert rows[0]["followed"] is None and len(acted) == 800
    for row, part in zip(rows[1:], (acted[:400], acted[400:])):
        np.testing.assert_allclose(row["followed"], np.bincount(part, minlength=6) / 400)
    assert min(rows[1]["followed"]) > 0.1  # the uniform schedule followed every head
    assert any(p.name.startswith("events.") for p in (run / "tb").iterdir())
    # The config file is enough to rebuild the run.
    loaded = load_run(run)
    assert loaded.step == 800 and loaded.task_names == config["task_names"]


def test_same_seed_gives_bit_identical_metrics(tmp_path):
    a = read_metrics(train(tiny(tmp_path / "a"), progress=False))
    b = read_metrics(train(tiny(tmp_path / "b"), progress=False))
    assert comparable(a) == comparable(b)
    c = read_metrics(train(tiny(tmp_path / "c", seed=1), progress=False))
    assert comparable(a) != comparable(c)


LEARNING_OPTIONS = dict(n_step=3, target_clip=True, twin_critics=True, target_noise=0.2, actor_delay=2,
                        exploration="gaussian", epsilon=0.1, obs_norm=True, rewarded_fraction=0.5, rare_share=0.2,
                        preact_l2=0.1, self_imitation=0.5, head_imitation=0.5, bootstrap="best-other-head",
                        bootstrap_heads="intentional")


@pytest.mark.parametrize("options", [{}, LEARNING_OPTIONS, dict(update_every=3)],
                         ids=["default-agent", "learning-options", "update-every-3"])
def test_resume_equals_an_uninterrupted_run(tmp_path, monkeypatch, options):
    """Also with every learning option on (the autograd learner, its second critic and noise
    generator, n-step sampling, the exploration's generators, the rewarded pool and the learned
    schedule's table all come back from the checkpoint)."""
    monkeypatch.setattr(ReplayBuffer, "POOL_REFRESH", 170)  # rebuilt on both sides of the split, not at it
    agent = AgentConfig(warmup=100, replay_size=5_000, **options)
    schedule = "learned" if options is LEARNING_OPTIONS else "fixed"
    whole = read_metrics(train(tiny(tmp_path / "whole", agent=agent, schedule=schedule), progress=False))
    train(tiny(tmp_path / "split", steps=400, agent=agent, schedule=schedule), progress=False)
    resumed = read_metrics(train(tiny(tmp_path / "split", steps=800, agent=agent, schedule=schedule), resume=True,
                                 progress=False))
    assert comparable(resumed) == comparable(whole)
    config = json.loads((tmp_path / "whole" / "config.json").read_text())
    assert config["agent"]["learner"] == ("autograd" if options is LEARNING_OPTIONS else "fast")  # what "auto" resolved to
    if options is LEARNING_OPTIONS:  # the rewarded pool was in use: rows report it
        assert all(0 < r["replay_pool_share"] < 1 for r in whole[1:]) and whole[-1]["replay_rare_tasks"] >= 1


@pytest.mark.parametrize("crash_at", [0, 400])
def test_resume_after_a_crash_drops_rows_past_the_checkpoint(tmp_path, monkeypatch, crash_at):
    """A run killed between checkpoints continues from the last one and matches a whole run
    (crash_at 0: right after the initial evaluation, which is not repeated on resume)."""
    whole = read_metrics(train(tiny(tmp_path / "whole"), progress=False))

    import iu.experiments.train as train_module

    calls = {"n": 0}
    real_save = train_module.save_checkpoint

    def save_then_crash(path, payload):
        real_save(path, payload)
        calls["n"] += 1
        if payload["step"] == crash_at:
            raise KeyboardInterrupt  # the process dies right after this checkpoint

    monkeypatch.setattr(train_module, "save_checkpoint", save_then_crash)
    with pytest.raises(KeyboardInterrupt):
        train(tiny(tmp_path / "crash"), progress=False)
    monkeypatch.setattr(train_module, "save_checkpoint", real_save)
    # A metrics row for a step past the checkpoint (as if written before a later crash).
    with (tmp_path / "crash" / "metrics.jsonl").open("a") as handle:
        handle.write(json.dumps({"step": 600, "test_reward": [0.0] * 6}) + "\n")
    resumed = read_metrics(train(tiny(tmp_path / "crash"), resume=True, progress=False))
    assert comparable(resumed) == comparable(whole)


def test_resuming_to_a_step_already_reached_is_refused_and_changes_nothing(tmp_path):
    run = train(tiny(tmp_path / "run", steps=400), progress=False)
    before = {p.name: p.read_bytes() for p in run.iterdir() if p.is_file()}
    for steps in (400, 200):
        with pytest.raises(ValueError, match="already at step 400"):
            train(tiny(tmp_path / "run", steps=steps), resume=True, progress=False)
    assert {p.name: p.read_bytes() for p in run.iterdir() if p.is_file() and p.name in before} == before


def test_tensorboard_holds_every_evaluation_after_resumes(tmp_path):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    run = tmp_path / "run"
    train(tiny(run, steps=400), progress=False)
    (run / ".checkpoint.pt.stale").write_bytes(b"half a checkpoint")  # a killed write's temp file
    train(tiny(run, steps=800), resume=True, progress=False)
    train(tiny(run, steps=1200), resume=True, progress=False)
    events = EventAccumulator(str(run / "tb"))
    events.Reload()
    assert [e.step for e in events.Scalars("test/intentional_reward")] == [0, 400, 800, 1200]
    assert not list(run.glob(".checkpoint.pt.*"))


def test_an_out_folder_that_cannot_be_a_folder_is_a_clear_error(tmp_path):
    (tmp_path / "file").write_text("mine")
    for out, message in ((tmp_path / "file", "is a file"), (tmp_path / "file" / "run", "cannot make")):
        with pytest.raises(ValueError, match=message):
            train(tiny(out), progress=False)
    assert (tmp_path / "file").read_text() == "mine"
    with pytest.raises(ValueError, match="--out must not be empty"):
        train(dataclasses.replace(tiny(tmp_path / "x"), out=""), progress=False)
    assert not (tmp_path / "x").exists() and not Path("runs").exists()


def test_threads_are_capped_at_the_core_count(capsys):
    import os

    from iu.experiments.train import usable_threads

    cores = len(os.sched_getaffinity(0))
    assert usable_threads(1) == 1 and capsys.readouterr().err == ""
    assert usable_threads(1000) == cores
    assert f"using {cores}" in capsys.readouterr().err


def test_a_non_empty_folder_is_not_overwritten(tmp_path):
    (tmp_path / "run").mkdir()
    (tmp_path / "run" / "notes.txt").write_text("mine")
    with pytest.raises(ValueError, match="not empty"):
        train(tiny(tmp_path / "run"), progress=False)
    assert [p.name for p in (tmp_path / "run").iterdir()] == ["notes.txt"]


@pytest.mark.parametrize(
    "change, message",
    [
        (dict(tasks=5), "6, 18|1, 6, 18"),
        (dict(experiment="fig9"), "unknown experiment"),
        (dict(eval_every=300), "multiple of the episode length"),
        (dict(steps=0), "steps must be a positive multiple"),
        (dict(steps=700), "multiple of the episode length"),
        (dict(steps=400, agent=AgentConfig(warmup=400)), "warm-up"),
        (dict(seed=-1), "seed must be"),
        (dict(seed=2 ** 40), "seed must be"),
        (dict(intentional=" "), "--intentional must not be empty"),
        (dict(tasks=2, task_list="near(fist, red); near(fist,red)"), "twice"),
        (dict(schedule="sometimes"), "schedule"),
        (dict(eval_compose=-1), "eval_compose must be a whole number"),
        (dict(eval_compose=2.5), "eval_compose must be a whole number"),
        (dict(task_list="near(red, purple"), "position"),
        (dict(action_repeat=0), "action_repeat must be a whole number >= 1 that divides"),
        (dict(action_repeat=3), "action_repeat must be a whole number >= 1 that divides"),
        (dict(action_repeat=True), "action_repeat must be a whole number"),
        pytest.param(dict(agent=AgentConfig(device="cuda", warmup=100)), "device 'cuda' is not available",
                     marks=pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has CUDA")),
    ],
)
def test_bad_configs_raise_clear_errors_and_write_nothing(tmp_path, change, message):
    with pytest.raises(ValueError, match=message):
        train(tiny(tmp_path / "run", **change), progress=False)
    assert not (tmp_path / "run").exists()


def test_a_run_records_the_precision_that_auto_resolved_to(tmp_path, monkeypatch):
    from iu.agent import config as config_module
    from iu.agent.config import resolve_precision

    run = train(tiny(tmp_path / "run", steps=400), progress=False)  # this machine's own choice
    stored = json.loads((run / "config.json").read_text())["agent"]["precision"]
    assert stored == resolve_precision("auto", 6) and load_run(run).learner.precision == stored
    for native in (True, False):
        monkeypatch.setattr(config_module, "native_bf16_matmul", lambda: native)
        assert tiny(tmp_path / "a").resolved().agent.precision == ("bfloat16" if native else "float32")
        assert tiny(tmp_path / "a", tasks=1).resolved().agent.precision == "float32"


def test_a_custom_task_list_replaces_the_preset_stream(tmp_path):
    run = train(
        tiny(tmp_path / "run", tasks=None, task_list="near(fist, red); far(fist, blue)", steps=400),
        progress=False,
    )
    config = json.loads((run / "config.json").read_text())
    assert config["task_names"] == ["near(fist, red)", "far(fist, blue)"]
    assert config["intentional_index"] == 0


def test_a_run_folder_in_training_is_refused_to_a_second_trainer(tmp_path):
    """Two trainers on one run folder would interleave checkpoints and metrics: the second is
    refused at once (its lock is the run folder's .lock, which the emptiness check ignores)."""
    from iu.experiments.files import LOCK_NAME, exclusive_lock

    run = tmp_path / "run"
    run.mkdir()
    with exclusive_lock(run / LOCK_NAME, "held"):
        with pytest.raises(ValueError, match="is in use by another process"):
            train(tiny(run), progress=False)
    assert [p.name for p in run.iterdir()] == [LOCK_NAME]
    train(tiny(run, steps=400), progress=False)  # free again; the lock file alone is "empty"
    assert [r["step"] for r in read_metrics(run)] == [0, 400]


def test_run_files_follow_the_umask(tmp_path):
    import os

    old = os.umask(0o022)
    try:
        run = train(tiny(tmp_path / "run", steps=400), progress=False)
    finally:
        os.umask(old)
    for name in ("config.json", "metrics.jsonl", "checkpoint.pt", "progress.json"):
        assert (run / name).stat().st_mode & 0o777 == 0o644, name


def test_a_count_task_s_rewards_set_the_clipped_targets_range():
    """Count tasks give rewards above 1 (the cubes far from the fist): the default agent's
    clipped targets take the task list's largest possible reward instead of stopping on it."""
    from iu.agent import agent_config

    config = TrainConfig(experiment="fig5-left", task_list="far(fist, cube); near(red, blue)", tasks=2,
                         out="unused").resolved()
    from iu.playroom import PlayroomEnv

    bound = PlayroomEnv(blocks=3, tasks=["far(fist, cube)"], intentional=0).compiled.max_value  # the static bound
    assert bound > 1 and (config.agent.reward_min, config.agent.reward_max) == (0.0, float(bound))
    given = TrainConfig(experiment="fig5-left", task_list="far(fist, cube)", tasks=1, out="unused",
                        agent=agent_config(reward_max=3.0)).resolved()
    assert given.agent.reward_max == 3.0
    assert TrainConfig(out="unused").resolved().agent.reward_max == 1.0


def test_the_full_observation_reaches_the_playroom_and_the_run_folder(tmp_path):
    """`observation="full"` adds the fist's arena position and every velocity (2 blocks: 4 + 2 + 2
    + 4 values) to training, evaluation and a reloaded run alike; an unknown one is an error."""
    run = train(tiny(tmp_path / "run", steps=400, observation="full"), progress=False)
    assert json.loads((run / "config.json").read_text())["observation"] == "full"
    loaded = load_run(run)
    assert loaded.make_env().observation_space.shape == (12,) and loaded.learner.obs_dim == 12
    with pytest.raises(ValueError, match="observation"):
        train(tiny(tmp_path / "bad", observation="pixels"), progress=False)


def test_task_head_inputs_train_resume_and_reload_with_the_playroom_masks(tmp_path):
    """head_inputs "task": the run trains with the autograd learner on the playroom's masks,
    resumes to the same metrics as an uninterrupted run, and loads back with those masks."""
    agent = AgentConfig(warmup=100, replay_size=5_000, head_inputs="task")
    whole = train(tiny(tmp_path / "whole", agent=agent), progress=False)
    part = tiny(tmp_path / "part", agent=agent, steps=400)
    train(part, progress=False)
    train(dataclasses.replace(part, steps=800), resume=True, progress=False)
    assert comparable(read_metrics(whole)) == comparable(read_metrics(tmp_path / "part"))
    loaded = load_run(whole)
    assert loaded.learner.kind == "autograd"
    # fig3-left's 6 tasks name red, blue or both: 3 distinct masks over (red x, red y, blue x, blue y).
    np.testing.assert_array_equal(loaded.learner.state.actor.mask_groups.numpy(),
                                  [[0, 0, 1, 1], [1, 1, 0, 0], [1, 1, 1, 1]])


def test_head_input_masks_need_an_environment_that_has_them(capsys):
    from iu.experiments.train import head_input_masks
    from iu.playroom import PlayroomEnv

    assert head_input_masks(AgentConfig(), object()) is None
    with pytest.raises(ValueError, match="task_input_masks"):
        head_input_masks(AgentConfig(head_inputs="task"), object())
    env = PlayroomEnv(blocks=2, observed=("red",), tasks=["near(fist, red)", "near(fist, blue)"])
    np.testing.assert_array_equal(head_input_masks(AgentConfig(head_inputs="task"), env), [[1, 1], [0, 0]])
    assert "head(s) 1 read no observation column" in capsys.readouterr().err


def test_observe_hides_a_block_from_training_and_from_a_reloaded_run(tmp_path):
    """`observe="red"` gives the agent only red's position (2 values of fig3-left's 4); a name
    the scene lacks is an error before the run folder is made."""
    run = train(tiny(tmp_path / "run", steps=400, observe="red"), progress=False)
    loaded = load_run(run)
    assert loaded.make_env().observation_space.shape == (2,) and loaded.learner.obs_dim == 2
    with pytest.raises(ValueError, match="observed must list distinct objects"):
        train(tiny(tmp_path / "bad", observe="red,green"), progress=False)
    assert not (tmp_path / "bad").exists()


def test_action_repeat_holds_each_action_for_several_control_steps(tmp_path):
    """With action_repeat 4 the playroom decides every 0.2 s: an episode of 50 decisions (the
    same 10 s), a full-speed action moves the fist 0.2 s at full speed where one control step
    moves it 0.05 s (less the substep that reaches the speed from rest), videos play at 5 frames per second,
    and a reloaded run builds the same playroom."""
    moved = {}
    for repeat in (1, 4):
        env = make_env_factory(tiny(tmp_path, action_repeat=repeat).resolved())()
        assert env.episode_steps == 200 // repeat and env.metadata["render_fps"] == pytest.approx(20 / repeat)
        env.reset(seed=0)
        before = env.positions()["fist"].copy()
        towards_centre = -np.sign(before[0])  # away from the nearest wall, clear of seed 0's blocks
        env.step(np.array([towards_centre, 0.0], dtype=np.float32))
        moved[repeat] = (env.positions()["fist"] - before) * towards_centre
    # From rest the first 0.01-s substep is spent reaching the speed; then 0.5 m/s throughout.
    assert 0.02 < moved[1][0] <= 0.5 * 0.05 and abs(moved[1][1]) < 1e-3
    assert moved[4][0] == pytest.approx(moved[1][0] + 3 * 0.5 * 0.05, abs=1e-3) and abs(moved[4][1]) < 1e-3
    run = train(tiny(tmp_path / "run", steps=400, eval_every=200, action_repeat=4), progress=False)
    assert [r["step"] for r in read_metrics(run)] == [0, 200, 400]
    assert load_run(run).make_env().episode_steps == 50
    edited = dataclasses.replace(load_run(run).config, action_repeat=3)  # e.g. a config.json edited by hand
    with pytest.raises(ValueError, match="action_repeat must be a whole number"):
        make_env_factory(edited)
    with pytest.raises(ValueError, match="--action-repeat is a playroom option"):
        TrainConfig(env="Pendulum-v1", action_repeat=2).resolved()


@pytest.mark.parametrize("every, per_step", [(1, 1), (4, 1), (3, 2)])
def test_update_every_n_steps_updates_at_every_nth_step_after_the_warm_up(tmp_path, monkeypatch, every, per_step):
    import iu.experiments.train as train_module

    at_steps = []
    make_learner = train_module.make_learner

    def counting(*args, **kwargs):
        learner = make_learner(*args, **kwargs)
        update = learner.update
        learner.update = lambda batch: (at_steps.append(len(replays[-1])), update(batch))[1]
        return learner

    replays, buffer_init = [], ReplayBuffer.__init__
    monkeypatch.setattr(ReplayBuffer, "__init__", lambda self, *a, **k: (replays.append(self), buffer_init(self, *a, **k))[1])
    monkeypatch.setattr(train_module, "make_learner", counting)
    agent = AgentConfig(warmup=100, replay_size=5_000, update_every=every, updates_per_step=per_step)
    train(tiny(tmp_path / "run", steps=400, eval_every=200, agent=agent), progress=False)
    # the replay holds one transition a step: an update's replay length is its step
    assert at_steps == [s for s in range(100, 401) if s % every == 0 for _ in range(per_step)]
    with pytest.raises(ValueError, match="update_every"):
        AgentConfig(update_every=0)


def test_with_action_repeat_the_schedules_segments_last_as_many_seconds(tmp_path, monkeypatch):
    """segment's 40 steps (2 s) become 10 decisions at action_repeat 4, composed's hold of 10
    steps 2; at least one decision each; nothing changes at 1. The training loop follows them."""
    from iu.agent.learner import Learner
    from iu.experiments.train import schedule_timing

    assert schedule_timing("segment", 4) == {"steps": 10} and schedule_timing("composed", 4) == {"steps": 10, "hold": 2}
    assert schedule_timing("composed", 200) == {"steps": 1, "hold": 1}
    assert schedule_timing("segment", 1) == {} and schedule_timing("fixed", 4) == {}
    acted, act = [], Learner.act
    monkeypatch.setattr(Learner, "act", lambda self, obs, heads: (np.ndim(heads) == 0 and acted.append(int(heads)),
                                                                  act(self, obs, heads))[1])
    train(tiny(tmp_path / "run", steps=400, eval_every=200, action_repeat=4, schedule="segment"), progress=False)
    switches = [t for t in range(1, len(acted)) if acted[t] != acted[t - 1]]
    # 40-decision segments would switch only at 40 into each 50-decision episode and at its end.
    assert all(t % 10 == 0 for t in switches) and any(t % 50 in (10, 20, 30) for t in switches)


def test_behaviour_tasks_restrict_the_heads_followed_and_are_matched_by_formula(tmp_path, monkeypatch):
    """--behaviour-tasks: the training loop follows only the heads of the tasks named (a named
    compound matches its formula, spaces do not matter); a task outside the stream, a task
    named twice and a schedule that cannot take it are refused before anything is written."""
    from iu.agent.learner import Learner
    from iu.experiments.train import behaviour_heads, load_run_config

    pad = ["near(red, pad)", "near(blue, pad)", "near(red, pad) & near(blue, pad)"]
    assert behaviour_heads("near(red,pad)&near(blue,pad);near(red, pad)", pad) == [2, 0]
    assert behaviour_heads(None, pad) is None
    three = ["near(red, pad)", "near(blue, pad)", "near(green, pad)", "gather_to_pad"]
    assert behaviour_heads("near(red,pad) & near(blue,pad) & near(green,pad)", three) == [3]
    with pytest.raises(ValueError, match="'near\\(red, blue\\)', which is not a task of this run's stream"):
        behaviour_heads("near(red, blue)", pad)
    with pytest.raises(ValueError, match="twice"):
        behaviour_heads("near(red, pad);near(red,pad)", pad)

    acted, act = [], Learner.act
    monkeypatch.setattr(Learner, "act", lambda self, obs, heads: (np.ndim(heads) == 0 and acted.append(int(heads)),
                                                                  act(self, obs, heads))[1])
    config = tiny(tmp_path / "run", steps=600, eval_every=200, schedule="segment")
    names = config.resolved().stream()
    chosen = f"{names[4]};{names[1]}"
    run = train(dataclasses.replace(config, behaviour_tasks=chosen), progress=False)
    assert set(acted) == {1, 4}
    assert json.loads((run / "config.json").read_text())["behaviour_tasks"] == chosen
    acted.clear()
    train(dataclasses.replace(load_run_config(run), steps=800), resume=True, progress=False)  # as config.json says
    assert acted and set(acted) <= {1, 4}
    for bad, message in (({"behaviour_tasks": "near(red, pad)"}, "not a task of this run's stream"),
                         ({"behaviour_tasks": names[0], "schedule": "fixed"}, "goes with the uniform, segment, composed schedules"),
                         ({"behaviour_tasks": " ; "}, "must not be empty")):
        with pytest.raises(ValueError, match=message):
            train(tiny(tmp_path / "bad", **{"schedule": "segment", **bad}), progress=False)
        assert not (tmp_path / "bad").exists()


def test_composed_evaluations_sum_every_episodes_choices_and_a_single_head_run_has_none(tmp_path):
    """Each evaluation of --eval-compose plays its own episodes from their first step (each
    row's choices add up to one episode's), on the same scenes as the plain one; one head has
    nothing to compose."""
    run = train(tiny(tmp_path / "run", steps=800, eval_every=400, eval_compose=7), progress=False)
    rows = [json.loads(l) for l in (run / "metrics.jsonl").read_text().splitlines()]
    per_episode = -(-200 // 7)  # choices at steps 0, 7, ..., 196
    for row in rows:
        choices = np.array(row["composed_choices"])
        assert choices.sum(1).tolist() == [per_episode * e for e in row["test_episodes"]]
        assert len(row["composed_test_reward"]) == 6
    single = train(tiny(tmp_path / "one", tasks=1, steps=400, eval_compose=7), progress=False)
    assert all("composed_test_reward" not in json.loads(l) for l in (single / "metrics.jsonl").read_text().splitlines())


def test_composed_schedule_asks_the_intentional_critic_at_the_states_reached_and_resumes(tmp_path, monkeypatch):
    """The training loop hands the composed schedule each observation reached and the learner,
    and follows the head it chooses; a resumed run is the uninterrupted one."""
    from iu.agent.learner import Learner

    asked, acted = [], []  # critic_choice's observations; each training step's (observation, head)
    act = Learner.act

    def recording_choice(self, obs, heads, others_only=False):
        asked.append((obs.copy(), np.array(heads)))
        return np.array([2])  # a head other than the intentional one (4), followed until the next choice

    def recording_act(self, obs, heads):
        if np.ndim(heads) == 0:
            acted.append((obs[0].copy(), int(heads)))
        return act(self, obs, heads)

    monkeypatch.setattr(Learner, "critic_choice", recording_choice)
    monkeypatch.setattr(Learner, "act", recording_act)
    whole = read_metrics(train(tiny(tmp_path / "whole", schedule="composed"), progress=False))
    config = json.loads((tmp_path / "whole" / "config.json").read_text())
    assert config["intentional_index"] == 4 and all(h.tolist() == [4] for _, h in asked)
    # Each composed episode (every step follows head 2) asks at its start and after every 10th
    # step but the last, at the observation then acted on; a segment episode never asks.
    episodes = [acted[i:i + 200] for i in range(0, 800, 200)]
    composed = [e for e in episodes if all(h == 2 for _, h in e)]
    assert 0 < len(composed) < 4 and len(asked) == 20 * len(composed)
    expected = [obs for e in composed for obs, _ in e[::10]]
    assert all(np.array_equal(o[0], x) for (o, _), x in zip(asked, expected, strict=True))
    train(tiny(tmp_path / "split", steps=400, schedule="composed"), progress=False)
    resumed = read_metrics(train(tiny(tmp_path / "split", steps=800, schedule="composed"), resume=True, progress=False))
    assert comparable(resumed) == comparable(whole)
