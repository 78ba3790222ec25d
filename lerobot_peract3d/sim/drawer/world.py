"""The cabinet world: a Panda on a table before a three-drawer cabinet, as a robosuite manipulation env.

Per-control-step OSC deltas drive it (the expert and the recorder); `keyframe_env` wraps it for the policy.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np

from robosuite.controllers import load_composite_controller_config
from robosuite.environments.manipulation.manipulation_env import ManipulationEnv
from robosuite.models.arenas import TableArena
from robosuite.models.objects import MujocoXMLObject
from robosuite.models.tasks import ManipulationTask

from lerobot_peract3d import schema
from lerobot_peract3d.schema import CAMERAS, CONDITIONS, DRAWERS, IMAGE_HEIGHT, IMAGE_WIDTH, check_drawer
from lerobot_peract3d.sim.cameras import (
    WRIST_CAMERA_MJ, CameraFrame, FreesItsOwnRenderer, add_look_at_cameras, render_cameras,
)
from lerobot_peract3d.sim.drawer.cabinet import CabinetSpec, spec_for, write_cabinet_xml
from lerobot_peract3d.sim.world import RobosuiteArm

SUCCESS_OPENING_M = 0.15  # a drawer counts as open once its slide joint is past 15 cm
TABLE_TOP_Z = 0.8
# the table, (x depth, y width, z thickness) in metres: deep enough for the cabinet at its farthest x, wide
# enough for it at any yaw in CABINET_YAW_RANGE_DEG
TABLE_SIZE_M = (0.8, 1.2, 0.05)
# Cabinet placement, drawn per episode: centre (x, y) ranges and yaw about world z (0: the drawers face the robot).
CABINET_X_RANGE = (0.28, 0.36)
CABINET_Y_RANGE = (-0.10, 0.10)
CABINET_YAW_RANGE_DEG = (-45.0, 45.0)
# second word of an episode's seed sequence: the placement draw gets a stream of its own, apart from other
# generators seeded with the same episode seed
EPISODE_DRAW_STREAM = 7103
# The static cameras: name -> (position, look-at point, vertical field of view in degrees). World frame, metres.
STATIC_CAMERAS: dict[str, tuple[tuple[float, float, float], tuple[float, float, float], float]] = {
    "front": ((1.05, 0.0, 1.75), (0.05, 0.0, 1.05), 55.0),
    "left_shoulder": ((-0.55, 0.65, 1.65), (0.15, 0.0, 1.05), 55.0),
    "right_shoulder": ((-0.55, -0.65, 1.65), (0.15, 0.0, 1.05), 55.0),
}
MUJOCO_CAMERAS = {cam: WRIST_CAMERA_MJ if cam == "wrist" else cam for cam in CAMERAS}


@dataclass(frozen=True)
class EpisodeSpec:
    """What one episode is: drawn from a seed and a condition, so a seed names an episode exactly."""

    seed: int
    condition: str
    drawer: str
    cabinet: CabinetSpec
    cabinet_xy: tuple[float, float]
    cabinet_yaw: float  # radians, world frame; 0 means the drawers face world -x (the robot)

    def body_yaw(self) -> float:
        """The cabinet body's yaw about world z, radians: its drawers open along its body x, so a half-turn on
        top of `cabinet_yaw` faces them to the robot."""
        return np.pi + self.cabinet_yaw


def draw_episode(seed: int, condition: str = "open_drawer", drawer: str = "random") -> EpisodeSpec:
    """Draw an episode's cabinet pose, appearance and target drawer: named, drawn ("random") or DRAWERS[seed % 3]
    ("cycle"). The pose and appearance depend on the seed alone, whatever the drawer."""
    if condition not in CONDITIONS:
        raise ValueError(f"unknown condition {condition!r}; expected one of {CONDITIONS}")
    check_drawer(drawer, "drawer")
    rng = np.random.default_rng([seed, EPISODE_DRAW_STREAM])
    xy = (float(rng.uniform(*CABINET_X_RANGE)), float(rng.uniform(*CABINET_Y_RANGE)))
    yaw = float(np.deg2rad(rng.uniform(*CABINET_YAW_RANGE_DEG)))
    picked = {"random": DRAWERS[int(rng.integers(len(DRAWERS)))], "cycle": DRAWERS[seed % len(DRAWERS)]}.get(drawer,
                                                                                                          drawer)
    return EpisodeSpec(seed=seed, condition=condition, drawer=picked,
                       cabinet=spec_for(condition, rng), cabinet_xy=xy, cabinet_yaw=yaw)


def _panda_osc_config() -> dict:
    """robosuite's BASIC composite controller (OSC_POSE, delta inputs) with only the parts a Panda has."""
    cfg = load_composite_controller_config(controller="BASIC", robot="Panda")
    cfg["body_parts"] = {"right": cfg["body_parts"]["right"]}
    return cfg


