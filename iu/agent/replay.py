"""Uniform replay of `(s, a, r_vector, s', terminal)` (paper section 2), a preallocated ring,
optionally sampled as n-step returns (D4PG, Barth-Maron et al. 2018) and with a share of each
batch drawn from the transitions that reach a rare task's reward."""

from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np
import torch


class Batch(NamedTuple):
    """A minibatch of B transitions as float32 torch tensors."""

    obs: torch.Tensor  # (B, obs_dim)
    action: torch.Tensor  # (B, action_dim), the action taken (behaviour policy)
    rewards: torch.Tensor  # (B, K), every task's reward
    next_obs: torch.Tensor  # (B, obs_dim)
    terminal: torch.Tensor  # (B,), 1.0 at a true terminal; 0.0 otherwise, time-limit truncation included
    steps: torch.Tensor | None = None
    """(B,) float: how many rewards `rewards` sums (an n-step return's n_j, at most the replay's
    n_step; fewer where the episode or the stored stream ends first), so the bootstrap from
    `next_obs` is discounted by gamma^steps; None means one-step transitions."""
    returns: torch.Tensor | None = None
    """(B, K): every task's discounted return from the transition to its episode's end,
    `sum_{k >= 0} gamma^k r_{j+k}` (no bootstrap: where a time limit ended it, a lower bound when rewards are non-negative),
    NaN while the episode is unfinished; None unless the replay keeps returns."""

    @property
    def discount_mask(self) -> torch.Tensor:
        """1 - terminal: 0 where the return ends, 1 where it bootstraps."""
        return 1.0 - self.terminal

    def to(self, device: str | torch.device) -> "Batch":
        """The same batch on `device`."""
        return Batch(*(None if t is None else t.to(device) for t in self))


