"""The batched test episodes: the same results as the episodes run one at a time, in any
number of stepping threads."""

from __future__ import annotations

import numpy as np
import pytest

from iu.experiments.evaluate import ComposedPolicy, Evaluator, random_choice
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


class ChoosingLearner:
    """A stand-in learner for ComposedPolicy: its critic chooses head (h + t) % 3 for a row of
    head h at its t-th choice, and its actor's action names the head that acts."""

    num_heads = 3

    def __init__(self):
        self.choices = 0

    def critic_choice(self, obs: np.ndarray, heads: np.ndarray, others_only: bool = False) -> np.ndarray:
        self.choices += 1
        return (np.asarray(heads) + self.choices - 1) % self.num_heads

    def act(self, obs: np.ndarray, heads: np.ndarray) -> np.ndarray:
        return np.stack([np.asarray(heads, dtype=np.float32)] * 2, axis=1)


def test_a_composed_policy_holds_each_choice_of_the_critic_for_its_steps():
    learner = ChoosingLearner()
    policy = ComposedPolicy(learner, steps=3)
    heads = np.array([0, 1, 2, 2])
    acting = [policy(np.zeros((4, 6)), heads)[:, 0].astype(int).tolist() for _ in range(7)]
    assert learner.choices == 3  # at steps 0, 3 and 6
    assert acting == [[0, 1, 2, 2]] * 3 + [[1, 2, 0, 0]] * 3 + [[2, 0, 1, 1]]
    # counts[own head, chosen head]: each row's three choices
    assert policy.counts.tolist() == [[1, 1, 1], [1, 1, 1], [2, 2, 2]]


@pytest.mark.parametrize("steps", [0, -2, 1.5, True])
def test_a_composed_policy_needs_a_positive_whole_number_of_steps(steps):
    with pytest.raises(ValueError, match="steps >= 1"):
        ComposedPolicy(ChoosingLearner(), steps)


def test_a_composition_whose_critics_choose_their_own_heads_is_the_heads_own_evaluation():
    class OwnChoice(ChoosingLearner):
        def critic_choice(self, obs, heads, others_only=False):
            return np.asarray(heads)

        def act(self, obs, heads):
            return globals()["act"](obs, heads)

    evaluator = Evaluator(make_env, len(TASKS), intentional=0, episodes=2, intentional_episodes=2)
    plain = evaluator.run(act, seed=5)
    composed = evaluator.run(ComposedPolicy(OwnChoice(), steps=4), seed=5)
    np.testing.assert_array_equal(composed.reward, plain.reward)
    np.testing.assert_array_equal(composed.success, plain.success)


@pytest.mark.parametrize("masked", [False, True])
def test_critic_choice_is_each_rows_own_critics_argmax_over_every_heads_action(masked):
    import torch

    from iu.agent import AgentConfig, make_learner

    K, obs_dim, action_dim = 4, 6, 2
    masks = np.array([[1, 1, 0, 0, 1, 1], [1, 1, 1, 1, 0, 0], [0, 0, 1, 1, 1, 1], [1, 1, 1, 1, 1, 1]], dtype=np.float32)
    config = AgentConfig(actor_hidden=16, critic_hidden=24, head_inputs="task" if masked else "all")
    learner = make_learner(config, obs_dim, action_dim, K, seed=2, input_masks=masks if masked else None)
    rng = np.random.default_rng(0)
    for seen in rng.normal(2.0, 4.0, size=(500, obs_dim)).astype(np.float32):
        learner.observe(seen)  # normalisation statistics far from the identity
    obs = rng.normal(size=(40, obs_dim)).astype(np.float32) * 3
    heads = np.arange(40) % K
    chosen = learner.critic_choice(obs, heads)
    others = learner.critic_choice(obs, heads, others_only=True)
    s = learner.state
    with torch.no_grad():  # the reference: one row, one candidate action at a time, on the normalised obs
        for n in range(len(obs)):
            x = torch.from_numpy(learner.obs_norm(obs[n:n + 1]))
            q = [s.critic(x, s.actor(x)[:, j])[0, heads[n]].item() for j in range(K)]
            assert chosen[n] == int(np.argmax(q))
            q[heads[n]] = -np.inf
            assert others[n] == int(np.argmax(q)) != heads[n]
    assert len(set(chosen.tolist())) > 1  # the choice depends on the row
    with pytest.raises(ValueError, match="one entry per row"):
        learner.critic_choice(obs, heads[:3])
    with pytest.raises(ValueError, match=r"heads must be in \[0, 4\)"):
        learner.critic_choice(obs, heads + 1)


def test_a_random_composition_draws_every_head_and_ignores_the_critics():
    learner = ChoosingLearner()
    policy = ComposedPolicy(learner, steps=2, choose=random_choice(3, seed=0))
    for _ in range(200):
        policy(np.zeros((5, 6)), np.zeros(5, dtype=int))
    assert learner.choices == 0
    assert policy.counts[0].sum() == 500 and policy.counts[0].min() > 130 and policy.counts[1:].sum() == 0


def test_a_composed_policy_reused_for_another_run_starts_its_episodes_afresh():
    """Evaluator.run restarts the policy's step count: a reused policy plays as a new one (the
    tiny env's 20-step episodes are not a multiple of the 3-step hold)."""
    evaluator = Evaluator(make_env, len(TASKS), intentional=0, episodes=2, intentional_episodes=2)
    reused = ComposedPolicy(ChoosingLearner(), steps=3)
    evaluator.run(reused, seed=1)
    again = evaluator.run(reused, seed=2)
    fresh_learner = ChoosingLearner()
    fresh_learner.choices = reused.learner.choices - 7  # the choice count the second run started from
    fresh = evaluator.run(ComposedPolicy(fresh_learner, steps=3), seed=2)
    np.testing.assert_array_equal(again.reward, fresh.reward)
    assert reused.t == 20  # counted from the second run's first step, not on from the first run's 20
    assert reused.counts.sum() == 2 * 7 * 6  # 7 choices an episode (steps 0, 3, ..., 18), 6 slots, 2 runs


def test_others_only_is_the_critics_choice_and_random_others_never_draws_the_rows_head():
    with pytest.raises(ValueError, match="others_only"):
        ComposedPolicy(ChoosingLearner(), 2, choose=random_choice(3, seed=0), others_only=True)
    choose = random_choice(4, seed=0, others_only=True)
    heads = np.arange(4000) % 4
    drawn = choose(np.zeros((4000, 6)), heads)
    assert (drawn != heads).all()
    counts = np.bincount(drawn[heads == 2], minlength=4)
    assert counts[2] == 0 and counts[[0, 1, 3]].min() > 280  # uniform over the other three
