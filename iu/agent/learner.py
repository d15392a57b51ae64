"""The IU learner: multi-head DDPG updates (paper eq. 2-4) on an explicit training state."""

from __future__ import annotations

import copy
import ctypes
import dataclasses
import sys
from typing import Any

import numpy as np
import torch

from iu.agent import kernels
from iu.agent.config import AgentConfig, check_device, resolve_precision
from iu.agent.losses import (action_penalty, action_penalty_grad, actor_loss, actor_loss_grad, return_bounds,
                             td_loss, td_target)
from iu.agent.networks import Actor, Critic
from iu.agent.normaliser import ObservationNormaliser
from iu.agent.replay import Batch


@dataclasses.dataclass
class TrainingState:
    """Everything an update reads and writes."""

    actor: Actor
    critic: Critic
    target_actor: Actor
    target_critic: Critic
    actor_opt: torch.optim.Adam
    critic_opt: torch.optim.Adam
    num_updates: int = 0


_MALLOC_TUNED = False


def tune_malloc() -> bool:
    """Keep freed memory in the process heap (glibc only; once per process; True if applied).

    An update allocates tensors of several MB (per-head activations, gradients). glibc serves
    those from fresh mmap'd pages, or trims the heap when they are freed, so every update took
    ~1000 page faults, about 10% of its time at K = 43. With a high mmap threshold and no heap
    trimming the same pages are reused. The cost: the heap does not shrink back to the OS.
    """
    global _MALLOC_TUNED
    if _MALLOC_TUNED or not sys.platform.startswith("linux"):
        return _MALLOC_TUNED
    try:
        libc = ctypes.CDLL("libc.so.6")
        libc.gnu_get_libc_version  # glibc, not musl
    except (OSError, AttributeError):
        return False
    M_TRIM_THRESHOLD, M_TOP_PAD, M_MMAP_THRESHOLD = -1, -2, -3
    ok = all(libc.mallopt(opt, val) == 1 for opt, val in (
        (M_MMAP_THRESHOLD, 1 << 30), (M_TRIM_THRESHOLD, 1 << 30), (M_TOP_PAD, 64 << 20)))
    _MALLOC_TUNED = ok
    return ok


def _adam(params, lr: float, **kw) -> torch.optim.Adam:
    # Fused Adam is one kernel for all parameters (PROBES: ~25% faster update than the default).
    try:
        return torch.optim.Adam(params, lr=lr, fused=True, **kw)
    except (RuntimeError, ValueError):  # a device without a fused kernel
        return torch.optim.Adam(params, lr=lr, foreach=True, **kw)


def critic_adam_groups(critic: Critic, l2: float) -> list[dict]:
    """The critic's Adam parameter groups: the weight matrices with L2 decay, the biases without."""
    weights = {id(p) for p in critic.weight_matrices()}
    return [
        {"params": [p for p in critic.parameters() if id(p) in weights], "weight_decay": l2},
        {"params": [p for p in critic.parameters() if id(p) not in weights], "weight_decay": 0.0},
    ]


