"""Behaviour: Ornstein-Uhlenbeck exploration noise and the choice of which head to follow.

The behaviour policy is `beta(a|s) = mu_i(s) + Z` (paper section 2) with Z from an OU process and
i the followed head, chosen by a schedule (paper sections 2 and 5). A schedule's interface:

    head = schedule.start_episode(obs, learner)  # at reset; obs: the first observation
    head = schedule.step(rewards, obs, learner)  # after each step; rewards: the K task rewards,
                                                 # obs: the observation reached (None at an episode's end)

`step` returns the head to follow at the next step (only `composed` reads its obs and learner).
Each schedule (and each noise process) should get its own `np.random.Generator`, so that their
`state_dict`s restore independently.
"""

from __future__ import annotations

import inspect
from typing import Any, Callable, Sequence

import numpy as np


def _rng(rng: np.random.Generator | int | None) -> np.random.Generator:
    return rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)


def _restore_rng(state: dict[str, Any]) -> np.random.Generator:
    rng = np.random.default_rng()
    rng.bit_generator.state = state
    return rng


class OrnsteinUhlenbeck:
    """Temporally correlated noise `x <- x + theta (mu - x) dt + sigma sqrt(dt) N(0, I)`
    (Lillicrap et al. 2016: theta 0.15, sigma 0.2), starting from `mu` at each `reset()`."""

    def __init__(self, action_dim: int, theta: float = 0.15, sigma: float = 0.2, dt: float = 1.0,
                 rng: np.random.Generator | int | None = None, mu: float = 0.0):
        if action_dim < 1 or theta < 0 or sigma < 0 or dt <= 0:
            raise ValueError(f"OrnsteinUhlenbeck needs action_dim >= 1, theta >= 0, sigma >= 0, dt > 0; "
                             f"got {action_dim}, {theta}, {sigma}, {dt}")
        self.action_dim, self.theta, self.sigma, self.dt, self.mu = action_dim, theta, sigma, dt, mu
        self.rng = _rng(rng)
        self.x = np.full(action_dim, mu, dtype=np.float64)

    def reset(self) -> None:
        """Back to the mean (at the start of an episode)."""
        self.x[:] = self.mu

    def sample(self) -> np.ndarray:
        """Advance one step and return the noise, float32 (action_dim,)."""
        noise = self.rng.standard_normal(self.action_dim)
        self.x += self.theta * (self.mu - self.x) * self.dt + self.sigma * np.sqrt(self.dt) * noise
        return self.x.astype(np.float32)

    def state_dict(self) -> dict[str, Any]:
        return {"x": self.x.tolist(), "rng": self.rng.bit_generator.state}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        x = np.asarray(state["x"], dtype=np.float64)
        if x.shape != (self.action_dim,):
            raise ValueError(f"OU state has shape {x.shape}, expected ({self.action_dim},)")
        self.x, self.rng = x.copy(), _restore_rng(state["rng"])


class Gaussian:
    """Independent noise `sigma N(0, I)` at every step (TD3's exploration); the same interface
    as `OrnsteinUhlenbeck`."""

    def __init__(self, action_dim: int, sigma: float = 0.2, rng: np.random.Generator | int | None = None):
        if action_dim < 1 or sigma < 0:
            raise ValueError(f"Gaussian noise needs action_dim >= 1 and sigma >= 0; got {action_dim}, {sigma}")
        self.action_dim, self.sigma = action_dim, sigma
        self.rng = _rng(rng)

    def reset(self) -> None:
        """Nothing to reset: the noise has no state between steps."""

    def sample(self) -> np.ndarray:
        return (self.sigma * self.rng.standard_normal(self.action_dim)).astype(np.float32)

    def state_dict(self) -> dict[str, Any]:
        return {"rng": self.rng.bit_generator.state}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.rng = _restore_rng(state["rng"])


