"""`iu train --env`: any Gymnasium environment with a reward vector (iu.envs)."""

from __future__ import annotations

import json

import gymnasium
import numpy as np
import pytest
from gymnasium import spaces

from iu.agent import agent_config
from iu.cli import main
from iu.envs import VectorRewardEnv, load_reward_function, make_gymnasium_env, parse_env_kwargs
from iu.envs.point import GOALS, goal_reward_vector
from iu.experiments.checkpoint import load_checkpoint
from iu.experiments.run import read_metrics
from iu.experiments.train import TrainConfig, train

pytestmark = pytest.mark.usefixtures("one_thread")

POINT = "iu/PointGoals-v0"
SMALL = dict(actor_hidden=32, critic_hidden=32, batch_size=32, replay_size=5_000, warmup=200)


def point(reward_format="info", rewards=None, **kw) -> VectorRewardEnv:
    fn = load_reward_function(rewards) if rewards else None
    return VectorRewardEnv(make_gymnasium_env(POINT, {"reward_format": reward_format, **kw}), rewards=fn)


def test_every_reward_convention_gives_the_same_vector():
    """info["rewards"], a vector reward with a reward_space, and a user function on a scalar-reward
    env: one vector per step, the same one; head names from the env, the space's size, the function."""
    envs = {"info": point("info"), "vector": point("vector"),
            "scalar": point("scalar", rewards="iu.envs.point:goal_rewards")}
    assert envs["info"].task_names == envs["scalar"].task_names == ["goal0", "goal1", "goal2", "goal3"]
    assert envs["vector"].task_names == ["r0", "r1", "r2", "r3"]
    actions = np.repeat([[1, 1], [-1, 0], [0, -1], [1, 0]], 12, axis=0)  # to the corners in turn
    seen = {}
    for name, env in envs.items():
        env.reset(seed=3)
        seen[name] = np.array([env.step(a)[4]["rewards"] for a in actions])
    np.testing.assert_array_equal(seen["info"], seen["vector"])
    np.testing.assert_array_equal(seen["info"], seen["scalar"])
    assert (seen["info"].sum(0) > 0).all()  # every goal was reached: the comparison is not of zeros


def test_a_scalar_reward_alone_is_one_head():
    env = point("scalar")
    assert env.task_names == ["reward"] and env.intentional_index == 0


class Recorder(gymnasium.Env):
    """Asymmetric action bounds and a Dict observation; records the actions it receives."""

    def __init__(self, reward=None):
        self.action_space = spaces.Box(np.array([0.0, -3.0], np.float32), np.array([10.0, 1.0], np.float32))
        self.observation_space = spaces.Dict({"b": spaces.Box(-1, 1, (1,)), "a": spaces.Box(-1, 1, (2,))})
        self.received, self.reward, self.t = [], reward, 0

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        return {"b": np.array([0.5], np.float32), "a": np.array([1.0, 2.0], np.float32)}, {}

    def step(self, action):
        self.received.append(np.array(action))
        self.t += 1
        reward = self.reward(self.t) if self.reward else np.array([0.0, 1.0])
        return {"b": np.array([0.5], np.float32), "a": np.array([1.0, 2.0], np.float32)}, reward, False, False, {}


def test_actions_are_rescaled_to_the_env_bounds_and_dict_observations_flattened_by_key():
    base = Recorder()
    env = VectorRewardEnv(base, episode_steps=10)
    assert env.action_space.low.tolist() == [-1, -1] and env.action_space.high.tolist() == [1, 1]
    assert env.observation_keys == ["a", "b"]
    obs, _ = env.reset(seed=0)
    np.testing.assert_array_equal(obs, [1.0, 2.0, 0.5])  # "a" then "b", whatever the Dict's order
    for action in ([-1, -1], [1, 1], [0, 0], [5, -7]):  # outside [-1, 1]: clipped first
        env.step(np.array(action, np.float32))
    np.testing.assert_allclose(base.received[-4:], [[0, -3], [10, 1], [5, -1], [10, -3]], atol=1e-6)


def test_a_reward_that_changes_length_is_one_clear_error():
    env = VectorRewardEnv(Recorder(reward=lambda t: np.zeros(2 if t < 3 else 3)), episode_steps=10)
    env.reset(seed=0)
    env.step(np.zeros(2))
    env.step(np.zeros(2))
    with pytest.raises(ValueError, match=r"the vector reward must be a vector of 2 rewards at every step"):
        env.step(np.zeros(2))


