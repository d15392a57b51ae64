"""The scripted pusher: the attainable level that the intentional-task figures show."""

from __future__ import annotations

import json

import numpy as np
import pytest

from iu.cli import main
from iu.experiments.scripted import scripted_level
from iu.playroom import PlayroomEnv
from iu.playroom.scripted import ScriptedPusher

pytestmark = pytest.mark.usefixtures("one_thread")


def test_it_brings_red_and_blue_together():
    level = scripted_level("fig3-left", episodes=50)
    assert level.task == "near(red, blue)" and level.episodes == 50
    assert level.reward >= 0.7 and level.success >= 0.9


@pytest.mark.parametrize("task", ["near(red, pad)", "near(green, pad)"])
def test_it_pushes_a_block_onto_the_pad(task):
    assert scripted_level("fig5-left", task, episodes=20).reward >= 0.5


def test_gather_to_pad_is_rewarded_in_most_episodes():
    env = PlayroomEnv(blocks=3, pad=True, tasks=["gather_to_pad"])
    pusher = ScriptedPusher("gather_to_pad", env.config)
    rewarded = []
    for seed in range(20):
        env.reset(seed=seed)
        hits = 0
        for _ in range(env.config.episode_steps):
            action = pusher.act(env.positions())
            assert action.shape == (2,) and action.dtype == np.float32 and np.abs(action).max() <= 1.0
            hits += env.step(action)[4]["rewards"][0] > 0
        rewarded.append(hits > 0)
    assert np.mean(rewarded) > 0.5, f"gather_to_pad rewarded in {np.mean(rewarded):.0%} of the episodes"


def test_it_sees_the_agents_test_episodes():
    """The same seed, the same scenes: two calls agree exactly; another seed differs."""
    a, b = scripted_level("fig3-left", episodes=5, seed=3), scripted_level("fig3-left", episodes=5, seed=3)
    assert a == b
    assert scripted_level("fig3-left", episodes=5, seed=4).reward != a.reward


@pytest.mark.parametrize("task,message", [("north(red, blue)", "scripted pusher"), ("near(fist, red)", "scripted pusher"),
                                          ("far(red, blue)", "scripted pusher"), ("near(red, pad)", "pad")])
def test_a_task_it_cannot_solve_is_a_clear_error(task, message):
    with pytest.raises(ValueError, match=message):
        scripted_level("fig3-left", task, episodes=1)  # fig3-left's scene has no pad


def test_iu_eval_scripted(capsys):
    assert main(["eval", "--scripted", "--experiment", "fig3-left", "--intentional-episodes", "4", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["scripted"] and out["task"] == "near(red, blue)" and out["episodes"] == 4
    assert main(["eval", "--scripted", "--experiment", "fig3-left", "--intentional-episodes", "4"]) == 0
    assert "near(red, blue)" in capsys.readouterr().out
    assert main(["eval", "--scripted"]) == 2
    assert "--experiment" in capsys.readouterr().err
    assert main(["eval"]) == 2
    assert main(["eval", "--scripted", "--experiment", "fig3-left", "--task", "west(red, blue)"]) == 2
    assert "west(red, blue)" in capsys.readouterr().err


def test_deciding_every_0_2_s_it_still_gathers_less(tmp_path, capsys):
    """--action-repeat 4: the pusher holds each action 0.2 s, in 50-decision episodes of the same
    scenes; it still solves the task, less well than deciding every 0.05 s. `iu eval --scripted
    RUN` decides as the run does."""
    from iu.experiments.train import TrainConfig

    fine, coarse = scripted_level("fig3-left", episodes=5), scripted_level("fig3-left", episodes=5, action_repeat=4)
    assert coarse.action_repeat == 4 and fine.action_repeat == 1
    assert 0.3 < coarse.reward < fine.reward
    with pytest.raises(ValueError, match="divides the episode"):
        scripted_level("fig3-left", episodes=1, action_repeat=3)
    run = tmp_path / "run"
    run.mkdir()
    config = TrainConfig(experiment="fig3-left", tasks=1, action_repeat=4, out=str(run)).resolved()
    (run / "config.json").write_text(json.dumps({**config.to_dict(), "task_names": config.stream(),
                                                 "intentional_index": 0}))
    assert main(["eval", str(run), "--scripted", "--intentional-episodes", "5", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["action_repeat"] == 4 and out["reward"] == pytest.approx(coarse.reward)
    assert main(["eval", str(run), "--scripted", "--intentional-episodes", "5", "--action-repeat", "1"]) == 0
    assert f"{fine.reward:.3f}" in capsys.readouterr().out
    assert main(["eval", str(run), "--action-repeat", "2"]) == 2
    assert "go with --scripted" in capsys.readouterr().err
