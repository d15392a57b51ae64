"""iu.agent: networks (batched heads vs a per-head reference), losses (eq. 2-4), learner."""

import copy
import dataclasses
import io

import numpy as np
import pytest
import torch

from iu.agent import AgentConfig, Batch, Learner, actor_loss, agent_config, critic_loss, make_learner
from iu.agent import kernels
from iu.agent.learner import AdamStepper
from iu.agent.networks import Actor, Critic
from iu.agent.reference import ReferenceLearner, actor_forward, critic_forward

OBS, ACT = 8, 2
FORMS = ("preactivation", "additive")


pytestmark = pytest.mark.usefixtures("one_thread")


def _gen(seed=0):
    return torch.Generator().manual_seed(seed)


def _batch(B, K, seed=1, terminal_every=0, obs_dim=OBS):
    g = _gen(seed)
    term = torch.zeros(B)
    if terminal_every:
        term[::terminal_every] = 1.0
    return Batch(torch.randn(B, obs_dim, generator=g), torch.rand(B, ACT, generator=g) * 2 - 1,
                 torch.rand(B, K, generator=g), torch.randn(B, obs_dim, generator=g), term)


def _max_diff(a, b):
    return max((x - y).abs().max().item() for x, y in zip(a, b))


# ---------------------------------------------------------------- networks


@pytest.mark.parametrize("K", [1, 18, 43])
@pytest.mark.parametrize("form", FORMS)
def test_shapes(K, form):
    actor = Actor(OBS, ACT, K, 200, generator=_gen())
    critic = Critic(OBS, ACT, K, 400, form, generator=_gen())
    obs = torch.randn(5, OBS)
    a = actor(obs)
    assert a.shape == (5, K, ACT) and a.abs().max() <= 1.0
    assert critic(obs, a).shape == (5, K)
    assert critic(obs, a[:, 0]).shape == (5, K)  # one action broadcast to every head
    assert actor.forward_heads(obs, torch.tensor([0, K - 1, 0, 0, K - 1])).shape == (5, ACT)


def test_init_ranges():
    actor = Actor(OBS, ACT, 3, 200, generator=_gen())
    critic = Critic(OBS, ACT, 3, 400, "preactivation", generator=_gen())
    assert actor.w4.abs().max() <= 3e-3 and critic.v.abs().max() <= 3e-3 and critic.d.abs().max() <= 3e-3
    assert actor.w1.abs().max() <= 1 / np.sqrt(OBS) and actor.w1.abs().max() > 0.5 / np.sqrt(OBS)
    assert actor.w3.abs().max() <= 1 / np.sqrt(200) and actor.w3.abs().max() > 0.9 / np.sqrt(200)
    assert critic.u.abs().max() <= 1 / np.sqrt(402)
    additive = Critic(OBS, ACT, 3, 400, "additive", generator=_gen())
    assert additive.u.abs().max() > 0.5 and additive.u.abs().max() <= 1 / np.sqrt(ACT)


@pytest.mark.parametrize("K", [1, 18, 43])
@pytest.mark.parametrize("form", FORMS)
def test_batched_heads_match_per_head_reference(K, form):
    """Outputs and gradients (wrt every parameter and the inputs) equal a per-head loop."""
    actor = Actor(OBS, ACT, K, 32, generator=_gen())
    critic = Critic(OBS, ACT, K, 48, form, generator=_gen(1))
    obs = torch.randn(6, OBS, generator=_gen(2)).requires_grad_()
    replayed = (torch.rand(6, ACT, generator=_gen(3)) * 2 - 1).requires_grad_()
    w = torch.randn(6, K, generator=_gen(4))

    def outputs(fa, fc):
        a = fa(actor, obs)
        return a, fc(critic, obs, a), fc(critic, obs, replayed)

    fast = outputs(lambda m, x: m(x), lambda m, x, a: m(x, a))
    ref = outputs(actor_forward, critic_forward)
    params = [obs, replayed, *actor.parameters(), *critic.parameters()]
    for f, r in zip(fast, ref):
        torch.testing.assert_close(f, r, rtol=1e-5, atol=1e-6)
    # One scalar through all three outputs, so every parameter gets a gradient.
    def scalar(outs):
        return (outs[0] ** 2).sum() + (outs[1] * w).sum() + (outs[2] * w).sum()
    g_fast = torch.autograd.grad(scalar(fast), params)
    g_ref = torch.autograd.grad(scalar(ref), params)
    for gf, gr in zip(g_fast, g_ref):
        torch.testing.assert_close(gf, gr, rtol=1e-4, atol=1e-6)


