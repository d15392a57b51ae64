"""The Intentional Unintentional agent: one stream of experience, many tasks."""

import os

# Headless rendering by default; a user's own MUJOCO_GL choice wins.
os.environ.setdefault("MUJOCO_GL", "egl")

__version__ = "0.1.0"

from iu.playroom import register as _register_envs  # noqa: E402

_register_envs()
