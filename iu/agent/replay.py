"""Uniform replay of `(s, a, r_vector, s', terminal)` (paper section 2), a preallocated ring."""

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

    @property
    def discount_mask(self) -> torch.Tensor:
        """1 - terminal: 0 where the return ends, 1 where it bootstraps."""
        return 1.0 - self.terminal


class ReplayBuffer:
    """A ring of `capacity` transitions; `sample` draws uniform indices (with replacement) from
    the buffer's own seeded generator.

    All fields live in one float32 array, one row per transition, so that a sample is one
    vectorised gather and one tensor, split into views.
    """

    def __init__(self, capacity: int, obs_dim: int, action_dim: int, num_rewards: int,
                 seed: int = 0, device: str | torch.device = "cpu"):
        for name, v in (("capacity", capacity), ("obs_dim", obs_dim), ("action_dim", action_dim),
                        ("num_rewards", num_rewards)):
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
                raise ValueError(f"ReplayBuffer {name} must be a positive integer, got {v!r}")
        self.capacity, self.obs_dim, self.action_dim, self.num_rewards = (
            int(capacity), int(obs_dim), int(action_dim), int(num_rewards))
        self.device = torch.device(device)
        o, a, k = self.obs_dim, self.action_dim, self.num_rewards
        # Column layout: obs | action | rewards | next_obs | terminal.
        self._widths = [o, a, k, o, 1]
        self._cols = [int(c) for c in np.cumsum([0, *self._widths])]
        self._data = np.zeros((self.capacity, self._cols[-1]), dtype=np.float32)  # lazily paged
        self._scratch = np.zeros(self._cols[-1], dtype=np.float32)
        self._pos = 0
        self._size = 0
        self._rng = np.random.default_rng(seed)

    def __len__(self) -> int:
        return self._size

    def add(self, obs, action, rewards, next_obs, terminal: bool = False) -> None:
        """Store one transition; the oldest is overwritten when the ring is full."""
        # Built in a scratch row first: a wrong shape raises (from NumPy, a ValueError) before
        # anything in the ring changes.
        row, c = self._scratch, self._cols
        row[c[0]:c[1]] = obs
        row[c[1]:c[2]] = action
        row[c[2]:c[3]] = rewards
        row[c[3]:c[4]] = next_obs
        row[c[4]] = 1.0 if terminal else 0.0
        self._data[self._pos] = row
        self._pos = (self._pos + 1) % self.capacity
        self._size = min(self._size + 1, self.capacity)

    def add_batch(self, obs, action, rewards, next_obs, terminal) -> None:
        """Store N transitions at once (arrays with a leading N axis), in order."""
        rows = np.concatenate([
            np.asarray(obs, np.float32).reshape(-1, self.obs_dim),
            np.asarray(action, np.float32).reshape(-1, self.action_dim),
            np.asarray(rewards, np.float32).reshape(-1, self.num_rewards),
            np.asarray(next_obs, np.float32).reshape(-1, self.obs_dim),
            np.asarray(terminal, np.float32).reshape(-1, 1),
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

    def sample(self, batch_size: int) -> Batch:
        """`batch_size` transitions drawn uniformly (with replacement) from the filled part."""
        if self._size == 0:
            raise ValueError("cannot sample from an empty ReplayBuffer")
        idx = self._rng.integers(0, self._size, size=batch_size)
        t = torch.from_numpy(self._data[idx])  # one gather, one tensor
        if self.device.type != "cpu":
            t = t.to(self.device, non_blocking=True)
        obs, action, rewards, next_obs, terminal = torch.split(t, self._widths, dim=1)
        return Batch(obs, action, rewards, next_obs, terminal[:, 0])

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
        }

    @staticmethod
    def stored_rewards(state: dict[str, Any]) -> np.ndarray:
        """The rewards (N, K) of a `state_dict()`'s transitions, oldest first (a full ring's
        storage order starts at its write position)."""
        obs_dim, action_dim, k = (int(x) for x in state["dims"])
        data = state["data"]
        data = data.numpy() if isinstance(data, torch.Tensor) else np.asarray(data, dtype=np.float32)
        rewards = data[:, obs_dim + action_dim:obs_dim + action_dim + k]  # the column layout of __init__
        if len(rewards) == int(state["capacity"]):
            rewards = np.roll(rewards, -int(state["pos"]), axis=0)
        return rewards

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore `state_dict()`'s contents; a buffer of other sizes raises ValueError."""
        dims = tuple(int(x) for x in state["dims"])
        if int(state["capacity"]) != self.capacity or dims != (self.obs_dim, self.action_dim, self.num_rewards):
            raise ValueError(
                f"ReplayBuffer state is for capacity {state['capacity']} and dims {dims}, this buffer has "
                f"capacity {self.capacity} and dims {(self.obs_dim, self.action_dim, self.num_rewards)}")
        data = state["data"]
        data = data.numpy() if isinstance(data, torch.Tensor) else np.asarray(data, dtype=np.float32)
        size, pos = int(state["size"]), int(state["pos"])
        if data.shape != (size, self._data.shape[1]) or not 0 <= pos < self.capacity or size > self.capacity:
            raise ValueError("ReplayBuffer state is inconsistent (data shape, size or pos)")
        rng = np.random.default_rng()
        rng.bit_generator.state = state["rng"]
        self._data[:size] = data
        if self._size > size:  # rows past `size` are never sampled; clear only what was written
            self._data[size:self._size] = 0.0
        self._pos, self._size, self._rng = pos, size, rng