@pytest.mark.parametrize("form", FORMS)
def test_head_functions_gradcheck(form):
    """The hand-written backward passes against finite differences (float64)."""
    from iu.agent.networks import _ActorHeads, _CriticHeads

    g = _gen(8)
    K, H, A, B = 3, 5, 2, 4
    r = lambda *shape: torch.randn(*shape, generator=g, dtype=torch.float64).requires_grad_()
    assert torch.autograd.gradcheck(_ActorHeads.apply, (r(B, H), r(K, H, H), r(K, H), r(K, A, H), r(K, A), None))
    for action in (r(B, A), r(B, K, A)):
        args = (r(B, H), action, r(K, H, A), r(K, H), r(K, H), r(K), form == "additive")
        assert torch.autograd.gradcheck(_CriticHeads.apply, args)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])  # the C kernel | the torch path
@pytest.mark.parametrize("K,form", [(1, "preactivation"), (4, "preactivation"), (4, "additive")])
def test_hand_written_backward_matches_autograd(K, form, dtype):
    """`forward_train` / `backward` / `value_and_action_grad` (what the learner uses) give the
    per-head reference's outputs and autograd's gradients wrt every parameter and the action."""
    actor = Actor(OBS, ACT, K, 32, generator=_gen()).to(dtype)
    critic = Critic(OBS, ACT, K, 48, form, generator=_gen(1)).to(dtype)
    obs = torch.randn(6, OBS, generator=_gen(2), dtype=dtype)
    ga = torch.randn(6, K, ACT, generator=_gen(3), dtype=dtype)
    gq = torch.randn(6, K, generator=_gen(4), dtype=dtype)
    tol = dict(rtol=1e-4, atol=1e-6) if dtype == torch.float32 else dict(rtol=1e-10, atol=1e-12)
    with torch.no_grad():
        actions, a_saved = actor.forward_train(obs)
        a_grads = actor.backward(a_saved, ga)
        q, c_saved = critic.forward_train(obs, actions)
        c_grads = critic.backward(c_saved, gq)
        q2, da = critic.value_and_action_grad(obs, actions, gq)
    ref_actions = actor_forward(actor, obs)
    torch.testing.assert_close(actions, ref_actions, **tol)
    want = torch.autograd.grad((ref_actions * ga).sum(), [p for _, p in actor.named_parameters()])
    for (name, _), w in zip(actor.named_parameters(), want):
        torch.testing.assert_close(a_grads[name], w, **tol)
    a = ref_actions.detach().requires_grad_()
    ref_q = critic_forward(critic, obs, a)
    torch.testing.assert_close(q, ref_q, **tol)
    torch.testing.assert_close(q2, ref_q, **tol)
    names = [n for n, _ in critic.named_parameters()]
    want = torch.autograd.grad((ref_q * gq).sum(), [a, *(p for _, p in critic.named_parameters())])
    torch.testing.assert_close(da, want[0], **tol)
    assert set(c_grads) == set(names)
    for name, w in zip(names, want[1:]):
        torch.testing.assert_close(c_grads[name], w, **tol)


@pytest.mark.parametrize("heads", [
    [0, 6, 3, 3, 1, 0, 2, 5, 4],  # every head, uneven groups
    [5],  # one row
    [2, 2, 4, 2],  # some heads
    [1] * 30 + [0, 6],  # one large group: computing all heads is cheaper than padding
    list(range(7)) * 5,  # every head, even groups (evaluation): no gather
])
def test_forward_heads_matches_forward(heads):
    actor = Actor(OBS, ACT, 7, 32, generator=_gen())
    heads = torch.tensor(heads)
    obs = torch.randn(len(heads), OBS, generator=_gen(9))
    torch.testing.assert_close(actor.forward_heads(obs, heads), actor(obs)[torch.arange(len(heads)), heads])


@pytest.mark.parametrize("runs", [[3, 3, 6], [4, 2, 2, 8], [5], [1, 2, 3]])
def test_forward_heads_in_runs_matches_forward(runs):
    """The evaluator's layout: runs of one head (computed one gather per run)."""
    actor = Actor(OBS, ACT, 7, 32, generator=_gen())
    heads = torch.cat([torch.full((r,), (3 * i) % 7) for i, r in enumerate(runs)])
    obs = torch.randn(len(heads), OBS)
    torch.testing.assert_close(actor.forward_heads(obs, heads), actor(obs)[torch.arange(len(heads)), heads])


