"""A small environment with a reward vector, for examples and tests (Gymnasium id
`iu/PointGoals-v0`): a point in the unit square, moved by a velocity action, and one reward per
goal, 1 while the point is within `radius` of that goal.

It exercises each convention that `iu train --env` reads (`reward_format`): the reward vector
in `info["rewards"]` (the playroom's), as the `reward` itself with a `reward_space`
(MO-Gymnasium's), or only a scalar reward (the first goal's), whose vector `goal_rewards`
computes from the observations (`--rewards iu.envs.point:goal_rewards`). `dict_obs` gives a Dict
observation (`position`, `goals`), `terminate_on` ends an episode on reaching that goal, and the
action bounds are +-`max_speed`, not [-1, 1].
"""

from __future__ import annotations

import gymnasium
import numpy as np
from gymnasium import spaces

ENV_ID = "iu/PointGoals-v0"
GOALS = np.array([[0.1, 0.1], [0.9, 0.1], [0.9, 0.9], [0.1, 0.9]], dtype=np.float32)
RADIUS = 0.15


class PointGoals(gymnasium.Env):
    metadata = {"render_modes": ["rgb_array"], "render_fps": 20}

    def __init__(self, reward_format: str = "info", dict_obs: bool = False, terminate_on: int | None = None,
                 max_speed: float = 0.1, render_mode: str | None = None):
        if reward_format not in ("info", "vector", "scalar"):
            raise ValueError(f"reward_format must be info, vector or scalar, got {reward_format!r}")
        self.reward_format, self.dict_obs, self.terminate_on = reward_format, dict_obs, terminate_on
        self.max_speed, self.render_mode = float(max_speed), render_mode
        self.action_space = spaces.Box(-self.max_speed, self.max_speed, shape=(2,), dtype=np.float32)
        position = spaces.Box(0.0, 1.0, shape=(2,), dtype=np.float32)
        goals = spaces.Box(-1.0, 1.0, shape=(2 * len(GOALS),), dtype=np.float32)
        self.observation_space = spaces.Dict({"position": position, "goals": goals}) if dict_obs else \
            spaces.Box(-1.0, 1.0, shape=(2 + 2 * len(GOALS),), dtype=np.float32)
        if reward_format == "info":
            self.task_names = [f"goal{i}" for i in range(len(GOALS))]
        if reward_format == "vector":
            self.reward_space = spaces.Box(0.0, 1.0, shape=(len(GOALS),), dtype=np.float32)
        self.position = np.full(2, 0.5, dtype=np.float32)

    def _obs(self):
        offsets = (GOALS - self.position).reshape(-1)  # where each goal is, seen from the point
        if self.dict_obs:
            return {"position": self.position.copy(), "goals": offsets}
        return np.concatenate([self.position, offsets]).astype(np.float32)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self.position = self.np_random.uniform(0.3, 0.7, size=2).astype(np.float32)
        return self._obs(), {}

    def step(self, action):
        a = np.clip(np.asarray(action, dtype=np.float32), -self.max_speed, self.max_speed)
        self.position = np.clip(self.position + a, 0.0, 1.0).astype(np.float32)
        vector = goal_reward_vector(self.position)
        terminated = self.terminate_on is not None and bool(vector[self.terminate_on])
        if self.reward_format == "info":
            return self._obs(), float(vector[0]), terminated, False, {"rewards": vector}
        if self.reward_format == "vector":
            return self._obs(), vector, terminated, False, {}
        return self._obs(), float(vector[0]), terminated, False, {}

    def render(self):
        frame = np.full((64, 64, 3), 255, dtype=np.uint8)
        for goal in GOALS:
            x, y = (goal * 63).astype(int)
            frame[max(0, 63 - y - 2):64 - y + 1, max(0, x - 2):x + 3] = (0, 160, 0)
        x, y = (self.position * 63).astype(int)
        frame[max(0, 63 - y - 1):64 - y + 1, max(0, x - 1):x + 2] = (200, 0, 0)
        return frame


def goal_reward_vector(position: np.ndarray) -> np.ndarray:
    """1 for each goal within RADIUS of `position`, else 0."""
    return (np.linalg.norm(GOALS - np.asarray(position)[None], axis=1) < RADIUS).astype(np.float64)


def goal_rewards(obs, action, next_obs, info) -> np.ndarray:
    """The reward vector from the next observation (a user function for `--rewards`)."""
    position = next_obs["position"] if isinstance(next_obs, dict) else np.asarray(next_obs)[:2]
    return goal_reward_vector(position)


goal_rewards.names = [f"goal{i}" for i in range(len(GOALS))]


def register() -> None:
    """Register `iu/PointGoals-v0` with Gymnasium (idempotent), 50 steps an episode."""
    if ENV_ID not in gymnasium.registry:
        gymnasium.register(id=ENV_ID, entry_point="iu.envs.point:PointGoals", max_episode_steps=50,
                           disable_env_checker=True)  # its "vector" format returns a vector reward