def test_intentional_by_name_or_index_and_a_clear_error_otherwise():
    assert VectorRewardEnv(make_gymnasium_env(POINT), intentional="goal2").intentional_index == 2
    assert VectorRewardEnv(make_gymnasium_env(POINT), intentional="3").intentional_index == 3
    with pytest.raises(ValueError, match="'goal9' is not a head of iu/PointGoals-v0: goal0, goal1"):
        VectorRewardEnv(make_gymnasium_env(POINT), intentional="goal9")
    with pytest.raises(ValueError, match="has heads 0..3"):
        VectorRewardEnv(make_gymnasium_env(POINT), intentional=4)


def test_a_head_subset_learns_only_those_heads():
    env = VectorRewardEnv(make_gymnasium_env(POINT), heads=["goal2", "0"], intentional="goal0")
    assert env.task_names == ["goal2", "goal0"] and env.intentional_index == 1 and len(env.env_heads) == 4
    env.reset(seed=0)
    for _ in range(12):
        _, reward, _, _, info = env.step(np.array([1.0, 1.0]))  # to goal 2's corner
    assert info["rewards"].tolist() == [1.0, 0.0] and reward == 0.0
    with pytest.raises(ValueError, match="names a head twice"):
        VectorRewardEnv(make_gymnasium_env(POINT), heads=["goal1", "1"])
    # --intentional names a head of the env (an index among all its heads), whatever the subset
    assert VectorRewardEnv(make_gymnasium_env(POINT), heads=["1", "3"], intentional="1").intentional_index == 0
    assert VectorRewardEnv(make_gymnasium_env(POINT), heads=["3"], intentional="3").task_names == ["goal3"]
    with pytest.raises(ValueError, match="the intentional head 'goal0' is not among --heads goal1, goal3"):
        VectorRewardEnv(make_gymnasium_env(POINT), heads=["1", "3"], intentional="goal0")
    with pytest.raises(ValueError, match="--heads names no head"):
        VectorRewardEnv(make_gymnasium_env(POINT), heads=[])