class Exploration:
    """The behaviour's action from the followed head's greedy action: plus the noise process
    (OU or Gaussian), and with probability `epsilon` a uniformly random action instead;
    clipped to [-1, 1]. With `epsilon` 0 no random number is drawn for it, so the actions are
    exactly the noise process's alone."""

    def __init__(self, noise: OrnsteinUhlenbeck | Gaussian, epsilon: float = 0.0,
                 rng: np.random.Generator | int | None = None):
        if not 0.0 <= epsilon <= 1.0:
            raise ValueError(f"epsilon must be in [0, 1], got {epsilon!r}")
        self.noise, self.epsilon, self.rng = noise, float(epsilon), _rng(rng)

    def reset(self) -> None:
        """At the start of an episode."""
        self.noise.reset()

    def __call__(self, greedy: np.ndarray) -> np.ndarray:
        """The action to take, float32, in [-1, 1]."""
        action = greedy + self.noise.sample()
        if self.epsilon > 0 and self.rng.random() < self.epsilon:
            action = self.rng.uniform(-1.0, 1.0, size=np.shape(greedy))
        return np.clip(action, -1.0, 1.0).astype(np.float32)

    def state_dict(self) -> dict[str, Any]:
        return {"noise": self.noise.state_dict(), "rng": self.rng.bit_generator.state}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        if "noise" not in state:  # a checkpoint that held the OU process's state alone
            self.noise.load_state_dict(state)
            return
        self.noise.load_state_dict(state["noise"])
        self.rng = _restore_rng(state["rng"])


def make_exploration(config, action_dim: int, seed: int) -> Exploration:
    """The behaviour noise that an `AgentConfig` names, from generators derived from `seed`
    (the OU process's is the one the training loop has always used)."""
    if config.exploration == "gaussian":
        noise = Gaussian(action_dim, config.gaussian_sigma, rng=np.random.default_rng([seed, 7]))
    else:
        noise = OrnsteinUhlenbeck(action_dim, config.ou_theta, config.ou_sigma, rng=np.random.default_rng([seed, 7]))
    return Exploration(noise, config.epsilon, rng=np.random.default_rng([seed, 9]))


class Schedule:
    """Base: follows `self.head`; subclasses decide when it changes."""

    name = ""

    def __init__(self, num_heads: int, intentional: int, rng: np.random.Generator | int | None = None):
        if num_heads < 1 or not 0 <= intentional < num_heads:
            raise ValueError(f"intentional head {intentional} out of range [0, {num_heads})")
        self.num_heads, self.intentional = int(num_heads), int(intentional)
        self.rng = _rng(rng)
        self.head = self.intentional

    def start_episode(self, obs: np.ndarray | None = None, learner: Any = None) -> int:
        return self.head

    def step(self, rewards: np.ndarray, obs: np.ndarray | None = None, learner: Any = None) -> int:
        return self.head

    def state_dict(self) -> dict[str, Any]:
        return {"head": self.head, "rng": self.rng.bit_generator.state}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.head, self.rng = int(state["head"]), _restore_rng(state["rng"])


class Fixed(Schedule):
    """Always the intentional head (the paper's default)."""

    name = "fixed"


class RandomEpisode(Schedule):
    """A head drawn uniformly from all K at the start of each episode, followed all episode."""

    name = "random-episode"

    def start_episode(self, obs=None, learner=None) -> int:
        self.head = int(self.rng.integers(self.num_heads))
        return self.head


class SwitchOnSuccess(Schedule):
    """Each episode starts on the intentional head. After a step where the followed head's own
    task gave reward > 0, follow a head drawn uniformly from the other K - 1 (at most one switch
    per step; the new head may switch again after the next step if its task is rewarded too).
    With K = 1 it never switches."""

    name = "switch-on-success"

    def start_episode(self, obs=None, learner=None) -> int:
        self.head = self.intentional
        return self.head

    def step(self, rewards: np.ndarray, obs=None, learner=None) -> int:
        if self.num_heads > 1 and rewards[self.head] > 0:
            other = int(self.rng.integers(self.num_heads - 1))
            self.head = other + (other >= self.head)  # uniform over heads != current
        return self.head


def check_heads(heads: Sequence[int], num_heads: int, schedule: str) -> list[int]:
    """`heads` as a list of distinct head indices in [0, num_heads); ValueError otherwise."""
    heads = list(heads)
    if (not heads or len(set(heads)) != len(heads)
            or any(isinstance(h, bool) or not isinstance(h, (int, np.integer)) or not 0 <= h < num_heads
                   for h in heads)):
        raise ValueError(f"{schedule} schedule needs heads: distinct head indices in [0, {num_heads}), "
                         f"got {heads!r}")
    return [int(h) for h in heads]