class AdamStepper:
    """`opt.step()` for a fused Adam with less Python per update, and, given the target network
    and tau, the soft target update of its parameters in the same pass.

    On float32 CPU parameters with the C kernels, one `kernels.FusedAdam` call steps every
    parameter group and updates the targets (torch's Adam and lerp within float rounding; the
    tests compare them); elsewhere (a GPU, no compiler, `kernel=False`) it is the one fused
    torch call per parameter group that `Adam.step` makes, then `_foreach_lerp_` (exactly
    torch's step). Either runs on the optimiser's own state tensors, so its state_dict and
    checkpoints are unchanged, with the argument lists built once instead of at every step.
    Until Adam's state exists (the first step) and for Adams the fast paths do not cover
    (amsgrad and the like) it calls `opt.step()`. Call `reset()` after `opt.load_state_dict`,
    which replaces the state tensors.

    `shadows` / `target_shadows` map parameter names to bfloat16 tensors of the same shape that
    the step keeps equal to bfloat16(parameter) / bfloat16(its target), written in the same
    pass (they need the C kernels); a shadowed parameter's gradient may come as bfloat16."""

    def __init__(self, opt: torch.optim.Adam, module: torch.nn.Module | None = None, *,
                 target: torch.nn.Module | None = None, tau: float = 0.0,
                 shadows: dict[str, torch.Tensor] | None = None,
                 target_shadows: dict[str, torch.Tensor] | None = None, kernel: bool = True):
        self.opt = opt
        self.params = [p for g in opt.param_groups for p in g["params"]]
        # The parameters' names in `module`, for `step(grads)` with gradients by name.
        names = {id(p): n for n, p in module.named_parameters()} if module is not None else {}
        self.names = [names.get(id(p)) for p in self.params]
        self.targets = None
        if target is not None:
            by_name = dict(target.named_parameters())
            self.targets = [by_name[n] for n in self.names]
        self.tau = float(tau)
        self.shadows = dict(shadows or {})
        self.target_shadows = dict(target_shadows or {})
        unknown = (set(self.shadows) | set(self.target_shadows)) - set(self.names)
        if unknown:
            raise ValueError(f"AdamStepper shadows name no parameter of the module: {sorted(unknown)}")
        if (self.shadows or self.target_shadows) and not kernels.available():
            raise ValueError("AdamStepper shadows need the C kernels (iu.agent.kernels.available())")
        self.kernel = kernel
        self._lowp_grads: dict[str, torch.Tensor] = {}
        self._plan: tuple | bool | None = None  # None: not built yet; False: use opt.step()

    def reset(self) -> None:
        self._plan = None

    def __getstate__(self) -> dict:
        # A copy (deepcopy, pickle) rebuilds its plan: the kernel's plan holds raw pointers to
        # the original's tensors.
        return {**self.__dict__, "_plan": None}

    def refresh_shadows(self) -> None:
        """Set every shadow from its parameter or target (after they changed outside `step`)."""
        for j, (p, name) in enumerate(zip(self.params, self.names)):
            if name in self.shadows:
                self.shadows[name].copy_(p.detach())
            if name in self.target_shadows:
                self.target_shadows[name].copy_(self.targets[j].detach())

    def _make_plan(self) -> tuple | bool:
        opt = self.opt
        for group in opt.param_groups:
            if group["amsgrad"] or group["maximize"] or group.get("decoupled_weight_decay") \
                    or group.get("capturable") or group.get("differentiable") or torch.is_tensor(group["lr"]):
                return False
        betas = {g["betas"] for g in opt.param_groups}
        eps = {g["eps"] for g in opt.param_groups}
        states = [opt.state[p] for p in self.params]
        # The step counts as views of one tensor, so that one `add_` counts every parameter's
        # step (`_foreach_add_` over 0-d tensors cost about 40 us a call on the CPU).
        counts = torch.stack([s["step"].detach() for s in states])
        for j, state in enumerate(states):
            state["step"] = counts[j]
        self._counts = counts
        tensors = [*self.params, *(self.targets or [])]
        same_step = len(set(counts.tolist())) == 1  # as Adam's parameters always are here
        if self.kernel and same_step and len(betas) == 1 and len(eps) == 1 \
                and kernels.usable(*tensors):
            (beta1, beta2), = betas
            group_of = {id(p): g for g in opt.param_groups for p in g["params"]}
            fused = kernels.FusedAdam(
                [p.detach() for p in self.params], [s["exp_avg"] for s in states],
                [s["exp_avg_sq"] for s in states],
                lrs=[group_of[id(p)]["lr"] for p in self.params],
                weight_decays=[group_of[id(p)]["weight_decay"] for p in self.params],
                beta1=beta1, beta2=beta2, eps=eps.pop(),
                shadows=[self.shadows.get(n) for n in self.names],
                targets=None if self.targets is None else [t.detach() for t in self.targets],
                tau=self.tau,
                target_shadows=None if self.targets is None else [self.target_shadows.get(n) for n in self.names])
            return "kernel", fused
        if self.shadows or self.target_shadows or getattr(torch, "_fused_adam_", None) is None \
                or not all(g.get("fused") for g in opt.param_groups):
            return False
        groups = [(g, g["params"], [opt.state[p]["exp_avg"] for p in g["params"]],
                   [opt.state[p]["exp_avg_sq"] for p in g["params"]],
                   [opt.state[p]["step"] for p in g["params"]]) for g in opt.param_groups]
        return "torch", groups

    def step(self, grads: dict[str, torch.Tensor] | None = None) -> None:
        """One Adam step (and soft update) from the parameters' `.grad`, or first set them from
        `grads` (by name in the module given to the constructor; a shadowed parameter's
        gradient may be bfloat16)."""
        if grads is not None:
            for p, name in zip(self.params, self.names):
                if name in self.shadows:  # may be bf16, which `.grad` of a float32 tensor refuses
                    self._lowp_grads[name] = grads[name]
                    p.grad = None
                else:
                    # torch's fused CPU Adam reads a strided gradient as if it were contiguous
                    # (torch 2.13: wrong steps, no error), so none reaches it strided.
                    g = grads[name]
                    p.grad = g if g.is_contiguous() else g.contiguous()
        if self._plan is None and all(p in self.opt.state for p in self.params):
            self._plan = self._make_plan()
        ready = all(p.grad is not None or name in self._lowp_grads for p, name in zip(self.params, self.names))
        if not self._plan or not ready:
            self._step_with_opt()
            return
        kind, plan = self._plan
        self._counts.add_(1)  # every parameter's step count (views of it)
        if kind == "kernel":
            g = [self._lowp_grads.pop(n) if n in self._lowp_grads else p.grad
                 for p, n in zip(self.params, self.names)]
            plan.step(g, self._counts[0].item())  # all equal (checked when the plan was made)
            return
        for group, params, exp_avgs, exp_avg_sqs, group_steps in plan:
            beta1, beta2 = group["betas"]
            torch._fused_adam_(params, [p.grad for p in params], exp_avgs, exp_avg_sqs, [], group_steps,
                               lr=group["lr"], beta1=beta1, beta2=beta2, weight_decay=group["weight_decay"],
                               eps=group["eps"], amsgrad=False, maximize=False)
        self._soft_update()

    def _soft_update(self) -> None:
        """t <- t + tau (p - t) for every parameter's target (the torch paths' one call)."""
        if self.targets is not None:
            with torch.no_grad():
                torch._foreach_lerp_(self.targets, self.params, self.tau)

    def _step_with_opt(self) -> None:
        # The optimiser's own step (the first one, which creates its state, or an Adam the fast
        # paths do not cover): the shadowed parameters' gradients promoted to `.grad`, then the
        # soft update, then the shadows set.
        for p, name in zip(self.params, self.names):
            if name in self._lowp_grads:
                p.grad = self._lowp_grads.pop(name).to(p.dtype)
        self.opt.step()
        self._soft_update()
        self.refresh_shadows()


