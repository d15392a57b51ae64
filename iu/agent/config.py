"""Agent hyperparameters: the default agent, and the paper's (SPEC section 3: Lillicrap et al. 2016,
Appendix A) one preset away (`agent_config("paper")`, `--agent paper`)."""

from __future__ import annotations

import dataclasses
import math

CRITIC_FORMS = ("preactivation", "additive")
PRECISIONS = ("auto", "float32", "bfloat16")
LEARNERS = ("auto", "fast", "autograd")
HEAD_INPUTS = ("all", "task")
SELF_IMITATION_BASELINES = ("critic", "mean")
BOOTSTRAPS = ("own", "best-head", "best-other-head")
BOOTSTRAP_HEADS = ("all", "intentional")
EXPLORATIONS = ("ou", "gaussian")
AUTO_BFLOAT16_MIN_HEADS = 6
""""auto" runs bfloat16 from this many heads on a CPU with bf16 matmul instructions. Measured on
an AMX CPU (docs/performance.md): faster at K = 6, 7, 12, 18, 36, 43 (1.08-1.48x, 1 and 2
threads), slower at K = 1-3 (0.88-1.00x), mixed at K = 4-5 (0.98-1.11x); a CPU with
AVX512-BF16 but no AMX was not measured."""


def native_bf16_matmul() -> bool:
    """Whether this CPU has bf16 matrix instructions (AMX or AVX512-BF16) for torch's CPU matmuls."""
    import torch

    cpu = getattr(torch, "cpu", None)
    checks = [getattr(cpu, name, None) for name in ("_is_amx_tile_supported", "_is_avx512_bf16_supported")]
    try:
        return any(check() for check in checks if check is not None)
    except RuntimeError:
        return False


def resolve_precision(precision: str, num_heads: int, device: str = "cpu") -> str:
    """The precision that `precision` names for a learner of `num_heads` heads on `device`:
    "auto" is "bfloat16" on a CPU with bf16 matmul instructions from AUTO_BFLOAT16_MIN_HEADS
    heads (where it is the faster path and passes the learning test), else "float32"; the other
    names stand for themselves."""
    if precision != "auto":
        return precision
    on_cpu = str(device).split(":")[0] == "cpu"
    fast = on_cpu and num_heads >= AUTO_BFLOAT16_MIN_HEADS and native_bf16_matmul()
    return "bfloat16" if fast else "float32"


def device_problem(device: str) -> str | None:
    """Why tensors cannot be made on `device` in this process ("cuda" on a CPU build of torch
    or a machine without a GPU, a device index past the last one), or None if they can.
    `AgentConfig` checks only that `device` is a device string, so that a run's config made on
    one machine still loads on another; this is the check before training on it."""
    import torch

    try:
        torch.empty(1, device=device)
    except (RuntimeError, AssertionError, ValueError, TypeError) as e:  # CPU builds raise AssertionError
        reason = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        extra = "" if str(device).split(":")[0] != "cuda" else f" (torch {torch.__version__}: " \
            f"torch.cuda.is_available() is {torch.cuda.is_available()})"
        return f"device {device!r} is not available here: {reason}{extra}"
    return None


def check_training_steps(steps: int, episode_steps: int, agent: "AgentConfig") -> None:
    """ValueError unless a run of `steps` environment steps ends on an episode boundary (so its
    last step is checkpointed and evaluated) and reaches the first update of `agent`."""
    if steps < 1 or steps % episode_steps:
        raise ValueError(f"steps must be a positive multiple of the episode length ({episode_steps}), "
                         f"so that the last step is checkpointed and evaluated; got {steps!r}")
    first_update = max(agent.warmup, agent.batch_size)
    if steps <= first_update:
        raise ValueError(f"steps ({steps}) must exceed the warm-up ({first_update} steps before the "
                         f"first update): the agent would never be updated")


