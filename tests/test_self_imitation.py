"""Self-imitation (`AgentConfig.self_imitation`): the replay's episode returns, the loss, and the
autograd learner's update against the per-head reference."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from iu.agent import AutogradLearner, Batch, ReplayBuffer, agent_config, make_learner
from iu.agent.losses import imitation_loss, return_baseline
from iu.agent.reference import ReferenceLearner

OBS, ACT = 6, 2
GAMMA = 0.5

pytestmark = pytest.mark.usefixtures("one_thread")


def _returns_by_hand(rewards: list[float], gamma: float = GAMMA) -> list[float]:
    out, g = [], 0.0
    for r in reversed(rewards):
        g = r + gamma * g
        out.append(g)
    return out[::-1]


def _store(buf: ReplayBuffer, rewards: list[float], last: list[bool], start: int = 0) -> None:
    for t, (r, end) in enumerate(zip(rewards, last)):
        buf.add(np.full(OBS, start + t), np.zeros(ACT), [r, 2 * r], np.zeros(OBS), last=end)


def _stored_returns(buf: ReplayBuffer) -> dict[int, np.ndarray]:
    """{transition t (its obs): its returns (K,)} over the stored rows."""
    return {int(buf._data[i, 0]): buf._returns[i].copy() for i in range(len(buf))}


def test_each_transition_holds_its_discounted_return_to_its_episode_s_end():
    buf = ReplayBuffer(100, OBS, ACT, 2, gamma=GAMMA, returns=True)
    rewards = [1.0, 0.0, 2.0, 4.0, 1.0, 3.0, 5.0]
    _store(buf, rewards, [False, False, True, False, True, False, False])  # episodes 3, 2 and an unfinished 2
    got = _stored_returns(buf)
    expected = _returns_by_hand(rewards[:3]) + _returns_by_hand(rewards[3:5])
    for t, g in enumerate(expected):
        np.testing.assert_allclose(got[t], [g, 2 * g], rtol=1e-6)
    assert np.isnan(got[5]).all() and np.isnan(got[6]).all()  # the unfinished episode: never imitated
    buf.add(np.full(OBS, 7), np.zeros(ACT), [1.0, 2.0], np.zeros(OBS), terminal=True)  # ends it
    got = _stored_returns(buf)
    for t, g in zip((5, 6, 7), _returns_by_hand([3.0, 5.0, 1.0])):
        np.testing.assert_allclose(got[t], [g, 2 * g], rtol=1e-6)


def test_returns_across_the_ring_s_wrap_and_after_overwriting():
    buf = ReplayBuffer(5, OBS, ACT, 2, gamma=GAMMA, returns=True)
    rewards = [1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0]
    _store(buf, rewards, [False, True, False, False, False, False, True, False])
    got = _stored_returns(buf)  # rows hold t = 3..7: episode t = 2..6 (its t = 2 overwritten), then 7
    assert sorted(got) == [3, 4, 5, 6, 7]
    for t, g in zip(range(2, 7), _returns_by_hand(rewards[2:7])):
        if t >= 3:
            np.testing.assert_allclose(got[t], [g, 2 * g], rtol=1e-6)
    assert np.isnan(got[7]).all()


def test_an_episode_longer_than_the_ring_fills_the_rows_that_survive():
    buf = ReplayBuffer(4, OBS, ACT, 2, gamma=GAMMA, returns=True)
    rewards = [1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0]
    _store(buf, rewards, [False] * 6 + [True])  # one 7-step episode into 4 rows: t = 3..6 survive
    got = _stored_returns(buf)
    assert sorted(got) == [3, 4, 5, 6]
    for t, g in enumerate(_returns_by_hand(rewards)):
        if t >= 3:
            np.testing.assert_allclose(got[t], [g, 2 * g], rtol=1e-6)


def test_add_batch_and_a_reloaded_state_give_the_returns_that_add_gives():
    rng = np.random.default_rng(0)
    n = 57
    rewards = rng.random((n, 2)).astype(np.float32)
    last = rng.random(n) < 0.15
    obs = np.arange(n, dtype=np.float32)[:, None].repeat(OBS, 1)
    one = ReplayBuffer(40, OBS, ACT, 2, gamma=0.9, returns=True)
    for i in range(n):
        one.add(obs[i], np.zeros(ACT), rewards[i], obs[i], last=bool(last[i]))
    batched = ReplayBuffer(40, OBS, ACT, 2, gamma=0.9, returns=True)
    for lo, hi in ((0, 9), (9, 30), (30, 31), (31, n)):  # episodes that span batches
        batched.add_batch(obs[lo:hi], np.zeros((hi - lo, ACT)), rewards[lo:hi], obs[lo:hi],
                          np.zeros(hi - lo), last[lo:hi])
    reloaded = ReplayBuffer(40, OBS, ACT, 2, gamma=0.9, returns=True)
    reloaded.load_state_dict(one.state_dict())  # checkpoints do not hold returns: recomputed
    for other in (batched, reloaded):
        np.testing.assert_array_equal(other._returns, one._returns)  # NaNs in the same places
        assert other._episode_rows == one._episode_rows
    for buf in (one, reloaded):  # and the next episode's end fills the same rows
        buf.add(obs[0], np.zeros(ACT), [1.0, 1.0], obs[0], last=True)
    np.testing.assert_array_equal(reloaded._returns, one._returns)


@pytest.mark.parametrize("n_step", [1, 3])
def test_sampled_batches_carry_the_returns_of_their_transitions(n_step):
    buf = ReplayBuffer(50, OBS, ACT, 2, gamma=GAMMA, n_step=n_step, returns=True)
    rewards = [float(t % 4) for t in range(30)]
    _store(buf, rewards, [t % 10 == 9 for t in range(30)])
    batch = buf.sample(64)
    by_t = _stored_returns(buf)
    for o, g in zip(batch.obs[:, 0].tolist(), batch.returns.numpy()):
        np.testing.assert_array_equal(g, by_t[int(o)])
    plain = ReplayBuffer(50, OBS, ACT, 2, n_step=n_step)
    _store(plain, rewards, [t % 10 == 9 for t in range(30)])
    assert plain.sample(4).returns is None  # kept only when asked for


def test_the_loss_weights_the_distance_to_the_replayed_action_by_the_return_s_excess():
    actions = torch.tensor([[[0.5, 0.5], [0.0, 0.0]], [[1.0, -1.0], [0.2, 0.2]]])  # (B=2, K=2, A=2)
    behaviour = torch.tensor([[0.0, 0.5], [1.0, 0.0]])
    returns = torch.tensor([[3.0, 10.0], [float("nan"), 1.0]])
    q = torch.tensor([[1.0, 12.0], [0.0, 0.5]])
    # (j, i) = (0, 0): excess 2, distance (0.25 + 0) / 2; (0, 1): G < Q; (1, 0): unfinished (NaN);
    # (1, 1): excess 0.5, distance (0.64 + 0.04) / 2.
    expected = 3.0 * (2.0 * 0.125 + 0.5 * 0.34) / 2
    loss = imitation_loss(actions, behaviour, returns, q, weight=3.0)
    assert loss.item() == pytest.approx(expected, rel=1e-6)
    q.requires_grad_(True)
    actions.requires_grad_(True)
    imitation_loss(actions, behaviour, returns, q, weight=3.0).backward()
    assert q.grad is None  # the weights are not trained
    # d/d mu_0(s_0) = 3 * 2 * 2 (mu - a) / (2 * 2): only where imitated
    torch.testing.assert_close(actions.grad[0, 0], torch.tensor([1.5, 0.0]))
    assert (actions.grad[0, 1] == 0).all() and (actions.grad[1, 0] == 0).all()


def _batch_with_returns(B, K, seed):
    g = torch.Generator().manual_seed(seed)
    returns = torch.rand(B, K, generator=g) * 40
    returns[::7] = float("nan")
    return Batch(torch.randn(B, OBS, generator=g), torch.rand(B, ACT, generator=g) * 2 - 1,
                 torch.rand(B, K, generator=g) * 3, torch.randn(B, OBS, generator=g), torch.zeros(B),
                 returns=returns)


def test_the_mean_baseline_is_each_head_s_mean_over_its_finished_rows():
    returns = torch.tensor([[3.0, 10.0], [float("nan"), 1.0], [5.0, float("nan")]])
    torch.testing.assert_close(return_baseline(returns), torch.tensor([[4.0, 5.5]]))
    assert torch.isnan(return_baseline(torch.full((3, 1), float("nan")))).all()  # nothing finished
    # The loss with it: (j, i) = (0, 1) beats the mean 5.5 by 4.5, (2, 0) the mean 4 by 1.
    actions = torch.zeros(3, 2, 2)
    behaviour = torch.tensor([[1.0, 1.0], [1.0, 1.0], [0.0, 2.0]])
    loss = imitation_loss(actions, behaviour, returns, return_baseline(returns).expand(3, 2), weight=1.0)
    assert loss.item() == pytest.approx((4.5 * 1.0 + 1.0 * 2.0) / 3, rel=1e-6)


@pytest.mark.parametrize("baseline", ["critic", "mean"])
@pytest.mark.parametrize("masked", [False, True])
def test_the_autograd_learner_makes_the_per_head_reference_update(masked, baseline):
    masks = torch.tensor([[1, 1, 0, 0, 0, 0], [1, 1, 1, 1, 0, 0], [1, 1, 1, 1, 1, 1]], dtype=torch.float32)
    cfg = agent_config("paper", actor_hidden=32, critic_hidden=48, batch_size=16, replay_size=1000, tau=0.05,
                       self_imitation=2.0, self_imitation_baseline=baseline, head_inputs="task" if masked else "all")
    learner = make_learner(cfg, OBS, ACT, 3, seed=3, input_masks=masks if masked else None)
    assert isinstance(learner, AutogradLearner)
    ref = ReferenceLearner(cfg, learner.state.actor, learner.state.critic)
    for step in range(4):
        batch = _batch_with_returns(16, 3, seed=step)
        m, m_ref = learner.update(batch), ref.update(batch)
        assert m["actor_loss"] == pytest.approx(m_ref["actor_loss"], rel=1e-5)
        assert 0 < m["imitated_share"] < 1
    for a, b in ((learner.state.actor, ref.actor), (learner.state.critic, ref.critic)):
        assert max((x - y).abs().max().item() for x, y in zip(a.parameters(), b.parameters())) < 1e-5


def test_a_head_moves_towards_the_replayed_action_only_where_the_return_beats_its_critic():
    """With a critic that ignores the action, the actor moves by self-imitation alone: towards
    a replayed action whose return exceeds Q, and not at all where the return falls short."""
    moved = {}
    for name, ret in (("better", 50.0), ("worse", 0.0)):
        cfg = agent_config("paper", actor_hidden=32, critic_hidden=48, batch_size=16, replay_size=1000,
                           actor_lr=1e-2, critic_lr=1e-30, self_imitation=1.0)
        learner = make_learner(cfg, OBS, ACT, 1, seed=0)
        with torch.no_grad():
            learner.state.critic.u.zero_()  # Q no longer depends on the action
            learner.state.critic.d.fill_(10.0)  # Q ~ 10: below the return 50, above 0
        obs = torch.randn(16, OBS, generator=torch.Generator().manual_seed(5))
        before = learner.state.actor(obs)[:, 0].detach()
        for _ in range(50):
            learner.update(Batch(obs, torch.full((16, ACT), 0.7), torch.zeros(16, 1), obs, torch.zeros(16),
                                 returns=torch.full((16, 1), ret)))
        after = learner.state.actor(obs)[:, 0].detach()
        moved[name] = ((before - 0.7).abs().mean() - (after - 0.7).abs().mean()).item()
    assert moved["better"] > 0.3
    assert moved["worse"] == pytest.approx(0.0, abs=1e-6)


def test_the_mean_baseline_imitates_where_the_return_beats_the_batch_s_mean_whatever_the_critic_says():
    """A critic that overvalues its head (Q ~ 100, above every return) stops the critic baseline
    from imitating anything; the mean baseline imitates the rows above the batch's mean return."""
    obs = torch.randn(16, OBS, generator=torch.Generator().manual_seed(5))
    returns = torch.where(torch.arange(16) < 4, 60.0, 0.0).unsqueeze(1)  # mean 15
    moved = {}
    for baseline in ("critic", "mean"):
        cfg = agent_config("paper", actor_hidden=32, critic_hidden=48, batch_size=16, replay_size=1000,
                           actor_lr=1e-2, critic_lr=1e-30, self_imitation=1.0, self_imitation_baseline=baseline)
        learner = make_learner(cfg, OBS, ACT, 1, seed=0)
        with torch.no_grad():
            learner.state.critic.u.zero_()
            learner.state.critic.d.fill_(100.0)
        before = learner.state.actor(obs)[:4, 0].detach()
        for _ in range(50):
            m = learner.update(Batch(obs, torch.full((16, ACT), 0.7), torch.zeros(16, 1), obs, torch.zeros(16),
                                     returns=returns))
        after = learner.state.actor(obs)[:4, 0].detach()
        moved[baseline] = ((before - 0.7).abs().mean() - (after - 0.7).abs().mean()).item()
        assert m["imitated_share"] == pytest.approx(0.0 if baseline == "critic" else 0.25)
    assert moved["critic"] == pytest.approx(0.0, abs=1e-6)
    assert moved["mean"] > 0.3


