"""The IU actor and critic (paper Figure 1) with all K heads as stacked weight tensors.

Every per-head weight is one tensor with a leading head axis, in `F.linear` layout
(`(K, out, in)`), so that the heads are computed by one wide matmul (when all heads read the
same input) or one batched matmul, never by a Python loop over heads. `iu.agent.reference`
computes the same functions head by head; the tests hold the two equal.

Initialisation (Lillicrap et al. 2016, Appendix A): output layers U(-3e-3, 3e-3), every other
layer U(-1/sqrt(f), 1/sqrt(f)) with f the fan-in of that head's own layer (weights and biases).
"""

from __future__ import annotations

import math

import torch
from torch import nn
import torch.nn.functional as F

from iu.agent import kernels
from iu.agent.losses import td_loss_grad

FINAL_INIT = 3e-3


class _Tanh(torch.autograd.Function):
    """tanh by the C kernel (`kernels.tanh`), its backward torch's `tanh_backward`."""

    @staticmethod
    def forward(ctx, x):
        y = kernels.tanh(x)
        ctx.save_for_backward(y)
        return y

    @staticmethod
    def backward(ctx, g):
        (y,) = ctx.saved_tensors
        return torch.ops.aten.tanh_backward(g, y)


def tanh(x: torch.Tensor) -> torch.Tensor:
    """`torch.tanh(x)` for the shared layers: on contiguous float32 CPU tensors the C kernel's
    (within a few float ulps; torch's took 5-8 ns a value on an AVX2 CPU, 7x the kernel's), which
    matters where those layers run once per input mask."""
    if x.is_contiguous() and kernels.usable(x):
        return _Tanh.apply(x)
    return torch.tanh(x)


def tanh_(x: torch.Tensor) -> torch.Tensor:
    """`x.tanh_()` as `tanh` computes it (the fast learner's no-grad passes: the same values);
    where autograd records x, torch's own, which it can differentiate."""
    if x.is_contiguous() and kernels.usable(x) and not (torch.is_grad_enabled() and x.requires_grad):
        kernels.tanh(x, out=x)
        torch.autograd.graph.increment_version(x)  # written in place: a saved x is stale now
        return x
    return x.tanh_()


def _uniform(shape: tuple[int, ...], bound: float, generator: torch.Generator | None) -> nn.Parameter:
    # Drawn on the CPU from the learner's own generator, so init is identical on every device.
    u = torch.rand(shape, generator=generator, dtype=torch.float32)
    return nn.Parameter(u.mul_(2.0 * bound).sub_(bound))


def _register_input_masks(module: nn.Module, input_masks: torch.Tensor | None, num_heads: int, obs_dim: int) -> None:
    """Per-head input masks (AgentConfig.head_inputs "task"): head i reads `obs * input_masks[i]`.
    Buffers `input_masks` (K, D) (None: every head reads the whole observation), and, derived
    from it, `mask_groups` (M, D), its distinct rows, and `head_group` (K,), each head's row of
    `mask_groups`: the shared layers run once per distinct mask (M <= K), not once per head."""
    groups = group_of = None
    if input_masks is not None:
        input_masks = torch.as_tensor(input_masks, dtype=torch.float32).clone()  # not the caller's memory
        if input_masks.shape != (num_heads, obs_dim) or not ((input_masks == 0) | (input_masks == 1)).all():
            raise ValueError(f"input_masks must be a (num_heads, obs_dim) = ({num_heads}, {obs_dim}) array of 0 "
                             f"and 1, got shape {tuple(input_masks.shape)} with values "
                             f"{sorted(set(input_masks.flatten().tolist()))[:5]}")
        groups, group_of = torch.unique(input_masks, dim=0, return_inverse=True)
    # Not in the module's state_dict: the masks are fixed at construction (everything below is
    # derived from them), and `Learner.state_dict` keeps them to check a checkpoint against.
    module.register_buffer("input_masks", input_masks, persistent=False)
    module.register_buffer("mask_groups", groups, persistent=False)
    module.register_buffer("head_group", group_of, persistent=False)
    # The runs of consecutive heads that share a mask (`run_groups`: each run's row of
    # `mask_groups`, `run_sizes`: its heads): a run's heads are one contiguous slice of the
    # stacked per-head weights, so the per-head part reads views of them (the backward pass is
    # one concatenation, no scatter), and the runs' outputs concatenate in head order. The
    # playroom's task lists put each mask's tasks side by side: as many runs as masks.
    module.run_groups = module.run_sizes = None
    if input_masks is not None:
        run_groups, run_sizes = torch.unique_consecutive(group_of, return_counts=True)
        module.run_groups, module.run_sizes = run_groups.tolist(), run_sizes.tolist()