def check_device(device: str, label: str = "--device") -> None:
    """ValueError `label: <device_problem>` if `device` cannot be used here."""
    problem = device_problem(device)
    if problem:
        raise ValueError(f"{label}: {problem}")


@dataclasses.dataclass(frozen=True)
class AgentConfig:
    """Everything the learner needs besides the problem's sizes. Invalid values raise ValueError.
    The field defaults are the default agent (docs/learning.md); `agent_config(name)` builds a
    named preset, such as the paper's."""

    preset: str = "default"
    """The named agent these values start from (AGENT_PRESETS): "default", the learning study's
    winner on fig3-left (docs/learning.md), or "paper", the SPEC's / Lillicrap's agent; flags
    given beside it override its values, and config.json records both."""

    actor_hidden: int = 200
    """Actor width: two shared tanh layers, then per head one tanh layer of this width and a
    linear output to the action, squashed by tanh to [-1, 1]."""

    critic_hidden: int = 400
    """Critic width: a shared tanh layer on the observation, a second layer that the per-head
    action branch joins (see `critic_form`), then a per-head linear output to Q."""

    critic_form: str = "preactivation"
    """How the action enters the critic. "preactivation" (default):
    `h_i = tanh(W2 h1(s) + U_i a_i + c_i)`, `Q_i = v_i . h_i + d_i`.
    "additive" (the paper's figure, literally):
    `Q_i = v_i . (tanh(W2 h1(s) + b2) + tanh(U_i a_i + c_i)) + d_i`, additively separable,
    so dQ_i/da is the same in every state."""

    actor_lr: float = 1e-3
    """Adam learning rate of the actor."""

    critic_lr: float = 1e-3
    """Adam learning rate of the critic."""

    critic_l2: float = 0.0
    """L2 weight decay on the critic's weight matrices (not biases), i.e. `critic_l2/2 ||W||^2`
    added to the loss (Adam's coupled `weight_decay`); the paper agent's is Lillicrap's 1e-2."""

    gamma: float = 0.99
    """Discount factor."""

    tau: float = 5e-3
    """Soft target update rate: `target <- (1 - tau) target + tau online` after every update."""

    batch_size: int = 64
    """Minibatch size of one update."""

    replay_size: int = 1_000_000
    """Replay capacity in transitions (a ring: the oldest is overwritten)."""

    ou_theta: float = 0.15
    """Ornstein-Uhlenbeck mean reversion rate."""

    ou_sigma: float = 0.2
    """Ornstein-Uhlenbeck noise scale."""

    warmup: int = 1000
    """Environment steps collected before the first update (the replay must also hold at
    least one batch)."""

    updates_per_step: int = 1
    """Learner updates per environment step after the warm-up."""

    update_every: int = 1
    """Environment steps between updates: `updates_per_step` updates at every N-th step after the
    warm-up, a replay ratio of updates_per_step / N. N > 1 gathers N steps of experience per
    update, as distributed DDPG's many actors do (D4PG), and a run's steps come up to N times as
    fast where the update is most of a step's time (43 heads)."""

    device: str = "cpu"
    """Torch device of the networks and of sampled batches."""

    precision: str = "auto"
    """"auto" (default), "float32" or "bfloat16". "auto" is the faster of the two for this
    learner (`resolve_precision`): bfloat16 from 6 heads on a CPU with AMX or AVX512-BF16,
    else float32; a run's config.json records what it resolved to, and a sweep resolves one
    precision for all its runs. bfloat16 runs the actor's per-head layer-3 products (forward,
    input and weight gradients, online and target actor) on bf16 copies of their inputs;
    parameters, optimiser state, the critic and the losses stay float32 (docs/performance.md)."""

    n_step: int = 5
    """n-step returns for every head (D4PG): each TD target sums up to n discounted rewards of
    consecutive stored transitions and bootstraps from the state n steps on, never across an
    episode's end (a time limit bootstraps there, a terminal does not). 1 is the paper agent's
    one-step target."""

    target_clip: bool = True
    """Clip every TD target to the range of a discounted return, `[reward_min, reward_max] /
    (1 - gamma)` (HER's DDPG); it bounds the critics' overestimation."""

    action_l2: float = 0.0
    """Weight of HER's action penalty on the actor, `action_l2 (1/B) sum_j sum_i mean_d
    mu_i(s_j)_d^2` added to eq. 4's loss (HER uses 1); 0 (default) is the paper's actor loss.
    Meant to pull a head whose critic is still flat back from full-speed actions (on
    fig3-right it did not help: docs/results.md)."""

    preact_l2: float = 0.0
    """Weight of a penalty on the actor's pre-tanh outputs `u_i(s)` (`mu_i = tanh(u_i)`),
    `preact_l2 (1/B) sum_j sum_i mean_d u_i(s_j)_d^2` added to eq. 4's loss (as SAC's code
    regularises its pre-tanh mean); 0 (default) is the paper's actor loss. Unlike the action
    penalty, its gradient does not vanish where tanh saturates, so it keeps the heads where
    the critic's gradient still moves them (docs/learning.md)."""

    self_imitation: float = 0.0
    """Weight of self-imitation (Oh et al. 2018) on every head's actor: `self_imitation (1/B)
    sum_j sum_i (G_i - Q_i(s_j, mu_i(s_j)))_+ (1/A) ||mu_i(s_j) - a_j||^2` added to eq. 4's loss,
    where G_i is head i's discounted return in the replay from transition j to its episode's end
    and a_j the replayed action: each head imitates the behaviour where the behaviour did better
    than its critic expects of the head itself (on a rare task, the few episodes that reached
    it). 0 (default) is the paper's actor loss; > 0 needs the autograd learner."""

    self_imitation_baseline: str = "critic"
    """What self-imitation's return G_i must beat: "critic" (default), `Q_i(s_j, mu_i(s_j))`,
    the head's critic at its own action (Oh et al.'s V(s)); or "mean", the mean of G_i over the
    minibatch's rows whose episode has ended, a baseline that does not depend on the critic (MARWIL's
    advantage with a constant baseline): where a critic overvalues its own head, as a rare
    task's does, the critic baseline imitates almost nothing."""

    bootstrap: str = "own"
    """The action each head's TD target bootstraps from at the next state: "own" (default, eq.
    2), its own target actor's, `Q'_i(s', mu'_i(s'))`; or "best-head", the best of every head's
    target action by its own target critic, `max_j Q'_i(s', mu'_j(s'))` (Q-learning over the
    heads' actions, the step of generalised policy improvement, Barreto et al. 2017): a head whose
    actor has not learned its task is valued as the best chain of the other heads' actions that
    its critic knows, not as its own actor, which its critic overvalues; or "best-other-head",
    the best of the other heads' target actions, `max_{j != i} Q'_i(s', mu'_j(s'))`: the critic
    then values "this action, then the best chain of the other heads' actions", a policy that
    its own actor can improve on but not inflate (the critic's error at its own actor's actions,
    which are off the replay's data, does not enter its target). K target-critic passes per
    critic and update instead of one (`bootstrap_heads` "all"); needs the autograd learner."""

    intentional_weight: float = 1.0
    """The intentional head's weight in the sums over heads of the critic's and the actor's losses
    (eq. 2-4 weigh every head 1): its share of the gradient that reaches the shared layers (the
    critic's trunk, the actor's torso), which with 43 heads is a 43rd where with 7 it is a 7th.
    Adam normalises each parameter's step, so every head's own layers move as at 1 (where no
    critic_l2 is added to the gradient, as in the default agent). Needs the autograd learner and
    the learner's intentional head."""

    bootstrap_heads: str = "all"
    """The heads whose TD target `bootstrap` sets: "all" (default), or "intentional", the
    intentional head alone (every other head bootstraps from its own action, eq. 2): the head of
    the hard task, whose own actor has nothing to bootstrap from, at the cost of K passes of one
    head's critic instead of K of every head's."""

    behaviour_cloning: float = 0.0
    """TD3+BC's alpha (Fujimoto and Gu 2021; they use 2.5): every head's actor loss becomes
    `sum_i [-(alpha / mean_j |Q_i(s_j, mu_i(s_j))|) (1/B) sum_j Q_i(s_j, mu_i(s_j)) + (1/B) sum_j
    (1/A) ||mu_i(s_j) - a_j||^2]`, eq. 4 normalised per head and a pull towards the replayed
    action a_j: the actor stays where the replay has data, so its critic is read where it was
    fitted instead of where it errs upward. 0 (default) is the paper's actor loss; > 0 needs the
    autograd learner."""

    head_imitation: float = 0.0
    """Weight of imitation between heads: for each replayed state s_j, a head k drawn uniformly,
    and every head i pulled towards head k's greedy action where head i's critic values it above
    its own, `head_imitation (1/B) sum_j sum_i (Q_i(s_j, mu_k(s_j)) - Q_i(s_j, mu_i(s_j)))_+
    (1/A) ||mu_i(s_j) - mu_k(s_j)||^2` added to eq. 4's loss: the step of generalised policy
    improvement over the heads' actions that composing them by the critic makes at acting time
    (`--eval-compose`), taught to the head's own actor, which the critic's gradient alone moves
    only locally. 0 (default) is the paper's actor loss; > 0 needs the autograd learner."""

    rewarded_fraction: float = 0.0
    """Share of each minibatch drawn from the stored transitions that reach a rare task's reward
    (its reward is positive there or within the next n_step - 1 steps of the same episode), the
    rest uniformly from the whole replay; 0 (default) is the paper's uniform replay. It shows the
    critics of sparse tasks their few rewarded transitions more often, at the price of a
    sampling distribution that no longer matches the behaviour's."""

    rare_share: float = 0.05
    """With rewarded_fraction > 0: a task is rare while its reward is positive in fewer than this
    share of the stored transitions (recomputed every 1000 stored transitions)."""

    reward_min: float = 0.0
    """The smallest per-step reward of any head (the playroom's tasks: 0), for `target_clip`."""

    reward_max: float = 1.0
    """The largest per-step reward of any head (the playroom's tasks: 1), for `target_clip`."""

    twin_critics: bool = False
    """TD3's clipped double Q: two critics per head, each regressing on the smaller of their two
    targets; the actor follows the first (needs the autograd learner)."""

    target_noise: float = 0.0
    """TD3's target policy smoothing: the std of Gaussian noise added to the target actor's
    actions in the TD target (clipped to +-target_noise_clip, then to [-1, 1]); 0 is off
    (needs the autograd learner when > 0)."""

    target_noise_clip: float = 0.5
    """The bound of the target policy smoothing noise."""

    actor_delay: int = 1
    """TD3's delayed policy updates: the actor and the targets are updated every this many
    critic steps (1: every update, as DDPG; > 1 needs the autograd learner)."""

    exploration: str = "ou"
    """Behaviour noise added to the followed head's action: "ou" (Ornstein-Uhlenbeck, the
    paper's; ou_theta, ou_sigma) or "gaussian" (independent per step; gaussian_sigma)."""

    gaussian_sigma: float = 0.2
    """The std of the "gaussian" exploration noise, in action units ([-1, 1])."""

    epsilon: float = 0.0
    """The probability, at each step, of a uniformly random action instead of the noisy one
    (either exploration)."""

    obs_norm: bool = True
    """Normalise every observation by the running mean and std of those the behaviour has
    seen (per dimension, then clipped to +-obs_norm_clip), in acting and in updates; the
    statistics are kept in checkpoints (HER's DDPG)."""

    obs_norm_clip: float = 5.0
    """The bound of a normalised observation."""

    head_inputs: str = "all"
    """What each head's networks read: "all", the whole observation (the paper's), or "task", only
    the columns of the objects that its task names (near(red, blue): red's and blue's, not
    green's). The shared layers' weights stay shared; they run once per distinct set of columns.
    Needs an environment that maps tasks to columns (the playroom does) and the autograd
    learner."""

    learner: str = "auto"
    """Which learner computes the updates: "fast" (hand-written backward passes and C kernels),
    "autograd" (the same losses through plain PyTorch autograd, batched over heads: every
    option works there), or "auto" (default): fast where it covers the options, else autograd,
    with a message."""

    def fast_path_gaps(self) -> list[str]:
        """The options set here that the fast learner does not implement (empty: it covers this
        configuration)."""
        gaps = []
        if self.twin_critics:
            gaps.append("twin_critics")
        if self.target_noise > 0:
            gaps.append("target_noise")
        if self.actor_delay > 1:
            gaps.append("actor_delay")
        if self.head_inputs != "all":
            gaps.append("head_inputs")
        if self.self_imitation > 0:
            gaps.append("self_imitation")
        if self.head_imitation > 0:
            gaps.append("head_imitation")
        if self.behaviour_cloning > 0:
            gaps.append("behaviour_cloning")
        if self.bootstrap != "own":
            gaps.append("bootstrap")
        if self.intentional_weight != 1.0:
            gaps.append("intentional_weight")
        return gaps

    def __post_init__(self) -> None:
        def positive_int(name: str) -> None:
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"AgentConfig.{name} must be a positive integer, got {v!r}")

        def number(name: str, lo: float, hi: float, lo_open: bool, hi_open: bool) -> None:
            v = getattr(self, name)
            ok = isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
            if ok:
                ok = (v > lo if lo_open else v >= lo) and (v < hi if hi_open else v <= hi)
            if not ok:
                lb, rb = "(" if lo_open else "[", ")" if hi_open else "]"
                raise ValueError(f"AgentConfig.{name} must be in {lb}{lo}, {hi}{rb}, got {v!r}")

        for name in ("actor_hidden", "critic_hidden", "batch_size", "replay_size",
                     "updates_per_step", "update_every", "n_step", "actor_delay"):
            positive_int(name)
        if isinstance(self.warmup, bool) or not isinstance(self.warmup, int) or self.warmup < 0:
            raise ValueError(f"AgentConfig.warmup must be a non-negative integer, got {self.warmup!r}")
        if self.batch_size > self.replay_size:
            raise ValueError(f"AgentConfig.batch_size ({self.batch_size}) must not exceed "
                             f"replay_size ({self.replay_size})")
        number("actor_lr", 0.0, math.inf, True, True)
        number("critic_lr", 0.0, math.inf, True, True)
        number("critic_l2", 0.0, math.inf, False, True)
        number("gamma", 0.0, 1.0, False, False)
        number("tau", 0.0, 1.0, True, False)
        number("ou_theta", 0.0, math.inf, False, True)
        number("ou_sigma", 0.0, math.inf, False, True)
        number("gaussian_sigma", 0.0, math.inf, False, True)
        number("epsilon", 0.0, 1.0, False, False)
        number("rewarded_fraction", 0.0, 1.0, False, True)
        number("action_l2", 0.0, math.inf, False, True)
        number("preact_l2", 0.0, math.inf, False, True)
        number("self_imitation", 0.0, math.inf, False, True)
        number("behaviour_cloning", 0.0, math.inf, False, True)
        number("head_imitation", 0.0, math.inf, False, True)
        number("intentional_weight", 0.0, math.inf, True, True)
        number("rare_share", 0.0, 1.0, True, False)
        number("target_noise", 0.0, math.inf, False, True)
        number("target_noise_clip", 0.0, math.inf, False, True)
        number("reward_min", -math.inf, math.inf, True, True)
        number("reward_max", -math.inf, math.inf, True, True)
        if self.reward_min > self.reward_max:
            raise ValueError(f"AgentConfig.reward_min ({self.reward_min}) must not exceed "
                             f"reward_max ({self.reward_max})")
        for name, allowed in (("learner", LEARNERS), ("head_inputs", HEAD_INPUTS), ("self_imitation_baseline", SELF_IMITATION_BASELINES), ("bootstrap", BOOTSTRAPS), ("bootstrap_heads", BOOTSTRAP_HEADS), ("exploration", EXPLORATIONS), ("preset", tuple(AGENT_PRESETS))):
            if getattr(self, name) not in allowed:
                raise ValueError(f"AgentConfig.{name} must be one of {allowed}, got {getattr(self, name)!r}")
        if self.bootstrap_heads != "all" and self.bootstrap == "own":
            raise ValueError(f"AgentConfig.bootstrap_heads {self.bootstrap_heads!r} needs a bootstrap other than "
                             "'own' (--bootstrap best-head or best-other-head)")
        if self.intentional_weight != 1.0 and self.behaviour_cloning > 0:
            raise ValueError("AgentConfig.intentional_weight weighs eq. 4's actor loss; it does not go with "
                             "behaviour_cloning's")
        if self.self_imitation_baseline != "critic" and self.self_imitation == 0:
            raise ValueError(f"AgentConfig.self_imitation_baseline {self.self_imitation_baseline!r} "
                             "needs self_imitation > 0 (--self-imitation W)")
        number("obs_norm_clip", 0.0, math.inf, True, True)
        for name in ("target_clip", "twin_critics", "obs_norm"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"AgentConfig.{name} must be true or false, got {getattr(self, name)!r}")
        if self.learner == "fast" and self.fast_path_gaps():
            raise ValueError(f"AgentConfig.learner 'fast' does not implement {', '.join(self.fast_path_gaps())}; "
                             f"use learner 'autograd' (or 'auto')")
        if self.critic_form not in CRITIC_FORMS:
            raise ValueError(f"AgentConfig.critic_form must be one of {CRITIC_FORMS}, "
                             f"got {self.critic_form!r}")
        if self.precision not in PRECISIONS:
            raise ValueError(f"AgentConfig.precision must be one of {PRECISIONS}, "
                             f"got {self.precision!r}")
        if not isinstance(self.device, str) or not self.device:
            raise ValueError(f"AgentConfig.device must be a device string, got {self.device!r}")
        try:
            import torch

            torch.device(self.device)
        except (RuntimeError, TypeError) as e:
            raise ValueError(f"AgentConfig.device: {e}") from None