def test_additive_critic_is_separable():
    """The literal form: dQ/da does not depend on the state; the default form's does."""
    a = torch.tensor([[0.3, -0.5]]).requires_grad_()

    def action_grad(critic, obs):
        return torch.autograd.grad(critic(obs, a).sum(), a)[0]

    s1, s2 = torch.randn(1, OBS, generator=_gen(5)), torch.randn(1, OBS, generator=_gen(6))
    additive = Critic(OBS, ACT, 3, 64, "additive", generator=_gen())
    torch.testing.assert_close(action_grad(additive, s1), action_grad(additive, s2), rtol=1e-6, atol=1e-9)
    pre = Critic(OBS, ACT, 3, 64, "preactivation", generator=_gen())
    assert not torch.allclose(action_grad(pre, s1), action_grad(pre, s2), rtol=1e-3, atol=0)


# ---------------------------------------------------------------- losses


def test_losses_match_equations():
    """eq. 2-3 and eq. 4 by hand on a tiny case (2 transitions, 3 heads, one terminal)."""
    q = np.array([[0.5, -1.0, 2.0], [0.0, 0.25, 1.0]])
    r = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 1.0]])
    q_next = np.array([[2.0, 3.0, -1.0], [4.0, 5.0, 6.0]])
    terminal = np.array([0.0, 1.0])
    gamma = 0.9
    expected = 0.0
    for j in range(2):
        for i in range(3):
            delta = r[j, i] + gamma * (1 - terminal[j]) * q_next[j, i] - q[j, i]  # eq. 2
            expected += delta ** 2 / 2  # summed over heads, mean over the batch
    t = lambda x: torch.tensor(x, dtype=torch.float64)
    got = critic_loss(t(q), t(r), t(q_next), 1 - t(terminal), gamma).item()
    assert got == pytest.approx(expected, rel=1e-12)
    assert actor_loss(t(q)).item() == pytest.approx(-q.sum() / 2, rel=1e-12)


def test_critic_loss_gradient_is_td_error():
    """d loss / d Q_i(s_j, a_j) = -2 delta_j^i / B, and no gradient reaches the target."""
    q = torch.tensor([[0.5, -1.0]], requires_grad=True)
    q_next = torch.tensor([[1.0, 2.0]], requires_grad=True)
    loss = critic_loss(q, torch.tensor([[1.0, 0.0]]), q_next, torch.ones(1), 0.5)
    gq, gn = torch.autograd.grad(loss, [q, q_next], allow_unused=True)
    delta = torch.tensor([[1.0 + 0.5 - 0.5, 0.0 + 1.0 + 1.0]])
    torch.testing.assert_close(gq, -2 * delta)
    assert gn is None or torch.all(gn == 0)


def test_loss_gradients_match_autograd():
    """The losses' hand-written gradients (the learner's) equal autograd's through
    `critic_loss` and `actor_loss`, with a terminal transition in the batch."""
    from iu.agent.losses import actor_loss_grad, td_loss, td_loss_grad, td_target

    g = _gen(6)
    q = torch.randn(5, 3, generator=g, dtype=torch.float64, requires_grad=True)
    r, q_next = torch.rand(5, 3, generator=g, dtype=torch.float64), torch.randn(5, 3, generator=g, dtype=torch.float64)
    mask = torch.tensor([1.0, 0.0, 1.0, 1.0, 1.0], dtype=torch.float64)
    loss = critic_loss(q, r, q_next, mask, 0.9)
    y = td_target(r, q_next, mask, 0.9)
    torch.testing.assert_close(td_loss(q.detach(), y), loss.detach())
    torch.testing.assert_close(td_loss_grad(q.detach(), y), torch.autograd.grad(loss, q)[0])
    loss = actor_loss(q)
    got_grad = actor_loss_grad(5, 3, dtype=torch.float64)
    torch.testing.assert_close(got_grad, torch.autograd.grad(loss, q)[0])


# ---------------------------------------------------------------- learner


def _small_config(**kw):
    """Small networks, float32 unless `precision` is given (the reference learner's arithmetic)."""
    return AgentConfig(actor_hidden=32, critic_hidden=48, **{"precision": "float32", **kw})