def test_self_imitation_needs_the_autograd_learner_and_batches_with_returns():
    with pytest.raises(ValueError, match="self_imitation_baseline"):
        agent_config("default", self_imitation=1.0, self_imitation_baseline="median")
    with pytest.raises(ValueError, match="needs self_imitation > 0"):  # a baseline for a loss that is off
        agent_config("default", self_imitation_baseline="mean")
    with pytest.raises(ValueError, match="self_imitation"):
        agent_config("default", self_imitation=1.0, learner="fast")
    with pytest.raises(ValueError, match="self_imitation"):
        agent_config("default", self_imitation=-1.0)
    cfg = agent_config("paper", actor_hidden=32, critic_hidden=48, batch_size=16, self_imitation=1.0)
    learner = make_learner(cfg, OBS, ACT, 2, seed=0)
    assert learner.kind == "autograd"
    batch = _batch_with_returns(16, 2, seed=0)
    with pytest.raises(ValueError, match="returns"):
        learner.update(batch._replace(returns=None))


def test_a_batch_larger_than_the_ring_keeps_the_returns_of_what_survives():
    rewards = np.arange(1, 9, dtype=np.float32)[:, None].repeat(2, 1)
    last = np.array([0, 0, 0, 1, 0, 0, 1, 0], bool)
    buf = ReplayBuffer(5, OBS, ACT, 2, gamma=GAMMA, returns=True)
    buf.add(np.zeros(OBS), np.zeros(ACT), [9.0, 9.0], np.zeros(OBS))  # an unfinished episode, overwritten
    obs = np.arange(8, dtype=np.float32)[:, None].repeat(OBS, 1)
    buf.add_batch(obs, np.zeros((8, ACT)), rewards, obs, np.zeros(8), last)
    got = _stored_returns(buf)  # t = 3..7 survive: the end of an episode (t <= 3), one whole (4-6), one unfinished
    np.testing.assert_allclose(got[3][0], 4.0)
    for t, g in zip((4, 5, 6), _returns_by_hand([5.0, 6.0, 7.0])):
        np.testing.assert_allclose(got[t][0], g, rtol=1e-6)
    assert np.isnan(got[7]).all() and buf._episode_rows == 1