class Segment(Schedule):
    """SAC-X's uniform scheduler (Riedmiller et al. 2018): a head drawn uniformly from all K at
    the start of each episode and again every `steps` steps (default 40, five per 200-step
    episode), followed in between. Its two ends are the uniform mixture (`steps` 1) and
    random-episode (`steps` >= the episode). The OU noise process is not reset at a switch.
    `heads` (default: all K) restricts the draw to those heads; every head still learns from
    what they do."""

    name = "segment"

    def __init__(self, num_heads: int, intentional: int, rng=None, steps: int = 40,
                 heads: Sequence[int] | None = None):
        super().__init__(num_heads, intentional, rng)
        if isinstance(steps, bool) or not isinstance(steps, (int, np.integer)) or steps < 1:
            raise ValueError(f"{self.name} schedule needs steps >= 1, got {steps!r}")
        self.steps, self.count = int(steps), 0
        self.heads = None if heads is None else check_heads(heads, num_heads, self.name)

    def _choose(self) -> int:
        """A new segment: its head (here drawn uniformly), with the step count restarted."""
        if self.heads is None:
            self.head = int(self.rng.integers(self.num_heads))
        else:
            self.head = self.heads[int(self.rng.integers(len(self.heads)))]
        self.count = 0
        return self.head

    def _period(self) -> int:
        """The steps a segment lasts."""
        return self.steps

    def start_episode(self, obs=None, learner=None) -> int:
        return self._choose()

    def step(self, rewards: np.ndarray, obs=None, learner=None) -> int:
        self.count += 1
        if self.count == self._period():
            return self._choose()
        return self.head

    def state_dict(self) -> dict[str, Any]:
        return {**super().state_dict(), "count": self.count}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        super().load_state_dict(state)
        self.count = int(state.get("count", 0))  # a uniform schedule's older checkpoint: always 0


class Uniform(Segment):
    """A uniform mixture of the actors: a head drawn uniformly from all K at every step
    (and at the episode's start), the segment schedule with `steps` 1. The OU noise process is
    not reset at a switch."""

    name = "uniform"

    def __init__(self, num_heads: int, intentional: int, rng=None, heads: Sequence[int] | None = None):
        super().__init__(num_heads, intentional, rng, steps=1, heads=heads)


class Adaptive(Schedule):
    """Chosen by the critics at the start of each episode, followed all episode.

    With probability `intentional_prob` the intentional head; otherwise head i with probability
    `softmax(-z_i / temperature)`, where `z = (q - mean(q)) / (std(q) + 1e-6)` standardises
    `q_i = Q_i(s0, mu_i(s0))` (`learner.q_values`) across heads, so that tasks the critics rate
    low are favoured whatever the reward scale. Needs the learner at `start_episode`.
    """

    name = "adaptive"

    def __init__(self, num_heads: int, intentional: int, rng=None, temperature: float = 1.0,
                 intentional_prob: float = 0.5):
        super().__init__(num_heads, intentional, rng)
        if not temperature > 0 or not 0 <= intentional_prob <= 1:
            raise ValueError(f"adaptive schedule needs temperature > 0 and intentional_prob in [0, 1], "
                             f"got {temperature}, {intentional_prob}")
        self.temperature, self.intentional_prob = float(temperature), float(intentional_prob)
        self.last_probs = np.full(num_heads, 1.0 / num_heads)

    def probabilities(self, q: np.ndarray) -> np.ndarray:
        """The distribution over heads given the K values `q` (intentional mass included)."""
        q = np.asarray(q, dtype=np.float64).reshape(-1)
        z = (q - q.mean()) / (q.std() + 1e-6)
        logits = -z / self.temperature
        p = np.exp(logits - logits.max())
        p *= (1.0 - self.intentional_prob) / p.sum()
        p[self.intentional] += self.intentional_prob
        return p

    def start_episode(self, obs=None, learner=None) -> int:
        if learner is None or obs is None:
            raise ValueError("the adaptive schedule needs obs and learner at start_episode")
        q = learner.q_values(np.asarray(obs, dtype=np.float32).reshape(1, -1))[0]
        self.last_probs = self.probabilities(q)
        self.head = int(self.rng.choice(self.num_heads, p=self.last_probs))
        return self.head


