"""The drawer world's recording (`--world drawer`): one condition, drawers drawn, cycled or named per seed."""

from __future__ import annotations

import argparse

from lerobot_peract3d import schema


class DrawerRecording:
    """A `sim.recording.WorldRecording`: every episode is one group, its seed drawing the cabinet's pose."""

    source = schema.SOURCE_ROBOSUITE
    robot_type = "panda"
    cameras = schema.CAMERAS
    scene_bounds = schema.WORKSPACE_BOUNDS

    @staticmethod
    def add_arguments(group: argparse._ArgumentGroup) -> None:
        group.add_argument("--condition", default=None, help=f"one of {', '.join(schema.CONDITIONS)} (default open_drawer)")
        group.add_argument("--drawer", default=None,
                           help="top, middle, bottom, random (drawn per seed; the default) or cycle (top, middle, "
                                "bottom in turn by seed)")

    def __init__(self, args: argparse.Namespace):
        self.condition = args.condition or "open_drawer"
        self.drawer = args.drawer or "random"
        if self.condition not in schema.CONDITIONS:
            raise ValueError(f"--condition {self.condition!r} is unknown; expected one of {schema.CONDITIONS}")
        schema.check_drawer(self.drawer, "--drawer")

    def camera_sizes(self) -> dict[str, tuple[int, int]]:
        return schema.default_cameras()

    def groups(self) -> dict[str, dict[str, int]]:
        return {"episodes": {}}

    def episode(self, group: str, seed: int):
        from lerobot_peract3d.sim.drawer.world import draw_episode

        return draw_episode(seed, self.condition, self.drawer)

    def make_world(self, first_episode):
        from lerobot_peract3d.sim.drawer.world import CabinetWorld

        return CabinetWorld(first_episode)

    def expert(self, episode):
        from lerobot_peract3d.sim.drawer.expert import plan

        return plan

    def labels(self, episode) -> dict[str, int]:
        return {schema.EPISODE_SEED_KEY: episode.seed,
                schema.EPISODE_CONDITION_KEY: schema.CONDITIONS.index(episode.condition),
                schema.EPISODE_DRAWER_KEY: schema.DRAWERS.index(episode.drawer)}

    def metadata(self) -> dict:
        return {"conditions": list(schema.CONDITIONS), "drawers": list(schema.DRAWERS)}

    def resume_must_match(self) -> dict[str, str]:
        return {}
