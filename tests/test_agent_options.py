"""The learning options: n-step returns, clipped targets, the autograd learner and its TD3 options,
Gaussian and epsilon exploration."""

from __future__ import annotations

import copy
import dataclasses

import numpy as np
import pytest
import torch

from iu.agent import (AgentConfig, AutogradLearner, agent_config, Batch, Exploration, Gaussian, Learner, OrnsteinUhlenbeck,
                      ReplayBuffer, make_exploration, make_learner, resolve_learner, td_target)
from iu.agent.losses import return_bounds
from iu.agent.reference import ReferenceLearner

OBS, ACT = 6, 2

pytestmark = pytest.mark.usefixtures("one_thread")


def _small(**kw) -> AgentConfig:
    """A small paper agent: each option below is switched on alone from the paper's baseline."""
    return agent_config("paper", actor_hidden=32, critic_hidden=48, batch_size=16, replay_size=1000, **kw)


def _batch(B, K, seed=1, steps=False):
    g = torch.Generator().manual_seed(seed)
    term = torch.zeros(B)
    term[::5] = 1.0
    n = torch.randint(1, 6, (B,), generator=g).float() if steps else None
    return Batch(torch.randn(B, OBS, generator=g), torch.rand(B, ACT, generator=g) * 2 - 1,
                 torch.rand(B, K, generator=g) * 3, torch.randn(B, OBS, generator=g), term, n)


def _params(*nets):
    return [p.detach().clone() for net in nets for p in net.parameters()]


# ---------------------------------------------------------------- n-step replay


def _episode_stream(buf, lengths, terminal_at_end=(), k=3, start=0):
    """Store episodes of the given lengths; transition t has obs t, next_obs t + 0.5 and
    rewards t * (1, 2, ..., k). Episode e ends in a terminal if e is in `terminal_at_end`,
    else at a time limit."""
    t = start
    for e, n in enumerate(lengths):
        for i in range(n):
            end = i == n - 1
            buf.add(np.full(OBS, t), np.zeros(ACT), t * np.arange(1, k + 1), np.full(OBS, t + 0.5),
                    terminal=end and e in terminal_at_end, last=end)
            t += 1
    return t


def _expected_n_step(t, ends, terminals, newest, n, gamma, k=3):
    """The n-step return from transition t, written out step by step."""
    reward, m, j = np.zeros(k), 0, t
    while True:
        reward += gamma ** m * j * np.arange(1, k + 1)
        m += 1
        if m == n or j in ends or j == newest:
            break
        j += 1
    return reward, m, j + 0.5, float(j in terminals)


@pytest.mark.parametrize("n", [1, 2, 5])
def test_n_step_returns_stop_at_episode_ends_and_the_newest_transition(n):
    gamma = 0.9
    buf = ReplayBuffer(100, OBS, ACT, 3, seed=0, n_step=n, gamma=gamma)
    lengths = [7, 3, 1, 6]  # the last episode is still going: its transition 16 is the newest
    total = _episode_stream(buf, lengths[:3], terminal_at_end=(1,))
    for i in range(lengths[3]):
        buf.add(np.full(OBS, total + i), np.zeros(ACT), (total + i) * np.arange(1, 4), np.full(OBS, total + i + 0.5))
    ends, terminals, newest = {6, 9, 10}, {9}, total + lengths[3] - 1
    b = buf.sample(400)
    assert (b.steps is None) == (n == 1)
    for j in range(len(b.obs)):
        t = int(b.obs[j, 0])
        reward, m, next_obs, term = _expected_n_step(t, ends, terminals, newest, n, gamma)
        np.testing.assert_allclose(b.rewards[j].numpy(), reward, rtol=1e-6)
        assert b.next_obs[j, 0].item() == next_obs and b.terminal[j].item() == term
        if n > 1:
            assert b.steps[j].item() == m


def test_n_step_returns_do_not_wrap_into_overwritten_data():
    """A full ring: the newest transition's successor in storage is the oldest, which is not its
    next step, so no return runs from one into the other."""
    buf = ReplayBuffer(8, OBS, ACT, 3, seed=0, n_step=4, gamma=0.5)
    _episode_stream(buf, [20])  # one unfinished-looking episode: transitions 0..19, the last marked last
    buf.add(np.full(OBS, 20), np.zeros(ACT), 20 * np.arange(1, 4), np.full(OBS, 20.5))  # newest: 20
    b = buf.sample(300)
    for j in range(len(b.obs)):
        t = int(b.obs[j, 0])
        assert 13 <= t <= 20
        last = 20 if t > 19 else min(t + 3, 19)  # 19 ended its episode; 20 is the newest
        assert b.next_obs[j, 0].item() == last + 0.5


def test_one_step_sampling_is_unchanged_by_the_n_step_option():
    a, b = ReplayBuffer(50, OBS, ACT, 3, seed=4), ReplayBuffer(50, OBS, ACT, 3, seed=4, n_step=1, gamma=0.5)
    for buf in (a, b):
        _episode_stream(buf, [10, 10])
    sa, sb = a.sample(32), b.sample(32)
    assert all(torch.equal(x, y) for x, y in zip(sa[:5], sb[:5])) and sa.steps is None


