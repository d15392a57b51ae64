"""The IU update through plain PyTorch autograd, batched over heads: every option of
`AgentConfig` works here, so a new idea is a few lines in `AutogradLearner.update`.

The fast `Learner` (hand-written backward passes, C kernels) is a specialisation of this update
for the options it covers (`AgentConfig.fast_path_gaps`); the tests hold the two equal there.
"""

from __future__ import annotations

import copy
import sys
from typing import Any

import torch

from iu.agent.config import AgentConfig
from iu.agent.learner import Learner, _adam, critic_adam_groups, network_state
from iu.agent.losses import (action_penalty, actor_loss, bc_actor_loss, imitation_loss, return_baseline, td_loss,
                             td_target, weighted_actor_loss)
from iu.agent.networks import Critic
from iu.agent.replay import Batch


def resolve_learner(config: AgentConfig) -> str:
    """The learner that `config.learner` names: "auto" is "fast" unless the config sets an
    option that only the autograd learner implements."""
    if config.learner != "auto":
        return config.learner
    return "autograd" if config.fast_path_gaps() else "fast"


def make_learner(config: AgentConfig, obs_dim: int, action_dim: int, num_heads: int, seed: int = 0,
                 announce: bool = False, input_masks=None, intentional: int | None = None) -> Learner:
    """The learner `resolve_learner(config)` names; with `announce`, one line on stderr when
    "auto" falls back to autograd (and why). `input_masks` (num_heads, obs_dim): the per-head
    input masks that `head_inputs` "task" needs; `intentional`: the intentional head's index,
    which `bootstrap_heads` "intentional" needs."""
    kind = resolve_learner(config)
    if announce and config.learner == "auto" and kind == "autograd":
        print(f"iu: the fast learner does not implement {', '.join(config.fast_path_gaps())}; "
              f"training with the autograd learner", file=sys.stderr)
    cls = AutogradLearner if kind == "autograd" else Learner
    return cls(config, obs_dim, action_dim, num_heads, seed=seed, input_masks=input_masks, intentional=intentional)


