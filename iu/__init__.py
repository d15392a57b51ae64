"""The Intentional Unintentional agent: one stream of experience, many tasks."""

import os

# Headless rendering by default; a user's own MUJOCO_GL choice wins.
os.environ.setdefault("MUJOCO_GL", "egl")
# OpenMP threads that wait passively: spinning threads (the runtime's default) make a 2-thread
# learner about 2x slower than 1 thread whenever another process is busy, for no gain on an idle
# machine (`python -m bench.threads`). OpenMP reads this once, when torch loads: it applies if
# `iu` is imported before torch (as the `iu` command does); a user's own setting wins.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

__version__ = "0.1.0"

from iu.playroom import register as _register_envs  # noqa: E402

_register_envs()

from iu.envs.fetch import register as _register_fetch  # noqa: E402
from iu.envs.point import register as _register_point  # noqa: E402

_register_point()
_register_fetch()