def _run_split(module: nn.Module, *tensors: torch.Tensor, dim: int = 0) -> list[tuple[torch.Tensor, ...]]:
    """Each tensor's head axis (`dim`) split into the runs' slices (views): one tuple of slices
    per run."""
    return list(zip(*(torch.split(t, module.run_sizes, dim) for t in tensors)))


def _per_head_inputs(module: nn.Module, obs: torch.Tensor) -> torch.Tensor:
    """`obs` (B, D) under each distinct mask, (M, B, D)."""
    return obs.unsqueeze(0) * module.mask_groups.unsqueeze(1)


def _check_unmasked(module: nn.Module, what: str) -> None:
    if module.input_masks is not None:
        raise RuntimeError(f"{what} is the fast learner's pass, which has no per-head input masks "
                           "(AgentConfig.head_inputs 'task' trains with the autograd learner)")


class Actor(nn.Module):
    """`mu_i(s)` for K heads: shared `tanh(W1 s + b1)`, `tanh(W2 . + b2)`, then per head
    `tanh(W3_i . + b3_i)` and `tanh(W4_i . + b4_i)` (the action, in [-1, 1]).

    With `input_masks` (K, obs_dim) of 0 and 1, head i computes all of that from
    `s * input_masks[i]`: the shared layers' weights are still shared, but each head's features
    see only the observation columns its mask keeps (plain autograd operations only)."""

    def __init__(self, obs_dim: int, action_dim: int, num_heads: int, hidden: int = 200,
                 generator: torch.Generator | None = None, input_masks: torch.Tensor | None = None):
        super().__init__()
        if min(obs_dim, action_dim, num_heads, hidden) < 1:
            raise ValueError("Actor sizes must be positive")
        self.obs_dim, self.action_dim, self.num_heads, self.hidden = obs_dim, action_dim, num_heads, hidden
        K, H, A = num_heads, hidden, action_dim
        b_in, b_h = 1 / math.sqrt(obs_dim), 1 / math.sqrt(H)
        self.w1 = _uniform((H, obs_dim), b_in, generator)
        self.b1 = _uniform((H,), b_in, generator)
        self.w2 = _uniform((H, H), b_h, generator)
        self.b2 = _uniform((H,), b_h, generator)
        self.w3 = _uniform((K, H, H), b_h, generator)
        self.b3 = _uniform((K, H), b_h, generator)
        self.w4 = _uniform((K, A, H), FINAL_INIT, generator)
        self.b4 = _uniform((K, A), FINAL_INIT, generator)
        _register_input_masks(self, input_masks, K, obs_dim)
        # The dtype of the per-head layer-3 products in `forward` (the update's largest matmuls):
        # torch.bfloat16 runs them on bf16 copies of W3 and h2 (AMX on CPUs that have it), with
        # the parameters, gradients and every other operation in float32 (AgentConfig.precision).
        self.matmul_dtype: torch.dtype | None = None  # None: the parameters' own dtype

    def torso(self, obs: torch.Tensor) -> torch.Tensor:
        """The shared features `h2(s)`, (B, H)."""
        h1 = tanh(F.linear(obs, self.w1, self.b1))
        return tanh(F.linear(h1, self.w2, self.b2))

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        """Actions of every head, (B, K, A) (a permuted view of a head-major (K, A, B) tensor)."""
        if self.input_masks is not None:
            # One torso pass per mask, (M, B, H), unbound (not indexed), so that the backward
            # pass stacks the M gradients once instead of filling an (M, B, H) tensor per use.
            h2 = self.torso(_per_head_inputs(self, obs)).unbind(0)
            parts = [_ActorHeads.apply(h2[g], *weights, self.matmul_dtype)
                     for g, weights in zip(self.run_groups, _run_split(self, self.w3, self.b3, self.w4, self.b4))]
            return torch.cat(parts, 0).permute(2, 0, 1)
        actions = _ActorHeads.apply(self.torso(obs), self.w3, self.b3, self.w4, self.b4, self.matmul_dtype)
        return actions.permute(2, 0, 1)

    def forward_train(self, obs: torch.Tensor,
                      w3_lowp: torch.Tensor | None = None) -> tuple[torch.Tensor, tuple]:
        """`forward` without autograd, for `backward`: the actions (B, K, A) and what
        `backward` reads. `w3_lowp`: a copy of W3 in `matmul_dtype` kept current by the caller
        (the learner's bf16 shadow), used instead of converting W3. Call under `torch.no_grad()`."""
        _check_unmasked(self, "Actor.forward_train")
        h1 = tanh_(torch.addmm(self.b1, obs, self.w1.t()))
        h2 = tanh_(torch.addmm(self.b2, h1, self.w2.t()))
        act, heads = actor_heads_forward(h2, self.w3, self.b3, self.w4, self.b4, self.matmul_dtype, w3_lowp)
        return act.permute(2, 0, 1), (obs, h1, h2, heads)

    def preactivations(self, obs: torch.Tensor) -> torch.Tensor:
        """The heads' pre-tanh outputs `u_i(s)` (`mu_i = tanh(u_i)`), (B, K, A) (the learners'
        pre-activation penalty, AgentConfig.preact_l2)."""
        return self.actions_and_preactivations(obs)[1]

    def actions_and_preactivations(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """`forward(obs)` and `preactivations(obs)` from one pass, both (B, K, A) and
        differentiable (the actor step with AgentConfig.preact_l2), in plain autograd operations:
        every head's layer 3 in one batched product (measured faster here than a product per
        run of heads that share a mask)."""
        # Head-major, h2 (K, H, B), h3 (K, H, B), u (K, A, B), as `actor_heads_forward`: the
        # backward's products give dW3 and dW4 in the parameters' own layout (dW3 transposed was
        # a 7 MB copy at K = 43), and dW3 = g3 h2^T reads h2 as the transposed view it runs fastest on.
        if self.input_masks is None:
            h2 = self.torso(obs).t().expand(self.num_heads, -1, -1)  # every head the same
        else:
            h2 = self.torso(_per_head_inputs(self, obs)).transpose(1, 2)[self.head_group]  # each its mask's
        h3 = tanh(torch.baddbmm(self.b3.unsqueeze(2), self.w3, h2))
        u = torch.baddbmm(self.b4.unsqueeze(2), self.w4, h3).permute(2, 0, 1)
        return torch.tanh(u), u

    def saved_preactivations(self, saved: tuple) -> torch.Tensor:
        """`preactivations` from what `forward_train` saved, (B, K, A) (a view of head-major)."""
        _, _, w4, h3, _ = saved[3]
        return torch.baddbmm(self.b4.unsqueeze(2), w4, h3).permute(2, 0, 1)

    def backward(self, saved: tuple, g_actions: torch.Tensor,
                 lowp_grad: bool = False, g_preact: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
        """Gradients of `sum(g_actions * actions)` wrt every parameter, by name (the hand-written
        backward pass of `forward_train`; g_actions (B, K, A)), plus `sum(g_preact * u)` where
        `g_preact` (B, K, A), a gradient wrt the pre-tanh outputs, is given. With `lowp_grad`,
        the gradient of W3 stays in the reduced `matmul_dtype` that its product returns (for an
        optimiser step that reads it so); every other gradient is float32."""
        obs, h1, h2, heads = saved
        dh2, dw3, db3, dw4, db4 = actor_heads_backward(
            heads, g_actions.permute(1, 2, 0), lowp_grad=lowp_grad,
            g_pre=None if g_preact is None else g_preact.permute(1, 2, 0))
        g2 = torch.ops.aten.tanh_backward(dh2, h2)
        g1 = torch.ops.aten.tanh_backward(torch.mm(g2, self.w2), h1)
        return {"w1": torch.mm(g1.t(), obs), "b1": g1.sum(0), "w2": torch.mm(g2.t(), h1), "b2": g2.sum(0),
                "w3": dw3, "b3": db3, "w4": dw4, "b4": db4}

    def forward_heads(self, obs: torch.Tensor, heads: torch.Tensor) -> torch.Tensor:
        """The action of head `heads[n]` for row n, (N, A) (acting and evaluation).

        The rows are grouped by head and padded to the largest group, so that each head's rows
        go through its weights in one batched matmul (U groups of m rows, no loop); when that
        padding would cost more than computing every head for every row (U * m > N * K), all
        heads are computed and each row's head picked out instead."""
        K, H = self.num_heads, self.hidden
        N = heads.shape[0]
        h2 = self.torso(obs if self.input_masks is None else obs * self.input_masks[heads])
        sorted_heads, order = torch.sort(heads, stable=True)
        groups, group_of, counts = torch.unique_consecutive(sorted_heads, return_inverse=True, return_counts=True)
        U, m = groups.shape[0], int(counts.max())
        if U * m > N * K:
            return self.forward(obs)[torch.arange(N, device=obs.device), heads]
        pos = torch.arange(N, device=obs.device) - (torch.cumsum(counts, 0) - counts)[group_of]
        x = h2.new_zeros(U, m, H)
        x[group_of, pos] = h2[order]
        if U == K:  # every head present: the stacked weights as they are, no gather
            w3, b3, w4, b4 = self.w3, self.b3, self.w4, self.b4
        else:
            w3, b3, w4, b4 = self.w3[groups], self.b3[groups], self.w4[groups], self.b4[groups]
        h3 = torch.tanh(torch.baddbmm(b3.unsqueeze(1), x, w3.transpose(1, 2)))  # (U, m, H)
        a = torch.tanh(torch.baddbmm(b4.unsqueeze(1), h3, w4.transpose(1, 2)))  # (U, m, A)
        out = a.new_empty(N, a.shape[2])
        out[order] = a[group_of, pos]
        return out


class Critic(nn.Module):
    """`Q_i(s, a_i)` for K heads. Shared `h1 = tanh(W1 s + b1)`; then per `form`:

    - "preactivation": `h_i = tanh(W2 h1 + U_i a_i + c_i)`, `Q_i = v_i . h_i + d_i`
      (head i's second layer has fan-in H + A, as Lillicrap's critic with the action entering
      the second layer);
    - "additive": `Q_i = v_i . (tanh(W2 h1 + b2) + tanh(U_i a_i + c_i)) + d_i` (the paper's
      figure literally; `U_i` is its own layer of fan-in A).

    `input_masks`: as the Actor's, head i's Q is computed from `s * input_masks[i]`.
    """

    def __init__(self, obs_dim: int, action_dim: int, num_heads: int, hidden: int = 400,
                 form: str = "preactivation", generator: torch.Generator | None = None,
                 input_masks: torch.Tensor | None = None):
        super().__init__()
        if form not in ("preactivation", "additive"):
            raise ValueError(f"Critic form must be 'preactivation' or 'additive', got {form!r}")
        if min(obs_dim, action_dim, num_heads, hidden) < 1:
            raise ValueError("Critic sizes must be positive")
        self.obs_dim, self.action_dim, self.num_heads, self.hidden = obs_dim, action_dim, num_heads, hidden
        self.form = form
        K, H, A = num_heads, hidden, action_dim
        b_in = 1 / math.sqrt(obs_dim)
        self.w1 = _uniform((H, obs_dim), b_in, generator)
        self.b1 = _uniform((H,), b_in, generator)
        if form == "preactivation":
            b2 = 1 / math.sqrt(H + A)
            self.w2 = _uniform((H, H), b2, generator)
            self.b2 = None  # the per-head c_i is this layer's bias
            self.u = _uniform((K, H, A), b2, generator)
            self.c = _uniform((K, H), b2, generator)
        else:
            b2, b_a = 1 / math.sqrt(H), 1 / math.sqrt(A)
            self.w2 = _uniform((H, H), b2, generator)
            self.b2 = _uniform((H,), b2, generator)
            self.u = _uniform((K, H, A), b_a, generator)
            self.c = _uniform((K, H), b_a, generator)
        self.v = _uniform((K, H), FINAL_INIT, generator)
        self.d = _uniform((K,), FINAL_INIT, generator)
        _register_input_masks(self, input_masks, K, obs_dim)

    def weight_matrices(self) -> list[nn.Parameter]:
        """The parameters under L2 weight decay (weights, not biases)."""
        return [self.w1, self.w2, self.u, self.v]

    def trunk(self, obs: torch.Tensor) -> torch.Tensor:
        """The state-only part of the second layer, (B, H): `W2 h1(s)` ("preactivation") or
        `tanh(W2 h1(s) + b2)` ("additive")."""
        h1 = tanh(F.linear(obs, self.w1, self.b1))
        if self.form == "preactivation":
            return F.linear(h1, self.w2)
        return tanh(F.linear(h1, self.w2, self.b2))

    def heads(self, trunk: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """Q of every head, (B, K), from `trunk(s)` and the action: (B, A), one action for all
        heads (the replayed action), or (B, K, A), one action per head."""
        return _CriticHeads.apply(trunk, action, self.u, self.c, self.v, self.d, self.form == "additive")

    def forward(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """Q of every head, (B, K); `action` is (B, A) or (B, K, A)."""
        if self.input_masks is not None:
            return self._masked_forward(obs, action)
        return self.heads(self.trunk(obs), action)

    def head_forward(self, obs: torch.Tensor, action: torch.Tensor, head: int) -> torch.Tensor:
        """Q of head `head` alone, (B,), at `action` (B, A): the trunk once, on that head's
        masked input (what `forward(obs, action)[:, head]` computes, without the other heads)."""
        z = self.trunk(obs if self.input_masks is None else obs * self.input_masks[head])
        h = slice(head, head + 1)
        return _CriticHeads.apply(z, action, self.u[h], self.c[h], self.v[h], self.d[h],
                                  self.form == "additive")[:, 0]

    def _masked_forward(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """`forward` with per-head input masks: the trunk once per mask, then each run of heads
        through the per-head part on its mask's trunk."""
        z = self.trunk(_per_head_inputs(self, obs)).unbind(0)  # M of (B, H); unbound as in the Actor's
        heads = _run_split(self, self.u, self.c, self.v, self.d)
        actions = [action] * len(heads) if action.dim() == 2 else [a for a, in _run_split(self, action, dim=1)]
        additive = self.form == "additive"
        parts = [_CriticHeads.apply(z[g], a, u, c, v, d, additive)
                 for g, a, (u, c, v, d) in zip(self.run_groups, actions, heads)]
        return torch.cat(parts, 1)

    def _trunk_train(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """`trunk` without autograd: (h1, z), both (B, H). In the pre-activation form z is the
        transposed view of an (H, B) product, the layout the per-head part reads (no copy)."""
        _check_unmasked(self, "Critic's training pass")
        h1 = tanh_(torch.addmm(self.b1, obs, self.w1.t()))
        if self.form == "preactivation":
            return h1, torch.mm(self.w2, h1.t()).t()
        return h1, tanh_(torch.addmm(self.b2, h1, self.w2.t()))

    def forward_train(self, obs: torch.Tensor, action: torch.Tensor) -> tuple[torch.Tensor, tuple]:
        """`forward` without autograd, for `backward`: Q (B, K) and what `backward` reads.
        Call under `torch.no_grad()`."""
        h1, z = self._trunk_train(obs)
        q, heads = critic_heads_forward(z, action, self.u, self.c, self.v, self.d, self.form == "additive")
        return q, (obs, h1, z, heads)

    def backward(self, saved: tuple, gq: torch.Tensor) -> dict[str, torch.Tensor]:
        """Gradients of `sum(gq * Q)` wrt every parameter, by name (the hand-written backward
        pass of `forward_train`; gq (B, K))."""
        obs, h1, z, heads = saved
        dz, _, du, dc, dv, dd = critic_heads_backward(heads, gq, (True, False, True, True, True, True))
        return self._trunk_backward(obs, h1, z, dz, {"u": du, "c": dc, "v": dv, "d": dd})

    def _trunk_backward(self, obs, h1, z, dz, grads: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """`grads` with the trunk's gradients added, from dz (B, H), the gradient wrt `z`."""
        if self.form == "additive":
            dz = torch.ops.aten.tanh_backward(dz, z)
            grads["b2"] = dz.sum(0)
        grads["w2"] = torch.mm(dz.t(), h1)
        g1 = torch.ops.aten.tanh_backward(torch.mm(dz, self.w2), h1)
        grads["w1"], grads["b1"] = torch.mm(g1.t(), obs), g1.sum(0)
        return grads

    def td_step(self, obs: torch.Tensor, action: torch.Tensor,
                y: torch.Tensor) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """The critic step's Q (B, K) at the replayed action (B, A) and the gradients of
        `losses.td_loss(Q, y)` (eq. 2-3) for the TD targets y (B, K) wrt every parameter, by
        name: `forward_train`, `td_loss_grad` and `backward`, which in the pre-activation form
        on the C kernel are one pass that keeps the hidden layer instead of recomputing it. Call
        under `torch.no_grad()`."""
        if self.form == "preactivation" and kernels.usable(obs, action, y, self.u, action_size=self.u.shape[2]):
            h1, z = self._trunk_train(obs)
            z_t, a_t = _kernel_layout(z, action, False)
            q, g, dz_t, du, dc, dv = kernels.critic_td_step(z_t, a_t, self.u, self.c, self.v, self.d,
                                                            y.t().contiguous(), 2.0 / obs.shape[0])
            grads = {"u": du, "c": dc, "v": dv, "d": g.sum(1)}
            return q.t(), self._trunk_backward(obs, h1, z, dz_t.t(), grads)
        q, saved = self.forward_train(obs, action)
        return q, self.backward(saved, td_loss_grad(q, y))

    def value_and_action_grad(self, obs: torch.Tensor, action: torch.Tensor,
                              gq: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Q (B, K) and the gradient of `sum(gq * Q)` wrt `action` (its shape), the parameters
        held fixed (the actor loss, eq. 4, whose gradient wrt Q does not depend on Q). Call
        under `torch.no_grad()`."""
        _, z = self._trunk_train(obs)
        return critic_heads_value_and_action_grad(z, action, self.u, self.c, self.v, self.d,
                                                  self.form == "additive", gq)


# ---------------------------------------------------------------------------------------------
# The per-head parts: forward functions and their hand-written backward passes, called directly
# by `forward_train` / `backward` (the learner) and, through thin autograd Functions, by
# `forward` (so the modules stay differentiable for anyone else).
#
# Why: at K = 43 the per-head tensors ((B, K, 200) in the actor, (B, K, 400) in the critic) are
# larger than the L2 cache, so every elementwise op is a pass through memory; autograd's generic
# backward of the same graph makes 2-3 times as many passes and copies strided views for the
# small batched matmuls. Here everything per-head is kept head-major, (K, features, B), so each
# step is one contiguous matmul / batched matmul or one in-place elementwise pass (the matmul
# orientations were chosen by measurement: MKL's speed differs by 2-3x between them).


def actor_heads_forward(h2, w3, b3, w4, b4, dtype=None, w3_lowp=None):
    """Layers 3-4 of every head: h3_i = tanh(W3_i h2 + b3_i), mu_i = tanh(W4_i h3_i + b4_i).
    In: h2 (B, H). Out: the actions, head-major (K, A, B), and what the backward pass reads.

    With `dtype` bfloat16 (None: the parameters' dtype) the three layer-3 products (forward,
    dh2, dW3) take bf16 copies of W3, h2 and the layer-3 gradient and return bf16, promoted to
    float32 at once (bias, tanh and everything after stay float32). On this project's AMX CPU
    each product ran 2-7x faster than in float32 (docs/performance.md). `w3_lowp`, W3 already
    in `dtype` (the learner's shadow), saves converting it here. On float32 CPU tensors with the
    C kernels, everything after the product is one pass (`kernels.actor_out_forward`)."""
    K, H = b3.shape
    w3_flat = w3.reshape(K * H, -1)
    if dtype is not None and dtype != w3.dtype:
        w3_flat = w3_flat.to(dtype) if w3_lowp is None else w3_lowp.view(K * H, -1)
        h2 = h2.to(dtype)
    if w3_flat.dtype in (torch.float32, torch.bfloat16) and kernels.usable(b3, w4, b4, action_size=w4.shape[1]):
        # One wide matmul for all heads (they all read h2): (K*H, H) x (H, B); then one pass.
        act, h3 = kernels.actor_out_forward(torch.mm(w3_flat, h2.t()), b3.reshape(K * H), w4, b4)
        return act, (h2, w3_flat, w4, h3.view(K, H, -1), act)  # h2, W3 in the products' dtype
    if w3_flat.dtype == b3.dtype:
        h3 = torch.addmm(b3.reshape(K * H, 1), w3_flat, h2.t()).tanh_()
    else:
        h3 = torch.add(torch.mm(w3_flat, h2.t()), b3.reshape(K * H, 1)).tanh_()  # float32
    h3 = h3.view(K, H, -1)
    act = torch.baddbmm(b4.unsqueeze(2), w4, h3).tanh_()  # (K, A, H) x (K, H, B)
    return act, (h2, w3_flat, w4, h3, act)


def actor_heads_backward(saved, g_act, need=(True,) * 5, lowp_grad=False, g_pre=None):
    """Gradients (dh2, dW3, db3, dW4, db4) of `sum(g_act * actions)` (g_act (K, A, B)), plus
    `sum(g_pre * u)` with `g_pre` (K, A, B) a gradient wrt the pre-tanh outputs u if given; None
    where `need` (one flag per input of `actor_heads_forward`) is False. With `lowp_grad`, dW3
    is left in the reduced dtype of its product (if there was one)."""
    h2, w3_flat, w4, h3, act = saved
    K, H, B = h3.shape
    if g_pre is None and w3_flat.dtype in (torch.float32, torch.bfloat16) and kernels.usable(
            g_act, h3, act, w4, action_size=w4.shape[1]):
        # Everything between the actions' gradient and the two products in one pass.
        g3_mm, db3, dw4, db4 = kernels.actor_out_backward(g_act.contiguous(), act, h3.view(K * H, B), w4,
                                                          w3_flat.dtype)
        db3 = db3.view(K, H)
    else:
        g_out = torch.ops.aten.tanh_backward(g_act, act)  # (K, A, B)
        if g_pre is not None:
            g_out = g_out + g_pre
        dw4 = torch.bmm(g_out, h3.transpose(1, 2))
        db4 = g_out.sum(2)
        g3 = torch.bmm(w4.transpose(1, 2), g_out)  # (K, H, B)
        torch.ops.aten.tanh_backward.grad_input(g3, h3, grad_input=g3)
        g3 = g3.view(K * H, B)
        db3 = g3.sum(1).view(K, H)
        g3_mm = g3.to(w3_flat.dtype)  # no copy in float32
    # The products in W3's dtype; dh2 back in the parameters' dtype at once (dW3 too unless lowp_grad).
    dh2 = torch.mm(g3_mm.t(), w3_flat).to(h3.dtype) if need[0] else None
    dw3 = torch.mm(g3_mm, h2).view(K, H, -1) if need[1] else None
    if dw3 is not None and not lowp_grad:
        dw3 = dw3.to(h3.dtype)
    return dh2, dw3, db3 if need[2] else None, dw4 if need[3] else None, db4 if need[4] else None


class _ActorHeads(torch.autograd.Function):
    """`actor_heads_forward` for autograd: in (h2, w3, b3, w4, b4, dtype), out (K, A, B)."""

    @staticmethod
    def forward(ctx, h2, w3, b3, w4, b4, dtype):
        act, saved = actor_heads_forward(h2, w3, b3, w4, b4, dtype)
        ctx.save_for_backward(*saved)
        return act

    @staticmethod
    def backward(ctx, g_act):
        return (*actor_heads_backward(ctx.saved_tensors, g_act, ctx.needs_input_grad[:5]), None)


def _with_ones(x: torch.Tensor, dim: int) -> torch.Tensor:
    """`x` with a row of ones appended along `dim` (the bias input of an augmented matmul)."""
    shape = list(x.shape)
    shape[dim] = 1
    return torch.cat([x, x.new_ones(shape)], dim)


def critic_heads_forward(z, action, u, c, v, d, additive):
    """The critic's per-head part, Q (B, K), from the trunk z (B, H) and the action (B, A) or
    (B, K, A); also returns what `critic_heads_backward` reads. Pre-activation form:
    Q_i = v_i . tanh(z + U_i a_i + c_i) + d_i; additive form: Q_i = v_i . (z + tanh(U_i a_i +
    c_i)) + d_i, with z = tanh(W2 h1 + b2) already applied.

    Two implementations of the same function: on float32 CPU tensors the fused C kernel
    (`iu.agent.kernels`, 1.7x faster on these tensors at K = 43), otherwise torch ops (GPU,
    float64, no C compiler, `kernels.use_kernels(False)`); the tests hold them equal."""
    if kernels.usable(z, action, u, c, v, d, action_size=u.shape[2]):
        # No (K, H, B) tensor is stored: the backward pass recomputes the hidden layer.
        z_t, a_t = _kernel_layout(z, action, additive)
        q = kernels.critic_forward(z_t, a_t, u, c, v, d)  # (K, B)
        if additive:
            q.addmm_(v, z.t())  # + v_i . z
        return q.t(), (True, additive, (z, z_t, a_t, u, c, v))
    K, H, A = u.shape
    B = z.shape[0]
    if action.dim() == 2:
        a_t = action.t()  # (A, B)
        pre = torch.addmm(c.view(K * H, 1), u.view(K * H, A), a_t).view(K, H, B)
    else:
        a_t = action.permute(1, 2, 0)  # (K, A, B); contiguous when it comes from the Actor
        pre = torch.baddbmm(c.unsqueeze(2), u, a_t)
    if not additive:
        pre.add_(z.t().contiguous())  # contiguous: a strided broadcast add is 5x slower
    h = pre.tanh_()  # (K, H, B)
    q = torch.baddbmm(d.view(K, 1, 1), v.unsqueeze(1), h).view(K, B)
    if additive:
        q.addmm_(v, z.t())  # + v_i . z
    return q.t(), (False, additive, (z, a_t, u, v, h))


def _kernel_layout(z, action, additive):
    """The trunk (H, B) (None in the additive form, where z is added outside the kernel) and
    the action (A, B) or (K, A, B), contiguous as the C kernel reads them; no copy where they
    already are (the trunk of `Critic.forward_train`, the actor's head-major actions). The
    head parameters u, c, v, d are the module's own tensors: contiguous."""
    z_t = None if additive else z.t().contiguous()
    a_t = action.t().contiguous() if action.dim() == 2 else action.permute(1, 2, 0).contiguous()
    return z_t, a_t


def critic_heads_backward(saved, gq, need=(True,) * 6):
    """Gradients (dz, da, du, dc, dv, dd) of `sum(gq * Q)` (gq (B, K)), None where `need`
    (one flag per tensor input of `critic_heads_forward`) is False; da has the action's shape."""
    fused, additive, tensors = saved
    g = gq.t().contiguous()  # (K, B)
    if fused:
        z, z_t, a_t, u, c, v = tensors
        _, dz_t, du, dc, dv, da = kernels.critic_backward(
            z_t, a_t, u, c, v, g, need_dz=need[0] and not additive, need_du=need[2],
            need_dc=need[3], need_dv=need[4], need_da=need[1])
        dd = g.sum(1) if need[5] else None
        dz = _additive_trunk_grads(additive, need, g, gq, z, v, dv)
        if need[0] and not additive:
            dz = dz_t.t()
        if da is not None:
            da = da.t() if a_t.dim() == 2 else da.permute(2, 0, 1)  # (B, A) | (B, K, A)
        return dz, da, du, dc, dv, dd
    z, a_t, u, v, h = tensors
    K, H, B = h.shape
    A = u.shape[2]
    dv = torch.bmm(g.unsqueeze(1), h.transpose(1, 2)).view(K, H) if need[4] else None
    dd = g.sum(1) if need[5] else None
    dz = _additive_trunk_grads(additive, need, g, gq, z, v, dv)
    dpre = torch.mul(v.unsqueeze(2), g.unsqueeze(1))  # (K, H, B)
    torch.ops.aten.tanh_backward.grad_input(dpre, h, grad_input=dpre)
    if need[0] and not additive:
        dz = dpre.sum(0).t()
    du = dc = da = None
    # dU and dc in one pass over dpre: the action with a row of ones appended.
    a1 = _with_ones(a_t, a_t.dim() - 2) if need[2] or need[3] else None  # (A+1, B) | (K, A+1, B)
    if a_t.dim() == 2:
        flat = dpre.view(K * H, B)
        if need[2] or need[3]:
            duc = torch.mm(a1, flat.t())  # (A+1, K*H)
            du = duc[:A].t().contiguous().view(K, H, A) if need[2] else None  # contiguous: see AdamStepper
            dc = duc[A].view(K, H) if need[3] else None
        if need[1]:
            da = torch.mm(flat.t(), u.reshape(K * H, A))
    else:
        if need[2] or need[3]:
            duc = torch.bmm(a1, dpre.transpose(1, 2))  # (K, A+1, H)
            du = duc[:, :A].transpose(1, 2).contiguous() if need[2] else None
            dc = duc[:, A].contiguous() if need[3] else None
        if need[1]:
            da = torch.bmm(u.transpose(1, 2), dpre).permute(2, 0, 1)  # (B, K, A)
    return dz, da, du, dc, dv, dd


def critic_heads_value_and_action_grad(z, action, u, c, v, d, additive, gq):
    """`critic_heads_forward`'s Q and `critic_heads_backward`'s gradient wrt the action, for
    gq (B, K) known in advance: with the C kernel in one pass over the hidden layer."""
    if not kernels.usable(z, action, u, c, v, d, gq, action_size=u.shape[2]):
        q, saved = critic_heads_forward(z, action, u, c, v, d, additive)
        return q, critic_heads_backward(saved, gq, (False, True, False, False, False, False))[1]
    z_t, a_t = _kernel_layout(z, action, additive)
    q, *_, da = kernels.critic_backward(z_t, a_t, u, c, v, gq.t().contiguous(), need_dz=False,
                                        need_du=False, need_dc=False, need_dv=False, need_da=True, d=d)
    if additive:
        q.addmm_(v, z.t())  # + v_i . z
    return q.t(), da.t() if a_t.dim() == 2 else da.permute(2, 0, 1)


def _additive_trunk_grads(additive, need, g, gq, z, v, dv):
    """Additive form: Q_i has the extra term v_i . z; add its part of dv (in place) and return
    dz. None in the pre-activation form."""
    if not additive:
        return None
    if need[4]:
        dv.addmm_(g, z)
    return torch.mm(gq, v) if need[0] else None


class _CriticHeads(torch.autograd.Function):
    """`critic_heads_forward` for autograd: in (z, action, u, c, v, d, additive), out Q (B, K)."""

    @staticmethod
    def forward(ctx, z, action, u, c, v, d, additive):
        q, (fused, additive, tensors) = critic_heads_forward(z, action, u, c, v, d, additive)
        ctx.flags = fused, additive
        ctx.save_for_backward(*tensors)
        return q

    @staticmethod
    def backward(ctx, gq):
        saved = (*ctx.flags, ctx.saved_tensors)
        return (*critic_heads_backward(saved, gq, ctx.needs_input_grad[:6]), None)