def test_a_batch_that_overwrites_the_start_of_the_episode_it_ends_leaves_the_next_one_unfinished():
    buf = ReplayBuffer(4, 1, 1, 1, gamma=0.5, returns=True)
    for t in range(2):
        buf.add([t], [0.0], [1.0], [t], last=False)
    obs = np.arange(2, 6, dtype=np.float32)[:, None]  # t = 2 ends the episode of t = 0, 1 (both overwritten)
    buf.add_batch(obs, np.zeros((4, 1)), np.ones((4, 1)), obs, np.zeros(4), [True, False, False, False])
    got = {int(buf._data[i, 0]): buf._returns[i, 0] for i in range(4)}
    assert got[2] == 1.0 and all(np.isnan(got[t]) for t in (3, 4, 5))
    assert buf._episode_rows == 3


# ---------------------------------------------------------------- head imitation


@pytest.mark.parametrize("masked", [False, True])
@pytest.mark.parametrize("options", [{"head_imitation": 2.0}, {"head_imitation": 2.0, "self_imitation": 1.0}])
def test_head_imitation_makes_the_per_head_reference_update(masked, options):
    masks = torch.tensor([[1, 1, 0, 0, 0, 0], [1, 1, 1, 1, 0, 0], [1, 1, 1, 1, 1, 1]], dtype=torch.float32)
    cfg = agent_config("paper", actor_hidden=32, critic_hidden=48, batch_size=16, replay_size=1000, tau=0.05,
                       head_inputs="task" if masked else "all", **options)
    learner = make_learner(cfg, OBS, ACT, 3, seed=3, input_masks=masks if masked else None)
    ref = ReferenceLearner(cfg, learner.state.actor, learner.state.critic)
    shares = []
    for step in range(4):
        batch = _batch_with_returns(16, 3, seed=step)
        draws = torch.Generator().set_state(learner.head_gen.get_state())
        other = torch.randint(0, 3, (16,), generator=draws)
        m, m_ref = learner.update(batch), ref.update(batch, other_heads=other)
        assert m["actor_loss"] == pytest.approx(m_ref["actor_loss"], rel=1e-5)
        shares.append(m["head_imitated_share"])
    assert 0 < max(shares) < 1
    for a, b in ((learner.state.actor, ref.actor), (learner.state.critic, ref.critic)):
        assert max((x - y).abs().max().item() for x, y in zip(a.parameters(), b.parameters())) < 1e-5