@pytest.mark.parametrize("K,form", [(1, "preactivation"), (5, "preactivation"), (5, "additive"), (18, "preactivation")])
@pytest.mark.parametrize("kernel", [True, False])
def test_update_matches_reference_update(K, form, kernel):
    """Same init, same batches: the learner and the per-head-loop, plain-Adam reference agree,
    with the C kernels and on the torch path (as without a compiler: there the critic's
    gradients come from torch ops, one of them a strided view, and Adam is torch's)."""
    cfg = _small_config(critic_form=form, tau=0.05)
    with kernels.use_kernels(kernel):
        learner = Learner(cfg, OBS, ACT, K, seed=3)
    ref = ReferenceLearner(cfg, learner.state.actor, learner.state.critic)
    for step in range(4):
        batch = _batch(16, K, seed=step, terminal_every=5)
        with kernels.use_kernels(kernel):
            m = learner.update(batch)
        mr = ref.update(batch)
        assert m["critic_loss"] == pytest.approx(mr["critic_loss"], rel=1e-5)
        assert m["actor_loss"] == pytest.approx(mr["actor_loss"], rel=1e-5, abs=1e-7)
    s = learner.state
    for net, rnet in ((s.actor, ref.actor), (s.critic, ref.critic),
                      (s.target_actor, ref.target_actor), (s.target_critic, ref.target_critic)):
        assert _max_diff(net.parameters(), rnet.parameters()) < 1e-5
    assert s.num_updates == 4


F32_SUM_TOL = 64 * torch.finfo(torch.float32).eps
"""Relative to a gradient's largest entry: how far two float32 sums of the same few terms, in
different orders (hand-written passes against autograd, AVX2 against AVX-512 kernels), may
differ."""


def test_actor_loss_does_not_touch_critic():
    """After an update the critic's gradients are exactly the critic loss's (eq. 2-3): the actor
    loss (eq. 4), backpropagated after them, added nothing."""
    learner = Learner(_small_config(), OBS, ACT, 3, seed=0)
    s = learner.state
    batch = _batch(8, 3)
    with torch.no_grad():
        next_q = s.target_critic(batch.next_obs, s.target_actor(batch.next_obs))
    critic = copy.deepcopy(s.critic)
    loss = critic_loss(critic(batch.obs, batch.action), batch.rewards, next_q, 1 - batch.terminal, 0.99)
    expected = torch.autograd.grad(loss, list(critic.parameters()))
    learner.update(batch)
    for p, g in zip(s.critic.parameters(), expected):
        # The two paths sum the same float32 products in different orders: each entry may differ
        # by a few units of rounding of the largest gradient, whatever the CPU's instructions.
        torch.testing.assert_close(p.grad, g, rtol=1e-5, atol=F32_SUM_TOL * float(g.abs().max()))
    assert all(p.grad is not None for p in s.actor.parameters())


def test_targets_move_by_tau():
    cfg = _small_config(tau=0.01)
    learner = Learner(cfg, OBS, ACT, 4, seed=0)
    s = learner.state
    before = [p.detach().clone() for p in (*s.target_actor.parameters(), *s.target_critic.parameters())]
    online0 = [p.detach().clone() for p in (*s.actor.parameters(), *s.critic.parameters())]
    assert _max_diff(before, online0) == 0.0  # targets start as copies
    learner.update(_batch(8, 4))
    after = [*s.target_actor.parameters(), *s.target_critic.parameters()]
    online = [*s.actor.parameters(), *s.critic.parameters()]
    for t0, t1, w in zip(before, after, online):
        torch.testing.assert_close(t1, t0 + 0.01 * (w - t0), rtol=0, atol=1e-7)
    assert _max_diff(online, online0) > 0  # the online networks did move


@pytest.mark.parametrize("precision,options", [
    ("float32", {}), ("bfloat16", {}),
    ("float32", dict(learner="autograd", twin_critics=True, target_noise=0.2, actor_delay=2, n_step=1))])
def test_each_head_learns_its_own_reward(precision, options):
    """Only task j is ever rewarded: Q_j rises, every other head stays near zero (the fast
    learner in both precisions, and the autograd learner with TD3's options)."""
    K, j = 4, 2
    cfg = _small_config(critic_l2=0.0, gamma=0.5, precision=precision, **options)
    learner = make_learner(cfg, OBS, ACT, K, seed=0)
    g = _gen(7)
    obs = torch.randn(64, OBS, generator=g)
    rewards = torch.zeros(64, K)
    rewards[:, j] = 1.0
    for _ in range(150):
        idx = torch.randint(0, 64, (32,), generator=g)
        learner.update(Batch(obs[idx], torch.rand(32, ACT, generator=g) * 2 - 1, rewards[idx],
                             obs[idx].roll(1, 0), torch.zeros(32)))
    q = learner.q_values(obs.numpy()).mean(axis=0)
    assert q[j] > 0.8  # true value 1 / (1 - 0.5) = 2
    assert np.abs(np.delete(q, j)).max() < 0.1


