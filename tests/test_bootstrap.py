"""The bootstraps over the heads' actions (`AgentConfig.bootstrap` "best-head", "best-other-head";
`bootstrap_heads`): each head's TD target from the best of every head's (or every other head's)
target action by its own target critic, for every head or for the intentional head alone."""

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


def _learner(bootstrap: str, masked: bool = False, intentional=None, **kw):
    masks = torch.tensor([[1, 1, 0, 0, 0, 0], [1, 1, 1, 1, 0, 0], [1, 1, 1, 1, 1, 1]], dtype=torch.float32)
    cfg = agent_config("paper", actor_hidden=32, critic_hidden=48, batch_size=16, replay_size=1000, gamma=GAMMA,
                       bootstrap=bootstrap, head_inputs="task" if masked else "all", **kw)
    return make_learner(cfg, OBS, ACT, K, seed=4, input_masks=masks if masked else None, intentional=intentional)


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


def _sharpened(learner):
    """The learner with target heads whose actions differ and are valued differently."""
    with torch.no_grad():
        learner.state.target_actor.w4.mul_(300.0)
        learner.state.target_critic.v.mul_(300.0)
        learner.state.target_critic.u.mul_(5.0)
    return learner


def _target_values(learner, b):
    """q[b, i, j] = Q'_i(s'_b, mu'_j(s'_b)), by the reference forward passes."""
    s = learner.state
    next_action = actor_forward(s.target_actor, b.next_obs)
    return torch.stack([critic_forward(s.target_critic, b.next_obs, next_action[:, j]) for j in range(K)], dim=2)


def _expected_loss(learner, b, next_value):
    y = b.rewards + GAMMA * (1 - b.terminal).unsqueeze(1) * next_value
    return td_loss(critic_forward(learner.state.critic, b.obs, b.action), y).item()


@pytest.mark.parametrize("masked", [False, True])
def test_best_other_head_bootstraps_from_the_best_action_of_the_other_heads(masked):
    learner = _sharpened(_learner("best-other-head", masked))
    b = _batch(2)
    with torch.no_grad():
        q = _target_values(learner, b)
        others = q.masked_fill(torch.eye(K, dtype=torch.bool), -torch.inf).amax(dim=2)
        expected = _expected_loss(learner, b, others)
    # Each head's own action is the best by its critic at some states: leaving it out matters.
    assert (q.amax(dim=2) > others).any()
    assert learner.update(b)["critic_loss"] == pytest.approx(expected, rel=1e-5)


@pytest.mark.parametrize("bootstrap", ["best-head", "best-other-head"])
@pytest.mark.parametrize("masked", [False, True])
def test_bootstrap_heads_intentional_changes_that_head_s_target_alone(bootstrap, masked):
    intentional = 1
    learner = _sharpened(_learner(bootstrap, masked, intentional=intentional, bootstrap_heads="intentional"))
    b = _batch(3)
    with torch.no_grad():
        q = _target_values(learner, b)
        next_value = torch.diagonal(q, dim1=1, dim2=2).clone()  # every head: its own action (eq. 2)
        candidates = [j for j in range(K) if bootstrap == "best-head" or j != intentional]
        next_value[:, intentional] = q[:, intentional, candidates].amax(dim=1)
        expected = _expected_loss(learner, b, next_value)
        assert (next_value[:, intentional] != q[:, intentional, intentional]).any()
    assert learner.update(b)["critic_loss"] == pytest.approx(expected, rel=1e-5)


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


def test_with_twin_critics_the_intentional_head_alone_takes_the_smaller_of_the_two():
    intentional = 2
    learner = _learner("best-other-head", twin_critics=True, intentional=intentional, bootstrap_heads="intentional")
    b = _batch(4)
    with torch.no_grad():
        critics = (learner.state.target_critic, learner.target_critic2)
        for c in critics:
            c.v.mul_(300.0)
        next_action = actor_forward(learner.state.target_actor, b.next_obs)
        values = []
        for c in critics:
            q = torch.stack([critic_forward(c, b.next_obs, next_action[:, j]) for j in range(K)], dim=2)
            v = torch.diagonal(q, dim1=1, dim2=2).clone()
            v[:, intentional] = q[:, intentional, :intentional].amax(dim=1)  # the heads other than 2
            values.append(v)
        expected = _expected_loss(learner, b, torch.minimum(*values))
    assert learner.update(b)["critic_loss"] == pytest.approx(expected, rel=1e-5)


def test_the_bootstrap_is_checked_and_needs_the_autograd_learner():
    with pytest.raises(ValueError, match="bootstrap"):
        agent_config("default", bootstrap="max")
    with pytest.raises(ValueError, match="bootstrap"):
        agent_config("default", bootstrap="best-head", learner="fast")
    with pytest.raises(ValueError, match="bootstrap_heads"):
        agent_config("default", bootstrap_heads="gather")
    with pytest.raises(ValueError, match="bootstrap other than 'own'"):
        agent_config("default", bootstrap_heads="intentional")
    with pytest.raises(ValueError, match="intentional head"):
        _learner("best-head", bootstrap_heads="intentional")
    with pytest.raises(ValueError, match="out of range"):
        _learner("best-head", bootstrap_heads="intentional", intentional=K)
    cfg = agent_config("paper", actor_hidden=8, critic_hidden=8, batch_size=4, replay_size=100,
                       bootstrap="best-other-head")
    with pytest.raises(ValueError, match="at least two heads"):
        make_learner(cfg, OBS, ACT, 1)
