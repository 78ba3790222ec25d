"""What the recorder (`python -m conversion.record`) asks of a world: its own options, its episodes and experts,
and the labels its dataset stores. The recorder knows no world beyond this; each world has one
(sim/drawer/recording.py, sim/libero/recording.py).

Import-cheap on purpose: the recorder builds its command line from every world's options without importing a
simulator.
"""

from __future__ import annotations

import argparse
from typing import Any, Protocol

from lerobot_peract3d.sim.demo import Expert
from lerobot_peract3d.sim.world import World


class WorldRecording(Protocol):
    """Built from the recorder's parsed arguments (raise ValueError, naming the flag, on a bad one)."""

    source: str  # the dataset's source (schema.SOURCES)
    robot_type: str
    cameras: tuple[str, ...]
    scene_bounds: tuple[float, ...]

    @staticmethod
    def add_arguments(group: argparse._ArgumentGroup) -> None:
        """The world's own options, each defaulting to None (given means asked for: the recorder refuses another
        world's options)."""

    def camera_sizes(self) -> dict[str, tuple[int, int]]:
        """Camera -> (H, W) of the rig."""

    def groups(self) -> dict[str, dict[str, int]]:
        """The groups that get --episodes demos each (e.g. one per task), each with the labels its episodes carry."""

    def episode(self, group: str, seed: int) -> Any:
        """The episode a seed draws in a group."""

    def make_world(self, first_episode: Any) -> World:
        """The world, built for the first episode it will run."""

    def expert(self, episode: Any) -> Expert:
        """The scripted expert for an episode."""

    def labels(self, episode: Any) -> dict[str, int]:
        """Per-frame integer labels of an episode (schema's episode label keys; its seed under EPISODE_SEED_KEY)."""

    def metadata(self) -> dict:
        """World facts for meta/peract3d.json beyond what every dataset records (e.g. its conditions)."""

    def resume_must_match(self) -> dict[str, str]:
        """meta/peract3d.json fields a --resume must find equal, each with the flag that sets it."""