def test_a_terminal_state_is_stored_as_one_and_the_time_limit_is_not(tmp_path):
    """Episodes end on the env's termination (stored done: no bootstrap) or its time limit
    (stored as an episode's last step, not done); evaluations wait for an episode's end."""
    config = TrainConfig(env=POINT, env_kwargs=json.dumps({"terminate_on": 1}), steps=1_500, eval_every=500,
                         eval_episodes=2, eval_episodes_intentional=2, threads=1, out=str(tmp_path / "run"),
                         agent=agent_config(**SMALL))
    run = train(config, progress=False)
    replay = load_checkpoint(run / "checkpoint.pt")["replay"]
    data = replay["data"].numpy()  # columns: obs | action | rewards | next_obs | terminal | last
    obs_dim, action_dim, k = replay["dims"]
    done, last = data[:, -2] > 0, data[:, -1] > 0
    at_goal = data[:, obs_dim + action_dim + 1] > 0
    assert done.any() and (done == at_goal).all()  # terminal exactly where goal 1 was reached
    assert (last[done]).all() and (last & ~done).any()  # time limits end episodes too, not as terminals
    ends = np.flatnonzero(last) + 1
    assert np.diff(np.r_[0, ends]).max() <= 50  # the time limit
    steps = [r["step"] for r in read_metrics(run)]
    assert steps[0] == 0 and all(s in set(ends) for s in steps[1:]) and steps[-1] >= 1_500
    assert [s // 500 for s in steps[1:]] == [1, 2, 3]  # one evaluation after each multiple of 500


def test_the_playroom_through_env_trains_exactly_as_the_playroom(tmp_path):
    """`--env iu/Playroom-v0` goes through the generic adapter; with the same tasks it is the
    same run as the built-in path: the adapter changes nothing it need not."""
    tasks = ["near(red, blue)", "far(fist, red)"]
    common = dict(steps=1_000, eval_every=1_000, eval_episodes=2, eval_episodes_intentional=2,
                  threads=1, agent=agent_config(**{**SMALL, "warmup": 400}))
    native = train(TrainConfig(task_list=";".join(tasks), tasks=2, intentional=tasks[0],
                               out=str(tmp_path / "native"), **common), progress=False)
    generic = train(TrainConfig(env="iu/Playroom-v0", env_kwargs=json.dumps({"tasks": tasks}), intentional="0",
                                out=str(tmp_path / "generic"), **common), progress=False)
    a, b = read_metrics(native), read_metrics(generic)
    drop = ("wall_s",)
    assert [{k: v for k, v in r.items() if k not in drop} for r in a] == \
        [{k: v for k, v in r.items() if k not in drop} for r in b]


def test_the_heads_of_a_foreign_env_learn_from_one_stream(tmp_path):
    """Following goal 1, the point also learns goal 2's head (the neighbouring corner) off-policy."""
    out = tmp_path / "run"
    assert main(["train", "--env", POINT, "--env-kwargs", '{"reward_format": "scalar", "dict_obs": true}',
                 "--rewards", "iu.envs.point:goal_rewards", "--intentional", "goal1", "--steps", "3000",
                 "--eval-every", "3000", "--eval-episodes", "10", "--eval-episodes-intentional", "20",
                 "--warmup", "500", "--threads", "1", "--out", str(out), "--quiet"]) == 0
    rows = read_metrics(out)
    names = json.loads((out / "config.json").read_text())["task_names"]
    assert names == ["goal0", "goal1", "goal2", "goal3"]
    before, after = np.array(rows[0]["test_reward"]), np.array(rows[-1]["test_reward"])
    assert after[1] > 0.7, after  # the intentional head: within reach of its goal most of the episode
    assert after[1] > before[1] + 0.5
    assert main(["eval", str(out), "--episodes", "2", "--intentional-episodes", "2"]) == 0
    assert main(["plot", str(out), "--out", str(tmp_path / "plots")]) == 0
    assert main(["video", str(out), "--task", "goal2", "--out", str(tmp_path / "v.mp4")]) == 0
    assert (tmp_path / "v.mp4").stat().st_size > 0


@pytest.mark.parametrize("args, message", [
    (["--env", "CartPole-v1"], r"continuous \(Box\) action space; CartPole-v1 has Discrete\(2\)"),
    (["--env", POINT, "--env-kwargs", "{bad"], "--env-kwargs is not valid JSON"),
    (["--env", POINT, "--env-kwargs", "[1]"], "--env-kwargs must be a JSON object"),
    (["--env", POINT, "--env-kwargs", '{"colour": 1}'], "--env iu/PointGoals-v0 with --env-kwargs"),
    (["--env", "NoSuchEnv-v0"], "--env NoSuchEnv-v0: .*NoSuchEnv"),
    (["--env", POINT, "--rewards", "iu.envs.point"], "--rewards must be module:function"),
    (["--env", POINT, "--rewards", "no_such_module:f"], "cannot import 'no_such_module'"),
    (["--env", POINT, "--task-list", "near(red, blue)"], "--task-list is a playroom option"),
    (["--rewards", "iu.envs.point:goal_rewards"], "go with --env"),
    (["--env", POINT, "--scale", "1.5"], "--scale is a playroom option"),
    (["--env", POINT, "--observation", "full"], "--observation is a playroom option"),
    (["--env", POINT, "--observe", "red"], "--observe is a playroom option"),
    (["--env", POINT, "--head-inputs", "task"], "--head-inputs task is a playroom option"),
    (["--env", POINT, "--heads", " , "], "--heads must not be empty"),
    (["--env", POINT, "--heads", "goal1", "--intentional", "goal2"], "'goal2' is not among --heads goal1"),
    (["--env", POINT, "--intentional", "goal7"], "'goal7' is not a head"),
])
def test_bad_env_input_is_one_clear_line(args, message, tmp_path, capsys):
    code = main(["train", *args, "--steps", "1000", "--out", str(tmp_path / "run")])
    assert code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("iu train: error:"), err
    import re

    assert re.search(message, err[0]), err[0]
    assert not (tmp_path / "run").exists()


def test_a_missing_extra_names_its_install_command(monkeypatch):
    import builtins

    real_import = builtins.__import__

    def no_mo(name, *args, **kwargs):
        if name.startswith("mo_gymnasium"):
            raise ImportError("No module named 'mo_gymnasium'")
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", no_mo)
    with pytest.raises(ValueError, match=r"needs mo_gymnasium: pip install -e '\.\[mo\]'"):
        make_gymnasium_env("mo-mountaincarcontinuous-v0")


def test_env_kwargs_parse():
    assert parse_env_kwargs(None) == {} and parse_env_kwargs('{"a": [1, 2]}') == {"a": [1, 2]}
    assert goal_reward_vector(GOALS[2]).tolist() == [0, 0, 1, 0]


def test_an_mo_gymnasium_env_trains_one_head_per_objective(tmp_path):
    """MO-Gymnasium's convention (a vector reward, a reward_space), from the `mo` extra."""
    pytest.importorskip("mo_gymnasium")
    out = tmp_path / "run"
    assert main(["train", "--env", "mo-mountaincarcontinuous-v0", "--steps", "1500", "--eval-every", "1000",
                 "--eval-episodes", "1", "--eval-episodes-intentional", "1", "--warmup", "500",
                 "--replay-size", "5000", "--threads", "1", "--out", str(out), "--quiet"]) == 0
    config = json.loads((out / "config.json").read_text())
    assert config["task_names"] == ["r0", "r1"] and config["tasks"] == 2
    rows = read_metrics(out)
    assert rows[-1]["step"] >= 1500 and all(len(r["test_reward"]) == 2 for r in rows)
    assert rows[0]["test_reward"][0] < 0  # the time penalty: every step costs, until the goal


def test_the_api_page_s_examples_run(tmp_path, monkeypatch):
    """docs/api.md's Python blocks, as written (in a scratch folder: they write runs/)."""
    import re
    from pathlib import Path

    page = (Path(__file__).parents[1] / "docs" / "api.md").read_text()
    blocks = re.findall(r"```python\n(.*?)```", page, flags=re.S)
    assert len(blocks) == 2
    monkeypatch.chdir(tmp_path)
    for block in blocks:
        exec(compile(block, "docs/api.md", "exec"), {})
    assert (tmp_path / "runs" / "my-goals" / "metrics.jsonl").is_file()


def test_a_sweep_over_an_env_compares_head_subsets(tmp_path, capsys):
    """`iu sweep --env`: one run per head subset and seed, named by head count, resumable, plotted."""
    out = tmp_path / "sweep"
    args = ["sweep", "--env", POINT, "--heads", "goal1; all", "--intentional", "goal1", "--seeds", "2",
            "--steps", "600", "--eval-every", "300", "--eval-episodes", "1", "--eval-episodes-intentional", "2",
            "--workers", "1", "--warmup", "200", "--replay-size", "2000", "--out", str(out), "--quiet"]
    assert main(args) == 0
    names = sorted(p.name for p in out.iterdir() if p.is_dir())
    assert names == ["k1-fixed-s0", "k1-fixed-s1", "k4-fixed-s0", "k4-fixed-s1"]
    ddpg = json.loads((out / "k1-fixed-s0" / "config.json").read_text())
    iu_run = json.loads((out / "k4-fixed-s1" / "config.json").read_text())
    assert ddpg["task_names"] == ["goal1"] and ddpg["intentional_index"] == 0 and ddpg["seed"] == 0
    assert iu_run["task_names"][iu_run["intentional_index"]] == "goal1" and iu_run["seed"] == 1
    before = (out / "k4-fixed-s1" / "metrics.jsonl").read_text()
    assert main(args) == 0  # everything finished: nothing reruns
    assert (out / "k4-fixed-s1" / "metrics.jsonl").read_text() == before
    assert main(["plot", str(out), "--out", str(tmp_path / "plots")]) == 0
    assert (tmp_path / "plots" / "intentional-fixed.png").is_file()
    capsys.readouterr()
    assert main(["sweep", "--env", POINT, "--heads", "goal1;goal1", "--intentional", "goal1", "--out",
                 str(tmp_path / "x")]) == 2
    assert "must differ in size" in capsys.readouterr().err
    assert main(["sweep", "--heads", "goal1", "--out", str(tmp_path / "x")]) == 2
    assert "go with --env" in capsys.readouterr().err
    assert main(["sweep", "--intentional", "goal1", "--out", str(tmp_path / "x")]) == 2
    assert "go with --env" in capsys.readouterr().err
    assert main(["sweep", "--env", POINT, "--heads", "goal1;all", "--out", str(tmp_path / "x")]) == 2
    assert "the intentional head 'goal0' is not among --heads goal1" in capsys.readouterr().err
    assert main(["sweep", "--env", POINT, "--tasks", "1", "--out", str(tmp_path / "x")]) == 2
    assert "with --env give head subsets with --heads" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()


def test_fetch_push_has_its_reward_vector_and_trains(tmp_path):
    """iu/FetchPush-v0 (the robotics extra): a gripper driven to the block earns `reach`, none
    of the heads is rewarded at the start; and `iu train --env` runs on it."""
    pytest.importorskip("gymnasium_robotics")
    env = VectorRewardEnv(make_gymnasium_env("iu/FetchPush-v0"))
    assert env.task_names == ["reach", "moved", "push", "lift"]
    assert env.observation_keys == ["achieved_goal", "desired_goal", "observation"] and env.episode_steps == 50
    obs, _ = env.reset(seed=0)
    seen = []
    for _ in range(50):
        block, grip = obs[0:3], obs[6:9]  # achieved_goal is the block; observation starts with the gripper
        obs, _, _, truncated, info = env.step(np.r_[np.clip((block - grip) * 20, -1, 1), 1.0])
        seen.append(info["rewards"])
        if truncated:
            break
    seen = np.array(seen)
    assert seen[:, 0].any(), "the gripper never reached the block"
    assert seen[0].tolist() == [0, 0, 0, 0]
    out = tmp_path / "run"
    assert main(["train", "--env", "iu/FetchPush-v0", "--steps", "300", "--eval-every", "300", "--eval-episodes", "1",
                 "--eval-episodes-intentional", "1", "--warmup", "100", "--intentional", "push", "--threads", "1",
                 "--out", str(out), "--quiet"]) == 0
    assert json.loads((out / "config.json").read_text())["intentional_index"] == 2


def test_clipped_targets_take_the_env_s_reward_range_or_refuse_a_reward_outside_theirs(tmp_path):
    """MO-Gymnasium's reward_space gives the range; without one, a reward outside
    [reward_min, reward_max] stops the run with the flags that fix it."""
    bounded = TrainConfig(env=POINT, env_kwargs='{"reward_format": "vector"}', out=str(tmp_path / "a")).resolved()
    assert (bounded.agent.reward_min, bounded.agent.reward_max) == (0.0, 1.0)
    pytest.importorskip("mo_gymnasium")
    mo = TrainConfig(env="mo-mountaincarcontinuous-v0", out=str(tmp_path / "b")).resolved()
    assert (mo.agent.reward_min, mo.agent.reward_max) == (-1.0, 0.0)
    given = TrainConfig(env="mo-mountaincarcontinuous-v0", out=str(tmp_path / "c"),
                        agent=agent_config(reward_min=-2.0, reward_max=0.5)).resolved()
    assert (given.agent.reward_min, given.agent.reward_max) == (-2.0, 0.5)  # the user's range wins
    wrong = TrainConfig(env="mo-mountaincarcontinuous-v0", heads="r0", steps=400, eval_every=400, eval_episodes=1,
                        eval_episodes_intentional=1, out=str(tmp_path / "d"), threads=1,
                        agent=agent_config(**{**SMALL, "reward_min": 0.0, "reward_max": 2.0}))
    with pytest.raises(ValueError, match=r"a reward of -1.0 at step 1 is outside \[reward_min, reward_max\] = "
                                         r"\[0.0, 2.0\].*train again in a new --out.*--reward-min and --reward-max, or with "
                                         r"--target-clip false"):
        train(wrong, progress=False)


def test_the_plots_place_an_env_run_s_evaluations_at_the_multiples_they_follow():
    from iu.experiments.plots import _nominal_steps

    config = {"env": POINT, "eval_every": 300, "steps": 900}
    assert _nominal_steps(np.array([0, 318, 612, 915]), config).tolist() == [0, 300, 600, 900]
    assert _nominal_steps(np.array([0, 1012]), {**config, "steps": 1000}).tolist() == [0, 1000]
    assert _nominal_steps(np.array([0, 318]), {**config, "env": None}).tolist() == [0, 318]  # the playroom's


def test_a_video_and_the_scripted_level_of_an_env_run(tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["train", "--env", POINT, "--heads", "all", "--steps", "300", "--eval-every", "300",
                 "--eval-episodes", "1", "--eval-episodes-intentional", "1", "--warmup", "100", "--threads", "1",
                 "--out", str(out), "--quiet"]) == 0
    capsys.readouterr()
    assert main(["eval", str(out), "--scripted"]) == 2
    assert "--scripted is the playroom's pusher" in capsys.readouterr().err
    assert main(["video", str(out), "--task", "goal3", "--strip"]) == 2
    assert "--strip draws the playroom's object trajectories" in capsys.readouterr().err


def test_an_env_run_resumes_exactly(tmp_path):
    """Checkpoints at episode ends that terminations move: a resumed --env run equals an
    uninterrupted one (metrics, losses, evaluation steps)."""
    def config(out, steps):
        return TrainConfig(env=POINT, env_kwargs='{"terminate_on": 2, "dict_obs": true}', steps=steps,
                           eval_every=300, eval_episodes=2, eval_episodes_intentional=2, threads=1, out=str(out),
                           agent=agent_config(**SMALL))

    whole = read_metrics(train(config(tmp_path / "whole", 900), progress=False))
    train(config(tmp_path / "split", 600), progress=False)  # a multiple of eval_every, as a sweep extends
    resumed = read_metrics(train(config(tmp_path / "split", 900), resume=True, progress=False))
    strip = lambda rows: [{k: v for k, v in r.items() if k != "wall_s"} for r in rows]  # noqa: E731
    assert strip(resumed) == strip(whole)
    assert [r["step"] for r in whole][0] == 0 and whole[-1]["step"] >= 900