def test_a_head_moves_towards_another_head_s_action_only_where_its_critic_prefers_it():
    """Every critic rises with the first action coordinate alone, and head 1 acts higher than
    head 0 in both: the second coordinate, which no critic's gradient moves, moves in head 0
    towards head 1's only with head imitation; head 1, whose critic values head 0's action less,
    gets the same update of its own layers as without."""
    after, first_step = {}, {}
    for weight in (0.0, 1.0):
        cfg = agent_config("paper", actor_hidden=32, critic_hidden=48, batch_size=16, replay_size=1000,
                           actor_lr=1e-3, critic_lr=1e-30, critic_l2=0.0, head_imitation=weight)
        learner = make_learner(cfg, OBS, ACT, 2, seed=0)
        s = learner.state
        with torch.no_grad():
            s.critic.u.zero_()
            s.critic.u[:, :, 0] = 1.0  # Q_i increasing in a_0 only
            s.critic.v.fill_(0.01)
            s.actor.w4.zero_()
            s.actor.b4[0].fill_(-0.5)
            s.actor.b4[1].fill_(0.5)
        obs = torch.randn(16, OBS, generator=torch.Generator().manual_seed(5))
        before = s.actor(obs).detach()
        for step in range(10):
            if weight and step == 0:  # the draws the first update will make
                draws = torch.Generator().set_state(learner.head_gen.get_state())
            m = learner.update(Batch(obs, torch.zeros(16, ACT), torch.zeros(16, 2), obs, torch.zeros(16)))
            if step == 0:  # head 1's own layers (its shared layers' inputs differ after this)
                first_step[weight] = [p[1].detach().clone() for p in (s.actor.w3, s.actor.b3, s.actor.w4, s.actor.b4)]
                if weight:  # each row pairs one head with the other: head 0 prefers head 1's action, not the reverse
                    drawn_head_1 = (torch.randint(0, 2, (16,), generator=draws) == 1).float().mean().item()
                    assert m["head_imitated_share"] == pytest.approx(drawn_head_1)
        after[weight] = s.actor(obs).detach()
    assert torch.equal(after[0.0][:, 0, 1], before[:, 0, 1])  # the critics do not move a_1
    assert (after[1.0][:, 0, 1] - before[:, 0, 1]).min() > 0.02  # head imitation pulls it up to head 1's
    assert (after[1.0][:, 0, 1] < before[:, 1, 1]).all()
    assert all(torch.equal(a, b) for a, b in zip(first_step[0.0], first_step[1.0]))


def test_head_imitation_s_draws_come_back_from_a_checkpoint():
    cfg = agent_config("paper", actor_hidden=32, critic_hidden=48, batch_size=16, replay_size=1000, head_imitation=1.0)
    a = make_learner(cfg, OBS, ACT, 3, seed=0)
    for step in range(3):
        a.update(_batch_with_returns(16, 3, seed=step))
    b = make_learner(cfg, OBS, ACT, 3, seed=1)
    b.load_state_dict(a.state_dict())
    assert torch.equal(a.head_gen.get_state(), b.head_gen.get_state())
    with pytest.raises(ValueError, match="head_imitation"):
        agent_config("default", head_imitation=1.0, learner="fast")