def test_a_replay_saved_without_the_last_column_is_read_with_it():
    """Checkpoints from before the `last` column: episode ends are recovered from where the
    next stored transition does not start at this one's next_obs."""
    buf = ReplayBuffer(12, OBS, ACT, 3, seed=0, n_step=3, gamma=0.5)
    _episode_stream(buf, [5, 4, 6], terminal_at_end=(1,))  # wraps: 15 transitions in 12 rows
    state = buf.state_dict()
    old = dict(state, data=state["data"][:, :-1])
    # Transitions whose next_obs is the next one's obs: rewrite the stream that way.
    data = old["data"].numpy().copy()
    c = buf._cols
    order = np.roll(np.arange(12), -state["pos"])  # storage rows, oldest first
    for r, s in zip(order[:-1], order[1:]):
        if state["data"][r, c[5]] == 0:
            data[r, c[3]:c[4]] = data[s, c[0]:c[1]]
    old["data"] = torch.from_numpy(data)
    other = ReplayBuffer(12, OBS, ACT, 3, seed=0, n_step=3, gamma=0.5)
    other.load_state_dict(old)
    np.testing.assert_array_equal(other._data[:, c[5]], state["data"][:, c[5]].numpy())


# ---------------------------------------------------------------- the rewarded pool


def _sparse_stream(buf, episodes=10, length=100, rewarded_at=(40, 41), k=3):
    """Episodes whose transition t has obs (episode, t); task 0 is rewarded (1.0) at the steps
    `rewarded_at` of every episode (2% of the stream), task 1 at every second step, task 2 never."""
    for e in range(episodes):
        for t in range(length):
            r = np.array([1.0 if t in rewarded_at else 0.0, float(t % 2), 0.0][:k])
            buf.add(np.r_[e, t, np.zeros(OBS - 2)], np.zeros(ACT), r, np.r_[e, t + 1, np.zeros(OBS - 2)],
                    last=t == length - 1)


def test_the_pool_holds_the_transitions_whose_return_reaches_a_rare_reward():
    """With 5-step returns, task 0's pool is the rewarded steps and the 4 before each, within
    the episode; task 1 (rewarded in half the transitions) is not rare, task 2 never rewarded."""
    buf = ReplayBuffer(5000, OBS, ACT, 3, seed=0, n_step=5, rewarded_fraction=0.5, rare_share=0.05)
    _sparse_stream(buf, rewarded_at=(40, 41, 0))  # step 0 too: its lead must not reach the previous episode
    assert list(buf.rare_tasks()) == [0]
    steps = sorted({int(buf._data[row, 1]) for row in buf.rewarded_pool()})
    assert steps == [0, *range(36, 42)]  # 36: its return sums steps 36-40; not 96-99 (their episode ends)
    assert len(buf.rewarded_pool()) == 10 * 7


def test_the_pool_follows_the_ring_when_it_is_full():
    """700 transitions (7 episodes of 100) in a ring of 230: the stored ones are 470-699, the
    last episode runs across the ring's end (its step 89 in the last row, 90 in the first), and
    the newest transition, mid-episode, ends every return."""
    buf = ReplayBuffer(230, OBS, ACT, 3, seed=0, n_step=3, rewarded_fraction=0.5)
    _sparse_stream(buf, episodes=7, rewarded_at=(2, 51, 91))
    assert (int(buf._data[229, 0]), int(buf._data[229, 1]), int(buf._data[0, 1])) == (6, 89, 90)

    def pooled():
        buf._added_since_pool = buf.POOL_REFRESH  # rebuild now
        return sorted((int(buf._data[r, 0]), int(buf._data[r, 1])) for r in buf.rewarded_pool())

    leads = [0, 1, 2, 49, 50, 51, 89, 90, 91]  # each reward and the two steps before it
    assert pooled() == [(4, 89), (4, 90), (4, 91)] + [(e, t) for e in (5, 6) for t in leads]

    def add(t, reward):  # episode 7 goes on; its step t is the newest
        buf.add(np.r_[7, t, np.zeros(OBS - 2)], np.zeros(ACT), np.array([reward, 0.0, 0.0]),
                np.r_[7, t + 1, np.zeros(OBS - 2)])

    add(0, 0.0)
    add(1, 0.0)
    assert (7, 0) not in pooled() and len(pooled()) == 21  # their returns end at the newest, unrewarded
    add(2, 1.0)
    assert [p for p in pooled() if p[0] == 7] == [(7, 0), (7, 1), (7, 2)]


