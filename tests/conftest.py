"""Shared fixtures: one real robosuite cabinet world per test session (building one costs ~2 s)."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import pytest  # noqa: E402


@pytest.fixture(scope="session")
def world():
    from lerobot_peract3d.sim.world import CabinetWorld, draw_episode

    w = CabinetWorld(draw_episode(0))
    yield w
    w.close()


@pytest.fixture(autouse=True)
def _one_thread():
    """One intra-op thread: on a 2-core machine shared with other jobs, 2 OpenMP threads can run 40x slower."""
    import torch

    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)
