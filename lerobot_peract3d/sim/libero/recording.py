"""The LIBERO world's recording (`--world libero`): a suite's tasks, fresh placements only.

Each task is a group of `--episodes` demos, its seeds counting up from `--seed`; a seed draws a placement from
LIBERO's own sampler (never the benchmark's fixed initial states, which are its evaluation). Demos need a suite
with experts (env_config.SUITES); `--unlabeled` frames need none, so they take any suite's tasks whose scenes fit
the world's rig (world.RIG_PROBLEMS: LIBERO-90's kitchen and study scenes, not its living room).
"""

from __future__ import annotations

import argparse
import sys

from lerobot_peract3d import schema


class LiberoRecording:
    """A `sim.recording.WorldRecording` over one LIBERO suite (`--suite`), `--task` a task name or `all`."""

    source = schema.SOURCE_LIBERO
    robot_type = "panda"
    cameras = schema.CAMERAS

    @staticmethod
    def add_arguments(group: argparse._ArgumentGroup) -> None:
        group.add_argument("--suite", default=None, help="a LIBERO suite (default libero_goal)")
        group.add_argument("--task", default=None, nargs="+",
                           help="task names of the suite, or all (the default): --episodes demos each; with "
                                "--unlabeled, all is every task whose scene fits the rig")

    def __init__(self, args: argparse.Namespace):
        from lerobot_peract3d.sim.libero.env_config import SUITES, suite_tasks
        from lerobot_peract3d.sim.libero.world import SCENE_BOUNDS

        self.suite = args.suite or "libero_goal"
        if self.suite not in SUITES and not args.unlabeled:
            raise ValueError(f"--suite {self.suite!r} has no experts here; expected one of {SUITES} (--unlabeled "
                             f"records frames of any suite's scenes that fit the rig)")
        self.task_names = suite_tasks(self.suite)
        asked = args.task or ["all"]
        unknown = [t for t in asked if t != "all" and t not in self.task_names]
        if unknown:
            raise ValueError(f"--task {unknown} is not a task of {self.suite}; expected all or some of: "
                             f"{', '.join(self.task_names)}")
        self.tasks = self.task_names if "all" in asked else [t for t in self.task_names if t in asked]
        if self.suite not in SUITES:
            self.tasks = self._on_rig(self.tasks, "all" in asked)
        self.scene_bounds = SCENE_BOUNDS

    def _on_rig(self, tasks: list[str], all_asked: bool) -> list[str]:
        """The tasks whose scenes fit the rig: with `all`, the others are left out and named; a task named
        outright that does not fit is an error."""
        from lerobot_peract3d.sim.libero.world import RIG_PROBLEMS, LiberoWorld

        world = LiberoWorld(self.suite)
        off = [t for t in tasks if not world.fits_rig(self.task_names.index(t))]
        if off and not all_asked:
            raise ValueError(f"--task {off}: their scenes are not LIBERO problems whose robot stands where this "
                             f"world's cameras and bounds are placed ({', '.join(RIG_PROBLEMS)})")
        if off:
            print(f"--task all: {len(off)} tasks of {self.suite} are left out, their scenes off the rig: "
                  f"{', '.join(off)}", file=sys.stderr)
        return [t for t in tasks if t not in off]

    def camera_sizes(self) -> dict[str, tuple[int, int]]:
        return schema.default_cameras()

    def groups(self) -> dict[str, dict[str, int]]:
        return {name: {schema.EPISODE_TASK_KEY: self.task_names.index(name)} for name in self.tasks}

    def episode(self, group: str, seed: int):
        from lerobot_peract3d.sim.libero.world import LiberoEpisode

        return LiberoEpisode(task=self.task_names.index(group), seed=seed)

    def make_world(self, first_episode):
        from lerobot_peract3d.sim.libero.world import LiberoWorld

        return LiberoWorld(self.suite)

    def expert(self, episode):
        from lerobot_peract3d.sim.libero.experts import EXPERTS

        return EXPERTS[self.task_names[episode.task]]

    def labels(self, episode) -> dict[str, int]:
        return {schema.EPISODE_SEED_KEY: episode.seed, schema.EPISODE_TASK_KEY: episode.task}

    def metadata(self) -> dict:
        return {"suite": self.suite, "tasks": list(self.task_names)}

    def resume_must_match(self) -> dict[str, str]:
        return {"suite": "--suite"}