class Learned(Segment):
    """SAC-X's learned scheduler (SAC-Q, Riedmiller et al. 2018, section 4.2) for the intentional
    task: as the segment schedule, a head is chosen at the start of each episode and again every
    `steps` steps, but drawn from `softmax(Q(c, .) / (temperature * scale))`. The context c is the
    last `memory` heads chosen in this episode (fewer at its start; SAC-Q's context is every
    earlier choice, `memory` >= the choices an episode has, less one), and `Q(c, i)` is the
    running average (rate `rate`) of the intentional task's mean reward per step from a choice of
    head i after c to the episode's end, a Monte-Carlo estimate learned from the episodes
    collected; choices at every position of the episode share one table row per context. `scale`
    is the largest |Q| in the table, so that the temperature does not depend on the reward's
    scale: the best head of a context is favoured over one valued 0 by at most e^(1/temperature)
    (temperature 0.5: e^2, 7.4 times), never to the exclusion of the others. Q starts at 0 in
    every context, so until the intentional task is first rewarded this is the segment schedule.

    The table holds the contexts met so far; a finished episode is learned from at the next
    `start_episode`, so a checkpoint between episodes carries it."""

    name = "learned"

    def __init__(self, num_heads: int, intentional: int, rng=None, steps: int = 40, memory: int = 1,
                 temperature: float = 0.5, rate: float = 0.1):
        super().__init__(num_heads, intentional, rng, steps)
        if isinstance(memory, bool) or not isinstance(memory, (int, np.integer)) or memory < 0:
            raise ValueError(f"learned schedule needs integer memory >= 0, got {memory!r}")
        if not temperature > 0 or not 0 < rate <= 1:
            raise ValueError(f"learned schedule needs temperature > 0 and rate in (0, 1], got {temperature}, {rate}")
        self.memory, self.temperature, self.rate = int(memory), float(temperature), float(rate)
        self.table: dict[tuple[int, ...], np.ndarray] = {}  # context -> Q over the K heads
        self.choices: list[tuple[tuple[int, ...], int, int]] = []  # this episode's (context, head, step)
        self.rewards: list[float] = []  # this episode's intentional rewards, one per step

    def context(self) -> tuple[int, ...]:
        """The heads chosen last in this episode that the next choice is conditioned on."""
        return tuple(head for _, head, _ in self.choices[-self.memory:]) if self.memory else ()

    def probabilities(self, context: tuple[int, ...]) -> np.ndarray:
        """The distribution of the next choice after `context` (uniform in a context not met)."""
        q = self.table.get(tuple(context))
        scale = max((np.abs(row).max() for row in self.table.values()), default=0.0)
        if q is None or scale == 0:
            return np.full(self.num_heads, 1.0 / self.num_heads)
        p = np.exp((q - q.max()) / (self.temperature * scale))
        return p / p.sum()

    def _choose(self) -> int:
        """A new segment, its head drawn from the table's distribution after this episode's
        context."""
        context = self.context()
        self.head = int(self.rng.choice(self.num_heads, p=self.probabilities(context)))
        self.choices.append((context, self.head, len(self.rewards)))
        self.count = 0
        return self.head

    def _learn(self) -> None:
        """The finished episode's Monte-Carlo returns into the table, then forget the episode."""
        rewards = np.asarray(self.rewards, dtype=np.float64)
        to_go = np.cumsum(rewards[::-1])[::-1]  # to_go[t]: the sum of rewards from step t on
        for context, head, t in self.choices:
            if t < len(rewards):  # a choice that was followed for at least one step
                q = self.table.setdefault(context, np.zeros(self.num_heads))
                q[head] += self.rate * (to_go[t] / (len(rewards) - t) - q[head])
        self.choices, self.rewards = [], []

    def start_episode(self, obs=None, learner=None) -> int:
        self._learn()
        return self._choose()

    def step(self, rewards: np.ndarray, obs=None, learner=None) -> int:
        self.rewards.append(float(rewards[self.intentional]))
        return super().step(rewards)

    def state_dict(self) -> dict[str, Any]:
        return {**super().state_dict(), "rewards": list(self.rewards),
                "table": [[list(c), q.tolist()] for c, q in self.table.items()],
                "choices": [[list(c), h, t] for c, h, t in self.choices]}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        super().load_state_dict(state)
        self.rewards = [float(r) for r in state["rewards"]]
        self.table = {tuple(c): np.asarray(q, dtype=np.float64) for c, q in state["table"]}
        self.choices = [(tuple(c), int(h), int(t)) for c, h, t in state["choices"]]


