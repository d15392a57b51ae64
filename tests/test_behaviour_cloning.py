"""Behaviour cloning (`AgentConfig.behaviour_cloning`, TD3+BC's actor loss): the loss's values
and the autograd learner's update against the per-head reference."""

from __future__ import annotations

import pytest
import torch

from iu.agent import AutogradLearner, Batch, agent_config, make_learner
from iu.agent.losses import bc_actor_loss
from iu.agent.reference import ReferenceLearner

OBS, ACT = 6, 2

pytestmark = pytest.mark.usefixtures("one_thread")


def test_the_loss_normalises_each_head_s_q_by_its_mean_magnitude_and_adds_the_squared_distance():
    q = torch.tensor([[2.0, -10.0], [4.0, 30.0]])  # mean |Q|: head 0 3, head 1 20
    actions = torch.tensor([[[0.5, 0.5], [0.0, 1.0]], [[1.0, -1.0], [0.0, 0.0]]])  # (B, K, A)
    replayed = torch.tensor([[0.5, -0.5], [1.0, 1.0]])
    alpha = 2.5
    # head 0: -2.5/3 * mean(2, 4) + mean(0.5, 2.0); head 1: -2.5/20 * mean(-10, 30) + mean(1.25, 1.0)
    expected = (-2.5 / 3 * 3.0 + 1.25) + (-2.5 / 20 * 10.0 + 1.125)
    assert bc_actor_loss(q, actions, replayed, alpha).item() == pytest.approx(expected)


def test_the_q_term_s_gradient_does_not_depend_on_the_critic_s_scale():
    """lambda carries no gradient: d loss / d Q_i(s_j) = -alpha / (B mean |Q_i|), so scaling Q
    scales the Q-term's gradient by the inverse, which is what TD3+BC's normalisation is for."""
    actions = torch.zeros(4, 1, ACT)
    for scale in (1.0, 100.0):
        q = (torch.tensor([[1.0], [2.0], [3.0], [4.0]]) * scale).requires_grad_()
        bc_actor_loss(q, actions, torch.zeros(4, ACT), 2.5).backward()
        assert q.grad[:, 0].tolist() == pytest.approx([-2.5 / (4 * 2.5 * scale)] * 4)


@pytest.mark.parametrize("masked", [False, True])
def test_the_autograd_learner_makes_the_per_head_reference_update(masked):
    masks = torch.tensor([[1, 1, 0, 0, 0, 0], [1, 1, 1, 1, 0, 0], [1, 1, 1, 1, 1, 1]], dtype=torch.float32)
    cfg = agent_config("paper", actor_hidden=32, critic_hidden=48, batch_size=16, replay_size=1000, tau=0.05,
                       behaviour_cloning=2.5, head_inputs="task" if masked else "all")
    learner = make_learner(cfg, OBS, ACT, 3, seed=3, input_masks=masks if masked else None)
    assert isinstance(learner, AutogradLearner)
    ref = ReferenceLearner(cfg, learner.state.actor, learner.state.critic)
    gen = torch.Generator().manual_seed(0)
    for _ in range(4):
        obs = torch.randn(16, OBS, generator=gen)
        batch = Batch(obs, torch.rand(16, ACT, generator=gen) * 2 - 1, torch.rand(16, 3, generator=gen),
                      torch.randn(16, OBS, generator=gen), torch.zeros(16))
        m, m_ref = learner.update(batch), ref.update(batch)
        assert m["actor_loss"] == pytest.approx(m_ref["actor_loss"], rel=1e-5)
    for a, b in ((learner.state.actor, ref.actor), (learner.state.critic, ref.critic)):
        assert max((x - y).abs().max().item() for x, y in zip(a.parameters(), b.parameters())) < 1e-5


def test_with_a_critic_flat_in_the_action_the_actor_moves_to_the_replayed_action():
    cfg = agent_config("paper", actor_hidden=32, critic_hidden=48, batch_size=16, replay_size=1000,
                       actor_lr=1e-2, critic_lr=1e-30, behaviour_cloning=2.5)
    learner = make_learner(cfg, OBS, ACT, 1, seed=0)
    with torch.no_grad():
        learner.state.critic.u.zero_()  # Q no longer depends on the action
        learner.state.critic.d.fill_(10.0)
    obs = torch.randn(16, OBS, generator=torch.Generator().manual_seed(5))
    before = (learner.state.actor(obs)[:, 0].detach() - 0.7).abs().mean().item()
    for _ in range(100):
        learner.update(Batch(obs, torch.full((16, ACT), 0.7), torch.zeros(16, 1), obs, torch.zeros(16)))
    after = (learner.state.actor(obs)[:, 0].detach() - 0.7).abs().mean().item()
    assert before > 0.3 and after < 0.05


def test_behaviour_cloning_needs_the_autograd_learner_and_a_non_negative_alpha():
    with pytest.raises(ValueError, match="behaviour_cloning"):
        agent_config("default", behaviour_cloning=2.5, learner="fast")
    with pytest.raises(ValueError, match="behaviour_cloning"):
        agent_config("default", behaviour_cloning=-1.0)
    assert make_learner(agent_config("paper", behaviour_cloning=2.5), OBS, ACT, 2).kind == "autograd"