AGENT_PRESETS: dict[str, dict] = {
    "default": {},
    "paper": dict(actor_lr=1e-4, critic_lr=1e-3, critic_l2=1e-2, tau=1e-3, n_step=1, target_clip=False,
                  obs_norm=False),
}
"""Named agents, as the fields that differ from AgentConfig's defaults. "default": the field
defaults, the winner of the learning study (docs/learning.md: TD3's retuned DDPG settings, 5-step
returns, targets clipped to the return's range, normalised observations). "paper": exactly the
SPEC's agent (Lillicrap et al. 2016, Appendix A), which every run written before presets existed
used."""


def agent_config(preset: str = "default", **overrides) -> AgentConfig:
    """The agent named `preset` (AGENT_PRESETS), with `overrides` (field values) on top."""
    if preset not in AGENT_PRESETS:
        raise ValueError(f"unknown agent {preset!r}; choose from {', '.join(AGENT_PRESETS)}")
    return AgentConfig(**{**AGENT_PRESETS[preset], **overrides, "preset": preset})


def stored_agent_config(values: dict) -> AgentConfig:
    """The AgentConfig of a run's or a sweep's stored agent fields. Fields a file lacks take the
    values of its preset; a file without a preset was written before presets existed, by the
    paper agent (the defaults then), so it is the paper preset."""
    values = dict(values)
    return agent_config(values.pop("preset", "paper"), **values)
