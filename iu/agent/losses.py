"""The IU losses, as the paper's equations (Cabi et al. 2017, section 2). Pure functions.

Shapes: B transitions, K heads (tasks). Gradients of these losses give the paper's updates up to
a constant factor per loss (which Adam does not see).
"""

from __future__ import annotations

import torch


def td_target(rewards: torch.Tensor, next_q_target: torch.Tensor, discount_mask: torch.Tensor,
              gamma: float, steps: torch.Tensor | None = None,
              clip: tuple[float, float] | None = None) -> torch.Tensor:
    """`y_j^i = r_j^i + gamma * m_j * Q'_i(s_{j+1}, mu'_i(s_{j+1}))`, (B, K) (eq. 2).

    `discount_mask` m_j is 0 after a true terminal and 1 otherwise, including a time-limit
    truncation, which bootstraps. Shape (B,) or (B, 1): one per transition, shared by the heads.

    n-step returns (`steps` n_j, (B,)): `rewards` holds `sum_{k < n_j} gamma^k r_{j+k}`, the
    next state is `s_{j+n_j}`, and the bootstrap is discounted by `gamma^n_j`. `clip` (lo, hi)
    clips every target to the range of the return, `[r_min, r_max] / (1 - gamma)`
    (`return_bounds`), as HER's DDPG does.
    """
    discount = gamma * discount_mask.reshape(-1, 1) if steps is None else \
        torch.pow(gamma, steps.reshape(-1, 1)) * discount_mask.reshape(-1, 1)
    y = rewards + discount * next_q_target
    return y if clip is None else y.clamp_(clip[0], clip[1])


def return_bounds(reward_min: float, reward_max: float, gamma: float) -> tuple[float, float]:
    """The range of a discounted return `sum_k gamma^k r_k` with every `r_k` in [reward_min,
    reward_max], over any horizon: `[min(0, r_min), max(0, r_max)] / (1 - gamma)` (a return
    that ends early sums fewer rewards, so 0 is in range too)."""
    if gamma >= 1.0:
        return (-float("inf") if reward_min < 0 else 0.0, float("inf") if reward_max > 0 else 0.0)
    return min(0.0, reward_min) / (1.0 - gamma), max(0.0, reward_max) / (1.0 - gamma)


def td_loss(q: torch.Tensor, y: torch.Tensor, head_weights: torch.Tensor | None = None) -> torch.Tensor:
    """`(1/B) sum_j sum_i (y_j^i - Q_i(s_j, a_j))^2` (eq. 2-3) for TD targets `y` (B, K)
    (`td_target`; no gradient flows into them); with `head_weights` (K,), head i's terms
    weighed by w_i (AgentConfig.intentional_weight)."""
    # eq. 2: delta_j^i = y_j^i - Q_i(s_j, a_j)
    delta = y.detach() - q
    # eq. 3: w <- w + alpha sum_j sum_i delta_j^i grad_w Q_i, the descent direction of this loss
    squares = delta.square() if head_weights is None else delta.square() * head_weights
    return squares.sum(dim=1).mean()


def critic_loss(q: torch.Tensor, rewards: torch.Tensor, next_q_target: torch.Tensor,
                discount_mask: torch.Tensor, gamma: float, steps: torch.Tensor | None = None,
                clip: tuple[float, float] | None = None) -> torch.Tensor:
    """`(1/B) sum_j sum_i (delta_j^i)^2` (eq. 2-3): `td_loss` at the targets `td_target`.

    `q` (B, K) is every head's critic at the same replayed action `Q_i(s_j, a_j)`; `rewards`
    (B, K) holds head i's own reward in column i; `next_q_target` (B, K) is
    `Q'_i(s_{j+1}, mu'_i(s_{j+1}))` from the target networks (no gradient flows into it).
    """
    return td_loss(q, td_target(rewards, next_q_target.detach(), discount_mask, gamma, steps, clip))


def actor_loss(q_at_own_actions: torch.Tensor) -> torch.Tensor:
    """`-(1/B) sum_j sum_i Q_i(s_j, mu_i(s_j))` (eq. 4).

    `q_at_own_actions` (B, K): head i's critic at head i's own action. Its gradient wrt the actor
    is `-(1/B) sum_j sum_i grad_theta mu_i(s_j) grad_a Q_i(s_j, a)|_{a = mu_i(s_j)}`; the
    caller must keep this loss's gradient away from the critic's parameters.
    """
    return -q_at_own_actions.sum(dim=1).mean()


def weighted_actor_loss(q_at_own_actions: torch.Tensor, head_weights: torch.Tensor) -> torch.Tensor:
    """`-(1/B) sum_j sum_i w_i Q_i(s_j, mu_i(s_j))`: eq. 4 with head i weighed by w_i (K,)."""
    return -(q_at_own_actions * head_weights).sum(dim=1).mean()


