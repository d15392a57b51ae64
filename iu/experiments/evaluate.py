"""Greedy test episodes for every head, run side by side.

Each head acts on its own task in its own episodes. All heads' episodes form one batch of
environments stepped together, with one batched actor forward per control step, so evaluating
43 heads costs about one rollout's worth of network calls, not 43 x M. What remains is the
physics (about 70% of an evaluation on one core); with `threads` > 1 the environments are
stepped in that many threads, since MuJoCo's `mj_step` releases Python's lock.
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np


@dataclass
class EvalResult:
    """Per head: mean per-step reward of its own task and success rate at the last step."""

    task_names: list[str]
    reward: np.ndarray
    success: np.ndarray
    episodes: np.ndarray

    def as_dict(self) -> dict:
        return {
            "test_reward": [float(x) for x in self.reward],
            "test_success": [float(x) for x in self.success],
            "test_episodes": [int(x) for x in self.episodes],
        }


class Evaluator:
    """Holds a pool of environments and runs every head's test episodes in one batch.

    `make_env()` builds one environment of the run: an unwrapped `PlayroomEnv` with the run's task
    list, or a `VectorRewardEnv`. The pool is built once and reused across evaluations. `threads`: how many threads step the environments
    (each steps its own share; the result does not depend on the count).
    """

    def __init__(
        self,
        make_env: Callable[[], object],
        num_heads: int,
        intentional: int,
        episodes: int = 10,
        intentional_episodes: int = 50,
        heads: Sequence[int] | None = None,
        threads: int = 1,
    ):
        if episodes < 1 or intentional_episodes < 1:
            raise ValueError("test episodes per head must be at least 1")
        if isinstance(threads, bool) or not isinstance(threads, int) or threads < 1:
            raise ValueError(f"Evaluator threads must be a positive integer, got {threads!r}")
        heads = list(range(num_heads)) if heads is None else list(heads)
        counts = {h: (intentional_episodes if h == intentional else episodes) for h in heads}
        # Slots sorted by head, so that a grouped actor sees contiguous rows per head.
        self.slot_heads = np.array([h for h in heads for _ in range(counts[h])], dtype=np.int64)
        self.heads = heads
        self.num_heads = num_heads
        self.envs = [make_env() for _ in range(len(self.slot_heads))]
        self.episode_steps = self.envs[0].episode_steps
        self.task_names = list(self.envs[0].task_names)
        self.threads = min(threads, len(self.envs))
        self._shares = [range(len(self.envs))[t::self.threads] for t in range(self.threads)]
        self._pool = ThreadPoolExecutor(self.threads) if self.threads > 1 else None

    def run(self, act: Callable[[np.ndarray, np.ndarray], np.ndarray], seed: int) -> EvalResult:
        """Run one greedy episode in every slot; `act(obs[N], heads[N]) -> actions[N]`. An episode
        that terminates before the time limit scores 0 for its remaining steps; success is a
        rewarded last step of the head's own task. An `act` that keeps state across steps (a
        `ComposedPolicy`) is `start_episode()`d first."""
        if isinstance(act, ComposedPolicy):
            act.start_episode()
        seeds = np.random.SeedSequence(seed).generate_state(len(self.envs))
        obs = np.stack([env.reset(seed=int(s))[0] for env, s in zip(self.envs, seeds)])
        total = np.zeros(len(self.envs))
        success = np.zeros(len(self.envs))
        running = np.ones(len(self.envs), dtype=bool)
        envs, slot_heads = self.envs, self.slot_heads

        def step_share(share: range) -> None:  # each thread writes its own rows only
            for i in share:
                if running[i]:
                    obs[i], _, terminated, truncated, info = envs[i].step(actions[i])
                    reward = info["rewards"][slot_heads[i]]
                    total[i] += reward
                    success[i] = reward > 0
                    running[i] = not (terminated or truncated)

        for _ in range(self.episode_steps):
            actions = act(obs, slot_heads)
            if self._pool is None:
                step_share(self._shares[0])
            else:
                for future in [self._pool.submit(step_share, share) for share in self._shares]:
                    future.result()  # re-raises an environment's error here
            if not running.any():
                break
        per_step = total / self.episode_steps
        reward = np.full(self.num_heads, np.nan)
        rate = np.full(self.num_heads, np.nan)
        episodes = np.zeros(self.num_heads, dtype=np.int64)
        for h in self.heads:
            mask = self.slot_heads == h
            reward[h] = per_step[mask].mean()
            rate[h] = success[mask].mean()
            episodes[h] = mask.sum()
        return EvalResult(self.task_names, reward, rate, episodes)


class ComposedPolicy:
    """An `act` for `Evaluator.run` that plays each head's task by composing the heads: every
    `steps` steps, for each row, the head that the row's own critic values most
    (`Learner.critic_choice`: `argmax_j Q_i(s, mu_j(s))`) is chosen and its greedy actor acts until
    the next choice. A head's own actor never needs to have learned its task: only its critic
    does, to rank the other heads' actions. Switching at every step (`steps` 1) lets the heads'
    intentions interleave, so a choice is held for `steps` steps, as the segment schedule holds a
    head. `start_episode()` restarts the step count (`Evaluator.run` calls it); `counts` adds up
    the choices over every episode played.

    `others_only`: each critic chooses among the other heads (`Learner.critic_choice`).
    `choose(obs, heads) -> chosen heads` replaces the critic's choice (a baseline: a random
    head, `random_choice`)."""

    def __init__(self, learner, steps: int, choose: Callable[[np.ndarray, np.ndarray], np.ndarray] | None = None,
                 others_only: bool = False):
        if isinstance(steps, bool) or not isinstance(steps, (int, np.integer)) or steps < 1:
            raise ValueError(f"a composed policy holds each choice for steps >= 1, got {steps!r}")
        self.learner, self.steps, self.t = learner, int(steps), 0
        if choose is not None and others_only:
            raise ValueError("others_only goes with the critic's choice; a given choose makes its own")
        if choose is None:
            choose = lambda obs, heads: learner.critic_choice(obs, heads, others_only=others_only)  # noqa: E731
        self.choose = choose
        self.chosen: np.ndarray | None = None
        self.counts = np.zeros((learner.num_heads,) * 2, dtype=np.int64)  # (own head, chosen head): choices made

    def start_episode(self) -> None:
        """The next call makes a fresh choice: an episode starts."""
        self.t = 0

    def __call__(self, obs: np.ndarray, heads: np.ndarray) -> np.ndarray:
        if self.t % self.steps == 0:
            self.chosen = np.asarray(self.choose(obs, heads))
            np.add.at(self.counts, (np.asarray(heads), self.chosen), 1)
        self.t += 1
        return self.learner.act(obs, self.chosen)


def head_policy(learner, compose: int | None):
    """`act(obs, heads)` for `Evaluator.run`: the heads' own greedy actors, or with `compose` a
    new `ComposedPolicy` holding each choice for `compose` steps."""
    return learner.act if compose is None else ComposedPolicy(learner, compose)


def random_choice(num_heads: int, seed: int, others_only: bool = False) -> Callable[[np.ndarray, np.ndarray], np.ndarray]:
    """A `choose` for `ComposedPolicy` that ignores the critics: a head drawn uniformly for each
    row (the segment schedule's choice, without its exploration noise); with `others_only`, from
    the other heads than the row's own (the baseline of `critic_choice(..., others_only=True)`)."""
    rng = np.random.default_rng(seed)
    if not others_only or num_heads == 1:
        return lambda obs, heads: rng.integers(num_heads, size=len(heads))

    def choose(obs: np.ndarray, heads: np.ndarray) -> np.ndarray:
        heads = np.asarray(heads)
        drawn = rng.integers(num_heads - 1, size=len(heads))
        return drawn + (drawn >= heads)  # uniform over the heads != the row's own

    return choose