def test_a_rewarded_fraction_draws_that_share_of_the_batch_from_the_pool():
    buf = ReplayBuffer(5000, OBS, ACT, 3, seed=0, n_step=1, rewarded_fraction=0.5)
    _sparse_stream(buf)
    rewards = torch.cat([buf.sample(64).rewards for _ in range(50)])
    pooled = (rewards[:, 0] > 0).float().mean().item()
    assert 0.5 <= pooled <= 0.53  # the pooled half, plus the uniform half's 2%
    uniform = ReplayBuffer(5000, OBS, ACT, 3, seed=0, n_step=1)
    _sparse_stream(uniform)
    assert (torch.cat([uniform.sample(64).rewards for _ in range(50)])[:, 0] > 0).float().mean().item() < 0.05


def test_without_a_rare_reward_or_a_fraction_sampling_is_uniform():
    """An empty pool (no rare task rewarded) and a rewarded_fraction of 0 both sample exactly as
    the uniform replay does."""
    a = ReplayBuffer(5000, OBS, ACT, 3, seed=3, n_step=1)
    b = ReplayBuffer(5000, OBS, ACT, 3, seed=3, n_step=1, rewarded_fraction=0.5)
    for buf in (a, b):
        _sparse_stream(buf, rewarded_at=())
    assert len(b.rewarded_pool()) == 0
    assert torch.equal(a.sample(32).obs, b.sample(32).obs)


def test_the_pool_is_rebuilt_as_transitions_arrive_and_resumes_exactly():
    buf = ReplayBuffer(5000, OBS, ACT, 3, seed=0, n_step=3, rewarded_fraction=0.25)
    _sparse_stream(buf, episodes=3, rewarded_at=())
    assert len(buf.rewarded_pool()) == 0
    _sparse_stream(buf, episodes=5)  # 500 new transitions: not yet due for a rebuild
    assert len(buf.rewarded_pool()) == 0
    _sparse_stream(buf, episodes=5)
    assert len(buf.rewarded_pool()) == 10 * 4
    _sparse_stream(buf, episodes=2)
    other = ReplayBuffer(5000, OBS, ACT, 3, seed=9, n_step=3, rewarded_fraction=0.25)
    other.load_state_dict(buf.state_dict())
    for _ in range(12):  # across the next rebuild
        _sparse_stream(buf, episodes=1)
        _sparse_stream(other, episodes=1)
        x, y = buf.sample(64), other.sample(64)
        assert torch.equal(x.obs, y.obs) and torch.equal(x.rewards, y.rewards)
    assert buf.pool_stats() == other.pool_stats() and buf.pool_stats()["replay_rare_tasks"] == 1


def test_replay_rejects_a_bad_rewarded_fraction():
    with pytest.raises(ValueError, match="rewarded_fraction"):
        ReplayBuffer(10, OBS, ACT, 3, rewarded_fraction=1.0)
    with pytest.raises(ValueError, match="rare_share"):
        ReplayBuffer(10, OBS, ACT, 3, rewarded_fraction=0.5, rare_share=0.0)


def test_replay_rejects_a_bad_n_step():
    with pytest.raises(ValueError, match="n_step"):
        ReplayBuffer(10, OBS, ACT, 3, n_step=0)
    with pytest.raises(ValueError, match="n_step"):
        AgentConfig(n_step=0)


# ---------------------------------------------------------------- targets


def test_n_step_target_discounts_the_bootstrap_by_gamma_to_the_n():
    r = torch.tensor([[1.0, 2.0], [0.5, 0.0]])
    q = torch.tensor([[10.0, 20.0], [30.0, 40.0]])
    mask = torch.tensor([1.0, 0.0])
    y = td_target(r, q, mask, 0.9, steps=torch.tensor([3.0, 2.0]))
    torch.testing.assert_close(y, torch.tensor([[1 + 0.729 * 10, 2 + 0.729 * 20], [0.5, 0.0]]))
    torch.testing.assert_close(td_target(r, q, mask, 0.9, steps=torch.ones(2)), td_target(r, q, mask, 0.9))


def test_clipped_targets_stay_in_the_range_of_the_return():
    assert return_bounds(0.0, 1.0, 0.99) == pytest.approx((0.0, 100.0))
    assert return_bounds(-1.0, 2.0, 0.5) == pytest.approx((-2.0, 4.0))
    y = td_target(torch.ones(3, 2), torch.tensor([[150.0, -5.0]] * 3), torch.ones(3), 0.99, clip=(0.0, 100.0))
    assert y.max().item() == 100.0 and y.min().item() == 0.0


# ---------------------------------------------------------------- the action penalty


def test_action_penalty_is_her_action_l2_and_its_gradient():
    from iu.agent.losses import action_penalty, action_penalty_grad

    mu = torch.randn(8, 3, ACT, generator=torch.Generator().manual_seed(0), requires_grad=True)  # (B, K, A)
    written_out = 0.5 * sum((mu[j, i] ** 2).mean() for j in range(8) for i in range(3)) / 8
    penalty = action_penalty(mu, 8, ACT, 0.5)
    assert penalty.item() == pytest.approx(written_out.item(), rel=1e-6)
    (grad,) = torch.autograd.grad(penalty, mu)
    torch.testing.assert_close(action_penalty_grad(mu.detach(), 8, ACT, 0.5), grad)


