"""The MuJoCo playroom: `SceneConfig` -> MJCF -> `PlayroomEnv` (Gymnasium id `iu/Playroom-v0`)."""

import gymnasium

from iu.playroom.env import CAMERAS, PlayroomEnv
from iu.playroom.scene import BlockConfig, Scene, SceneConfig, build_mjcf

ENV_ID = "iu/Playroom-v0"

__all__ = ["PlayroomEnv", "SceneConfig", "BlockConfig", "Scene", "build_mjcf", "register",
           "ENV_ID", "CAMERAS"]


def register() -> None:
    """Register `iu/Playroom-v0` with Gymnasium (idempotent)."""
    if ENV_ID not in gymnasium.registry:
        gymnasium.register(id=ENV_ID, entry_point="iu.playroom.env:PlayroomEnv",
                           max_episode_steps=200)