class CabinetWorld(RobosuiteArm, FreesItsOwnRenderer, ManipulationEnv):
    """robosuite env of the drawer task, a `sim.world.World`. Call `reset_episode(spec)`; cameras render only when
    asked."""

    cameras = CAMERAS
    scene_bounds = schema.WORKSPACE_BOUNDS
    source = schema.SOURCE_ROBOSUITE

    def __init__(self, episode: EpisodeSpec | None = None, image_size: tuple[int, int] = (IMAGE_HEIGHT, IMAGE_WIDTH),
                 fast_render: bool = True, control_freq: int = 20):
        self.episode = episode or draw_episode(0)
        self.image_size = image_size
        self.fast_render = fast_render
        super().__init__(
            robots="Panda",
            controller_configs=_panda_osc_config(),
            initialization_noise=None,
            use_camera_obs=False,  # we render ourselves, only when a frame is needed
            has_renderer=False,
            has_offscreen_renderer=True,
            control_freq=control_freq,
            horizon=10_000,
            ignore_done=True,
            hard_reset=True,
            lite_physics=True,
            renderer="mujoco",
        )

    # ---- robosuite hooks ----
    def _load_model(self):
        super()._load_model()
        robot = self.robots[0]
        robot.robot_model.set_base_xpos(robot.robot_model.base_xpos_offset["table"](TABLE_SIZE_M[0]))
        arena = TableArena(table_full_size=TABLE_SIZE_M, table_offset=(0.0, 0.0, TABLE_TOP_Z))
        arena.set_origin([0, 0, 0])
        add_look_at_cameras(arena, STATIC_CAMERAS)
        xml_path = write_cabinet_xml(self.episode.cabinet)
        try:  # robosuite parses the file here; every reset writes a new one, so none is kept
            self.cabinet = MujocoXMLObject(xml_path, name="cabinet", joints=None, obj_type="all",
                                           duplicate_collision_geoms=True)
        finally:
            os.remove(xml_path)
        self.model = ManipulationTask(mujoco_arena=arena, mujoco_robots=[robot.robot_model],
                                      mujoco_objects=[self.cabinet])

    def _initialize_sim(self, xml_string=None):
        super()._initialize_sim(xml_string)
        if self.fast_render:  # no multisampling: set before the offscreen context is made
            self.sim.model._model.vis.quality.offsamples = 0

    def _setup_references(self):
        super()._setup_references()
        p = self.cabinet.naming_prefix
        self.cabinet_body_id = self.sim.model.body_name2id(self.cabinet.root_body)
        self.slide_qpos_addr = {d: self.sim.model.get_joint_qpos_addr(f"{p}{d}_slide") for d in DRAWERS}
        self.handle_site_id = {d: self.sim.model.site_name2id(f"{p}{d}_handle") for d in DRAWERS}

    def _reset_internal(self):
        super()._reset_internal()
        x, y = self.episode.cabinet_xy
        self.sim.model.body_pos[self.cabinet_body_id] = np.array([x, y, TABLE_TOP_Z])
        yaw = self.episode.body_yaw()
        self.sim.model.body_quat[self.cabinet_body_id] = np.array([np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)])
        if self.fast_render:
            import mujoco

            self.sim._render_context_offscreen.scn.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
        self.sim.forward()

    def _check_success(self):  # robosuite's hook (its reward and done logic call it)
        return self.success()

    def success(self) -> bool:
        """The episode's drawer is open by more than SUCCESS_OPENING_M."""
        return bool(self.drawer_opening(self.episode.drawer) > SUCCESS_OPENING_M)

    def reward(self, action=None):
        return float(self._check_success())

    # ---- sim.world.World ----
    @property
    def robosuite_env(self):
        return self

    def reset_episode(self, episode: EpisodeSpec) -> None:
        self.episode = episode
        self.reset()

    @property
    def instruction(self) -> str:
        return schema.instruction(self.episode.drawer)

    @property
    def control_steps(self) -> int:
        return self.timestep

    def robot_in_contact(self) -> bool:
        robot = self.robots[0]
        return bool(self.check_contact(robot.robot_model, self.cabinet)
                    or self.check_contact(robot.gripper["right"], self.cabinet))

    def render_frames(self, cameras=None, size=None) -> dict[str, CameraFrame]:
        h, w = size or self.image_size
        return render_cameras(self.sim, h, w, {cam: MUJOCO_CAMERAS[cam] for cam in (cameras or self.cameras)})

    # ---- the drawer task's own readouts (its expert) ----
    def drawer_opening(self, drawer: str) -> float:
        return float(self.sim.data.qpos[self.slide_qpos_addr[drawer]])

    def handle_pos(self, drawer: str) -> np.ndarray:
        return np.array(self.sim.data.site_xpos[self.handle_site_id[drawer]])

    def drawer_out_axis(self) -> np.ndarray:
        """Unit world vector along which the drawers open."""
        return np.array(self.sim.data.body_xmat[self.cabinet_body_id]).reshape(3, 3)[:, 0]