@pytest.mark.parametrize("learner", ["fast", "autograd"])
def test_with_a_flat_critic_the_action_penalty_pulls_the_actions_to_zero(learner):
    """A critic that ignores the action gives the actor no gradient: without the penalty its
    actions stay as they are; with it they shrink (the saturated heads come back)."""
    moved = {}
    for l2 in (0.0, 1.0):
        agent = make_learner(_small(action_l2=l2, learner=learner, actor_lr=1e-2, critic_lr=1e-30), OBS, ACT, 3, seed=0)
        with torch.no_grad():
            agent.state.critic.u.zero_()  # Q no longer depends on the action (and the critic stays put)
            agent.state.actor.b4.fill_(2.0)  # every head near the saturated end, +1
        obs = torch.randn(64, OBS, generator=torch.Generator().manual_seed(1))
        before = np.abs(agent.act(obs.numpy(), 0)).mean()
        for step in range(30):
            agent.update(_batch(16, 3, seed=step))
        moved[l2] = before - np.abs(agent.act(obs.numpy(), 0)).mean()
    assert moved[0.0] == pytest.approx(0.0, abs=1e-6) and moved[1.0] > 0.1


@pytest.mark.parametrize("learner", ["fast", "autograd"])
def test_the_preactivation_penalty_brings_back_deeply_saturated_heads(learner):
    """Deep in tanh's flat end (u = 8) the action penalty's gradient, like the critic's, is
    scaled by 1 - mu^2 ~ 5e-7 and moves nothing; the pre-activation penalty's is not, and brings
    the heads back to where the critic's gradient reaches them again."""
    after = {}
    for option in ("action_l2", "preact_l2"):
        agent = make_learner(_small(**{option: 1.0}, learner=learner, actor_lr=1e-2, critic_lr=1e-30), OBS, ACT, 3,
                             seed=0)
        with torch.no_grad():
            agent.state.critic.u.zero_()  # Q no longer depends on the action
            agent.state.actor.w4.zero_()
            agent.state.actor.b4.fill_(8.0)  # every head at u = 8, mu = tanh(8)
        for step in range(100):
            agent.update(_batch(16, 3, seed=step))
        after[option] = agent.state.actor.b4.detach().clone()
    assert after["action_l2"].min().item() > 7.99
    assert after["preact_l2"].max().item() < 7.9


def test_actor_saturation_is_the_share_of_outputs_past_tanh_s_flat_end():
    agent = make_learner(_small(), OBS, ACT, 4, seed=0)
    obs = np.random.default_rng(0).normal(size=(50, OBS)).astype(np.float32)
    assert agent.actor_saturation(obs) == 0.0  # a fresh actor's outputs are near 0
    with torch.no_grad():
        agent.state.actor.w4.zero_()
        agent.state.actor.b4[:1].fill_(-4.0)  # head 0 of 4 saturated in both dimensions
    assert agent.actor_saturation(obs) == 0.25


def test_replay_spread_observations_are_evenly_spaced_and_draw_nothing():
    replay = ReplayBuffer(100, OBS, ACT, 2, seed=0)
    for t in range(10):
        replay.add(np.full(OBS, t), np.zeros(ACT), np.zeros(2), np.zeros(OBS))
    state = replay._rng.bit_generator.state
    assert replay.spread_observations(4)[:, 0].tolist() == [0, 3, 6, 9]
    assert len(replay.spread_observations(50)) == 10 and replay._rng.bit_generator.state == state


def test_preactivations_are_the_actions_before_tanh():
    agent = make_learner(_small(), OBS, ACT, 4, seed=0)
    obs = torch.randn(6, OBS, generator=torch.Generator().manual_seed(2))
    actor = agent.state.actor
    u = actor.preactivations(obs)
    torch.testing.assert_close(torch.tanh(u), actor(obs))
    with torch.no_grad():
        torch.testing.assert_close(actor.saved_preactivations(actor.forward_train(obs)[1]), u)
    masked = make_learner(_masked(), OBS, ACT, 5, seed=0, input_masks=MASKS).state.actor
    act, u = masked.actions_and_preactivations(obs)  # each run of heads on its mask's torso
    torch.testing.assert_close(act, masked(obs))
    torch.testing.assert_close(torch.tanh(u), act)
    torch.testing.assert_close(masked.preactivations(obs), u)


# ---------------------------------------------------------------- the learners agree


@pytest.mark.parametrize("options", [{}, {"n_step": 3, "target_clip": True}, {"critic_form": "additive"},
                                     {"obs_norm": True}, {"action_l2": 1.0}, {"preact_l2": 0.5}])
