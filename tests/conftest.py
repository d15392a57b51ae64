"""Shared test setup."""

# iu sets MUJOCO_GL before MuJoCo is first imported, so rendering works headless everywhere.
import iu  # noqa: F401