def test_act_and_q_values():
    learner = Learner(_small_config(), OBS, ACT, 5, seed=0)
    obs = np.random.default_rng(0).standard_normal((6, OBS)).astype(np.float32)
    with torch.no_grad():
        all_a = learner.state.actor(torch.from_numpy(obs)).numpy()
        q = learner.state.critic(torch.from_numpy(obs), torch.from_numpy(all_a)).numpy()
    np.testing.assert_allclose(learner.act(obs, 3), all_a[:, 3], atol=1e-6)
    heads = np.array([0, 4, 1, 1, 2, 3])
    np.testing.assert_allclose(learner.act(obs, heads), all_a[np.arange(6), heads], atol=1e-6)
    np.testing.assert_allclose(learner.q_values(obs), q, atol=1e-6)
    assert learner.act(obs, 0).shape == (6, ACT) and learner.act(obs, 0).dtype == np.float32
    with pytest.raises(ValueError):
        learner.act(obs, 5)
    with pytest.raises(ValueError):
        learner.act(obs[:, :3], 0)
    with pytest.raises(ValueError):
        learner.act(obs, np.array([0, 1]))


def test_act_on_one_observation_matches_the_actor_as_it_learns():
    """The training loop's call (one observation, one head; NumPy on views of the parameters)
    gives the actor's own actions, and stays current through updates, a load and a copy."""
    learner = Learner(_small_config(), OBS, ACT, 3, seed=0)
    rng = np.random.default_rng(1)
    obs = rng.standard_normal((1, OBS)).astype(np.float32)

    def check(lr):
        with torch.no_grad():
            want = lr.state.actor(torch.from_numpy(obs)).numpy()[0]
        for head in range(3):
            got = lr.act(obs, head)
            assert got.shape == (1, ACT) and got.dtype == np.float32
            np.testing.assert_allclose(got[0], want[head], atol=1e-6)
            np.testing.assert_allclose(got, lr.act(np.repeat(obs, 2, 0), head)[:1], atol=1e-6)

    check(learner)
    batch = _batch(32, 3)
    for _ in range(3):
        learner.update(batch)
    check(learner)
    other = Learner(_small_config(), OBS, ACT, 3, seed=5)
    other.act(obs, 0)  # its views exist before the load
    other.load_state_dict(learner.state_dict())
    check(other)
    twin = copy.deepcopy(learner)
    twin.update(batch)
    check(twin)
    check(learner)
    with pytest.raises(ValueError):
        learner.act(obs, 3)
    with pytest.raises(ValueError):
        learner.act(obs[:, :2], 0)


def test_seeded_init_is_deterministic():
    a, b, c = (Learner(_small_config(), OBS, ACT, 3, seed=s) for s in (0, 0, 1))
    assert _max_diff(a.state.actor.parameters(), b.state.actor.parameters()) == 0.0
    assert _max_diff(a.state.critic.parameters(), b.state.critic.parameters()) == 0.0
    assert _max_diff(a.state.actor.parameters(), c.state.actor.parameters()) > 0
    batch = _batch(8, 3)
    assert a.update(batch) == b.update(batch)


def test_state_dict_round_trip_gives_identical_updates():
    cfg = _small_config()
    a = Learner(cfg, OBS, ACT, 3, seed=0)
    for i in range(3):
        a.update(_batch(8, 3, seed=i))
    buf = io.BytesIO()
    torch.save(a.state_dict(), buf)
    buf.seek(0)
    b = Learner(cfg, OBS, ACT, 3, seed=99)
    b.load_state_dict(torch.load(buf, weights_only=True))  # plain types and tensors only
    assert b.state.num_updates == 3
    for i in range(3, 6):
        assert a.update(_batch(8, 3, seed=i)) == b.update(_batch(8, 3, seed=i))
    for net in ("actor", "critic", "target_actor", "target_critic"):
        assert _max_diff(getattr(a.state, net).parameters(), getattr(b.state, net).parameters()) == 0.0
    with pytest.raises(ValueError):
        Learner(cfg, OBS, ACT, 4, seed=0).load_state_dict(a.state_dict())


def test_update_as_tensors_and_bfloat16():
    learner = Learner(_small_config(precision="bfloat16"), OBS, ACT, 3, seed=0)
    fp32 = Learner(_small_config(), OBS, ACT, 3, seed=0)
    for i in range(5):
        m = learner.update(_batch(16, 3, seed=i), as_tensors=True)
        m32 = fp32.update(_batch(16, 3, seed=i))
    assert set(m) == {"critic_loss", "actor_loss", "q_mean"}
    assert all(isinstance(v, torch.Tensor) and v.dim() == 0 and torch.isfinite(v) for v in m.values())
    for net in ("actor", "critic", "target_actor", "target_critic"):  # float32 master weights
        assert all(p.dtype == torch.float32 for p in getattr(learner.state, net).parameters())
    assert all(s["exp_avg"].dtype == torch.float32 for s in learner.state.actor_opt.state.values())
    # bf16-rounded layer-3 products: close to, not equal to, the float32 learner.
    assert m["critic_loss"].item() == pytest.approx(m32["critic_loss"], rel=0.05)
    assert _max_diff(learner.state.actor.parameters(), fp32.state.actor.parameters()) > 0


