"""Observation normalisation by running statistics (HER's DDPG, Andrychowicz et al. 2017)."""

from __future__ import annotations

from typing import Any

import numpy as np
import torch


class ObservationNormaliser:
    """`(x - mean) / std`, clipped to +-clip, per dimension, with the mean and std of every
    observation given to `observe` so far (Welford's running moments, in float64). Before any
    observation it is the identity. The statistics are part of the training state: they are
    saved and restored with the learner, so a resumed run normalises exactly as before."""

    def __init__(self, dim: int, clip: float = 5.0, eps: float = 1e-2):
        self.dim, self.clip, self.eps = int(dim), float(clip), float(eps)
        self.count = 0
        self.mean = np.zeros(self.dim)
        self.m2 = np.zeros(self.dim)
        self._cache: tuple | None = None  # (mean, inverse std) as float32 arrays and tensors

    def observe(self, x: np.ndarray) -> None:
        """Add observations (dim,) or (N, dim) to the statistics."""
        x = np.asarray(x, dtype=np.float64).reshape(-1, self.dim)
        for row in x:
            self.count += 1
            delta = row - self.mean
            self.mean += delta / self.count
            self.m2 += delta * (row - self.mean)
        self._cache = None

    def std(self) -> np.ndarray:
        """The running std, at least `eps` (a dimension that never varies is not blown up)."""
        var = self.m2 / self.count if self.count else np.ones(self.dim)
        return np.maximum(np.sqrt(var), self.eps)

    def _constants(self):
        if self._cache is None:
            self._cache = (self.mean.astype(np.float32), (1.0 / self.std()).astype(np.float32), {})
        return self._cache

    def __call__(self, x):
        """Normalised `x`: a NumPy array, or a torch tensor (on its device)."""
        if not self.count:
            return x if isinstance(x, torch.Tensor) else np.asarray(x, np.float32)
        mean, inv, tensors = self._constants()
        if isinstance(x, torch.Tensor):
            key = (x.device, x.dtype)
            if key not in tensors:
                tensors[key] = (torch.as_tensor(mean, device=x.device, dtype=x.dtype),
                                torch.as_tensor(inv, device=x.device, dtype=x.dtype))
            m, s = tensors[key]
            return torch.clamp((x - m) * s, -self.clip, self.clip)
        return np.clip((np.asarray(x, np.float32) - mean) * inv, -self.clip, self.clip)

    def state_dict(self) -> dict[str, Any]:
        return {"count": self.count, "mean": self.mean.tolist(), "m2": self.m2.tolist()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        mean, m2 = np.asarray(state["mean"], dtype=np.float64), np.asarray(state["m2"], dtype=np.float64)
        if mean.shape != (self.dim,) or m2.shape != (self.dim,):
            raise ValueError(f"observation statistics are for {mean.shape} observations, not ({self.dim},)")
        self.count, self.mean, self.m2, self._cache = int(state["count"]), mean, m2, None