def network_state(state: dict[str, Any]) -> dict[str, Any]:
    """A network's saved state without the input masks that checkpoints of the first masked runs
    held there (the masks are fixed at construction and checked by `Learner.load_state_dict`)."""
    return {k: v for k, v in state.items() if k != "input_masks"}


class Learner:
    """Owns a `TrainingState` and updates it from replayed batches (the fast path: hand-written
    backward passes and C kernels; `AutogradLearner` is the same update through autograd).

    `update` does, in order: the critic step (eq. 2-3, every head regressing on the replayed
    action with its own reward and its own target), the actor step (eq. 4, summed over heads,
    through the critic just updated, its parameters held fixed), and the soft target update
    (each network's with its own Adam step, in the same pass; the result is that of updating
    both targets after both steps, as nothing in the actor step reads or changes the critic's
    target or parameters). Deterministic on the CPU given `seed` (networks are initialised
    from their own generator; updates draw no random numbers).
    """

    kind = "fast"

    def __init__(self, config: AgentConfig, obs_dim: int, action_dim: int, num_heads: int, seed: int = 0,
                 input_masks: np.ndarray | torch.Tensor | None = None, intentional: int | None = None):
        for name, v in (("obs_dim", obs_dim), ("action_dim", action_dim), ("num_heads", num_heads)):
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
                raise ValueError(f"Learner {name} must be a positive integer, got {v!r}")
        if intentional is not None and not 0 <= intentional < num_heads:
            raise ValueError(f"Learner intentional head {intentional} out of range [0, {num_heads})")
        # The intentional head's index, where the update treats it apart (bootstrap_heads).
        self.intentional = None if intentional is None else int(intentional)
        check_device(config.device, "Learner")
        self.config = config
        self.obs_dim, self.action_dim, self.num_heads = int(obs_dim), int(action_dim), int(num_heads)
        self.device = torch.device(config.device)
        if (config.head_inputs == "task") != (input_masks is not None):
            raise ValueError("a learner with head_inputs 'task' needs input_masks (each head's observation "
                             "columns; the environment's task_input_masks()), and only such a learner takes them")
        if input_masks is not None and type(self) is Learner:
            raise ValueError("the fast learner has no per-head input masks; use the autograd learner")
        gen = torch.Generator().manual_seed(int(seed))
        actor = Actor(obs_dim, action_dim, num_heads, config.actor_hidden, generator=gen,
                      input_masks=input_masks).to(self.device)
        critic = Critic(obs_dim, action_dim, num_heads, config.critic_hidden, config.critic_form,
                        generator=gen, input_masks=input_masks).to(self.device)
        # NumPy copy of the actor's masks for `_act_one`.
        self._mask_array = None if input_masks is None else actor.input_masks.cpu().numpy()
        self.precision = resolve_precision(config.precision, self.num_heads, config.device)
        # Running observation statistics (AgentConfig.obs_norm), or None: `observe` feeds them.
        self.obs_norm = ObservationNormaliser(obs_dim, config.obs_norm_clip) if config.obs_norm else None
        # The TD targets' clipping range (AgentConfig.target_clip), or None.
        self.target_bounds = return_bounds(config.reward_min, config.reward_max, config.gamma) \
            if config.target_clip else None
        actor.matmul_dtype = torch.bfloat16 if self.precision == "bfloat16" else None
        target_actor, target_critic = copy.deepcopy(actor), copy.deepcopy(critic)
        for p in (*target_actor.parameters(), *target_critic.parameters()):
            p.requires_grad_(False)
        critic_groups = critic_adam_groups(critic, config.critic_l2)
        self.state = TrainingState(
            actor=actor, critic=critic, target_actor=target_actor, target_critic=target_critic,
            actor_opt=_adam(actor.parameters(), config.actor_lr),
            critic_opt=_adam(critic_groups, config.critic_lr),
        )
        # bfloat16 shadows of the online and the target W3, kept current by the actor's Adam
        # step and soft update in the same pass (kernels.FusedAdam), so that no update converts
        # W3 (about 1 ms each for the two at K = 43). Without the C kernels (GPU, no compiler)
        # the bf16 products convert W3 at each call instead.
        self._w3_shadow = self._target_w3_shadow = None
        if actor.matmul_dtype is not None and self.device.type == "cpu" and kernels.available():
            self._w3_shadow = actor.w3.detach().to(actor.matmul_dtype)
            self._target_w3_shadow = target_actor.w3.detach().to(actor.matmul_dtype)
        shadows = {"w3": self._w3_shadow} if self._w3_shadow is not None else {}
        target_shadows = {"w3": self._target_w3_shadow} if self._w3_shadow is not None else {}
        # Each network's soft update runs with its own Adam step (the same result as after both
        # steps: the actor step changes neither the critic nor a target).
        self._actor_step = AdamStepper(self.state.actor_opt, actor, target=target_actor, tau=config.tau,
                                       shadows=shadows, target_shadows=target_shadows)
        self._critic_step = AdamStepper(self.state.critic_opt, critic, target=target_critic, tau=config.tau)
        self._actor_loss_grad_cache: torch.Tensor | None = None
        self._actor_arrays: tuple[np.ndarray, ...] | None = None  # NumPy views, for `_act_one`
        if self.device.type == "cpu":
            tune_malloc()

    def __getstate__(self) -> dict:
        # A copy (deepcopy, pickle) makes its own NumPy views: these are views of this one's
        # parameters.
        return {**self.__dict__, "_actor_arrays": None}

    # ------------------------------------------------------------------ updates

    @torch.no_grad()
    def update(self, batch: Batch, *, as_tensors: bool = False) -> dict[str, Any]:
        """One update from `batch`; returns `critic_loss`, `actor_loss` and `q_mean` (the
        replayed-action Q averaged over batch and heads) as floats.

        The gradients come from the networks' hand-written backward passes (`forward_train` /
        `backward`), not from autograd: at K = 1 autograd's bookkeeping cost more than the
        arithmetic (docs/performance.md); the tests hold the result equal to the autograd
        reference. With `as_tensors=True` the metrics stay 0-d tensors, so no device sync is
        forced (this matters on a GPU; on the CPU `.item()` costs about a microsecond); call
        `.item()` when logging.
        """
        s, cfg = self.state, self.config
        obs, action, rewards, next_obs, terminal = self.normalised(batch)[:5]
        # Target Q'_i(s', mu'_i(s')) of every head at its own target action (eq. 2).
        next_q = s.target_critic.forward_train(
            next_obs, s.target_actor.forward_train(next_obs, self._target_w3_shadow)[0])[0]

        # Critic step (eq. 2-3): every head at the same replayed action a_j.
        y = td_target(rewards, next_q, 1.0 - terminal, cfg.gamma, batch.steps, self.target_bounds)
        q, critic_grads = s.critic.td_step(obs, action, y)
        c_loss = td_loss(q, y)
        self._critic_step.step(critic_grads)  # and its soft target update

        # Actor step (eq. 4) through the updated critic (Lillicrap's Algorithm 1 order): every
        # head's critic at that head's own action; the gradient reaches the actor through the
        # actions only (the critic's parameters are held fixed).
        actions, actor_saved = s.actor.forward_train(obs, self._w3_shadow)
        q_pi, g_actions = s.critic.value_and_action_grad(obs, actions, self._actor_loss_grad(q))
        a_loss = actor_loss(q_pi)
        if cfg.action_l2 > 0:
            B = obs.shape[0]
            a_loss = a_loss + action_penalty(actions, B, self.action_dim, cfg.action_l2)
            g_actions = g_actions + action_penalty_grad(actions, B, self.action_dim, cfg.action_l2)
        g_preact = None
        if cfg.preact_l2 > 0:
            B, u = obs.shape[0], s.actor.saved_preactivations(actor_saved)
            a_loss = a_loss + action_penalty(u, B, self.action_dim, cfg.preact_l2)
            g_preact = action_penalty_grad(u, B, self.action_dim, cfg.preact_l2)
        self._actor_step.step(s.actor.backward(actor_saved, g_actions, lowp_grad=self._w3_shadow is not None,
                                               g_preact=g_preact))
        s.num_updates += 1

        metrics = {"critic_loss": c_loss, "actor_loss": a_loss, "q_mean": q.mean()}
        if as_tensors:
            return metrics
        return {k: v.item() for k, v in metrics.items()}

    def observe(self, obs: np.ndarray) -> None:
        """Add an observation the behaviour met to the normalisation statistics (if any)."""
        if self.obs_norm is not None:
            self.obs_norm.observe(obs)

    def normalised(self, batch: Batch) -> Batch:
        """`batch` with its observations normalised (as they are when acting), or as it is."""
        if self.obs_norm is None:
            return batch
        return batch._replace(obs=self.obs_norm(batch.obs), next_obs=self.obs_norm(batch.next_obs))

    def _actor_loss_grad(self, like: torch.Tensor) -> torch.Tensor:
        """`actor_loss_grad` for batches shaped like `like` (B, K), made once per shape, as the
        transposed view of a head-major (K, B) tensor (the critic kernel's layout: no copy)."""
        if self._actor_loss_grad_cache is None or self._actor_loss_grad_cache.shape != like.shape:
            B, K = like.shape
            grad = actor_loss_grad(B, K, dtype=like.dtype, device=like.device)
            self._actor_loss_grad_cache = grad.t().contiguous().t()
        return self._actor_loss_grad_cache

    # ------------------------------------------------------------------ acting

    def _obs_array(self, obs: np.ndarray) -> np.ndarray:
        """The observations as the networks read them (normalised, with `obs_norm`)."""
        obs = np.asarray(obs, dtype=np.float32)
        if obs.ndim != 2 or obs.shape[1] != self.obs_dim:
            raise ValueError(f"obs must have shape (N, {self.obs_dim}), got {obs.shape}")
        return obs if self.obs_norm is None else self.obs_norm(obs)

    def _obs(self, obs: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(self._obs_array(obs)).to(self.device)

    def _check_head(self, h: int) -> None:
        if not 0 <= h < self.num_heads:
            raise ValueError(f"head {h} out of range [0, {self.num_heads})")

    def _row_heads(self, heads, rows: int) -> np.ndarray:
        """`heads` as one head index per row, checked: a ValueError names what is wrong."""
        idx = np.asarray(heads).reshape(-1)
        if len(idx) != rows:
            raise ValueError(f"heads must have one entry per row ({rows}), got {len(idx)}")
        if len(idx) and (idx.min() < 0 or idx.max() >= self.num_heads):
            raise ValueError(f"heads must be in [0, {self.num_heads}), got {idx.min()}..{idx.max()}")
        return idx

    def act(self, obs: np.ndarray, heads: np.ndarray | int) -> np.ndarray:
        """Greedy actions, (N, action_dim): row n from head `heads[n]` (or `heads` for all)."""
        if np.ndim(heads) == 0 and self.device.type == "cpu" and np.shape(obs)[:1] == (1,):
            return self._act_one(obs, int(heads))
        return self._act_batch(obs, heads)

    @torch.inference_mode()
    def _act_batch(self, obs: np.ndarray, heads: np.ndarray | int) -> np.ndarray:
        x = self._obs(obs)
        actor = self.state.actor
        if np.ndim(heads) == 0:
            h = int(heads)
            self._check_head(h)
            # One head for all rows: that head's slices of the stacked weights, no gather.
            h2 = actor.torso(x if actor.input_masks is None else x * actor.input_masks[h])
            h3 = torch.tanh(torch.nn.functional.linear(h2, actor.w3[h], actor.b3[h]))
            a = torch.tanh(torch.nn.functional.linear(h3, actor.w4[h], actor.b4[h]))
        else:
            idx = self._row_heads(heads, len(x))
            if len(idx) and (idx == idx[0]).all():
                return self.act(obs, int(idx[0]))
            # Gathering the rows' head weights reads less memory than computing all K heads.
            a = actor.forward_heads(x, torch.as_tensor(idx, dtype=torch.long, device=self.device))
        return a.float().cpu().numpy()

    SATURATED = 3.0  # |u| past which tanh'(u) = 1 - mu^2 < 0.01

    @torch.no_grad()
    def actor_saturation(self, obs: np.ndarray) -> float:
        """The share of the actor's outputs (every head, every action dimension, at `obs`) whose
        pre-tanh value is past `SATURATED`: there the critic's gradient reaches the actor scaled
        by less than 1/100, and a head that points the fist the wrong way barely turns."""
        if len(obs) == 0:
            return float("nan")
        u = self.state.actor.preactivations(self._obs(obs).to(self.state.actor.w1.dtype))
        return (u.abs() > self.SATURATED).float().mean().item()

    def _act_one(self, obs: np.ndarray, h: int) -> np.ndarray:
        """`act` for one observation on the CPU (the training loop's call, once a step): the
        same layers as matrix-vector products in NumPy, on NumPy views of the actor's parameters
        made once (like the optimiser's kernel, this relies on the parameters being updated in
        place). Inside the training loop, right after an update, this took about 40 us where the
        torch path took about 130 (16 small torch operations, each slow on caches that the
        update has just flushed)."""
        x = self._obs_array(obs)  # one row: `act` sends only those here
        self._check_head(h)
        if self._actor_arrays is None:
            actor = self.state.actor
            self._actor_arrays = tuple(getattr(actor, name).detach().numpy()
                                       for name in ("w1", "b1", "w2", "b2", "w3", "b3", "w4", "b4"))
        w1, b1, w2, b2, w3, b3, w4, b4 = self._actor_arrays
        h1 = np.tanh(w1 @ (x[0] if self._mask_array is None else x[0] * self._mask_array[h]) + b1)
        h2 = np.tanh(w2 @ h1 + b2)
        h3 = np.tanh(w3[h] @ h2 + b3[h])
        return np.tanh(w4[h] @ h3 + b4[h])[None]

    @torch.inference_mode()
    def q_values(self, obs: np.ndarray) -> np.ndarray:
        """(N, K): `Q_i(s, mu_i(s))`, each head's critic at its own greedy action."""
        x = self._obs(obs)
        s = self.state
        return s.critic(x, s.actor(x)).float().cpu().numpy()

    @torch.inference_mode()
    def critic_choice(self, obs: np.ndarray, heads: np.ndarray, others_only: bool = False) -> np.ndarray:
        """(N,): for row n, the head j whose greedy action head `heads[n]`'s critic values most,
        `argmax_j Q_h(s, mu_j(s))` with h = heads[n] (every head's action at every row, each
        scored by the row's own critic: N * K critic rows); with `others_only`, j != h (a head's
        actor is trained to maximise its critic, so the critic values it too well where the
        actor has not learned the task; with one head, that head)."""
        x = self._obs(obs)
        heads = self._row_heads(heads, len(x)).astype(np.int64)
        s, K = self.state, self.num_heads
        actions = s.actor(x)  # (N, K, A)
        chosen = np.empty(len(heads), dtype=np.int64)
        for h in np.unique(heads):  # each critic only at its own rows: N * K critic rows in all
            rows = np.flatnonzero(heads == h)
            q = s.critic.head_forward(x[rows].repeat_interleave(K, 0), actions[rows].reshape(len(rows) * K, -1), int(h))
            q = q.reshape(len(rows), K)
            if others_only and K > 1:
                q[:, int(h)] = -float("inf")
            chosen[rows] = q.argmax(1).cpu().numpy()
        return chosen

    # ------------------------------------------------------------------ checkpoints

    def state_dict(self) -> dict[str, Any]:
        """Networks, targets, optimisers and the update count (tensors are references: save or
        deep-copy before updating further)."""
        s = self.state
        return {
            "sizes": (self.obs_dim, self.action_dim, self.num_heads),
            "config": dataclasses.asdict(self.config),
            "actor": s.actor.state_dict(),
            "critic": s.critic.state_dict(),
            "target_actor": s.target_actor.state_dict(),
            "target_critic": s.target_critic.state_dict(),
            "actor_opt": s.actor_opt.state_dict(),
            "critic_opt": s.critic_opt.state_dict(),
            "num_updates": s.num_updates,
            "obs_norm": None if self.obs_norm is None else self.obs_norm.state_dict(),
            "input_masks": s.actor.input_masks,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore `state_dict()`; a state for other sizes raises ValueError."""
        sizes = tuple(int(x) for x in state["sizes"])
        if sizes != (self.obs_dim, self.action_dim, self.num_heads):
            raise ValueError(f"Learner state is for (obs_dim, action_dim, num_heads) = {sizes}, "
                             f"this learner has {(self.obs_dim, self.action_dim, self.num_heads)}")
        s = self.state
        # (Checkpoints of the first masked runs kept the masks in each network's state instead.)
        saved_masks = state.get("input_masks", state["actor"].get("input_masks"))
        mine = s.actor.input_masks
        if (saved_masks is None) != (mine is None) or (
                mine is not None and not torch.equal(saved_masks.to(mine), mine)):
            raise ValueError("Learner state was trained with other per-head input masks (head_inputs) "
                             "than this learner has")
        for name in ("actor", "critic", "target_actor", "target_critic"):
            getattr(s, name).load_state_dict(network_state(state[name]))
        for name in ("actor_opt", "critic_opt"):
            getattr(s, name).load_state_dict(state[name])
        self._actor_step.reset()  # the optimisers' state tensors were replaced
        self._critic_step.reset()
        self.refresh_shadows()
        s.num_updates = int(state["num_updates"])
        if self.obs_norm is not None:
            if state.get("obs_norm") is None:
                raise ValueError("Learner state has no observation statistics, but this learner has obs_norm")
            self.obs_norm.load_state_dict(state["obs_norm"])

    def refresh_shadows(self) -> None:
        """Set the bf16 shadows of W3 from the parameters. The updates keep them current; call
        this after changing the parameters in any other way (loading does it)."""
        self._actor_step.refresh_shadows()  # the actor's stepper holds both