def test_bfloat16_shadows_track_the_weights_and_resume():
    """With the C kernels, the bf16 learner keeps bf16 copies of the online and target W3 that
    the updates write; they equal bf16(W3) after every update, after loading a checkpoint, and
    a resumed learner continues exactly as the original."""
    if not kernels.available():
        pytest.skip("no C compiler: the bf16 products convert W3 at each call")
    cfg = _small_config(precision="bfloat16", tau=0.05)
    a = Learner(cfg, OBS, ACT, 3, seed=0)
    s = a.state

    def in_step():
        assert torch.equal(a._w3_shadow, s.actor.w3.detach().to(torch.bfloat16))
        assert torch.equal(a._target_w3_shadow, s.target_actor.w3.detach().to(torch.bfloat16))

    in_step()
    for i in range(4):  # the first update creates Adam's state (torch's step), then the kernel's
        w3, tw3 = s.actor.w3.detach().clone(), s.target_actor.w3.detach().clone()
        a.update(_batch(8, 3, seed=i))
        assert not torch.equal(w3, s.actor.w3) and not torch.equal(tw3, s.target_actor.w3)
        in_step()
    b = Learner(cfg, OBS, ACT, 3, seed=7)
    b.load_state_dict(copy.deepcopy(a.state_dict()))
    assert torch.equal(b._w3_shadow, a._w3_shadow) and torch.equal(b._target_w3_shadow, a._target_w3_shadow)
    for i in range(4, 7):
        assert a.update(_batch(8, 3, seed=i)) == b.update(_batch(8, 3, seed=i))
    for net in ("actor", "critic", "target_actor", "target_critic"):
        assert _max_diff(getattr(a.state, net).parameters(), getattr(b.state, net).parameters()) == 0.0
    in_step()


def test_bfloat16_shadowed_step_matches_the_converting_step():
    """The learner's bf16 path (shadows, the kernel's Adam reading the bf16 gradient) against
    the same networks stepped the plain way (W3 converted at each call, the gradient promoted,
    torch's fused Adam and lerp): the same update within float rounding."""
    if not kernels.available():
        pytest.skip("no C compiler")
    cfg = _small_config(precision="bfloat16", tau=0.05)
    learner = Learner(cfg, OBS, ACT, 3, seed=1)
    plain = copy.deepcopy(learner)
    plain._w3_shadow = plain._target_w3_shadow = None  # as without the kernels
    st = plain.state
    plain._actor_step = AdamStepper(st.actor_opt, st.actor, target=st.target_actor, tau=0.05, kernel=False)
    plain._critic_step = AdamStepper(st.critic_opt, st.critic, target=st.target_critic, tau=0.05, kernel=False)
    for i in range(5):
        m, m_plain = learner.update(_batch(16, 3, seed=i)), plain.update(_batch(16, 3, seed=i))
        assert m == pytest.approx(m_plain, rel=1e-4, abs=1e-6)
    for net in ("actor", "critic", "target_actor", "target_critic"):
        ours, theirs = getattr(learner.state, net).parameters(), getattr(plain.state, net).parameters()
        assert _max_diff(ours, theirs) < 1e-5


def test_bfloat16_actor_heads_match_float32_within_bf16_rounding():
    """The bf16 layer-3 products give the float32 actions and gradients to bf16's precision
    (8 significant bits: relative errors near 2^-8), in float32 tensors."""
    K, B = 5, 32
    actor = Actor(OBS, ACT, K, hidden=64, generator=_gen(0))
    obs = torch.randn(B, OBS, generator=_gen(1))
    g = torch.randn(B, K, ACT, generator=_gen(2))
    grads = {}
    for dtype in (None, torch.bfloat16):
        actor.matmul_dtype = dtype
        actor.zero_grad()
        a = actor(obs)
        (a * g).sum().backward()
        grads[dtype] = (a.detach(), *(p.grad.clone() for p in (actor.w1, actor.w3, actor.b3, actor.w4)))
    for x32, x16 in zip(grads[None], grads[torch.bfloat16]):
        assert x16.dtype == torch.float32
        err = (x16 - x32).abs().max() / x32.abs().max()
        assert 0 < err < 0.03, err  # rounded (not exact), and only by bf16 rounding


# ---------------------------------------------------------------- config


