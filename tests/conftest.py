"""Shared test setup."""

# iu sets MUJOCO_GL before MuJoCo is first imported, so rendering works headless everywhere.
import iu  # noqa: F401
import pytest
import torch


@pytest.fixture
def one_thread():
    """Small tensors: one thread is as fast, and immune to other processes on the cores
    (OpenMP threads that wait on a descheduled peer make tiny ops 10-100x slower)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)
