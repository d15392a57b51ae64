"""Gymnasium-Robotics' FetchPush with a reward vector (Gymnasium id `iu/FetchPush-v0`; the
`robotics` extra): four heads from one stream of the arm's experience.

- `reach`: the gripper within 5 cm of the object;
- `moved`: the object more than 5 cm from where the episode placed it;
- `push` (the task's own sparse reward, as 0/1): the object within 5 cm of the goal;
- `lift`: the object more than 3 cm above its resting height.

Observations are the env's Dict (`achieved_goal`, `desired_goal`, `observation`), which `iu
train --env` concatenates in that (alphabetical) order. The episode is FetchPush's 50 steps.
"""

from __future__ import annotations

from types import SimpleNamespace

import gymnasium
import numpy as np

ENV_ID = "iu/FetchPush-v0"
BASE_ID = "FetchPush-v4"
HEADS = ("reach", "moved", "push", "lift")
NEAR, MOVED, LIFTED = 0.05, 0.05, 0.03


class FetchRewards(gymnasium.Wrapper):
    """FetchPush with `task_names` and the four rewards of the module's list in `info["rewards"]`."""

    task_names = list(HEADS)

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        self._start = np.array(obs["achieved_goal"], dtype=np.float64)
        return obs, {**info, "rewards": self.rewards(obs)}

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        return obs, reward, terminated, truncated, {**info, "rewards": self.rewards(obs)}

    def rewards(self, obs) -> np.ndarray:
        grip = np.asarray(obs["observation"][:3], dtype=np.float64)
        block = np.asarray(obs["achieved_goal"], dtype=np.float64)
        goal = np.asarray(obs["desired_goal"], dtype=np.float64)
        return np.array([
            np.linalg.norm(grip - block) < NEAR,
            np.linalg.norm(block - self._start) > MOVED,
            np.linalg.norm(block - goal) < NEAR,
            block[2] - self._start[2] > LIFTED,
        ], dtype=np.float64)


def make_fetch_push(**kwargs) -> FetchRewards:
    """FetchPush-v4 (Gymnasium-Robotics) wrapped with its reward vector."""
    try:
        import gymnasium_robotics
    except ImportError:
        raise ValueError("--env iu/FetchPush-v0 needs gymnasium_robotics: pip install -e '.[robotics]'") from None
    _mujoco4_joint_types()
    gymnasium.register_envs(gymnasium_robotics)
    return FetchRewards(gymnasium.make(BASE_ID, **kwargs))


def _mujoco4_joint_types() -> None:
    """Gymnasium-Robotics 1.4.2 tests a joint's type with `model.jnt_type[i] in (mjJNT_HINGE,
    mjJNT_SLIDE)`, which is False under MuJoCo 4 (a numpy int is never `in` a tuple of its enum
    members), so every Fetch scene fails an assertion while it is built. Where that is so, its
    `mujoco_utils` sees the joint types as plain ints; nothing else changes."""
    import mujoco
    from gymnasium_robotics.utils import mujoco_utils

    slide = mujoco.mjtJoint.mjJNT_SLIDE
    if np.int32(int(slide)) in (slide,) or isinstance(mujoco_utils.mujoco, _IntJointTypes):
        return
    mujoco_utils.mujoco = _IntJointTypes(mujoco)


class _IntJointTypes:
    """The `mujoco` module, with `mjtJoint`'s members as ints."""

    def __init__(self, module):
        self._module = module
        self.mjtJoint = SimpleNamespace(**{name: int(getattr(module.mjtJoint, name))
                                           for name in ("mjJNT_FREE", "mjJNT_BALL", "mjJNT_SLIDE", "mjJNT_HINGE")})

    def __getattr__(self, name):
        return getattr(self._module, name)


def register() -> None:
    """Register `iu/FetchPush-v0` with Gymnasium (idempotent); it needs the robotics extra only
    when made."""
    if ENV_ID not in gymnasium.registry:
        gymnasium.register(id=ENV_ID, entry_point="iu.envs.fetch:make_fetch_push", max_episode_steps=50)