class Composed(Segment):
    """The intentional task played by every head as behaviour, in some episodes (not in the
    paper; `iu eval --compose`'s policy, followed in training): an episode is composed with
    probability `composed_prob`; its head is chosen at the start and again every `hold` steps by
    the intentional head's critic, `argmax_j Q_T(s, mu_j(s))` (`learner.critic_choice`, the
    intentional head among the candidates), and followed in between. The other episodes are the
    segment schedule's (a head drawn uniformly every `steps` steps), so that every head's own
    actor keeps acting. Where the composition reaches the intentional reward, the replay holds
    it, and the intentional actor's own choices are tried where its critic rates them best.
    Needs the learner at `start_episode` and `step`, and the observation, except after an
    episode's last step (obs None), where no choice is made: the next episode's start makes it."""

    name = "composed"

    def __init__(self, num_heads: int, intentional: int, rng=None, steps: int = 40, hold: int = 10,
                 composed_prob: float = 0.5, heads: Sequence[int] | None = None):
        super().__init__(num_heads, intentional, rng, steps, heads)
        if isinstance(hold, bool) or not isinstance(hold, (int, np.integer)) or hold < 1:
            raise ValueError(f"composed schedule needs hold >= 1, got {hold!r}")
        if not 0 <= composed_prob <= 1:
            raise ValueError(f"composed schedule needs composed_prob in [0, 1], got {composed_prob!r}")
        self.hold, self.composed_prob = int(hold), float(composed_prob)
        self.composed = False  # whether this episode is composed
        self._obs, self._learner = None, None

    def _choose(self) -> int:
        if not self.composed:
            return super()._choose()
        self.count = 0
        if self._obs is None:  # after an episode's last step: its successor's start chooses
            return self.head
        if self.num_heads == 1:  # nothing to choose from
            self.head = 0
            return self.head
        obs = np.asarray(self._obs, dtype=np.float32).reshape(1, -1)
        self.head = int(self._learner.critic_choice(obs, np.array([self.intentional]))[0])
        return self.head

    def _period(self) -> int:
        return self.hold if self.composed else self.steps

    def start_episode(self, obs=None, learner=None) -> int:
        if obs is None or learner is None:
            raise ValueError("the composed schedule needs the observation and learner at start_episode")
        self.composed = bool(self.rng.random() < self.composed_prob)
        self._obs, self._learner = obs, learner
        return self._choose()

    def step(self, rewards: np.ndarray, obs=None, learner=None) -> int:
        if learner is None:
            raise ValueError("the composed schedule needs the learner at step")
        self._obs, self._learner = obs, learner
        return super().step(rewards)

    def state_dict(self) -> dict[str, Any]:
        return {**super().state_dict(), "composed": self.composed}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        super().load_state_dict(state)
        self.composed = bool(state["composed"])


SCHEDULES: dict[str, Callable[..., Schedule]] = {
    cls.name: cls for cls in (Fixed, RandomEpisode, SwitchOnSuccess, Uniform, Segment, Adaptive, Learned,
                               Composed)
}


# The schedules whose draw a `heads` subset restricts: those whose constructor takes it.
SUBSET_SCHEDULES = tuple(name for name, cls in SCHEDULES.items() if "heads" in inspect.signature(cls).parameters)


def check_schedule_name(name: str) -> None:
    """ValueError unless `name` is one of `SCHEDULES`."""
    if name not in SCHEDULES:
        raise ValueError(f"unknown behaviour schedule {name!r}; choose from {', '.join(SCHEDULES)}")


def make_schedule(name: str, num_heads: int, intentional: int,
                  rng: np.random.Generator | int | None = None, **options) -> Schedule:
    """The schedule called `name` (one of `SCHEDULES`); `options` go to its constructor
    (`adaptive`: temperature, intentional_prob; `segment`: steps, heads; `uniform`: heads;
    `learned`: steps, memory, temperature, rate; `composed`: steps, hold, composed_prob, heads)."""
    check_schedule_name(name)
    try:
        return SCHEDULES[name](num_heads, intentional, rng, **options)
    except TypeError as e:  # an option this schedule does not take
        raise ValueError(f"behaviour schedule {name!r}: {e}") from None