@pytest.mark.parametrize("field,value", [
    ("actor_hidden", 0), ("critic_hidden", -1), ("critic_form", "concat"), ("actor_lr", 0.0),
    ("critic_lr", float("nan")), ("critic_l2", -1e-3), ("gamma", 1.5), ("tau", 0.0), ("tau", 2.0),
    ("batch_size", 0), ("replay_size", 10), ("ou_theta", -0.1), ("ou_sigma", float("inf")),
    ("warmup", -1), ("updates_per_step", 0), ("device", "tpu9"), ("precision", "float16"),
    ("actor_hidden", 2.5), ("batch_size", True),
])
def test_bad_config_raises_value_error_naming_the_field(field, value):
    with pytest.raises(ValueError, match=field if field != "replay_size" else "replay_size"):
        AgentConfig(**{field: value})


@pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has CUDA")
def test_a_device_this_machine_lacks_is_a_clear_error():
    from iu.agent.config import device_problem

    assert device_problem("cpu") is None
    assert "device 'cuda:1' is not available here" in device_problem("cuda:1")
    cfg = AgentConfig(device="cuda")  # a config names a device; using it is checked where it is used
    with pytest.raises(ValueError, match="Learner: device 'cuda' is not available here"):
        Learner(cfg, OBS, ACT, 2)


def test_paper_preset_is_lillicrap():
    c = agent_config("paper")
    assert (c.actor_hidden, c.critic_hidden, c.critic_form) == (200, 400, "preactivation")
    assert (c.actor_lr, c.critic_lr, c.critic_l2, c.gamma, c.tau) == (1e-4, 1e-3, 1e-2, 0.99, 1e-3)
    assert (c.batch_size, c.replay_size, c.ou_theta, c.ou_sigma) == (64, 1_000_000, 0.15, 0.2)
    assert (c.n_step, c.target_clip, c.obs_norm, c.twin_critics, c.target_noise, c.actor_delay) == \
        (1, False, False, False, 0.0, 1)
    assert (c.exploration, c.epsilon) == ("ou", 0.0)
    assert c.precision == "auto" and c.device == "cpu" and c.updates_per_step == 1 and c.preset == "paper"


def test_default_agent_is_the_paper_agent_with_the_study_s_changes():
    """The default agent differs from the paper's in exactly the fields the learning study kept
    (docs/learning.md), and flags given beside a preset override it."""
    default, paper = dataclasses.asdict(AgentConfig()), dataclasses.asdict(agent_config("paper"))
    assert default == dataclasses.asdict(agent_config("default"))
    changed = {k: v for k, v in default.items() if paper[k] != v}
    assert changed == dict(preset="default", actor_lr=1e-3, critic_l2=0.0, tau=5e-3, n_step=5, target_clip=True,
                           obs_norm=True)
    assert agent_config("paper", tau=0.01) == dataclasses.replace(agent_config("paper"), tau=0.01)
    with pytest.raises(ValueError, match="unknown agent 'lillicrap'; choose from default, paper"):
        agent_config("lillicrap")
    with pytest.raises(ValueError, match="AgentConfig.preset must be one of"):
        AgentConfig(preset="mine")


def test_a_stored_agent_without_a_preset_is_the_paper_agent():
    """Run files written before presets existed hold the paper agent's values, some fields not at
    all (those added later, such as n_step): they load as the paper preset."""
    from iu.agent.config import stored_agent_config

    old = {k: v for k, v in dataclasses.asdict(agent_config("paper")).items()
           if k not in ("preset", "n_step", "obs_norm", "target_clip", "learner")}
    assert stored_agent_config(old) == agent_config("paper")
    assert stored_agent_config({"preset": "default", "tau": 0.02}) == AgentConfig(tau=0.02)


def test_auto_precision_is_bfloat16_only_where_it_was_measured_faster(monkeypatch):
    from iu.agent import config as config_module
    from iu.agent.config import AUTO_BFLOAT16_MIN_HEADS, resolve_precision

    assert AUTO_BFLOAT16_MIN_HEADS == 6
    for named in ("float32", "bfloat16"):
        assert resolve_precision(named, 43) == resolve_precision(named, 1, "cuda") == named
    for native in (True, False):
        monkeypatch.setattr(config_module, "native_bf16_matmul", lambda: native)
        assert [resolve_precision("auto", k) for k in (1, 5, 6, 43)] == \
            ["float32", "float32"] + ["bfloat16" if native else "float32"] * 2
        assert resolve_precision("auto", 43, "cuda:0") == "float32"  # not measured on a GPU
        learner = Learner(_small_config(precision="auto"), OBS, ACT, 6)
        assert learner.precision == ("bfloat16" if native else "float32")
        assert learner.state.actor.matmul_dtype == (torch.bfloat16 if native else None)


