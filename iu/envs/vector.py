"""Any Gymnasium environment with a reward vector, as the IU agent sees it.

`VectorRewardEnv` wraps an environment with a continuous (Box) action space and gives it the
interface of the playroom that the training loop and the evaluator use: a flat float32
observation, actions in the actor's [-1, 1] (rescaled to the env's bounds), `task_names` (one
per head), `intentional_index`, `episode_steps` (the time limit), and every step's reward vector
in `info["rewards"]`. The reward vector comes from, in this order: the env's own
`info["rewards"]` (the playroom's convention), a vector `reward` (MO-Gymnasium's), or a user
function `(obs, action, next_obs, info) -> vector`. A scalar reward with none of these is one
head, "reward".
"""

from __future__ import annotations

import importlib
import json
from typing import Any, Callable, Sequence

import gymnasium
import numpy as np
from gymnasium import spaces

RewardFn = Callable[[Any, np.ndarray, Any, dict], Sequence[float]]


def load_reward_function(spec: str) -> RewardFn:
    """The function that `module:function` names (imported); ValueError if it cannot be."""
    module_name, sep, name = spec.partition(":")
    if not sep or not module_name or not name:
        raise ValueError(f"--rewards must be module:function, got {spec!r}")
    try:
        module = importlib.import_module(module_name)
    except ImportError as exc:
        raise ValueError(f"--rewards {spec}: cannot import {module_name!r}: {exc}") from None
    fn = getattr(module, name, None)
    if not callable(fn):
        raise ValueError(f"--rewards {spec}: {module_name} has no function {name!r}")
    return fn


def parse_env_kwargs(text: str | None) -> dict:
    """The keyword arguments that `--env-kwargs` gives as a JSON object."""
    if text is None or not text.strip():
        return {}
    try:
        value = json.loads(text)
    except json.JSONDecodeError as exc:
        raise ValueError(f"--env-kwargs is not valid JSON ({exc.msg} at character {exc.pos}): {text!r}") from None
    if not isinstance(value, dict):
        raise ValueError(f"--env-kwargs must be a JSON object such as '{{\"key\": 1}}', got {text!r}")
    return value


EXTRAS = {"mo-": ("mo_gymnasium", "mo"), "Fetch": ("gymnasium_robotics", "robotics"),
          "Hand": ("gymnasium_robotics", "robotics"), "PointMaze": ("gymnasium_robotics", "robotics"),
          "AntMaze": ("gymnasium_robotics", "robotics")}
"""Id prefixes whose environments another package registers: (module, extra of this package)."""


def make_gymnasium_env(env_id: str, kwargs: dict | None = None) -> gymnasium.Env:
    """`gymnasium.make(env_id, **kwargs)`, first importing the package that registers it (an
    optional extra: a clear error naming its install command if it is missing)."""
    for prefix, (module, extra) in EXTRAS.items():
        if env_id.startswith(prefix):
            try:
                registry = importlib.import_module(module)
            except ImportError:
                raise ValueError(f"--env {env_id} needs {module}: pip install -e '.[{extra}]'") from None
            if module == "gymnasium_robotics":
                from iu.envs.fetch import _mujoco4_joint_types

                _mujoco4_joint_types()
                gymnasium.register_envs(registry)
    try:
        return gymnasium.make(env_id, **(kwargs or {}))
    except gymnasium.error.Error as exc:
        raise ValueError(f"--env {env_id}: {exc}") from None
    except TypeError as exc:
        raise ValueError(f"--env {env_id} with --env-kwargs {json.dumps(kwargs)}: {exc}") from None