def action_penalty(actions: torch.Tensor, batch_size: int, action_dim: int, weight: float) -> torch.Tensor:
    """`weight (1/B) sum_j sum_i (1/A) ||mu_i(s_j)||^2`, added to eq. 4's actor loss: HER's action
    L2 (Andrychowicz et al. 2017, their weight 1). `actions`: every head's action for every row
    of the batch, in any layout ((B, K, A) or head-major). Where a critic is flat in the action
    it pulls the actor back from tanh's saturated ends (full speed into a wall), which the
    critic's gradient alone no longer leaves.

    The same expression of the pre-tanh outputs `u_i(s_j)` instead of the actions is the
    pre-activation penalty (`AgentConfig.preact_l2`): its gradient `2 weight u / (B A)` keeps
    its size where tanh saturates, where that of the action penalty, like the critic's,
    vanishes with `1 - mu^2`."""
    return actions.pow(2).sum() * (weight / (batch_size * action_dim))


def bc_actor_loss(q_at_own_actions: torch.Tensor, actions: torch.Tensor, replayed_action: torch.Tensor,
                  alpha: float) -> torch.Tensor:
    """TD3+BC's actor loss (Fujimoto and Gu 2021, eq. 3) per head, summed over the heads:
    `sum_i [-lambda_i (1/B) sum_j Q_i(s_j, mu_i(s_j)) + (1/B) sum_j (1/A) ||mu_i(s_j) - a_j||^2]`
    with `lambda_i = alpha / ((1/B) sum_j |Q_i(s_j, mu_i(s_j))|)` (no gradient flows through it),
    in place of eq. 4's. `q_at_own_actions` (B, K); `actions` (B, K, A), every head's action;
    `replayed_action` (B, A)."""
    lam = alpha / q_at_own_actions.detach().abs().mean(dim=0).clamp_min(1e-6)  # (K,)
    squared = (actions - replayed_action.detach().unsqueeze(1)).pow(2).mean(dim=2)  # (B, K)
    return (squared - lam * q_at_own_actions).sum(dim=1).mean()


def imitation_loss(actions: torch.Tensor, target_action: torch.Tensor, target_value: torch.Tensor,
                   q_at_own_actions: torch.Tensor, weight: float) -> torch.Tensor:
    """`weight (1/B) sum_j sum_i (V_j^i - Q_i(s_j, mu_i(s_j)))_+ (1/A) ||mu_i(s_j) - a_j||^2`, added
    to eq. 4's actor loss: every head pulled towards the action a_j where a_j is worth V_j^i, more
    than its critic gives its own action, by that excess (no gradient flows through it).

    - Self-imitation (`AgentConfig.self_imitation`; Oh et al. 2018, eq. 2, `-log pi(a|s) (R -
      V(s))_+`, for deterministic heads with the critic at the head's own action as V): a_j the
      replayed action, V_j^i head i's return from transition j to its episode's end (NaN, never
      imitated, while the episode is unfinished).
    - Head imitation (`AgentConfig.head_imitation`): a_j another head's greedy action at s_j,
      V_j^i = Q_i(s_j, a_j), head i's critic at it.

    `actions` (B, K, A): every head's action; `target_action` (B, A); `target_value` and
    `q_at_own_actions` (B, K). Self-imitation with the baseline "mean" passes the heads' mean
    returns (`return_baseline`) in place of `q_at_own_actions`."""
    excess = (target_value - q_at_own_actions.detach()).nan_to_num(nan=0.0).clamp_min(0.0)
    squared = (actions - target_action.detach().unsqueeze(1)).pow(2).mean(dim=2)  # (B, K)
    return weight * (excess.detach() * squared).sum(dim=1).mean()


def return_baseline(returns: torch.Tensor) -> torch.Tensor:
    """Each head's mean return over the rows whose episode has ended (the others are NaN), (1, K):
    self-imitation's baseline "mean" (`AgentConfig.self_imitation_baseline`); NaN for a head
    with no finished row, where nothing is imitated."""
    return returns.nanmean(dim=0, keepdim=True)


def action_penalty_grad(actions: torch.Tensor, batch_size: int, action_dim: int, weight: float) -> torch.Tensor:
    """The gradient of `action_penalty` wrt `actions` (their layout)."""
    return actions * (2.0 * weight / (batch_size * action_dim))


def td_loss_grad(q: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """The gradient of `td_loss` wrt `q`, `-(2/B) delta = (2/B) (q - y)` (B, K) (eq. 3's step is
    along `delta_j^i grad_w Q_i`), for the learner's hand-written backward pass (the critic's C
    kernel computes the same expression, `scale (Q - y)` with scale 2/B)."""
    return torch.sub(q, y).mul_(2.0 / q.shape[0])


def actor_loss_grad(batch_size: int, num_heads: int, **tensor_kw) -> torch.Tensor:
    """`d actor_loss / d Q_i(s_j, mu_i(s_j)) = -1/B` for every j and i (eq. 4), (B, K): it does
    not depend on Q, so the learner can pass it to the critic's backward pass together with the
    forward one. `tensor_kw`: dtype, device."""
    return torch.full((batch_size, num_heads), -1.0 / batch_size, **tensor_kw)
