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
