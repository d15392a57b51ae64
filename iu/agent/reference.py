"""A slow, obviously-correct reference: the same networks computed head by head.

Each head's output uses plain `F.linear` on that head's slice of the stacked weights, in a
Python loop. Used by the tests (the batched networks and learner must agree with it) and by
`bench.learner_speed` (the per-head-loop baseline). Not for training.
"""

from __future__ import annotations

import copy

import torch
import torch.nn.functional as F

from iu.agent.config import AgentConfig
from iu.agent.losses import action_penalty, actor_loss, critic_loss, return_bounds
from iu.agent.networks import Actor, Critic
from iu.agent.replay import Batch


def actor_forward(actor: Actor, obs: torch.Tensor) -> torch.Tensor:
    """(B, K, A), head by head."""
    return torch.tanh(actor_preactivations(actor, obs))


def _head_inputs(net, obs: torch.Tensor) -> list[torch.Tensor]:
    """What each head reads: the observation (one object for all heads), or with input masks,
    the observation times head i's mask."""
    if net.input_masks is None:
        return [obs] * net.num_heads
    return [obs * net.input_masks[i] for i in range(net.num_heads)]


def actor_preactivations(actor: Actor, obs: torch.Tensor) -> torch.Tensor:
    """The pre-tanh outputs u_i(s), (B, K, A), head by head."""
    outs, torso = [], {}
    for i, x in enumerate(_head_inputs(actor, obs)):
        if id(x) not in torso:  # the shared layers once per distinct input
            torso[id(x)] = torch.tanh(F.linear(torch.tanh(F.linear(x, actor.w1, actor.b1)), actor.w2, actor.b2))
        h2 = torso[id(x)]
        h3 = torch.tanh(F.linear(h2, actor.w3[i], actor.b3[i]))
        outs.append(F.linear(h3, actor.w4[i], actor.b4[i]))
    return torch.stack(outs, dim=1)


def critic_forward(critic: Critic, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
    """(B, K), head by head; `action` (B, A) for every head or (B, K, A) one per head."""
    qs, first = [], {}
    for i, x in enumerate(_head_inputs(critic, obs)):
        if id(x) not in first:
            first[id(x)] = torch.tanh(F.linear(x, critic.w1, critic.b1))
        h1 = first[id(x)]
        a = action if action.dim() == 2 else action[:, i]
        if critic.form == "preactivation":
            h = torch.tanh(F.linear(h1, critic.w2) + F.linear(a, critic.u[i], critic.c[i]))
        else:
            h = torch.tanh(F.linear(h1, critic.w2, critic.b2)) + torch.tanh(F.linear(a, critic.u[i], critic.c[i]))
        qs.append(F.linear(h, critic.v[i].unsqueeze(0), critic.d[i].unsqueeze(0)).squeeze(1))
    return torch.stack(qs, dim=1)


class ReferenceLearner:
    """The update of `iu.agent.learner.Learner`, written the plain way: per-head loops, default
    (per-parameter) Adam, the actor loss backpropagated into everything (the critic's gradients
    are discarded by its next `zero_grad`), a per-parameter soft update loop. n-step batches,
    clipped targets, self-imitation, head imitation and behaviour cloning as `AgentConfig` says; not the autograd learner's TD3 options."""

    def __init__(self, config: AgentConfig, actor: Actor, critic: Critic):
        self.config = config
        self.actor, self.critic = copy.deepcopy(actor), copy.deepcopy(critic)
        self.target_actor, self.target_critic = copy.deepcopy(actor), copy.deepcopy(critic)
        weights = {id(p) for p in self.critic.weight_matrices()}
        self.actor_opt = torch.optim.Adam(self.actor.parameters(), lr=config.actor_lr, foreach=False)
        self.critic_opt = torch.optim.Adam([
            {"params": [p for p in self.critic.parameters() if id(p) in weights], "weight_decay": config.critic_l2},
            {"params": [p for p in self.critic.parameters() if id(p) not in weights], "weight_decay": 0.0},
        ], lr=config.critic_lr, foreach=False)

    def update(self, batch: Batch, other_heads: torch.Tensor | None = None) -> dict[str, float]:
        """`other_heads` (B,): with head_imitation, the head whose action each row proposes (the
        draws of the learner under test)."""
        cfg = self.config
        obs, action, rewards, next_obs, terminal = batch[:5]
        clip = return_bounds(cfg.reward_min, cfg.reward_max, cfg.gamma) if cfg.target_clip else None
        with torch.no_grad():
            next_q = critic_forward(self.target_critic, next_obs, actor_forward(self.target_actor, next_obs))
        c_loss = critic_loss(critic_forward(self.critic, obs, action), rewards, next_q, 1.0 - terminal, cfg.gamma,
                             batch.steps, clip)
        self.critic_opt.zero_grad()
        c_loss.backward()
        self.critic_opt.step()

        u = actor_preactivations(self.actor, obs)
        actions = torch.tanh(u)
        q_own = critic_forward(self.critic, obs, actions)
        if cfg.behaviour_cloning > 0:  # TD3+BC in place of eq. 4, head by head
            a_loss = 0.0
            for i in range(actions.shape[1]):
                lam = cfg.behaviour_cloning / q_own[:, i].detach().abs().mean()
                a_loss = a_loss - lam * q_own[:, i].mean() + (actions[:, i] - batch.action).pow(2).mean()
        else:
            a_loss = actor_loss(q_own)
        for i in range(actions.shape[1] if cfg.self_imitation > 0 else 0):  # head by head
            if cfg.self_imitation_baseline == "critic":
                baseline = q_own[:, i].detach()
            else:  # the mean of the finished rows' returns
                finished = ~torch.isnan(batch.returns[:, i])
                baseline = batch.returns[finished, i].sum() / finished.sum()
            better = torch.where(torch.isnan(batch.returns[:, i]), 0.0, batch.returns[:, i] - baseline)
            distance = (actions[:, i] - batch.action).pow(2).mean(dim=1)
            a_loss = a_loss + cfg.self_imitation * (better.clamp(min=0.0) * distance).mean()
        if cfg.head_imitation > 0:
            with torch.no_grad():
                proposal = actions[torch.arange(len(obs)), other_heads]  # (B, A)
                q_proposal = critic_forward(self.critic, obs, proposal)
            for i in range(actions.shape[1]):
                better = (q_proposal[:, i] - q_own[:, i].detach()).clamp(min=0.0)
                a_loss = a_loss + cfg.head_imitation * (better * (actions[:, i] - proposal).pow(2).mean(dim=1)).mean()
        if cfg.action_l2 > 0:
            a_loss = a_loss + action_penalty(actions, obs.shape[0], actions.shape[2], cfg.action_l2)
        if cfg.preact_l2 > 0:
            a_loss = a_loss + action_penalty(u, obs.shape[0], actions.shape[2], cfg.preact_l2)
        self.actor_opt.zero_grad()
        a_loss.backward()
        self.actor_opt.step()

        with torch.no_grad():
            for net, target in ((self.actor, self.target_actor), (self.critic, self.target_critic)):
                for p, t in zip(net.parameters(), target.parameters()):
                    t.mul_(1.0 - cfg.tau).add_(cfg.tau * p)
        return {"critic_loss": c_loss.item(), "actor_loss": a_loss.item()}