class ReplayBuffer:
    """A ring of `capacity` transitions; `sample` draws uniform indices (with replacement) from
    the buffer's own seeded generator.

    All fields live in one float32 array, one row per transition, so that a sample is one
    vectorised gather and one tensor, split into views.

    With `n_step` > 1 a sampled transition j carries the n-step return of every head,
    `sum_{k < n_j} gamma^k r_{j+k}`, the observation `s_{j+n_j}` to bootstrap from, and
    `steps` = n_j: n_j = n_step, or fewer where the episode ends first (the transition stored
    with `last`: a time limit, which still bootstraps, or a terminal, which does not) or where
    the newest stored transition is reached. A return never crosses an episode boundary.

    With `returns`, it also keeps every transition's discounted return to its episode's end
    (`Batch.returns`), computed when the episode's last transition is stored (NaN until then)
    and, on `load_state_dict`, from the stored rewards: checkpoints do not hold them.

    With `rewarded_fraction` f > 0, round(f B) of a batch's B rows are drawn uniformly from the
    *rewarded pool* instead: the transitions whose return (as sampled: up to n_step rewards of
    the same episode) holds a positive reward of a rare task, a task rewarded in fewer than
    `rare_share` of the stored transitions. The pool is rebuilt from the stored rewards every
    `POOL_REFRESH` stored transitions; while it is empty every row is uniform. Once the ring is
    full, the rows overwritten since the last build stay in the pool until the next one (at most
    `POOL_REFRESH` of `capacity`).
    """

    POOL_REFRESH = 1000

    def __init__(self, capacity: int, obs_dim: int, action_dim: int, num_rewards: int,
                 seed: int = 0, device: str | torch.device = "cpu", n_step: int = 1, gamma: float = 0.99,
                 rewarded_fraction: float = 0.0, rare_share: float = 0.05, returns: bool = False):
        for name, v in (("capacity", capacity), ("obs_dim", obs_dim), ("action_dim", action_dim),
                        ("num_rewards", num_rewards), ("n_step", n_step)):
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
                raise ValueError(f"ReplayBuffer {name} must be a positive integer, got {v!r}")
        if not 0.0 <= gamma <= 1.0:
            raise ValueError(f"ReplayBuffer gamma must be in [0, 1], got {gamma!r}")
        if not 0.0 <= rewarded_fraction < 1.0 or not 0.0 < rare_share <= 1.0:
            raise ValueError(f"ReplayBuffer needs rewarded_fraction in [0, 1) and rare_share in (0, 1], "
                             f"got {rewarded_fraction!r} and {rare_share!r}")
        self.rewarded_fraction, self.rare_share = float(rewarded_fraction), float(rare_share)
        self._pool: np.ndarray | None = None  # storage rows of the rewarded pool; None: to build
        self._added_since_pool = 0
        self._pool_size_at_build, self._rare_at_build = 0, 0  # what pool_stats reports
        self.capacity, self.obs_dim, self.action_dim, self.num_rewards = (
            int(capacity), int(obs_dim), int(action_dim), int(num_rewards))
        self.n_step, self.gamma = int(n_step), float(gamma)
        self.device = torch.device(device)
        o, a, k = self.obs_dim, self.action_dim, self.num_rewards
        # Column layout: obs | action | rewards | next_obs | terminal | last (episode's last step).
        self._widths = [o, a, k, o, 1, 1]
        self._cols = [int(c) for c in np.cumsum([0, *self._widths])]
        self._data = np.zeros((self.capacity, self._cols[-1]), dtype=np.float32)  # lazily paged
        self._scratch = np.zeros(self._cols[-1], dtype=np.float32)
        self._pos = 0
        self._size = 0
        self._rng = np.random.default_rng(seed)
        # Episode returns (`returns`): one row per transition, and how many of the newest rows
        # belong to the unfinished episode (their returns are NaN until its last one is stored).
        self._returns = np.zeros((self.capacity, k), dtype=np.float32) if returns else None
        self._episode_rows = 0

    def __len__(self) -> int:
        return self._size

    def add(self, obs, action, rewards, next_obs, terminal: bool = False, last: bool | None = None) -> None:
        """Store one transition; the oldest is overwritten when the ring is full. `last`: the
        episode ends with it (a terminal or a time limit; default: `terminal`), so that no
        n-step return runs past it into the next episode."""
        # Built in a scratch row first: a wrong shape raises (from NumPy, a ValueError) before
        # anything in the ring changes.
        row, c = self._scratch, self._cols
        row[c[0]:c[1]] = obs
        row[c[1]:c[2]] = action
        row[c[2]:c[3]] = rewards
        row[c[3]:c[4]] = next_obs
        row[c[4]] = 1.0 if terminal else 0.0
        row[c[5]] = 1.0 if (terminal if last is None else last) else 0.0
        self._data[self._pos] = row
        if self._returns is not None:
            self._returns[self._pos] = np.nan
            self._episode_rows += 1
        self._pos = (self._pos + 1) % self.capacity
        self._size = min(self._size + 1, self.capacity)
        self._added_since_pool += 1
        if self._returns is not None and row[c[5]]:
            self._finish_episode()

    def add_batch(self, obs, action, rewards, next_obs, terminal, last=None) -> None:
        """Store N transitions at once (arrays with a leading N axis), in order (`last` as in
        `add`, default `terminal`)."""
        last = terminal if last is None else last
        rows = np.concatenate([
            np.asarray(obs, np.float32).reshape(-1, self.obs_dim),
            np.asarray(action, np.float32).reshape(-1, self.action_dim),
            np.asarray(rewards, np.float32).reshape(-1, self.num_rewards),
            np.asarray(next_obs, np.float32).reshape(-1, self.obs_dim),
            np.asarray(terminal, np.float32).reshape(-1, 1),
            np.asarray(last, np.float32).reshape(-1, 1),
        ], axis=1)
        n = len(rows)
        start = self._pos
        if n > self.capacity:  # as if added one by one: only the newest `capacity` survive
            start = (self._pos + n - self.capacity) % self.capacity
            rows = rows[-self.capacity:]
        idx = (start + np.arange(len(rows))) % self.capacity
        self._data[idx] = rows
        self._pos = int((self._pos + n) % self.capacity)
        self._size = min(self._size + n, self.capacity)
        self._added_since_pool += n
        if self._returns is not None:
            self._returns[idx] = np.nan
            ends = np.flatnonzero(rows[:, -1] != 0)
            # rows of the unfinished episode stored before this batch that the batch leaves
            before = min(self._episode_rows, self.capacity - n) if n <= self.capacity else 0
            for e, prev in zip(ends, np.concatenate([[-1], ends[:-1]])):
                self._episode_rows = (before if prev < 0 else 0) + int(e - prev)
                self._finish_episode(int(idx[e]) + 1)
            self._episode_rows = min(self.capacity, (before if not len(ends) else 0)
                                     + len(rows) - (int(ends[-1]) + 1 if len(ends) else 0))

    def _finish_episode(self, end: int | None = None) -> None:
        """Fill the returns of the episode whose last transition is stored just before storage
        row `end` (default: the write position): its `_episode_rows` newest rows."""
        end = self._pos if end is None else end
        length = min(self._episode_rows, self.capacity)
        rows = (end - length + np.arange(length)) % self.capacity
        rewards = self._data[rows, self._cols[2]:self._cols[3]]
        g = np.zeros(self.num_rewards, dtype=np.float64)
        out = np.empty_like(rewards)
        for t in range(length - 1, -1, -1):  # G_t = r_t + gamma G_{t+1}, from the episode's end
            g = rewards[t] + self.gamma * g
            out[t] = g
        self._returns[rows] = out
        self._episode_rows = 0

    def sample(self, batch_size: int) -> Batch:
        """`batch_size` transitions drawn uniformly (with replacement) from the filled part, or
        partly from the rewarded pool (see the class)."""
        if self._size == 0:
            raise ValueError("cannot sample from an empty ReplayBuffer")
        idx = self._sample_rows(batch_size)
        if self.n_step > 1:
            return self._sample_n_step(idx)
        t = torch.from_numpy(self._data[idx])  # one gather, one tensor
        if self.device.type != "cpu":
            t = t.to(self.device, non_blocking=True)
        obs, action, rewards, next_obs, terminal, _ = torch.split(t, self._widths, dim=1)
        return Batch(obs, action, rewards, next_obs, terminal[:, 0], returns=self._sampled_returns(idx))

    def _sampled_returns(self, idx: np.ndarray) -> torch.Tensor | None:
        if self._returns is None:
            return None
        return torch.from_numpy(self._returns[idx]).to(self.device)

    def _sample_rows(self, batch_size: int) -> np.ndarray:
        if self.rewarded_fraction == 0.0:
            return self._rng.integers(0, self._size, size=batch_size)
        pool = self.rewarded_pool()
        pooled = int(round(self.rewarded_fraction * batch_size)) if len(pool) else 0
        uniform = self._rng.integers(0, self._size, size=batch_size - pooled)
        if pooled == 0:
            return uniform
        return np.concatenate([uniform, pool[self._rng.integers(0, len(pool), size=pooled)]])

    def rewarded_pool(self) -> np.ndarray:
        """The storage rows of the rewarded pool (see the class), rebuilt when due."""
        if self._pool is None or self._added_since_pool >= self.POOL_REFRESH:
            self._pool = self._build_pool()
            self._added_since_pool = 0
        return self._pool

    def pool_stats(self) -> dict[str, float]:
        """The rewarded pool as last built: its share of the stored transitions and how many
        tasks were rare (empty before the first build)."""
        if self._pool is None or self._pool_size_at_build == 0:
            return {}
        return {"replay_pool_share": len(self._pool) / self._pool_size_at_build,
                "replay_rare_tasks": self._rare_at_build}

    def spread_observations(self, count: int) -> np.ndarray:
        """Up to `count` stored observations evenly spaced over the filled part, (n, obs_dim) (a
        fixed probe of the replay for diagnostics: it draws nothing from the sampling generator)."""
        idx = np.unique(np.linspace(0, self._size - 1, min(count, self._size)).astype(np.int64))
        return self._data[idx, self._cols[0]:self._cols[1]].copy()

    def rare_tasks(self, rewarded: np.ndarray | None = None) -> np.ndarray:
        """Indices of the tasks rewarded in some but fewer than `rare_share` of the stored
        transitions (those that fill the rewarded pool); `rewarded`: the stored rewards > 0,
        (N, K), if already at hand."""
        if rewarded is None:
            rewarded = self._data[:self._size, self._cols[2]:self._cols[3]] > 0
        share = rewarded.mean(axis=0)
        return np.flatnonzero((share > 0) & (share < self.rare_share))

    def _build_pool(self) -> np.ndarray:
        n, c = self._size, self._cols
        rewarded = self._data[:n, c[2]:c[3]] > 0
        rare = self.rare_tasks(rewarded)
        self._pool_size_at_build, self._rare_at_build = n, int(len(rare))
        reach = rewarded[:, rare].any(axis=1)
        if self.n_step > 1:  # a return reaches the rewards up to n_step - 1 steps on, in its episode
            hit = reach
            continues = self._data[:n, c[5]] == 0.0  # row i's episode goes on in its successor
            continues[(self._pos - 1) % self.capacity] = False  # the newest has none stored yet
            for _ in range(1, self.n_step):  # (row i's successor is row i + 1 of the ring)
                reach = hit | (continues & np.roll(reach, -1))
        return np.flatnonzero(reach)

    def _sample_n_step(self, idx: np.ndarray) -> Batch:
        """The n-step returns from the transitions at storage rows `idx` (see the class)."""
        c, cap = self._cols, self.capacity
        rows = self._data[idx]  # transition j: its obs and action, and the running fields below
        newest = (self._pos - 1) % cap
        rewards = rows[:, c[2]:c[3]].copy()
        end = idx.copy()  # storage row of the transition whose next_obs is bootstrapped from
        steps = np.ones(len(idx), dtype=np.float32)
        going = (rows[:, c[5]] == 0.0) & (idx != newest)
        scale = 1.0
        for _ in range(1, self.n_step):
            if not going.any():
                break
            scale *= self.gamma
            nxt = (end + 1) % cap
            following = self._data[nxt[going]]
            rewards[going] += scale * following[:, c[2]:c[3]]
            end[going] = nxt[going]
            steps[going] += 1.0
            still = (following[:, c[5]] == 0.0) & (nxt[going] != newest)
            going[going] = still
        final = self._data[end]
        out = np.concatenate([rows[:, c[0]:c[2]], rewards, final[:, c[3]:c[5]], steps[:, None]], axis=1)
        t = torch.from_numpy(out)
        if self.device.type != "cpu":
            t = t.to(self.device, non_blocking=True)
        obs, action, rewards_t, next_obs, terminal, steps_t = torch.split(t, self._widths, dim=1)
        return Batch(obs, action, rewards_t, next_obs, terminal[:, 0], steps_t[:, 0], self._sampled_returns(idx))

    def state_dict(self) -> dict[str, Any]:
        """The filled rows (in storage order, one float32 tensor), the ring position and the
        generator's state; plain types and tensors only, so `torch.load(weights_only=True)`
        reads it back."""
        return {
            "capacity": self.capacity,
            "dims": (self.obs_dim, self.action_dim, self.num_rewards),
            "data": torch.from_numpy(self._data[:self._size].copy()),
            "pos": self._pos,
            "size": self._size,
            "rng": self._rng.bit_generator.state,
            "pool": None if self._pool is None else torch.from_numpy(self._pool.astype(np.int64)),
            "added_since_pool": self._added_since_pool,
            "pool_built_at": [self._pool_size_at_build, self._rare_at_build],
        }

    @staticmethod
    def stored_transitions(state: dict[str, Any]) -> dict[str, np.ndarray | None]:
        """The obs (N, obs_dim), action (N, A), rewards (N, K) and `last` flags (N,) of a
        `state_dict()`'s transitions, oldest first (a full ring's storage order starts at its
        write position); `last` is None in a state written before that column existed."""
        obs_dim, action_dim, k = (int(x) for x in state["dims"])
        data = state["data"]
        data = data.numpy() if isinstance(data, torch.Tensor) else np.asarray(data, dtype=np.float32)
        if len(data) == int(state["capacity"]):
            data = np.roll(data, -int(state["pos"]), axis=0)
        cols = np.cumsum([0, obs_dim, action_dim, k])  # the column layout of __init__
        has_last = data.shape[1] == 2 * obs_dim + action_dim + k + 2
        return {"obs": data[:, cols[0]:cols[1]], "action": data[:, cols[1]:cols[2]],
                "rewards": data[:, cols[2]:cols[3]], "last": data[:, -1] > 0 if has_last else None}

    @staticmethod
    def stored_rewards(state: dict[str, Any]) -> np.ndarray:
        """The rewards (N, K) of a `state_dict()`'s transitions, oldest first."""
        return ReplayBuffer.stored_transitions(state)["rewards"]

    def reseed(self, seed: int) -> None:
        """Draw minibatches from a fresh generator seeded `seed` (a loaded state otherwise goes
        on with the draws of the run that saved it, whatever seed this buffer was made with)."""
        self._rng = np.random.default_rng(seed)

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore `state_dict()`'s contents, its sampling generator's state too; a buffer of
        other sizes raises ValueError."""
        dims = tuple(int(x) for x in state["dims"])
        if int(state["capacity"]) != self.capacity or dims != (self.obs_dim, self.action_dim, self.num_rewards):
            raise ValueError(
                f"ReplayBuffer state is for capacity {state['capacity']} and dims {dims}, this buffer has "
                f"capacity {self.capacity} and dims {(self.obs_dim, self.action_dim, self.num_rewards)}")
        data = state["data"]
        data = data.numpy() if isinstance(data, torch.Tensor) else np.asarray(data, dtype=np.float32)
        size, pos = int(state["size"]), int(state["pos"])
        if data.ndim == 2 and data.shape == (size, self._data.shape[1] - 1):
            data = self._with_last_column(data, pos)  # written before the `last` column existed
        if data.shape != (size, self._data.shape[1]) or not 0 <= pos < self.capacity or size > self.capacity:
            raise ValueError("ReplayBuffer state is inconsistent (data shape, size or pos)")
        rng = np.random.default_rng()
        rng.bit_generator.state = state["rng"]
        self._data[:size] = data
        if self._size > size:  # rows past `size` are never sampled; clear only what was written
            self._data[size:self._size] = 0.0
        self._pos, self._size, self._rng = pos, size, rng
        pool = state.get("pool")  # absent in a state written before the pool existed: rebuilt
        self._pool = None if pool is None else np.asarray(pool, dtype=np.int64)
        self._added_since_pool = int(state.get("added_since_pool", 0))
        self._pool_size_at_build, self._rare_at_build = (int(x) for x in state.get("pool_built_at", (0, 0)))
        if self._returns is not None:
            self._recompute_returns()

    def _recompute_returns(self) -> None:
        """Every stored transition's episode return from the stored rewards, as `add` computed
        them (the same arithmetic, so a resumed run samples the same values)."""
        order = (self._pos + np.arange(self._size)) % self.capacity if self._size == self.capacity \
            else np.arange(self._size)
        self._returns[order] = np.nan
        self._episode_rows = 0
        last = self._data[order, self._cols[5]] != 0
        previous = -1
        for e in np.flatnonzero(last):
            self._episode_rows = int(e - previous)
            self._finish_episode(int(order[e]) + 1)
            previous = e
        self._episode_rows = int(len(order) - 1 - previous)

    def _with_last_column(self, data: np.ndarray, pos: int) -> np.ndarray:
        """Rows of the layout without `last`, with it added: a transition ends its episode where
        it is terminal or the next stored one does not start from its next_obs (a reset). The
        newest ends one too: the training loop checkpoints only at episode boundaries."""
        c = self._cols
        following = np.roll(data, -1, axis=0)  # storage order: row i + 1 follows row i, ring wrap included
        breaks = (data[:, c[3]:c[4]] != following[:, c[0]:c[1]]).any(axis=1) | (data[:, c[4]] != 0)
        newest = (pos - 1) % len(data) if len(data) == self.capacity else len(data) - 1
        breaks[newest] = True  # its successor is not stored yet
        return np.concatenate([data, breaks[:, None].astype(np.float32)], axis=1)
