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