@pytest.mark.parametrize("K", [1, 5])
def test_fast_autograd_and_reference_learners_agree(options, K):
    """Same init, same batches: the fast path, the autograd learner and the per-head
    reference make the same updates on every option the fast path covers."""
    cfg = _small(tau=0.05, reward_max=2.0, **options)
    fast = Learner(cfg, OBS, ACT, K, seed=3)
    auto = AutogradLearner(dataclasses.replace(cfg, learner="autograd"), OBS, ACT, K, seed=3)
    ref = ReferenceLearner(cfg, fast.state.actor, fast.state.critic)
    assert _max_diff(_params(fast.state.actor, fast.state.critic), _params(auto.state.actor, auto.state.critic)) == 0
    seen = np.random.default_rng(0).normal(3.0, 2.0, size=(50, OBS))
    for learner in (fast, auto):
        learner.observe(seen)
    for step in range(4):
        batch = _batch(16, K, seed=step, steps=options.get("n_step", 1) > 1)
        m_fast, m_auto, m_ref = fast.update(batch), auto.update(batch), ref.update(fast.normalised(batch))
        for m in (m_auto, m_ref):
            assert m["critic_loss"] == pytest.approx(m_fast["critic_loss"], rel=1e-5)
            assert m["actor_loss"] == pytest.approx(m_fast["actor_loss"], rel=1e-5, abs=1e-7)
    for other in (auto.state, ref):
        for a, b in ((fast.state.actor, other.actor), (fast.state.critic, other.critic),
                     (fast.state.target_actor, other.target_actor), (fast.state.target_critic, other.target_critic)):
            assert _max_diff(_params(a), _params(b)) < 1e-5


def _max_diff(a, b):
    return max((x - y).abs().max().item() for x, y in zip(a, b))


def test_target_clip_changes_the_update_only_where_targets_leave_the_range():
    K = 2
    big = _batch(16, K, seed=0)
    big = big._replace(rewards=big.rewards + 200.0)  # every target above 100
    plain, clipped = (Learner(_small(target_clip=c), OBS, ACT, K, seed=0) for c in (False, True))
    assert plain.update(big)["critic_loss"] > clipped.update(big)["critic_loss"]
    small = _batch(16, K, seed=1)
    a, b = (Learner(_small(target_clip=c), OBS, ACT, K, seed=0) for c in (False, True))
    assert a.update(small) == b.update(small)


# ---------------------------------------------------------------- the autograd learner's own options


TD3 = dict(learner="autograd", twin_critics=True, target_noise=0.2, target_noise_clip=0.5, actor_delay=2)


def test_auto_learner_falls_back_to_autograd_only_for_what_the_fast_path_lacks(capsys):
    assert resolve_learner(_small()) == "fast"
    assert resolve_learner(_small(n_step=5, target_clip=True)) == "fast"
    for option in ({"twin_critics": True}, {"target_noise": 0.1}, {"actor_delay": 2}):
        cfg = _small(**option)
        assert resolve_learner(cfg) == "autograd"
        learner = make_learner(cfg, OBS, ACT, 2, announce=True)
        assert isinstance(learner, AutogradLearner)
        assert next(iter(option)) in capsys.readouterr().err
        with pytest.raises(ValueError, match="fast"):
            _small(learner="fast", **option)
    assert type(make_learner(_small(learner="autograd"), OBS, ACT, 2)) is AutogradLearner


def test_twin_critics_regress_on_the_smaller_target():
    """With target noise off and the actor delayed, one update's critics both step towards
    y = r + gamma min(Q'_1, Q'_2): the first critic's loss equals that of a fresh critic
    regressing on that target."""
    K = 3
    learner = AutogradLearner(_small(learner="autograd", twin_critics=True), OBS, ACT, K, seed=0)
    s = learner.state
    batch = _batch(16, K, seed=2)
    with torch.no_grad():
        a2 = s.target_actor(batch.next_obs)
        q1, q2 = s.target_critic(batch.next_obs, a2), learner.target_critic2(batch.next_obs, a2)
        assert not torch.equal(q1, q2)  # two independently initialised critics
        y = td_target(batch.rewards, torch.minimum(q1, q2), 1 - batch.terminal, 0.99)
        expected = (y - s.critic(batch.obs, batch.action)).square().sum(1).mean().item()
    assert learner.update(batch)["critic_loss"] == pytest.approx(expected, rel=1e-6)


def test_actor_delay_updates_the_actor_and_targets_every_d_steps():
    learner = AutogradLearner(_small(learner="autograd", actor_delay=3), OBS, ACT, 2, seed=0)
    s = learner.state
    seen = []
    for step in range(6):
        before = _params(s.actor, s.target_critic)
        m = learner.update(_batch(16, 2, seed=step))
        seen.append(("actor_loss" in m, _max_diff(before, _params(s.actor, s.target_critic)) > 0))
    assert seen == [(True, True), (False, False), (False, False)] * 2


def test_td3_learner_is_deterministic_and_resumes_exactly():
    K = 3
    a = AutogradLearner(_small(**TD3), OBS, ACT, K, seed=5)
    b = AutogradLearner(_small(**TD3), OBS, ACT, K, seed=5)
    for step in range(3):
        assert a.update(_batch(16, K, seed=step)) == b.update(_batch(16, K, seed=step))
    state = copy.deepcopy(a.state_dict())
    c = AutogradLearner(_small(**TD3), OBS, ACT, K, seed=99)
    c.load_state_dict(state)
    for step in range(3, 6):
        assert a.update(_batch(16, K, seed=step)) == c.update(_batch(16, K, seed=step))
    assert _max_diff(_params(a.critic2, a.state.actor), _params(c.critic2, c.state.actor)) == 0
    with pytest.raises(ValueError, match="second critic"):
        c.load_state_dict(Learner(_small(), OBS, ACT, K).state_dict())


