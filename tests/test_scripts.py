"""The helper scripts under scripts/ (run as a user runs them)."""

from __future__ import annotations

import json
import runpy
import sys
from pathlib import Path

import numpy as np
import pytest

from iu.agent.replay import ReplayBuffer
from iu.experiments.checkpoint import save_checkpoint

SCRIPTS = Path(__file__).resolve().parent.parent / "scripts"


def _run_with_replay(folder: Path, rewards: np.ndarray, capacity: int) -> Path:
    """A run folder whose checkpoint's replay got `rewards` (N, 2), one transition a row."""
    folder.mkdir(parents=True)
    (folder / "config.json").write_text(json.dumps(
        {"task_names": ["near(red, blue)", "far(red, blue)"], "intentional_index": 0}))
    buf = ReplayBuffer(capacity, 3, 2, 2)
    for r in rewards:
        buf.add(np.zeros(3), np.zeros(2), r, np.zeros(3))
    save_checkpoint(folder / "checkpoint.pt", {"step": len(rewards), "replay": buf.state_dict()})
    return folder


def _main(argv):
    module = runpy.run_path(str(SCRIPTS / "replay_rewards.py"))
    return module["main"](argv)


def test_replay_rewards_counts_in_collection_order(tmp_path: Path, capsys) -> None:
    # 10 transitions into a ring of 8: the stored ones are transitions 2..9, oldest at pos 2.
    hits = np.array([0, 0, 1, 1, 1, 0, 0, 0, 0, 1], dtype=np.float32)
    rewards = np.stack([hits, 1 - hits], axis=1)
    run = _run_with_replay(tmp_path / "k2-fixed-s0", rewards, capacity=8)
    out = tmp_path / "table.md"
    assert _main([str(run), "--window", "4", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    # stored in collection order: 1 1 1 0 | 0 0 0 1 -> 50% in all, windows 75% and 25%
    assert "| k2-fixed-s0 | near(red, blue) | 8 | 50.00 | 75.00 25.00 |" in printed
    assert "far(red, blue)" not in printed  # the intentional task only, unless --all-tasks
    assert out.read_text() == printed
    assert _main([str(run), "--window", "4", "--all-tasks"]) == 0
    assert "| k2-fixed-s0 | far(red, blue) | 8 | 50.00 | 25.00 75.00 |" in capsys.readouterr().out


def test_replay_rewards_without_runs(tmp_path: Path, capsys) -> None:
    assert _main([str(tmp_path)]) == 1
    assert "no run folder with a checkpoint" in capsys.readouterr().err
    empty = _run_with_replay(tmp_path / "k2-fixed-s1", np.zeros((0, 2), np.float32), capacity=8)
    assert _main([str(empty)]) == 1  # a step-0 checkpoint: skipped, said so, no NaN row
    err = capsys.readouterr().err
    assert "empty replay" in err and "no run folder with a checkpoint" in err
    with pytest.raises(SystemExit):
        _main([str(tmp_path), "--window", "0"])


def _study_run(folder: Path, intentional: list[float], seed: int) -> Path:
    """A run folder of the learning study: 2 tasks, the intentional one first, evaluated every 10k."""
    folder.mkdir(parents=True)
    (folder / "config.json").write_text(json.dumps({
        "experiment": "fig3-left", "task_names": ["near(red, blue)", "far(red, blue)"], "intentional_index": 0,
        "seed": seed, "agent": {"gamma": 0.99}}))
    rows = [{"step": 10_000 * i, "wall_s": 100.0 * i + 1.0, "test_reward": [r, 0.5], "q_mean": 10.0 * i}
            for i, r in enumerate(intentional)]
    (folder / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    return folder


def test_learning_table_averages_the_last_three_evaluations_over_seeds(tmp_path: Path, capsys) -> None:
    a = _study_run(tmp_path / "mine-k2-s0", [0.0, 0.1, 0.2, 0.3, 0.4], seed=0)
    b = _study_run(tmp_path / "mine-k2-s1", [0.0, 0.3, 0.3, 0.3, 0.9], seed=1)
    table = runpy.run_path(str(SCRIPTS / "learning_table.py"))["main"]
    assert table([str(a), str(b), "--scripted", "0.5", "--at", "30000", "--plot", str(tmp_path / "c.png")]) == 0
    row = [line for line in capsys.readouterr().out.splitlines() if line.startswith("| mine")][0]
    cells = [c.strip() for c in row.strip("|").split("|")]
    # at 30k: seed 0's last three 0.1, 0.2, 0.3 -> 0.2; seed 1's 0.3 -> 0.3; of the scripted 0.5: 0.4 and 0.6
    assert cells[:6] == ["mine", "2", "2", "30,000", "0.250 (0.200-0.300)", "0.50 (0.40-0.60)"]
    # the curve's mean to 30k (trapezoids): seed 0 (0.05+0.15+0.25)/3 = 0.15, seed 1 (0.15+0.3+0.3)/3 = 0.25;
    # seed 1 got to its level sooner and has the larger
    assert cells[6] == "0.200 (0.150-0.250)"
    assert (tmp_path / "c.png").stat().st_size > 0
    (tmp_path / "oddly").mkdir()
    (tmp_path / "oddly" / "config.json").write_text("{}")
    (tmp_path / "oddly" / "metrics.jsonl").write_text("")
    assert table([str(tmp_path / "oddly"), "--scripted", "1"]) == 2
    assert "<variant>-k<tasks>-s<seed>" in capsys.readouterr().err
    # A folder without config.json is skipped (a glob's plots/); one that is not there is an error.
    (tmp_path / "plots").mkdir()
    assert table([str(a), str(tmp_path / "plots"), "--scripted", "0.5"]) == 0
    capsys.readouterr()
    assert table([str(a), str(tmp_path / "mine-k2-s2"), "--scripted", "0.5"]) == 2
    assert "no such run folder" in capsys.readouterr().err


def test_learning_table_reports_the_named_tasks_heads(tmp_path: Path, capsys) -> None:
    """--tasks averages the named heads (found as the language finds a task, so spacing does not
    matter) in place of the intentional one; no scripted level is then assumed."""
    a = _study_run(tmp_path / "mine-k2-s0", [0.0, 0.1, 0.2, 0.3, 0.4], seed=0)  # far(red, blue) at 0.5 throughout
    table = runpy.run_path(str(SCRIPTS / "learning_table.py"))["main"]
    assert table([str(a), "--tasks", "far(red,blue)", "--at", "40000", "--plot", str(tmp_path / "c.png")]) == 0
    out = capsys.readouterr().out
    assert "| far(red,blue), last 3 evaluations | of scripted (-) |" in out
    row = [line for line in out.splitlines() if line.startswith("| mine")][0]
    assert [c.strip() for c in row.strip("|").split("|")][4:6] == ["0.500", "-"]
    assert table([str(a), "--tasks", "near(red, blue); far(red, blue)", "--at", "40000", "--label", "both"]) == 0
    out = capsys.readouterr().out
    assert "| both, last 3 evaluations |" in out
    row = [line for line in out.splitlines() if line.startswith("| mine")][0]
    # the last three evaluations' means over both heads: (0.2+0.5)/2, (0.3+0.5)/2, (0.4+0.5)/2 -> 0.4
    assert [c.strip() for c in row.strip("|").split("|")][4] == "0.400"
    assert table([str(a), "--tasks", "near(red, green)"]) == 2
    assert "'near(red, green)', which is not a task of" in capsys.readouterr().err


def test_learning_curves_show_a_run_at_zero_and_name_decisions(tmp_path: Path) -> None:
    """A run that never leaves 0 draws above the x axis, not on it; runs that hold each action 4
    steps are plotted against decisions."""
    module = runpy.run_path(str(SCRIPTS / "learning_table.py"))
    zero = _study_run(tmp_path / "ddpg-k1-s0", [0.0, 0.0, 0.0], seed=0)
    some = _study_run(tmp_path / "mine-k2-s0", [0.0, 0.1, 0.2], seed=0)
    for run in (zero, some):
        config = json.loads((run / "config.json").read_text())
        (run / "config.json").write_text(json.dumps({**config, "action_repeat": 4}))
    groups = {("ddpg", 1): [module["load"](zero)], ("mine", 2): [module["load"](some)]}
    fig = module["curves_figure"](groups, 0.5, None)
    ax = fig.axes[0]
    bottom, top = ax.get_ylim()
    assert bottom < 0.0 and top >= 0.5
    assert ax.get_xlabel() == "decisions (each held 4 x 0.05 s)"
    # a small scripted level keeps its digits in the legend (0.047 is not 0.05)
    fig = module["curves_figure"](groups, 0.047, None)
    assert "scripted pusher (0.047)" in [l.get_label() for l in fig.axes[0].get_lines()]
    # with a budget, as in the table, a run short of it is left out of its group's curve
    short = _study_run(tmp_path / "mine-k2-s1", [0.0, 0.1], seed=1)
    config = json.loads((short / "config.json").read_text())
    (short / "config.json").write_text(json.dumps({**config, "action_repeat": 4}))
    fig = module["curves_figure"]({("mine", 2): [module["load"](some), module["load"](short)]}, 0.5, 20_000)
    (line,) = [l for l in fig.axes[0].get_lines() if l.get_label().startswith("mine")]
    assert list(line.get_xdata()) == [0, 10_000, 20_000] and "(1 seed)" in line.get_label()
    # runs that hold their actions differently have no one scripted level: it must be given
    other = _study_run(tmp_path / "fine-k2-s0", [0.0, 0.1, 0.2], seed=0)  # action_repeat 1
    assert module["main"]([str(some), str(other)]) == 2


def test_learning_table_names_a_sweep_run_by_the_preset_its_values_are(tmp_path: Path) -> None:
    """A run inside an `iu sweep` folder is labelled by the preset whose values its agent has,
    whatever preset it recorded; an agent that no preset matches, by its sweep folder."""
    import dataclasses

    from iu.agent import agent_config

    load = runpy.run_path(str(SCRIPTS / "learning_table.py"))["load"]
    default = dataclasses.asdict(agent_config("default"))
    as_paper = {**default, "preset": "paper"}  # the paper preset with every field set to the default agent's
    for agent, variant in ((as_paper, "default"), (dataclasses.asdict(agent_config("paper")), "paper"),
                           ({**as_paper, "tau": 0.02}, "mysweep")):
        run = _study_run(tmp_path / variant / "mysweep" / "k2-fixed-s0", [0.0, 0.1], seed=0)
        config = json.loads((run / "config.json").read_text())
        (run / "config.json").write_text(json.dumps({**config, "agent": agent}))
        assert load(run)["variant"] == variant
    other = _study_run(tmp_path / "default" / "mysweep" / "k2-uniform-s0", [0.0, 0.1], seed=0)
    config = json.loads((other / "config.json").read_text())
    (other / "config.json").write_text(json.dumps({**config, "agent": default}))
    assert load(other)["variant"] == "default, uniform"  # another schedule: another row
    # beside a run under another schedule, the fixed schedule's row says that it is the fixed one
    fixed = tmp_path / "default" / "mysweep" / "k2-fixed-s0"
    (fixed / "config.json").write_text(json.dumps({**config, "agent": default}))
    name_fixed = runpy.run_path(str(SCRIPTS / "learning_table.py"))["name_fixed_schedule"]
    alone, both = [load(fixed)], [load(fixed), load(other)]
    name_fixed(alone)
    name_fixed(both)
    assert [r["variant"] for r in alone] == ["default"]
    assert [r["variant"] for r in both] == ["default, fixed", "default, uniform"]


def test_behaviour_probe_measures_where_the_fist_goes(tmp_path: Path, monkeypatch, capsys) -> None:
    """A behaviour pinned at full speed to the north-east (no noise) spends its episode against
    the outer wall, out of every block's reach; one that stands still moves no block and stays
    where it started, in or out of reach for a whole episode."""
    import iu.experiments.run as run_module
    from iu.agent import AgentConfig
    from iu.experiments.train import TrainConfig, train

    run = train(TrainConfig(experiment="fig5-left", tasks=7, steps=200, eval_every=200, eval_episodes=1,
                            eval_episodes_intentional=1, threads=1, out=str(tmp_path / "k7-fixed-s0"),
                            agent=AgentConfig(warmup=100, replay_size=1000, ou_sigma=0.0)), progress=False)
    probe = runpy.run_path(str(SCRIPTS / "behaviour_probe.py"))
    real_load = run_module.load_run
    for speed in (1.0, 0.0):
        def load_pinned(path, speed=speed):
            loaded = real_load(path)
            loaded.learner.act = lambda obs, head: np.full((len(obs), 2), speed, np.float32)
            return loaded

        monkeypatch.setattr(run_module, "load_run", load_pinned)
        (row,) = probe["probe"](run, ["fixed"], episodes=2)
        assert row["fist out of reach"] >= 0.8 if speed else row["fist out of reach"] in (0.0, 0.5, 1.0)
        assert set(row) == {"schedule", "fist out of reach", "blocks moved per episode", "intentional",
                            "near(block, block)", "near(block, pad)"}
        if speed == 0.0:
            assert row["blocks moved per episode"] == 0.0
    monkeypatch.setattr(run_module, "load_run", real_load)
    out = tmp_path / "probe.md"
    assert probe["main"]([str(run), "--schedules", "fixed", "uniform", "--episodes", "1", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "| uniform |" in printed and out.read_text() == printed
    assert probe["main"]([str(run), "--schedules", "fixed", "--episodes", "1", "--greedy"]) == 0
    assert "greedy: no exploration noise" in capsys.readouterr().out
    assert probe["main"]([str(tmp_path / "missing")]) == 2
    assert "behaviour_probe:" in capsys.readouterr().err


def test_actor_saturation_reads_the_heads_pre_tanh_outputs(tmp_path: Path, capsys) -> None:
    """A run whose heads are pinned deep in tanh's flat end reads as saturated everywhere; a fresh
    one as not at all; a run folder without a checkpoint is a clear error."""
    import torch

    from iu.agent import AgentConfig
    from iu.experiments.checkpoint import CHECKPOINT_NAME, load_checkpoint, save_checkpoint
    from iu.experiments.train import TrainConfig, train

    run = train(TrainConfig(experiment="fig3-left", tasks=6, steps=200, eval_every=200, eval_episodes=1,
                            eval_episodes_intentional=1, threads=1, out=str(tmp_path / "k6-fixed-s0"),
                            agent=AgentConfig(warmup=100, replay_size=1000, actor_lr=1e-12)), progress=False)
    script = runpy.run_path(str(SCRIPTS / "actor_saturation.py"))
    fresh = script["measure"](run, states=100)
    assert fresh["step"] == 200 and fresh["heads"] == 6 and fresh["every head"]["abs u > 3"] == 0.0
    ckpt = load_checkpoint(run / CHECKPOINT_NAME)
    ckpt["learner"]["actor"]["w4"] = torch.zeros_like(ckpt["learner"]["actor"]["w4"])
    ckpt["learner"]["actor"]["b4"] = torch.full_like(ckpt["learner"]["actor"]["b4"], 5.0)
    save_checkpoint(run / CHECKPOINT_NAME, ckpt)
    pinned = script["measure"](run, states=100)
    assert pinned["intentional"]["abs u > 3"] == 1.0 and pinned["every head"]["median abs u"] == pytest.approx(5.0)
    assert 0.0 <= pinned["every head"]["saturated, critic points back"] <= 1.0
    out = tmp_path / "saturation.md"
    assert script["main"]([str(run), "--states", "50", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "| 1.00 / 1.00 |" in printed and out.read_text() == printed
    assert script["main"]([str(tmp_path / "missing")]) == 2
    assert "actor_saturation:" in capsys.readouterr().err


def test_pad_stages_starts_episodes_with_blocks_at_the_pad(tmp_path: Path, monkeypatch, capsys) -> None:
    """With the fist held still, j blocks start and end at the pad, gather_to_pad is rewarded at
    every step exactly when all three are there, and the head's rows equal the at-rest reference;
    a scene without a pad and a missing run are clear errors."""
    import iu.experiments.run as run_module
    from iu.agent import AgentConfig
    from iu.experiments.train import TrainConfig, train

    run = train(TrainConfig(experiment="fig5-left", tasks=7, steps=200, eval_every=200, eval_episodes=1,
                            eval_episodes_intentional=1, threads=1, out=str(tmp_path / "k7-fixed-s0"),
                            agent=AgentConfig(warmup=100, replay_size=1000)), progress=False)
    script = runpy.run_path(str(SCRIPTS / "pad_stages.py"))
    real_load = run_module.load_run

    def load_still(path):
        loaded = real_load(path)
        loaded.learner.act = lambda obs, head: np.zeros((len(obs), 2), np.float32)
        return loaded

    monkeypatch.setattr(run_module, "load_run", load_still)
    task, step, rows = script["stage_rows"](run, None, episodes=3)
    assert task == "gather_to_pad" and step == 200
    assert [r["at the pad at the start"] for r in rows] == [0, 1, 2, 3]
    assert [r["at the pad at the end"] for r in rows] == [0, 1, 2, 3]
    assert [r["mean reward"] for r in rows] == [0, 0, 0, 1] == [r["fist at rest: mean reward"] for r in rows]
    _, _, one = script["stage_rows"](run, "near(red, pad)", episodes=6)
    assert all(0 <= r["mean reward"] <= 1 for r in one) and one[0]["mean reward"] == 0 and one[3]["mean reward"] == 1
    monkeypatch.setattr(run_module, "load_run", real_load)
    out = tmp_path / "stages.md"
    assert script["main"]([str(run), "--episodes", "1", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "gather_to_pad head" in printed and out.read_text() == printed
    no_pad = train(TrainConfig(experiment="fig3-left", tasks=1, steps=200, eval_every=200, eval_episodes=1,
                               eval_episodes_intentional=1, threads=1, out=str(tmp_path / "k1-fixed-s0"),
                               agent=AgentConfig(warmup=100, replay_size=1000)), progress=False)
    assert script["main"]([str(no_pad)]) == 2 and "has no pad" in capsys.readouterr().err
    assert script["main"]([str(tmp_path / "missing")]) == 2 and "pad_stages:" in capsys.readouterr().err


def test_critic_values_splits_replayed_states_by_reward(tmp_path: Path, capsys) -> None:
    """Each head's replayed states split into rewarded and not, whose shares add up to 1 and whose
    returns are the stored rewards' discounted sums to each episode's end, computed here per
    200-step episode; a run without a checkpoint is a clear error. With --head-actions, the
    intentional critic at every head's action, as computed here at every state."""
    import torch

    from iu.agent import AgentConfig
    from iu.experiments.checkpoint import CHECKPOINT_NAME, load_checkpoint
    from iu.experiments.run import load_run
    from iu.experiments.train import TrainConfig, train

    run = train(TrainConfig(experiment="fig3-left", tasks=6, steps=400, eval_every=200, eval_episodes=1,
                            eval_episodes_intentional=1, threads=1, out=str(tmp_path / "k6-fixed-s0"),
                            agent=AgentConfig(warmup=100, replay_size=1000)), progress=False)
    script = runpy.run_path(str(SCRIPTS / "critic_values.py"))
    result = script["critic_values"](run, window=400, states=400)
    rewards = ReplayBuffer.stored_rewards(load_checkpoint(run / CHECKPOINT_NAME)["replay"])
    assert rewards.shape == (400, 6) and result["step"] == 400 and result["gamma"] == 0.99
    assert 0 < (rewards > 0).mean() < 1  # both groups hold states
    discount = 0.99 ** np.arange(200)
    returns = np.concatenate([[(discount[:200 - t, None] * episode[t:]).sum(axis=0) for t in range(200)]
                              for episode in (rewards[:200], rewards[200:])])
    for i, row in enumerate(result["rows"]):
        positive = rewards[:, i] > 0
        assert row["rewarded: share"] + row["not rewarded: share"] == pytest.approx(1.0)
        for group, rows_in in (("rewarded", positive), ("not rewarded", ~positive)):
            if rows_in.any():
                assert row[f"{group}: return"] == pytest.approx(returns[rows_in, i].mean(), rel=1e-4, abs=1e-5)
                assert np.isfinite(row[f"{group}: Q(s, mu)"]) and np.isfinite(row[f"{group}: Q(s, a)"])
            else:
                assert row[f"{group}: Q(s, mu)"] is None
    out = tmp_path / "values.md"
    assert script["main"]([str(run), "--window", "400", "--states", "50", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "| near(red, blue) |" in printed and out.read_text() == printed
    assert script["main"]([str(tmp_path / "missing")]) == 2 and "critic_values:" in capsys.readouterr().err
    # --head-actions: every state of each group (states >= the window), so the means are by hand.
    heads = script["head_action_values"](run, window=400, states=400)
    loaded = load_run(run)
    stored = ReplayBuffer.stored_transitions(load_checkpoint(run / CHECKPOINT_NAME)["replay"])
    intentional = loaded.intentional_index
    assert intentional != 0  # a column mixed up with head 0 would show
    for group, rows_in in (("rewarded", rewards[:, intentional] > 0), ("not rewarded", rewards[:, intentional] <= 0)):
        rows = [r for r in heads["rows"] if r["group"] == group]
        assert len(rows) == 6 and sum(r["best"] for r in rows) == pytest.approx(1.0)
        x = torch.from_numpy(loaded.learner._obs_array(stored["obs"][rows_in]))
        with torch.no_grad():
            mu = loaded.learner.state.actor(x)
            q = torch.stack([loaded.learner.state.critic(x, mu[:, j])[:, intentional] for j in range(6)], 1)
        assert [r["Q_I(s, mu_j)"] for r in rows] == pytest.approx(q.mean(0).tolist(), rel=1e-4, abs=1e-4)
        assert rows[0]["spread"] == pytest.approx((q.amax(1) - q.amin(1)).mean().item(), rel=1e-4, abs=1e-4)
    assert script["main"]([str(run), "--head-actions", "--window", "400"]) == 0
    assert "| not rewarded | " in capsys.readouterr().out


def test_composition_plays_each_head_three_ways_on_the_eval_scenes(tmp_path: Path, monkeypatch, capsys) -> None:
    """The own-actor column is `iu eval`'s; a critic that picks each row's own head gives that
    column again; a missing run and bad --steps are clear errors."""
    import iu.experiments.run as run_module
    from iu.agent import AgentConfig
    from iu.experiments.evaluate import Evaluator
    from iu.experiments.train import TrainConfig, train

    run = train(TrainConfig(experiment="fig5-left", tasks=7, steps=200, eval_every=200, eval_episodes=1,
                            eval_episodes_intentional=1, threads=1, out=str(tmp_path / "k7-fixed-s0"),
                            agent=AgentConfig(warmup=100, replay_size=1000)), progress=False)
    script = runpy.run_path(str(SCRIPTS / "composition.py"))
    m = script["measure"](run, [3], episodes=1, intentional_episodes=2, seed=9)
    assert list(m["columns"]) == ["own actor", "critic, 3", "critic, others, 3", "random, 3", "random, others, 3"]
    assert m["step"] == 200
    loaded = run_module.load_run(run)
    plain = Evaluator(loaded.make_env, 7, loaded.intentional_index, 1, 2).run(loaded.learner.act, seed=9)
    np.testing.assert_array_equal(m["columns"]["own actor"][0], plain.reward)
    for reward, success in m["columns"].values():
        assert ((0 <= reward) & (reward <= 1)).all() and ((0 <= success) & (success <= 1)).all()
    real_load = run_module.load_run

    asked = []

    def load_own_choice(path):  # a critic that picks the row's own head, or the next one among the others
        loaded = real_load(path)

        def choice(obs, heads, others_only=False):
            asked.append(others_only)
            return (np.asarray(heads) + others_only) % 7

        loaded.learner.critic_choice = choice
        return loaded

    monkeypatch.setattr(run_module, "load_run", load_own_choice)
    own = script["measure"](run, [3], episodes=1, intentional_episodes=2, seed=9)
    np.testing.assert_array_equal(own["columns"]["critic, 3"][0], own["columns"]["own actor"][0])
    assert set(asked) == {False, True}
    loaded = real_load(run)
    next_head = Evaluator(loaded.make_env, 7, loaded.intentional_index, 1, 2).run(
        lambda obs, heads: loaded.learner.act(obs, (np.asarray(heads) + 1) % 7), seed=9)
    np.testing.assert_array_equal(own["columns"]["critic, others, 3"][0], next_head.reward)
    monkeypatch.setattr(run_module, "load_run", real_load)
    out = tmp_path / "composition.md"
    assert script["main"]([str(run), "--steps", "4", "--episodes", "1", "--intentional-episodes", "1",
                           "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "| gather_to_pad* |" in printed and "critic, 4" in printed and out.read_text() == printed
    assert script["main"]([str(tmp_path / "missing")]) == 2 and "composition:" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        script["main"]([str(run), "--steps", "0"])


def test_gpi_critics_start_as_the_tasks_critic_and_fit_the_tasks_value_under_each_head(tmp_path: Path, capsys) -> None:
    """Warm-started, every evaluation critic is the task's critic; fitted from scratch on a
    replay where only the task's reward is 1, every critic's value rises toward that reward's
    return and stays at 0 where it is 0; "the other heads" never chooses the task's own head
    and rows of another head are refused; a run without a replay and bad --holds are clear errors."""
    import torch

    from iu.agent import AgentConfig
    from iu.agent.replay import ReplayBuffer
    from iu.experiments.checkpoint import CHECKPOINT_NAME, load_checkpoint
    from iu.experiments.run import load_run
    from iu.experiments.train import TrainConfig, train

    run_dir = train(TrainConfig(experiment="fig5-left", tasks=7, steps=400, eval_every=400, eval_episodes=1,
                                eval_episodes_intentional=1, threads=1, out=str(tmp_path / "k7-fixed-s0"),
                                agent=AgentConfig(warmup=100, replay_size=1000, head_inputs="task")), progress=False)
    script = runpy.run_path(str(SCRIPTS / "gpi_critics.py"))
    run, state = load_run(run_dir), load_checkpoint(run_dir / CHECKPOINT_NAME)["replay"]
    task = run.intentional_index
    stored = ReplayBuffer.stored_transitions(state)["obs"]
    obs = run.learner._obs(stored[:50])
    action = torch.rand(50, 2) * 2 - 1
    start, _ = script["fit_task_critics"](run, state, task, 0, 32, "task")
    with torch.no_grad():
        own = run.learner.state.critic(obs, action)[:, task]
        np.testing.assert_allclose(start(obs, action).numpy(), own[:, None].expand(-1, 7).numpy(), rtol=1e-5, atol=1e-5)
    obs_dim, action_dim = run.learner.obs_dim, run.learner.action_dim
    for reward, low, high in ((1.0, 5.0, 100.0), (0.0, -0.5, 0.5)):
        rewarded = dict(state, data=torch.as_tensor(np.asarray(state["data"])).clone())
        rewarded["data"][:, obs_dim + action_dim:obs_dim + action_dim + 7] = 0.0
        rewarded["data"][:, obs_dim + action_dim + task] = reward  # only the task's column
        fitted, _ = script["fit_task_critics"](run, rewarded, task, 200, 64, "fresh")
        with torch.no_grad():
            values = fitted(obs, run.learner.state.actor(obs))
        assert low < values.min() and values.max() < high, (reward, values.min(), values.max())
    choose = script["gpi_choice"](run.learner, fitted, task, others_only=True)
    assert task not in choose(stored[:200], np.full(200, task))
    with pytest.raises(ValueError, match="value task"):
        choose(stored[:2], np.array([task, 0]))
    out = tmp_path / "gpi.md"
    assert script["main"]([str(run_dir), "--updates", "3", "--holds", "2", "--episodes", "1", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "| the other heads | 2 |" in printed and "| every head | 2 |" in printed and out.read_text() == printed
    no_replay = train(TrainConfig(experiment="fig5-left", tasks=7, steps=200, eval_every=200, eval_episodes=1,
                                  eval_episodes_intentional=1, threads=1, out=str(tmp_path / "no-replay"),
                                  save_replay=False, agent=AgentConfig(warmup=100, replay_size=1000)), progress=False)
    assert script["main"]([str(no_replay)]) == 2 and "holds no replay" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        script["main"]([str(run_dir), "--holds", "x"])


def test_offline_head_starts_from_the_run_s_head_and_learns_from_its_replay(tmp_path: Path, capsys) -> None:
    """`--init run` gives the one-head learner the run's head for the task (its actions and its
    critic's values, through the same input mask); `--whole-observation` drops the mask; --set
    parses AgentConfig fields by their type and refuses others; the script trains, evaluates
    and writes its table; a run without a replay is a clear error."""
    import torch

    from iu.agent import AgentConfig
    from iu.experiments.checkpoint import CHECKPOINT_NAME, load_checkpoint
    from iu.agent.replay import ReplayBuffer
    from iu.experiments.run import load_run
    from iu.experiments.train import TrainConfig, train

    run_dir = train(TrainConfig(experiment="fig5-left", tasks=7, steps=400, eval_every=400, eval_episodes=1,
                                eval_episodes_intentional=1, threads=1, out=str(tmp_path / "k7-fixed-s0"),
                                agent=AgentConfig(warmup=100, replay_size=1000, head_inputs="task")), progress=False)
    script = runpy.run_path(str(SCRIPTS / "offline_head.py"))
    run = load_run(run_dir)
    task = run.head_index("near(red, pad)")
    stored = ReplayBuffer.stored_transitions(load_checkpoint(run_dir / CHECKPOINT_NAME)["replay"])
    obs = run.learner._obs(stored["obs"][:50])
    action = torch.rand(50, 2) * 2 - 1
    learner = script["offline_learner"](run, task, {"behaviour_cloning": 2.5}, "run", 0)
    assert learner.config.behaviour_cloning == 2.5 and learner.num_heads == 1
    with torch.no_grad():
        np.testing.assert_allclose(learner.state.actor(obs)[:, 0].numpy(),
                                   run.learner.state.actor(obs)[:, task].numpy(), rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(learner.state.critic(obs, action)[:, 0].numpy(),
                                   run.learner.state.critic(obs, action)[:, task].numpy(), rtol=1e-5, atol=1e-5)
    assert learner.state.actor.input_masks[0].tolist() == run.learner.state.actor.input_masks[task].tolist()
    gather = run.intentional_index  # its actor started as near(red, pad)'s head: the same actions
    started = script["offline_learner"](run, gather, {}, "run", 0, actor_from=task)
    assert started.state.actor.input_masks[0].tolist() == run.learner.state.actor.input_masks[gather].tolist()
    with torch.no_grad():
        np.testing.assert_allclose(started.state.actor(obs)[:, 0].numpy(),
                                   run.learner.state.actor(obs)[:, task].numpy(), rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(started.state.critic(obs, action)[:, 0].numpy(),
                                   run.learner.state.critic(obs, action)[:, gather].numpy(), rtol=1e-5, atol=1e-5)
    with pytest.raises(ValueError, match="--init run"):
        script["offline_learner"](run, gather, {}, "fresh", 0, actor_from=task)
    whole = script["offline_learner"](run, task, {}, "fresh", 0, masked=False)
    assert whole.state.actor.input_masks is None and whole.config.head_inputs == "all"
    assert script["parse_sets"](["twin_critics=true", "target_noise=0.2", "actor_delay=2"]) == \
        {"twin_critics": True, "target_noise": 0.2, "actor_delay": 2}
    with pytest.raises(ValueError, match="need --all-heads"):  # one head has no other head to choose
        script["offline_learner"](run, task, {"bootstrap": "best-head"}, "fresh", 0)
    for bad in ("nonsense=1", "twin_critics=maybe", "tau", "actor_delay=2.5"):
        with pytest.raises(ValueError, match="--set"):
            script["parse_sets"]([bad])
    out = tmp_path / "offline.md"
    assert script["main"]([str(run_dir), "--task", "near(red, pad)", "--updates", "4", "--eval-every", "2",
                           "--episodes", "1", "--set", "behaviour_cloning=2.5", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "| 2 |" in printed and "| 4 |" in printed and "behaviour_cloning=2.5" in printed
    assert out.read_text() == printed
    # Composed steps added first: 200 more transitions in the replay (400 stored before, capacity 1000).
    assert script["main"]([str(run_dir), "--updates", "2", "--eval-every", "2", "--episodes", "1",
                           "--add-composed", "200", "--all-heads", "--set", "bootstrap=best-head"]) == 0
    printed = capsys.readouterr().out
    assert "(600 transitions" in printed and "200 steps (1 episodes)" in printed and "every head of the run" in printed
    assert script["main"]([str(run_dir), "--set", "bogus=1"]) == 2 and "AgentConfig field" in capsys.readouterr().err
    no_replay = train(TrainConfig(experiment="fig5-left", tasks=7, steps=200, eval_every=200, eval_episodes=1,
                                  eval_episodes_intentional=1, threads=1, out=str(tmp_path / "no-replay"),
                                  save_replay=False, agent=AgentConfig(warmup=100, replay_size=1000)), progress=False)
    assert script["main"]([str(no_replay)]) == 2 and "holds no replay" in capsys.readouterr().err


def test_clone_scripted_labels_the_visited_states_with_the_pusher_s_action(tmp_path: Path, capsys) -> None:
    """The labels are the scripted pusher's noise-free actions at the states it visited (the first
    one of an episode recomputed from its reset scene); the script fits, evaluates and writes its
    table with the pusher's own level."""
    from iu.agent import AgentConfig
    from iu.experiments.run import load_run
    from iu.experiments.train import TrainConfig, train
    from iu.playroom.scripted import ScriptedPusher

    run_dir = train(TrainConfig(experiment="fig5-left", tasks=7, steps=200, eval_every=200, eval_episodes=1,
                                eval_episodes_intentional=1, threads=1, out=str(tmp_path / "k7-fixed-s0"),
                                agent=AgentConfig(warmup=100, replay_size=1000, head_inputs="task")), progress=False)
    script = runpy.run_path(str(SCRIPTS / "clone_scripted.py"))
    run = load_run(run_dir)
    obs, labels = script["scripted_data"](run, run.intentional_index, 250, seed=3, progress=False)
    assert obs.shape == (250, run.learner.obs_dim) and labels.shape == (250, 2)
    env = run.make_env()
    first, _ = env.reset(seed=int(np.random.SeedSequence([3, 0]).generate_state(1)[0]))
    np.testing.assert_allclose(obs[0], first)
    np.testing.assert_allclose(labels[0], ScriptedPusher("gather_to_pad", env.config).act(env.positions()))
    assert np.abs(labels).max() <= 1.0 and len(np.unique(labels[:, 0])) > 10
    out = tmp_path / "clone.md"
    assert script["main"]([str(run_dir), "--steps", "200", "--updates", "4", "--eval-every", "2", "--episodes", "1",
                           "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "| 2 |" in printed and "| 4 |" in printed and "the scripted pusher itself" in printed
    assert "for the fitted actor's actions" in printed
    saved = tmp_path / "clone.pt"  # the fitted actor, started from by offline_head.py
    assert script["main"]([str(run_dir), "--steps", "200", "--updates", "2", "--eval-every", "2", "--episodes", "1",
                           "--save", str(saved)]) == 0
    capsys.readouterr()
    offline = runpy.run_path(str(SCRIPTS / "offline_head.py"))
    assert offline["main"]([str(run_dir), "--init", "run", "--actor-state", str(saved), "--updates", "2",
                            "--eval-every", "2", "--episodes", "1"]) == 0
    assert f"its actor loaded from {saved}" in capsys.readouterr().out
    assert out.read_text() == printed
    assert script["main"]([str(run_dir), "--task", "near(red, nowhere)"]) == 2


def test_gradient_shares_split_the_shared_layers_gradient_into_the_heads(tmp_path: Path, capsys) -> None:
    """The heads' gradients of the shared layers sum to the gradient of eq. 2-3's and eq. 4's
    sums (with the run's head weights and pre-activation penalty) on the same minibatch; the
    projected shares sum to 1 and are 1/K for heads that pull alike; a missing run is a clear error."""
    import torch

    from iu.agent import AgentConfig
    from iu.agent.losses import action_penalty, td_loss, td_target, weighted_actor_loss
    from iu.experiments.checkpoint import load_replay
    from iu.experiments.run import load_run
    from iu.experiments.train import TrainConfig, train

    agent = AgentConfig(warmup=100, replay_size=1000, learner="autograd", intentional_weight=3.0, preact_l2=0.1)
    run = train(TrainConfig(experiment="fig3-left", tasks=6, steps=400, eval_every=200, eval_episodes=1,
                            eval_episodes_intentional=1, threads=1, out=str(tmp_path / "k6-fixed-s0"), agent=agent),
                progress=False)
    script = runpy.run_path(str(SCRIPTS / "gradient_shares.py"))
    measured = script["head_gradients"](run, batches=1, seed=5)
    loaded = load_run(run)
    learner, cfg, s = loaded.learner, loaded.learner.config, loaded.learner.state
    replay = ReplayBuffer(cfg.replay_size, learner.obs_dim, learner.action_dim, 6, seed=5, n_step=cfg.n_step,
                          gamma=cfg.gamma)
    replay.load_state_dict(load_replay(run))
    replay.reseed(5)
    b = learner.normalised(replay.sample(cfg.batch_size))  # the script's first minibatch
    with torch.no_grad():
        y = td_target(b.rewards, s.target_critic(b.next_obs, s.target_actor(b.next_obs)), 1.0 - b.terminal,
                      cfg.gamma, b.steps, learner.target_bounds)
    weights = learner.head_weights
    assert weights[loaded.intentional_index] == 3.0
    shared = ("w1", "b1", "w2", "b2")
    critic_params = [p for n, p in s.critic.named_parameters() if n in shared]
    critic_total = torch.autograd.grad(td_loss(s.critic(b.obs, b.action), y, weights), critic_params)
    actions, u = s.actor.actions_and_preactivations(b.obs)
    actor_loss = weighted_actor_loss(s.critic(b.obs, actions), weights) + action_penalty(
        u, b.obs.shape[0], learner.action_dim, cfg.preact_l2)
    actor_total = torch.autograd.grad(actor_loss, [p for n, p in s.actor.named_parameters() if n in shared])
    for name, total in (("critic", critic_total), ("actor", actor_total)):
        flat = np.concatenate([g.reshape(-1).double().numpy() for g in total])
        assert measured[name].shape == (6, flat.size)
        np.testing.assert_allclose(measured[name].sum(axis=0), flat, rtol=1e-4, atol=1e-6)
        assert script["shares"](measured[name])["projected share"].sum() == pytest.approx(1.0)
    other = script["head_gradients"](run, batches=1, seed=6)  # other minibatches
    assert not np.allclose(other["critic"], measured["critic"])
    alike = script["shares"](np.ones((4, 3)))
    assert alike["projected share"] == pytest.approx([0.25] * 4) and alike["cos"] == pytest.approx([1.0] * 4)
    out = tmp_path / "shares.md"
    assert script["main"]([str(run), "--batches", "2", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "(intentional) |" in printed and printed in out.read_text()
    assert script["main"]([str(tmp_path / "missing")]) == 2 and "gradient_shares.py:" in capsys.readouterr().err