class AutogradLearner(Learner):
    """`Learner`'s networks, targets, optimisers, acting and checkpoints, with `update` written
    as the losses through autograd (the networks' `forward`). Adds, as `AgentConfig` asks:
    twin critics with clipped double Q, target policy smoothing and delayed actor updates
    (TD3, Fujimoto et al. 2018); n-step returns and clipped targets as the fast learner.

    Deterministic on the CPU given `seed`: the smoothing noise comes from its own generator,
    saved in checkpoints."""

    kind = "autograd"

    def __init__(self, config: AgentConfig, obs_dim: int, action_dim: int, num_heads: int, seed: int = 0,
                 input_masks=None, intentional: int | None = None):
        super().__init__(config, obs_dim, action_dim, num_heads, seed=seed, input_masks=input_masks,
                         intentional=intentional)
        if config.bootstrap_heads == "intentional" and intentional is None:
            raise ValueError("bootstrap_heads 'intentional' needs the learner's intentional head (intentional=...)")
        if config.intentional_weight != 1.0 and intentional is None:
            raise ValueError("intentional_weight needs the learner's intentional head (intentional=...)")
        self.head_weights = None  # (K,): 1 for every head but the intentional one
        if config.intentional_weight != 1.0:
            self.head_weights = torch.ones(num_heads, device=self.device)
            self.head_weights[intentional] = config.intentional_weight
        if config.bootstrap == "best-other-head" and num_heads < 2:
            raise ValueError("bootstrap 'best-other-head' needs at least two heads (there is no other head)")
        self.critic2 = self.target_critic2 = self.critic2_opt = None
        if config.twin_critics:
            gen = torch.Generator().manual_seed(int(seed) + 7919)  # its own initialisation
            self.critic2 = Critic(obs_dim, action_dim, num_heads, config.critic_hidden, config.critic_form,
                                  generator=gen, input_masks=self.state.actor.input_masks).to(self.device)
            self.target_critic2 = copy.deepcopy(self.critic2)
            for p in self.target_critic2.parameters():
                p.requires_grad_(False)
            self.critic2_opt = _adam(critic_adam_groups(self.critic2, config.critic_l2), config.critic_lr)
        self.noise_gen = torch.Generator(device=self.device).manual_seed(int(seed) + 104729)
        self.head_gen = torch.Generator(device=self.device).manual_seed(int(seed) + 130363)  # head_imitation's draws

    def _critics(self) -> list[tuple[Critic, Critic, torch.optim.Adam]]:
        s = self.state
        pairs = [(s.critic, s.target_critic, s.critic_opt)]
        if self.critic2 is not None:
            pairs.append((self.critic2, self.target_critic2, self.critic2_opt))
        return pairs

    def _bootstrap_values(self, target: Critic, next_obs: torch.Tensor, next_action: torch.Tensor) -> torch.Tensor:
        """The next state's value in each head's TD target, (B, K), as `bootstrap` and
        `bootstrap_heads` choose: `Q'_i(s', mu'_i(s'))` (eq. 2), or the max over the heads j (all,
        or all but i) of `Q'_i(s', mu'_j(s'))`."""
        cfg = self.config
        B, K, A = next_action.shape
        if cfg.bootstrap == "own":
            return target(next_obs, next_action)
        if cfg.bootstrap_heads == "all":  # (B, K_i, K_j), then the max over j
            q = torch.stack([target(next_obs, next_action[:, j]) for j in range(K)], dim=2)
            if cfg.bootstrap == "best-other-head":
                q = q.masked_fill(torch.eye(K, dtype=torch.bool, device=q.device), -torch.inf)
            return q.amax(dim=2)
        i = self.intentional  # one head: its critic at every candidate action in one batch of B * J rows
        candidates = [j for j in range(K) if cfg.bootstrap == "best-head" or j != i]
        J = len(candidates)
        q_i = target.head_forward(next_obs.repeat_interleave(J, dim=0), next_action[:, candidates].reshape(B * J, A), i)
        q = target(next_obs, next_action)
        q[:, i] = q_i.view(B, J).amax(dim=1)
        return q

    def update(self, batch: Batch, *, as_tensors: bool = False) -> dict[str, Any]:
        """One update from `batch` (see `Learner.update`): the critic step(s), then, every
        `actor_delay` updates, the actor step through the first critic and the soft update of
        every target."""
        s, cfg = self.state, self.config
        obs, action, rewards, next_obs, terminal = self.normalised(batch)[:5]
        critics = self._critics()
        with torch.no_grad():
            next_action = s.target_actor(next_obs)  # (B, K, A): every head's own target action
            if cfg.target_noise > 0:
                noise = torch.randn(next_action.shape, generator=self.noise_gen, device=self.device)
                noise = noise.mul_(cfg.target_noise).clamp_(-cfg.target_noise_clip, cfg.target_noise_clip)
                next_action = (next_action + noise).clamp_(-1.0, 1.0)
            next_q = None
            for _, target, _ in critics:  # clipped double Q: the smaller target per head
                q_next = self._bootstrap_values(target, next_obs, next_action)
                next_q = q_next if next_q is None else torch.minimum(next_q, q_next)
            y = td_target(rewards, next_q, 1.0 - terminal, cfg.gamma, batch.steps, self.target_bounds)

        # Critic step(s) (eq. 2-3): every head at the same replayed action, towards the same y.
        c_loss = q = None
        for critic, _, opt in critics:
            q_i = critic(obs, action)
            loss = td_loss(q_i, y, self.head_weights)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            if c_loss is None:  # reported as eq. 2-3's sum, whatever the heads' weights
                c_loss = loss.detach() if self.head_weights is None else td_loss(q_i.detach(), y)
                q = q_i.detach()

        # Actor step (eq. 4) through the updated first critic; its parameters get no gradient.
        a_loss = None
        if s.num_updates % cfg.actor_delay == 0:
            if cfg.preact_l2 > 0:
                actions, u = s.actor.actions_and_preactivations(obs)  # actions = tanh(u)
            else:
                actions = s.actor(obs)
            q_own = s.critic(obs, actions)
            if cfg.behaviour_cloning > 0:
                a_loss = bc_actor_loss(q_own, actions, action, cfg.behaviour_cloning)
            elif self.head_weights is not None:
                a_loss = weighted_actor_loss(q_own, self.head_weights)
            else:
                a_loss = actor_loss(q_own)
            if cfg.self_imitation > 0:
                if batch.returns is None:
                    raise ValueError("self_imitation needs batches with episode returns "
                                     "(a ReplayBuffer made with returns=True)")
                baseline = (q_own.detach() if cfg.self_imitation_baseline == "critic"
                            else return_baseline(batch.returns).expand_as(q_own))
                a_loss = a_loss + imitation_loss(actions, action, batch.returns, baseline, cfg.self_imitation)
                imitated = (batch.returns > baseline).float().mean()
            if cfg.head_imitation > 0:
                with torch.no_grad():  # one other head's action per state, scored by every critic
                    B, K = actions.shape[:2]
                    other = torch.randint(0, K, (B,), generator=self.head_gen, device=self.device)
                    proposal = actions[torch.arange(B, device=self.device), other]  # (B, A)
                    q_proposal = s.critic(obs, proposal)  # (B, K): Q_i(s_j, mu_k(s_j))
                a_loss = a_loss + imitation_loss(actions, proposal, q_proposal, q_own, cfg.head_imitation)
                # Over the pairs where head k is another head (its own action is no proposal).
                other_head = other.unsqueeze(1) != torch.arange(K, device=self.device)
                head_imitated = ((q_proposal > q_own.detach()) & other_head).sum() / other_head.sum().clamp_min(1)
            if cfg.action_l2 > 0:
                a_loss = a_loss + action_penalty(actions, obs.shape[0], self.action_dim, cfg.action_l2)
            if cfg.preact_l2 > 0:
                a_loss = a_loss + action_penalty(u, obs.shape[0], self.action_dim, cfg.preact_l2)
            actor_params = list(s.actor.parameters())
            grads = torch.autograd.grad(a_loss, actor_params)
            for p, g in zip(actor_params, grads):
                # In the parameter's own layout: fused Adam reads the gradient's memory as if it
                # were laid out like the parameter (a product's gradient may be transposed).
                p.grad = g.contiguous()
            s.actor_opt.step()
            with torch.no_grad():
                nets = [(s.actor, s.target_actor)] + [(c, t) for c, t, _ in critics]
                for net, target in nets:
                    torch._foreach_lerp_(list(target.parameters()), list(net.parameters()), cfg.tau)
            a_loss = a_loss.detach()
            self.refresh_shadows()  # the bf16 copies of W3 that the fast path's acting may read
        s.num_updates += 1
        metrics = {"critic_loss": c_loss, "q_mean": q.mean()}
        if a_loss is not None:
            metrics["actor_loss"] = a_loss
            if cfg.self_imitation > 0:
                metrics["imitated_share"] = imitated
            if cfg.head_imitation > 0:
                metrics["head_imitated_share"] = head_imitated
        if as_tensors:
            return metrics
        return {k: v.item() for k, v in metrics.items()}

    # ------------------------------------------------------------------ checkpoints

    def state_dict(self) -> dict[str, Any]:
        state = super().state_dict()
        state["noise_gen"] = self.noise_gen.get_state()
        state["head_gen"] = self.head_gen.get_state()
        if self.critic2 is not None:
            state.update(critic2=self.critic2.state_dict(), target_critic2=self.target_critic2.state_dict(),
                         critic2_opt=self.critic2_opt.state_dict())
        return state

    def load_state_dict(self, state: dict[str, Any]) -> None:
        if self.critic2 is not None and "critic2" not in state:
            raise ValueError("Learner state has no second critic, but this learner has twin_critics")
        super().load_state_dict(state)
        if "noise_gen" in state:
            self.noise_gen.set_state(state["noise_gen"])
        if "head_gen" in state:  # absent in a checkpoint written before head_imitation existed
            self.head_gen.set_state(state["head_gen"])
        if self.critic2 is not None:
            self.critic2.load_state_dict(network_state(state["critic2"]))
            self.target_critic2.load_state_dict(network_state(state["target_critic2"]))
            self.critic2_opt.load_state_dict(state["critic2_opt"])
