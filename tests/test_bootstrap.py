"""The best-head bootstrap (`AgentConfig.bootstrap` "best-head"): each head's TD target from the
best of every head's target action by its own target critic."""

from __future__ import annotations

import pytest
import torch

from iu.agent import Batch, agent_config, make_learner
from iu.agent.losses import td_loss
from iu.agent.reference import actor_forward, critic_forward

OBS, ACT, K = 6, 2, 3
GAMMA = 0.9

pytestmark = pytest.mark.usefixtures("one_thread")


def _batch(seed: int) -> Batch:
    gen = torch.Generator().manual_seed(seed)
    return Batch(torch.randn(16, OBS, generator=gen), torch.rand(16, ACT, generator=gen) * 2 - 1,
                 torch.rand(16, K, generator=gen), torch.randn(16, OBS, generator=gen),
                 (torch.rand(16, generator=gen) < 0.2).float())


def _learner(bootstrap: str, masked: bool = False, **kw):
    masks = torch.tensor([[1, 1, 0, 0, 0, 0], [1, 1, 1, 1, 0, 0], [1, 1, 1, 1, 1, 1]], dtype=torch.float32)
    cfg = agent_config("paper", actor_hidden=32, critic_hidden=48, batch_size=16, replay_size=1000, gamma=GAMMA,
                       bootstrap=bootstrap, head_inputs="task" if masked else "all", **kw)
    return make_learner(cfg, OBS, ACT, K, seed=4, input_masks=masks if masked else None)


@pytest.mark.parametrize("masked", [False, True])
def test_each_head_s_target_bootstraps_from_the_head_action_its_target_critic_values_most(masked):
    learner = _learner("best-head", masked)
    assert learner.kind == "autograd"
    s = learner.state
    b = _batch(0)
    with torch.no_grad():  # heads whose target actions differ, valued differently by the target critic
        s.target_actor.w4.mul_(300.0)
        s.target_critic.v.mul_(300.0)
        s.target_critic.u.mul_(5.0)
    own_learner = _learner("own", masked)
    own_learner.state.target_critic.load_state_dict(s.target_critic.state_dict())
    own_learner.state.target_actor.load_state_dict(s.target_actor.state_dict())
    with torch.no_grad():  # by hand, head by head: max_j Q'_i(s', mu'_j(s'))
        next_action = actor_forward(s.target_actor, b.next_obs)  # (B, K, A)
        q = torch.stack([critic_forward(s.target_critic, b.next_obs, next_action[:, j]) for j in range(K)], dim=2)
        y = b.rewards + GAMMA * (1 - b.terminal).unsqueeze(1) * q.max(dim=2).values
        expected = td_loss(critic_forward(s.critic, b.obs, b.action), y).item()
        own = td_loss(critic_forward(s.critic, b.obs, b.action),
                      b.rewards + GAMMA * (1 - b.terminal).unsqueeze(1) * torch.diagonal(q, dim1=1, dim2=2)).item()
    assert learner.update(b)["critic_loss"] == pytest.approx(expected, rel=1e-5)
    # The best head is not each head's own here, so the two targets differ.
    assert (q.max(dim=2).values - torch.diagonal(q, dim1=1, dim2=2)).mean() > 0.05
    assert own_learner.update(b)["critic_loss"] == pytest.approx(own, rel=1e-5)


def test_with_twin_critics_the_smaller_of_the_two_best_head_targets():
    learner = _learner("best-head", twin_critics=True)
    b = _batch(1)
    with torch.no_grad():
        for c in (learner.state.target_critic, learner.target_critic2):
            c.v.mul_(300.0)
        next_action = actor_forward(learner.state.target_actor, b.next_obs)
        best = [torch.stack([critic_forward(c, b.next_obs, next_action[:, j]) for j in range(K)], dim=2).amax(2)
                for c in (learner.state.target_critic, learner.target_critic2)]
        y = b.rewards + GAMMA * (1 - b.terminal).unsqueeze(1) * torch.minimum(*best)
        expected = td_loss(critic_forward(learner.state.critic, b.obs, b.action), y).item()
    assert learner.update(b)["critic_loss"] == pytest.approx(expected, rel=1e-5)


def test_the_bootstrap_is_checked_and_needs_the_autograd_learner():
    with pytest.raises(ValueError, match="bootstrap"):
        agent_config("default", bootstrap="max")
    with pytest.raises(ValueError, match="bootstrap"):
        agent_config("default", bootstrap="best-head", learner="fast")