@pytest.mark.parametrize("kernel", [False, True])
def test_adam_step_equals_torch_adam(kernel):
    """The learner's Adam step with its soft update gives torch.optim.Adam's step followed by
    `lerp_` of the target, with two parameter groups (weight decay on one), over several steps
    and a restored checkpoint, and the same state_dict: exactly on the torch path (one fused
    call per group), within float rounding in the C kernel's single pass."""
    if kernel and not kernels.available():
        pytest.skip("no C compiler")

    def make():
        g = _gen(4)
        net = torch.nn.Linear(3, 70_001 if kernel else 5)  # large enough for two threads' shares
        with torch.no_grad():
            for p in net.parameters():
                p.copy_(torch.randn(p.shape, generator=g))
        target = copy.deepcopy(net)
        opt = torch.optim.Adam([{"params": [net.weight], "weight_decay": 1e-2},
                                {"params": [net.bias], "weight_decay": 0.0}], lr=1e-2, fused=True)
        return net, target, opt

    (na, ta, oa), (nb, tb, ob) = make(), make()
    stepper = AdamStepper(ob, nb, target=tb, tau=0.1, kernel=kernel)
    g = _gen(5)
    for i in range(6):
        if i == 3:  # a checkpoint restored into the optimiser: new state tensors
            ob.load_state_dict(copy.deepcopy(ob.state_dict()))
            stepper.reset()
        grads = {n: torch.randn(p.shape, generator=g) for n, p in na.named_parameters()}
        for n, p in na.named_parameters():
            p.grad = grads[n].clone()
        oa.step()
        with torch.no_grad():
            for t, p in zip(ta.parameters(), na.parameters()):
                t.lerp_(p, 0.1)
        stepper.step({n: gr.clone() for n, gr in grads.items()})
    assert stepper._plan and stepper._plan[0] == ("kernel" if kernel else "torch")  # the fast path
    close = torch.equal if not kernel else (lambda x, y: torch.allclose(x, y, rtol=1e-5, atol=1e-6))
    for p, q in [*zip(na.parameters(), nb.parameters()), *zip(ta.parameters(), tb.parameters())]:
        assert close(p, q)
    sa, sb = oa.state_dict()["state"], ob.state_dict()["state"]
    for i in sa:
        for key in sa[i]:
            assert close(sa[i][key], sb[i][key]), key


def test_fused_adam_takes_strided_gradients():
    """The critic's torch path returns some gradients as strided views (dU); the C optimiser
    step takes them (as torch's fused Adam does): the same update as torch's step."""
    if not kernels.available():
        pytest.skip("no C compiler")
    a = Learner(_small_config(), OBS, ACT, 3, seed=2)
    b = copy.deepcopy(a)
    st = b.state
    tau = a.config.tau
    b._actor_step = AdamStepper(st.actor_opt, st.actor, target=st.target_actor, tau=tau, kernel=False)
    b._critic_step = AdamStepper(st.critic_opt, st.critic, target=st.target_critic, tau=tau, kernel=False)
    for i in range(2):  # Adam's state, then the steppers' plans (made once, here with the kernel)
        assert a.update(_batch(8, 3, seed=i)) == b.update(_batch(8, 3, seed=i))
    with kernels.use_kernels(False):  # the critic's torch path in both
        for i in range(2, 6):
            assert a.update(_batch(8, 3, seed=i)) == pytest.approx(b.update(_batch(8, 3, seed=i)), rel=1e-3)
    assert a._critic_step._plan[0] == "kernel" and b._critic_step._plan[0] == "torch"
    # Adam turns ulp-sized differences in tiny gradients into up to lr-sized steps (lr 1e-3, 1e-4):
    # a misread strided gradient would move whole tensors by ~lr per step.
    for net in ("actor", "critic", "target_actor", "target_critic"):
        assert _max_diff(getattr(a.state, net).parameters(), getattr(b.state, net).parameters()) < 2e-4


def test_adam_stepper_copies_do_not_share_the_kernel_plan():
    """A deep copy of a learner steps its own tensors: the kernel's plan, which holds pointers
    to the original's, is rebuilt in the copy."""
    a = Learner(_small_config(), OBS, ACT, 3, seed=0)
    for i in range(3):
        a.update(_batch(8, 3, seed=i))
    b = copy.deepcopy(a)
    before = [p.detach().clone() for p in a.state.actor.parameters()]
    b.update(_batch(8, 3, seed=9))
    assert _max_diff(a.state.actor.parameters(), before) == 0.0
    assert _max_diff(b.state.actor.parameters(), before) > 0.0