class VectorRewardEnv:
    """`env` (a Gymnasium environment, its TimeLimit included) with a reward vector; see the module."""

    def __init__(self, env: gymnasium.Env, *, rewards: RewardFn | None = None,
                 intentional: int | str | None = None, episode_steps: int | None = None,
                 heads: Sequence[int | str] | None = None):
        if not isinstance(env.action_space, spaces.Box):
            raise ValueError(f"the IU agent needs a continuous (Box) action space; "
                             f"{_env_name(env)} has {env.action_space}")
        low, high = env.action_space.low.astype(np.float64), env.action_space.high.astype(np.float64)
        if not (np.isfinite(low).all() and np.isfinite(high).all()):
            raise ValueError(f"{_env_name(env)}'s action space is unbounded ({env.action_space}); the actor's "
                             f"[-1, 1] cannot be rescaled to it")
        self.env = env
        self.reward_fn = rewards
        self._action_low, self._action_scale = low, (high - low) / 2.0
        self._action_shape = env.action_space.shape
        self.action_space = spaces.Box(-1.0, 1.0, shape=(int(np.prod(env.action_space.shape)),), dtype=np.float32)
        self.observation_keys = _dict_keys(env.observation_space)
        size = int(sum(np.prod(s.shape) for s in self._obs_parts(env.observation_space)))
        self.observation_space = spaces.Box(-np.inf, np.inf, shape=(size,), dtype=np.float32)
        limit = episode_steps or getattr(env.spec, "max_episode_steps", None)
        if not limit:
            raise ValueError(f"{_env_name(env)} has no time limit (max_episode_steps): give it one, for example "
                             f"gymnasium.make(id, max_episode_steps=1000)")
        self.episode_steps = int(limit)
        self.env_heads = self._head_names()  # every head the env has
        self._selected = None if heads is None else [self._head_index(h, self.env_heads) for h in heads]
        if self._selected is not None and not self._selected:
            raise ValueError("--heads names no head")
        if self._selected is not None and len(set(self._selected)) != len(self._selected):
            raise ValueError(f"--heads names a head twice: {', '.join(map(str, heads))}")
        self.task_names = self.env_heads if self._selected is None else [self.env_heads[i] for i in self._selected]
        # The intentional head, by its name or its index among the env's heads (default: the
        # first head learned).
        if intentional is None:
            self.intentional_index = 0
        else:
            chosen = self._head_index(intentional, self.env_heads)
            if self._selected is not None and chosen not in self._selected:
                raise ValueError(f"the intentional head {self.env_heads[chosen]!r} is not among --heads "
                                 f"{', '.join(self.task_names)}")
            self.intentional_index = chosen if self._selected is None else self._selected.index(chosen)

    @property
    def reward_bounds(self) -> tuple[float, float] | None:
        """The smallest and largest reward any learned head can get, from the env's `reward_space`
        where it has finite bounds (MO-Gymnasium's), else None (not known)."""
        space = self._env_attr("reward_space")
        if not isinstance(space, spaces.Box):
            return None
        low, high = np.broadcast_to(space.low, space.shape).reshape(-1), np.broadcast_to(space.high, space.shape).reshape(-1)
        if self._selected is not None:
            low, high = low[self._selected], high[self._selected]
        if not (np.isfinite(low).all() and np.isfinite(high).all()):
            return None
        return float(low.min()), float(high.max())

    # ---- the playroom's interface ---------------------------------------------------------
    @property
    def np_random(self) -> np.random.Generator:
        return self.env.unwrapped.np_random

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        obs, info = self.env.reset(seed=seed, options=options)
        self._last_obs = obs
        return self._flatten(obs), info

    def step(self, action):
        a = np.clip(np.asarray(action, dtype=np.float64).reshape(-1), -1.0, 1.0)
        if a.shape != self.action_space.shape:
            raise ValueError(f"action must have shape {self.action_space.shape}, got {np.shape(action)}")
        env_action = (self._action_low + (a + 1.0) * self._action_scale).reshape(self._action_shape)
        obs, reward, terminated, truncated, info = self.env.step(env_action.astype(self.env.action_space.dtype))
        vector = self._reward_vector(self._last_obs, env_action, obs, reward, info)
        self._last_obs = obs
        info = {**info, "rewards": vector}
        return self._flatten(obs), float(vector[self.intentional_index]), bool(terminated), bool(truncated), info

    def render(self):
        return self.env.render()

    def close(self) -> None:
        self.env.close()

    # ---- rewards --------------------------------------------------------------------------
    def _reward_vector(self, obs, action, next_obs, reward, info) -> np.ndarray:
        if "rewards" in info:
            raw, source = info["rewards"], 'info["rewards"]'
        elif np.ndim(reward) == 1:
            raw, source = reward, "the vector reward"
        elif self.reward_fn is not None:
            raw, source = self.reward_fn(obs, action, next_obs, info), "--rewards"
        else:
            raw, source = [reward], "the scalar reward"
        vector = np.asarray(raw, dtype=np.float64)
        expected = getattr(self, "env_heads", None)
        if vector.ndim != 1 or (expected is not None and vector.shape[0] != len(expected)) or not vector.size:
            want = f"a vector of {len(expected)} rewards" if expected is not None else "a vector of rewards"
            raise ValueError(f"{_env_name(self.env)}: {source} must be {want} at every step, got {raw!r}")
        selected = getattr(self, "_selected", None)
        return vector if selected is None else vector[selected]

    def _env_attr(self, name: str):
        """An attribute of the env or of any of its wrappers (None if none has it)."""
        try:
            return self.env.get_wrapper_attr(name)
        except AttributeError:
            return None

    def _head_names(self) -> list[str]:
        names = self._env_attr("task_names")
        if names is None:
            names = getattr(self.reward_fn, "names", None)
        if names is not None:
            return [str(n) for n in names]
        reward_space = self._env_attr("reward_space")
        if reward_space is not None and getattr(reward_space, "shape", None):
            return [f"r{i}" for i in range(int(np.prod(reward_space.shape)))]
        size = self._probe_reward_size()
        return ["reward"] if size is None else [f"r{i}" for i in range(size)]

    def _probe_reward_size(self) -> int | None:
        """The reward vector's length, from one step of a throwaway episode (None: a scalar reward
        with no other source, one head). The env is reset again before training uses it."""
        obs, _ = self.env.reset(seed=0)
        self._last_obs = obs
        action = (self._action_low + self._action_scale).reshape(self._action_shape)
        next_obs, reward, _, _, info = self.env.step(action.astype(self.env.action_space.dtype))
        if "rewards" not in info and np.ndim(reward) == 0 and self.reward_fn is None:
            return None
        return len(self._reward_vector(obs, action, next_obs, reward, info))

    def _head_index(self, head: int | str, names: list[str]) -> int:
        return head_index(head, names, _env_name(self.env))

    # ---- observations ---------------------------------------------------------------------
    def _obs_parts(self, space) -> list:
        if isinstance(space, spaces.Dict):
            return [space[k] for k in self.observation_keys]
        if isinstance(space, spaces.Box):
            return [space]
        raise ValueError(f"the IU agent needs a Box (or a Dict of Boxes) observation space; "
                         f"{_env_name(self.env)} has {space}")

    def _flatten(self, obs) -> np.ndarray:
        if self.observation_keys:
            return np.concatenate([np.asarray(obs[k], dtype=np.float32).reshape(-1) for k in self.observation_keys])
        return np.asarray(obs, dtype=np.float32).reshape(-1)

    def __repr__(self) -> str:
        return f"VectorRewardEnv({_env_name(self.env)}, heads={self.task_names})"


def head_index(head: int | str, names: list[str], owner: str) -> int:
    """The index in `names` (the heads of `owner`, for messages) of a head given by name or index."""
    if isinstance(head, str) and head.strip().lstrip("-").isdigit():
        head = int(head)
    if isinstance(head, int) and not isinstance(head, bool):
        if not 0 <= head < len(names):
            raise ValueError(f"head {head}: {owner} has heads 0..{len(names) - 1} ({', '.join(names)})")
        return head
    if isinstance(head, str) and head.strip() in names:
        return names.index(head.strip())
    raise ValueError(f"{head!r} is not a head of {owner}: {', '.join(names)}")


def _dict_keys(space) -> list[str]:
    """A Dict observation's keys in the order they are concatenated: sorted by name."""
    if isinstance(space, spaces.Dict):
        for key, sub in space.spaces.items():
            if not isinstance(sub, spaces.Box):
                raise ValueError(f"the IU agent flattens a Dict of Boxes; its key {key!r} is {sub}")
        return sorted(space.spaces)
    return []


def _env_name(env) -> str:
    spec = getattr(env, "spec", None)
    return spec.id if spec is not None else type(env.unwrapped).__name__
