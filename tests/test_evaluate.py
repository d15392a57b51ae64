"""The batched test episodes: the same results as the episodes run one at a time, in any
number of stepping threads."""

from __future__ import annotations

import numpy as np
import pytest

from iu.experiments.evaluate import Evaluator
from iu.playroom import PlayroomEnv

TASKS = ["near(red, blue)", "near(fist, red)", "near(fist, blue)"]


def make_env() -> PlayroomEnv:
    return PlayroomEnv(blocks=2, tasks=TASKS, episode_steps=20)


def act(obs: np.ndarray, heads: np.ndarray) -> np.ndarray:
    """A deterministic policy that differs by head: toward (or away from) a block."""
    sign = np.where(np.asarray(heads) % 2 == 0, 1.0, -1.0)[:, None]
    return np.clip(sign * obs[:, 2:4] * 3.0, -1.0, 1.0).astype(np.float32)


@pytest.mark.parametrize("threads", [1, 2, 3])
def test_batched_evaluation_equals_the_episodes_one_at_a_time(threads):
    evaluator = Evaluator(make_env, len(TASKS), intentional=0, episodes=2, intentional_episodes=3,
                          threads=threads)
    result = evaluator.run(act, seed=11)
    assert list(result.episodes) == [3, 2, 2]
    # The reference: each slot's episode alone, with the seed the evaluator gives that slot.
    seeds = np.random.SeedSequence(11).generate_state(len(evaluator.slot_heads))
    env = make_env()
    per_step, last = [], []
    for head, seed in zip(evaluator.slot_heads, seeds):
        obs, _ = env.reset(seed=int(seed))
        total = 0.0
        for _ in range(env.config.episode_steps):
            obs, _, _, _, info = env.step(act(obs[None], np.array([head]))[0])
            total += float(info["rewards"][head])
        per_step.append(total / env.config.episode_steps)
        last.append(info["rewards"][head])
    per_step, last = np.array(per_step), np.array(last)
    for h in range(len(TASKS)):
        mask = evaluator.slot_heads == h
        assert result.reward[h] == pytest.approx(per_step[mask].mean(), abs=1e-12)
        assert result.success[h] == pytest.approx((last[mask] > 0).mean())
    assert np.isfinite(result.reward).all() and result.reward.max() > 0  # not a trivial run


def test_an_environment_error_in_a_stepping_thread_is_raised_to_the_caller():
    evaluator = Evaluator(make_env, len(TASKS), intentional=0, episodes=1, intentional_episodes=1, threads=2)
    with pytest.raises(ValueError, match="action must be finite"):
        evaluator.run(lambda obs, heads: np.full((len(obs), 2), np.nan, dtype=np.float32), seed=0)


@pytest.mark.parametrize("threads", [0, -1, 1.5, True])
def test_bad_thread_counts_are_refused(threads):
    with pytest.raises(ValueError, match="threads"):
        Evaluator(make_env, len(TASKS), intentional=0, threads=threads)