# ---------------------------------------------------------------- observation normalisation


def test_normaliser_uses_the_running_mean_and_std_and_clips():
    from iu.agent.normaliser import ObservationNormaliser

    norm = ObservationNormaliser(3, clip=5.0)
    x = np.array([[1.0, 1.0, 1.0]])
    np.testing.assert_array_equal(norm(x), x)  # the identity before any observation
    data = np.random.default_rng(1).normal([0.0, 5.0, -2.0], [1.0, 0.1, 3.0], size=(500, 3))
    for row in data[:200]:
        norm.observe(row)
    norm.observe(data[200:])
    np.testing.assert_allclose(norm.mean, data.mean(0), rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(norm.std(), data.std(0), rtol=1e-10)
    z = norm(data)
    np.testing.assert_allclose(z.mean(0), 0.0, atol=1e-4)
    np.testing.assert_allclose(z.std(0), 1.0, rtol=1e-3)
    torch.testing.assert_close(norm(torch.from_numpy(data).float()), torch.from_numpy(z))
    assert norm(np.full((1, 3), 1e6)).max() == 5.0


def test_learner_acts_on_normalised_observations_and_keeps_the_statistics():
    learner = make_learner(_small(obs_norm=True), OBS, ACT, 2, seed=0)
    plain = make_learner(_small(), OBS, ACT, 2, seed=0)
    obs = np.random.default_rng(2).normal(10.0, 3.0, size=(40, OBS)).astype(np.float32)
    np.testing.assert_array_equal(learner.act(obs[:1], 0), plain.act(obs[:1], 0))  # no statistics yet
    learner.observe(obs)
    z = learner.obs_norm(obs)
    np.testing.assert_allclose(learner.act(obs[:1], 1), plain.act(z[:1], 1), rtol=1e-5)
    np.testing.assert_allclose(learner.act(obs, 1), plain.act(z, 1), rtol=1e-5)
    other = make_learner(_small(obs_norm=True), OBS, ACT, 2, seed=5)
    other.load_state_dict(copy.deepcopy(learner.state_dict()))
    np.testing.assert_array_equal(other.act(obs, 0), learner.act(obs, 0))
    with pytest.raises(ValueError, match="observation statistics"):
        other.load_state_dict(plain.state_dict())


# ---------------------------------------------------------------- exploration


def test_ou_exploration_without_epsilon_is_the_ou_process_alone():
    ou = OrnsteinUhlenbeck(2, rng=np.random.default_rng([3, 7]))
    explore = make_exploration(_small(), 2, seed=3)
    greedy = np.array([0.3, -0.2], dtype=np.float32)
    for _ in range(50):
        expected = np.clip(greedy + ou.sample(), -1, 1).astype(np.float32)
        assert np.array_equal(explore(greedy), expected)


def test_gaussian_and_epsilon_exploration():
    explore = make_exploration(_small(exploration="gaussian", gaussian_sigma=0.1), 2, seed=0)
    steps = np.array([explore(np.zeros(2, np.float32)) for _ in range(4000)])
    assert abs(steps.std() - 0.1) < 0.01 and abs(np.corrcoef(steps[:-1, 0], steps[1:, 0])[0, 1]) < 0.05
    explore = Exploration(Gaussian(2, 0.0), epsilon=0.25, rng=np.random.default_rng(1))
    steps = np.array([explore(np.full(2, 0.5, np.float32)) for _ in range(4000)])
    random = (steps != 0.5).any(axis=1)
    assert abs(random.mean() - 0.25) < 0.03
    assert steps[random].min() < -0.9 and steps[random].max() > 0.9  # uniform over [-1, 1]


def test_exploration_state_round_trips_and_reads_an_ou_only_state():
    a = make_exploration(_small(epsilon=0.3), 2, seed=0)
    for _ in range(5):
        a(np.zeros(2, np.float32))
    b = make_exploration(_small(epsilon=0.3), 2, seed=1)
    b.load_state_dict(copy.deepcopy(a.state_dict()))
    assert all(np.array_equal(a(np.zeros(2, np.float32)), b(np.zeros(2, np.float32))) for _ in range(20))
    ou = OrnsteinUhlenbeck(2, rng=np.random.default_rng(4))
    ou.sample()
    c = make_exploration(_small(), 2, seed=0)
    c.load_state_dict(ou.state_dict())  # a checkpoint written before Exploration existed
    assert np.array_equal(c.noise.x, ou.x)


@pytest.mark.parametrize("field,value", [("exploration", "levy"), ("epsilon", 1.5), ("gaussian_sigma", -1.0),
                                         ("learner", "jax"), ("target_noise", -0.1), ("actor_delay", 0),
                                         ("reward_min", 2.0), ("target_clip", "yes"),
                                         ("rewarded_fraction", 1.0), ("rare_share", 0.0), ("action_l2", -1.0),
                                         ("preact_l2", -1.0)])
def test_bad_options_name_the_field(field, value):
    with pytest.raises(ValueError, match=field):
        _small(**{field: value})


# ---------------------------------------------------------------- per-head input masks (head_inputs "task")


MASKS = torch.tensor([[1, 1, 0, 0, 0, 0], [1, 1, 1, 1, 0, 0], [0, 0, 1, 1, 0, 0], [1, 1, 0, 0, 0, 0],
                      [1, 1, 1, 1, 1, 1]], dtype=torch.float32)  # 5 heads, 4 distinct masks, OBS = 6


def _masked(**kw) -> AgentConfig:
    return _small(head_inputs="task", **kw)


@pytest.mark.parametrize("options", [{}, {"critic_form": "additive"}, {"n_step": 3, "target_clip": True},
                                     {"preact_l2": 0.5}])
def test_masked_learner_makes_the_per_head_reference_update(options):
    """Head i's networks compute everything from obs * mask_i: the autograd learner's update
    equals the per-head reference's (each head's torso run on its own masked input)."""
    cfg = _masked(tau=0.05, reward_max=2.0, **options)
    learner = make_learner(cfg, OBS, ACT, 5, seed=3, input_masks=MASKS)
    assert isinstance(learner, AutogradLearner)
    ref = ReferenceLearner(cfg, learner.state.actor, learner.state.critic)
    for step in range(4):
        batch = _batch(16, 5, seed=step, steps=options.get("n_step", 1) > 1)
        m, m_ref = learner.update(batch), ref.update(batch)
        assert m["critic_loss"] == pytest.approx(m_ref["critic_loss"], rel=1e-5)
        assert m["actor_loss"] == pytest.approx(m_ref["actor_loss"], rel=1e-5, abs=1e-7)
    s = learner.state
    for a, b in ((s.actor, ref.actor), (s.critic, ref.critic), (s.target_actor, ref.target_actor),
                 (s.target_critic, ref.target_critic)):
        assert _max_diff(_params(a), _params(b)) < 1e-5


def test_a_masked_head_ignores_the_columns_its_mask_drops_in_every_path():
    from iu.agent.reference import actor_forward, actor_preactivations, critic_forward

    learner = make_learner(_masked(**TD3), OBS, ACT, 5, seed=1, input_masks=MASKS)
    s = learner.state
    g = torch.Generator().manual_seed(0)
    obs = torch.randn(7, OBS, generator=g)
    moved = obs.clone()
    moved[:, 4:] += 3.0  # columns that only head 4 reads
    with torch.no_grad():
        for x in (obs, moved):
            torch.testing.assert_close(s.actor(x), actor_forward(s.actor, x))
            a = torch.rand(7, 5, ACT, generator=g) * 2 - 1
            torch.testing.assert_close(s.critic(x, a), critic_forward(s.critic, x, a))
            torch.testing.assert_close(s.critic(x, a[:, 0]), critic_forward(s.critic, x, a[:, 0]))
        a_obs, a_moved = s.actor(obs), s.actor(moved)
        assert torch.equal(a_obs[:, :4], a_moved[:, :4]) and not torch.allclose(a_obs[:, 4], a_moved[:, 4])
        for critic in (s.critic, learner.critic2, s.target_critic, learner.target_critic2):
            q_obs, q_moved = critic(obs, a_obs), critic(moved, a_obs)
            assert torch.equal(q_obs[:, :4], q_moved[:, :4]) and not torch.allclose(q_obs[:, 4], q_moved[:, 4])
        u_obs, u_moved = s.actor.preactivations(obs), s.actor.preactivations(moved)
        torch.testing.assert_close(u_obs, actor_preactivations(s.actor, obs))
        assert torch.equal(u_obs[:, :4], u_moved[:, :4]) and not torch.allclose(u_obs[:, 4], u_moved[:, 4])
    q, q_moved = learner.q_values(obs.numpy()), learner.q_values(moved.numpy())
    np.testing.assert_array_equal(q[:, :4], q_moved[:, :4])
    # Acting: one row (the NumPy path), one head for many rows, mixed heads; each the head's column.
    x = obs.numpy()
    want = actor_forward(s.actor, obs).detach().numpy()
    for h in range(5):
        np.testing.assert_allclose(learner.act(x[:1], h), want[:1, h], atol=1e-6)
        np.testing.assert_allclose(learner.act(x, h), want[:, h], atol=1e-6)
    heads = np.array([0, 4, 2, 2, 1, 3, 4])
    np.testing.assert_allclose(learner.act(x, heads), want[np.arange(7), heads], atol=1e-6)


def test_masks_are_required_checked_and_kept_in_checkpoints():
    with pytest.raises(ValueError, match="input_masks"):
        make_learner(_masked(), OBS, ACT, 5)
    with pytest.raises(ValueError, match="input_masks"):
        make_learner(_small(), OBS, ACT, 5, input_masks=MASKS)
    with pytest.raises(ValueError, match=r"\(5, 6\)"):
        make_learner(_masked(), OBS, ACT, 5, input_masks=MASKS[:, :4])
    with pytest.raises(ValueError, match="0 and 1"):
        make_learner(_masked(), OBS, ACT, 5, input_masks=MASKS * 2)
    with pytest.raises(ValueError, match="fast"):
        _masked(learner="fast")
    assert resolve_learner(_masked()) == "autograd"
    a = make_learner(_masked(), OBS, ACT, 5, seed=0, input_masks=MASKS)
    a.update(_batch(16, 5))
    b = make_learner(_masked(), OBS, ACT, 5, seed=9, input_masks=MASKS)
    b.load_state_dict(copy.deepcopy(a.state_dict()))
    x = np.random.default_rng(0).normal(size=(4, OBS)).astype(np.float32)
    np.testing.assert_array_equal(a.act(x, np.arange(4)), b.act(x, np.arange(4)))
    other = MASKS.clone()
    other[0, 2] = 1
    for wrong in (make_learner(_masked(), OBS, ACT, 5, input_masks=other), make_learner(_small(), OBS, ACT, 5)):
        with pytest.raises(ValueError, match="masks"):
            wrong.load_state_dict(a.state_dict())
    with pytest.raises(ValueError, match="masks"):  # an unmasked learner's state into a masked one
        a.load_state_dict(make_learner(_small(), OBS, ACT, 5).state_dict())
    # The first masked runs' checkpoints kept the masks in each network's state: they load too.
    old = copy.deepcopy(a.state_dict())
    masks = old.pop("input_masks")
    for name in ("actor", "critic", "target_actor", "target_critic"):
        old[name]["input_masks"] = masks
    c = make_learner(_masked(), OBS, ACT, 5, seed=9, input_masks=MASKS)
    c.load_state_dict(old)
    np.testing.assert_array_equal(a.act(x, np.arange(4)), c.act(x, np.arange(4)))
    given = MASKS.clone()
    d = make_learner(_masked(), OBS, ACT, 5, input_masks=given)
    given[0, 0] = 0  # the caller's array is not the learner's
    assert d.state.actor.input_masks[0, 0] == 1 and d.state.critic.input_masks[0, 0] == 1


# ---------------------------------------------------------------- the intentional head's weight


def test_weighted_losses_are_the_weighted_sums_over_heads():
    from iu.agent.losses import actor_loss, td_loss, weighted_actor_loss

    g = torch.Generator().manual_seed(0)
    q, y, w = torch.randn(5, 3, generator=g), torch.randn(5, 3, generator=g), torch.tensor([1.0, 4.0, 1.0])
    torch.testing.assert_close(td_loss(q, y, w), ((y - q) ** 2 * w).sum() / 5)
    torch.testing.assert_close(td_loss(q, y, torch.ones(3)), td_loss(q, y))
    torch.testing.assert_close(weighted_actor_loss(q, w), -(q * w).sum() / 5)
    torch.testing.assert_close(weighted_actor_loss(q, torch.ones(3)), actor_loss(q))


def test_the_intentional_weight_moves_the_shared_layers_and_leaves_the_other_heads_own_layers_alone():
    """One update from the same start and batch: the other heads' own critic layers get the
    same gradient and so the same Adam step; the intentional head's own layers a gradient W
    times larger, the same step but for Adam's epsilon; the shared trunk another step."""
    states = {}
    for weight in (1.0, 5.0):
        cfg = _small(learner="autograd", intentional_weight=weight, critic_l2=0.0)  # (L2 would not scale)
        learner = make_learner(cfg, OBS, ACT, 3, seed=4, intentional=1)
        assert isinstance(learner, AutogradLearner)
        learner.update(_batch(16, 3, seed=2))
        states[weight] = {k: v.detach().clone() for k, v in learner.state.critic.named_parameters()}
    one, five = states[1.0], states[5.0]
    for name in ("u", "c", "v", "d"):
        for head in (0, 2):
            assert torch.equal(one[name][head], five[name][head]), name
        torch.testing.assert_close(one[name][1], five[name][1], rtol=1e-3, atol=1e-7)
    assert not torch.equal(one["w2"], five["w2"])


def test_the_intentional_weight_is_checked():
    with pytest.raises(ValueError, match="intentional_weight"):
        _small(intentional_weight=0.0)
    with pytest.raises(ValueError, match="behaviour_cloning"):
        _small(intentional_weight=2.0, behaviour_cloning=2.5)
    with pytest.raises(ValueError, match="intentional head"):
        make_learner(_small(learner="autograd", intentional_weight=2.0), OBS, ACT, 3, seed=0)
    assert _small(intentional_weight=2.0).fast_path_gaps() == ["intentional_weight"]
