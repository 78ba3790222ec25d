"""LIBERO's scenes as a `sim.world.World`: one suite (LIBERO-Goal first), its tasks told apart by the instruction.

Each task is a BDDL file, from which LIBERO builds an env (a robosuite `ManipulationEnv`); tasks whose files
describe the same scene (all ten of LIBERO-Goal: they differ only in goal, instruction and objects of interest)
share one env, the task's goal swapped in at reset. An episode is a fresh placement drawn by LIBERO's own sampler
from the BDDL regions, made deterministic by the episode's seed, or one of the benchmark's 50 fixed initial states
(for evaluation only). After placing, 10 no-op control steps let the objects settle (as LeRobot's LIBERO env
does); `control_steps` counts from after them.

The env is the class LIBERO picks for the BDDL problem, subclassed only to add our static cameras and the
fast-render settings. The arm, controller (robosuite's BASIC composite, OSC_POSE delta, 20 Hz) and success test
(`_check_success`, the BDDL goal) are LIBERO's own.
"""

from __future__ import annotations

import contextlib
import io
from collections import OrderedDict
from collections.abc import Iterator, Sequence
from dataclasses import dataclass

import numpy as np

from lerobot_peract3d import schema
from lerobot_peract3d.schema import CAMERAS, IMAGE_HEIGHT, IMAGE_WIDTH
from lerobot_peract3d.sim.cameras import (
    WRIST_CAMERA_MJ, CameraFrame, FreesItsOwnRenderer, add_look_at_cameras, render_cameras,
)
from lerobot_peract3d.sim.world import RobosuiteArm

SETTLE_STEPS = 10  # LeRobot's LiberoEnv num_steps_wait
SETTLE_COMMAND = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0])  # LeRobot's get_libero_dummy_action: hold, open
MAX_CONTROL_STEPS = {"libero_spatial": 280, "libero_object": 280, "libero_goal": 300, "libero_10": 520,
                     "libero_90": 400}  # LeRobot's per-suite episode limits, after settling
PLACEMENT_ATTEMPTS = 20  # LIBERO retries a reset whose placement sampler fails; each retry draws afresh
PLACEMENT_STREAM = 5121  # second word of the placement seed: a stream of its own, apart from other seeded draws
TASK_ONLY_KEYS = ("goal_state", "language_instruction", "obj_of_interest")  # what tells a scene's tasks apart
TABLE_TOP_Z = 0.90  # LIBERO's tabletop problems put the table top here
# The static cameras: name -> (position, look-at point, vertical field of view in degrees); world frame, metres.
# The robot stands at x = -0.66 facing +x; the cabinet (drawers facing +y) is at (0.03, -0.23), the rack at
# (-0.25, -0.25), the stove at (-0.42, 0.2). "front" faces the robot over the cabinet; "left_shoulder" looks
# from the table's +y side into the drawer fronts, the stove and the rack's shelves; "right_shoulder" from the
# -y side over the rack and the cabinet's top. Both shoulders sit beside the robot rather than behind it, so its
# upper arm does not fill their view.
STATIC_CAMERAS: dict[str, tuple[tuple[float, float, float], tuple[float, float, float], float]] = {
    "front": ((0.75, 0.10, 1.70), (-0.15, -0.02, 0.95), 55.0),
    "left_shoulder": ((-0.25, 0.80, 1.60), (-0.12, -0.10, 0.95), 55.0),
    "right_shoulder": ((-0.45, -0.80, 1.65), (-0.12, 0.05, 0.95), 55.0),
}
MUJOCO_CAMERAS = {cam: WRIST_CAMERA_MJ if cam == "wrist" else f"peract3d_{cam}" for cam in CAMERAS}
# The policy's workspace (x_min, y_min, z_min, x_max, y_max, z_max), a 1 m cube (10 mm voxels at 100^3). Measured
# over placements and all ten experts (every control step): grip x -0.42..0.07, y -0.27..0.24, z 0.91..1.43;
# cabinet x -0.11..0.15, y -0.36..-0.13, up to 1.13; stove x -0.46..-0.16, y 0.12..0.31; rack x -0.39..-0.12,
# y -0.46..-0.13, up to 1.27; the table top is at 0.90. The robot's base stands at x = -0.66.
SCENE_BOUNDS: tuple[float, float, float, float, float, float] = (-0.65, -0.55, 0.80, 0.35, 0.45, 1.80)
# The rig above and the bounds are placed for the robot's base at RIG_ROBOT_BASE (LIBERO-Goal's table scene); a
# scene whose base stands further than RIG_BASE_TOLERANCE_M from it is refused. Measured on one placement of every
# LIBERO-90 scene: the kitchen scenes' base is there (0 m), the study scenes' 0.09 m behind it (their table top at
# 0.88), the living-room scenes' floor-standing robot 0.51 m away and its table at 0.42, below the bounds.
RIG_ROBOT_BASE = (-0.66, 0.0, 0.912)
RIG_BASE_TOLERANCE_M = 0.10
# LIBERO's problem classes whose robot stands at the rig's base, by the measurement above: what a suite's tasks
# can be checked against before any env is built
RIG_PROBLEMS = ("libero_tabletop_manipulation", "libero_kitchen_tabletop_manipulation",
                "libero_study_tabletop_manipulation")


@dataclass(frozen=True)
class LiberoEpisode:
    """One episode: a task of the suite and its scene.

    `seed` draws a fresh placement (LIBERO's sampler over the BDDL regions). `init_state` picks one of the
    benchmark's fixed initial states instead, for evaluation only; LIBERO re-samples the fixtures' positions at
    every reset (the states hold only joints), so `seed` (default: the state's index) also fixes those.
    """

    task: int
    seed: int | None = None
    init_state: int | None = None

    def placement_seed(self) -> int:
        if self.seed is not None:
            return self.seed
        if self.init_state is not None:
            return self.init_state
        raise ValueError(f"{self}: an episode needs a seed (fresh placement) or an init_state index (evaluation)")


class LiberoSuite:
    """A LIBERO benchmark suite's task list: names, instructions, BDDL files, fixed initial states."""

    def __init__(self, suite: str = "libero_goal"):
        from lerobot_peract3d.sim.libero.install import ensure_libero

        self.paths = ensure_libero()
        from libero.libero import benchmark

        suites = benchmark.get_benchmark_dict()
        if suite not in suites:
            raise ValueError(f"unknown LIBERO suite {suite!r}; expected one of {sorted(suites)}")
        self.name = suite
        with contextlib.redirect_stdout(io.StringIO()):  # LIBERO prints the task order it picks
            self._benchmark = suites[suite]()
        self.task_names: tuple[str, ...] = tuple(self._benchmark.get_task_names())
        self._init_states: dict[int, np.ndarray] = {}

    @property
    def num_tasks(self) -> int:
        return len(self.task_names)

    def check_task(self, task: int) -> None:
        if not isinstance(task, (int, np.integer)) or not 0 <= task < self.num_tasks:
            raise ValueError(f"task {task!r} is not a task index of {self.name} (0..{self.num_tasks - 1}: "
                             f"{', '.join(f'{i} {n}' for i, n in enumerate(self.task_names))})")

    def task_index(self, name: str) -> int:
        if name not in self.task_names:
            raise ValueError(f"{name!r} is not a task of {self.name}; its tasks are {self.task_names}")
        return self.task_names.index(name)

    def instruction(self, task: int) -> str:
        """The benchmark's instruction (from the task's file name), what LeRobot's LIBERO env gives as `task`."""
        self.check_task(task)
        return self._benchmark.get_task(task).language

    def bddl_file(self, task: int) -> str:
        self.check_task(task)
        return self._benchmark.get_task_bddl_file_path(task)

    def init_states(self, task: int) -> np.ndarray:
        """(50, state_dim) float64, read with an allow-list (init_states.py), never with torch.load."""
        from lerobot_peract3d.sim.libero.init_states import init_states_path, load_init_states

        self.check_task(task)
        if task not in self._init_states:
            self._init_states[task] = load_init_states(
                init_states_path(self.paths.init_states, self.name, self.task_names[task]))
        return self._init_states[task]


@contextlib.contextmanager
def seeded_global_numpy(seed_words: Sequence[int]) -> Iterator[None]:
    """LIBERO's placement samplers draw from numpy's global RNG: seed it for the block, then put it back as it was."""
    saved = np.random.get_state()
    np.random.seed(np.random.SeedSequence(list(seed_words)).generate_state(8))
    try:
        yield
    finally:
        np.random.set_state(saved)


def _panda_osc_config() -> dict:
    """LIBERO's controller: robosuite's default composite config for the Panda, arm part OSC_POSE (delta input)."""
    import robosuite

    cfg = robosuite.load_composite_controller_config(controller=None, robot="Panda")
    for part in cfg.get("body_parts", {}).values():
        part["type"] = "OSC_POSE"
    return cfg


def _world_env_class(problem_cls: type, fast_render: bool) -> type:
    """LIBERO's problem class plus our cameras and render settings. The subclass keeps the problem's name, which
    LIBERO checks against the BDDL file's problem name."""
    import mujoco

    class Env(FreesItsOwnRenderer, problem_cls):
        def _load_robots(self):
            # LIBERO's floor-standing Panda (the living-room scenes) declares no base, which robosuite 1.5's base
            # factory cannot build: robosuite's own empty mount stands in for it
            from robosuite.models.robots.robot_model import create_robot

            for name, config in zip(self.robot_names, self.robot_configs):
                if config.get("base_type", "default") == "default" and create_robot(name).default_base is None:
                    config["base_type"] = "NullMount"
            super()._load_robots()

        def _setup_camera(self, mujoco_arena):
            super()._setup_camera(mujoco_arena)
            add_look_at_cameras(mujoco_arena, {MUJOCO_CAMERAS[c]: pose for c, pose in STATIC_CAMERAS.items()})

        def _initialize_sim(self, xml_string=None):
            super()._initialize_sim(xml_string)
            if fast_render:  # no multisampling: must be set before the offscreen context is made
                self.sim.model._model.vis.quality.offsamples = 0

        def _reset_internal(self):
            super()._reset_internal()
            context = self.sim._render_context_offscreen
            if fast_render and context is not None:
                context.scn.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0

    Env.__name__ = Env.__qualname__ = problem_cls.__name__
    return Env


class LiberoWorld(RobosuiteArm):
    """A LIBERO suite's scenes as a `sim.world.World`; `reset_episode(LiberoEpisode(...))` picks task and scene.

    An env is built per scene on first use (~4 s, ~0.7 GB: LIBERO's meshes and 4k textures) and the last
    `max_cached_scenes` are kept; LIBERO-Goal's ten tasks share one scene, hence one env. `hard_reset=False`
    places each episode in the existing model (~0.1 s with settling) instead of rebuilding it from XML (~1.7 s);
    both give the same simulator state, bit for bit.
    """

    cameras = CAMERAS
    source = schema.SOURCE_LIBERO
    scene_bounds = SCENE_BOUNDS

    def __init__(self, suite: str = "libero_goal", image_size: tuple[int, int] = (IMAGE_HEIGHT, IMAGE_WIDTH),
                 fast_render: bool = True, hard_reset: bool = False, max_cached_scenes: int = 2):
        if max_cached_scenes < 1:
            raise ValueError(f"max_cached_scenes must be >= 1, got {max_cached_scenes}")
        self.suite = LiberoSuite(suite)
        self.image_size = image_size
        self.fast_render = fast_render
        self.hard_reset = hard_reset
        self.max_cached_scenes = max_cached_scenes
        self.max_control_steps = MAX_CONTROL_STEPS.get(suite)
        self._problems: dict[int, dict] = {}  # task -> LIBERO's parse of its BDDL file
        self._envs: OrderedDict[str, object] = OrderedDict()  # scene key -> env, least recently used first
        self._env = None
        self.episode: LiberoEpisode | None = None
        self._steps = 0

    # ---- envs ----
    def problem(self, task: int) -> dict:
        """LIBERO's parse of the task's BDDL file (regions, objects, initial and goal state, language)."""
        self.suite.check_task(task)
        if task not in self._problems:
            import libero.libero.envs.bddl_utils as bddl_utils

            self._problems[task] = bddl_utils.robosuite_parse_problem(self.suite.bddl_file(task))
        return self._problems[task]

    def scene_key(self, task: int) -> str:
        """What the env is built from: the BDDL problem without its goal, instruction and objects of interest.
        Tasks with equal keys (all ten of LIBERO-Goal) share one env, their goals swapped in at reset."""
        return repr({k: v for k, v in self.problem(task).items() if k not in TASK_ONLY_KEYS})

    def env_for(self, task: int):
        """The LIBERO env of `task`'s scene (built on first use, ~4 s and ~0.7 GB), its goal set to `task`'s."""
        key = self.scene_key(task)
        if key in self._envs:
            self._envs.move_to_end(key)
        else:
            while len(self._envs) >= self.max_cached_scenes:
                _, old = self._envs.popitem(last=False)
                if old is self._env:
                    self._env, self.episode = None, None
                old.close()
            self._envs[key] = self._make_env(task)
        env = self._envs[key]
        problem = self.problem(task)
        env.parsed_problem = problem  # _check_success reads its goal_state
        env.obj_of_interest = problem["obj_of_interest"]
        env.bddl_file_name = self.suite.bddl_file(task)
        return env

    def _make_env(self, task: int):
        from libero.libero.envs import TASK_MAPPING

        bddl = self.suite.bddl_file(task)
        problem = self.problem(task)["problem_name"]
        if problem not in TASK_MAPPING:
            raise ValueError(f"{bddl}: problem {problem!r} is not one LIBERO knows ({sorted(TASK_MAPPING)})")
        h, w = self.image_size
        env_cls = _world_env_class(TASK_MAPPING[problem], self.fast_render)
        with seeded_global_numpy([0, PLACEMENT_STREAM]):  # the placement made while building is discarded
            return env_cls(
                bddl, robots=["Panda"], controller_configs=_panda_osc_config(), gripper_types="default",
                initialization_noise=None, use_camera_obs=False, has_renderer=False, has_offscreen_renderer=True,
                render_camera=None, control_freq=20, horizon=100_000, ignore_done=True, hard_reset=self.hard_reset,
                camera_names=[MUJOCO_CAMERAS["front"]], camera_heights=h, camera_widths=w, camera_depths=False,
                renderer="mujoco")

    @property
    def robosuite_env(self):
        if self._env is None:
            raise RuntimeError("LiberoWorld: call reset_episode(LiberoEpisode(...)) first")
        return self._env

    @property
    def sim(self):
        return self.robosuite_env.sim

    # ---- sim.world.World ----
    def reset_episode(self, episode: LiberoEpisode) -> None:
        if not isinstance(episode, LiberoEpisode):
            raise TypeError(f"LiberoWorld.reset_episode takes a LiberoEpisode, got {type(episode).__name__}")
        self.suite.check_task(episode.task)
        seed = episode.placement_seed()
        if episode.init_state is not None:
            states = self.suite.init_states(episode.task)
            if not 0 <= episode.init_state < len(states):
                raise ValueError(f"init_state {episode.init_state} is out of range: task {episode.task} has "
                                 f"{len(states)} fixed initial states")
        env = self.env_for(episode.task)
        self._place(env, episode.task, seed)
        self._check_on_rig(env, episode.task)
        if episode.init_state is not None:
            state = self.suite.init_states(episode.task)[episode.init_state]
            if state.shape != env.sim.get_state().flatten().shape:
                raise ValueError(f"init state {episode.init_state} of task {episode.task} has {state.shape[0]} "
                                 f"values; this env's state has {env.sim.get_state().flatten().shape[0]}")
            env.sim.set_state_from_flattened(state)
            env.sim.forward()
            env._post_process()
            env._update_observables(force=True)
        self._env, self.episode = env, episode
        for _ in range(SETTLE_STEPS):
            env.step(SETTLE_COMMAND)
        self._steps = 0

    def _place(self, env, task: int, seed: int) -> None:
        """LIBERO's reset, its samplers seeded by the episode; a failed placement retries with the next draws."""
        from robosuite.utils.errors import RandomizationError

        env.rng = np.random.default_rng([seed, task, PLACEMENT_STREAM])  # robosuite's own (robot init noise)
        with seeded_global_numpy([seed, task, PLACEMENT_STREAM]):
            for _ in range(PLACEMENT_ATTEMPTS):
                try:
                    env.reset()
                    return
                except RandomizationError:
                    continue
        raise RuntimeError(f"LIBERO could not place task {task} ({self.suite.task_names[task]}) for seed {seed} "
                           f"in {PLACEMENT_ATTEMPTS} attempts")

    def fits_rig(self, task: int) -> bool:
        """Whether the task's scene is one whose robot stands where the rig is placed (RIG_PROBLEMS), without
        building it; reset_episode measures it."""
        return self.problem(task)["problem_name"] in RIG_PROBLEMS

    def _check_on_rig(self, env, task: int) -> None:
        robot = env.robots[0]
        base = np.array(env.sim.data.body_xpos[env.sim.model.body_name2id(robot.robot_model.root_body)])
        off = float(np.linalg.norm(base - np.asarray(RIG_ROBOT_BASE)))
        if off > RIG_BASE_TOLERANCE_M:
            raise ValueError(f"task {task} ({self.suite.task_names[task]}, LIBERO problem "
                             f"{self.problem(task)['problem_name']}) puts the robot's base at {np.round(base, 3).tolist()}"
                             f", {off:.2f} m from {list(RIG_ROBOT_BASE)} where this world's cameras and scene bounds "
                             f"are placed (at most {RIG_BASE_TOLERANCE_M} m): its table is not in their view")

    @property
    def instruction(self) -> str:
        return self.suite.instruction(self._current_episode().task)

    @property
    def task_name(self) -> str:
        return self.suite.task_names[self._current_episode().task]

    def _current_episode(self) -> LiberoEpisode:
        if self.episode is None:
            raise RuntimeError("LiberoWorld: call reset_episode(LiberoEpisode(...)) first")
        return self.episode

    @property
    def control_steps(self) -> int:
        return self._steps

    def step(self, command: np.ndarray) -> None:
        command = np.asarray(command, dtype=float).reshape(-1)
        if command.shape != (7,) or not np.all(np.isfinite(command)):
            raise ValueError(f"a control command is 7 finite values (OSC delta xyz, axis-angle, gripper), got "
                             f"{command.tolist()}")
        self.robosuite_env.step(command)
        self._steps += 1

    def success(self) -> bool:
        """LIBERO's own test of the BDDL goal."""
        return bool(self.robosuite_env._check_success())

    def robot_in_contact(self) -> bool:
        """Any contact between a robot geom and a geom of the scene's objects or fixtures (not table, floor)."""
        env = self.robosuite_env
        data = env.sim.data
        n = data.ncon
        if n == 0:
            return False
        robot_roots, scene_roots = self._contact_roots(env)
        m = env.sim.model._model
        geoms = np.array([[c.geom1, c.geom2] for c in data.contact[:n]])
        roots = m.body_rootid[m.geom_bodyid[geoms]]
        robot = np.isin(roots, robot_roots)
        scene = np.isin(roots, scene_roots)
        return bool(np.any((robot[:, 0] & scene[:, 1]) | (robot[:, 1] & scene[:, 0])))

    @staticmethod
    def _contact_roots(env) -> tuple[np.ndarray, np.ndarray]:
        """Top-level body ids of the robot (arm, mount, gripper) and of the objects and fixtures."""
        cached = getattr(env, "_peract3d_contact_roots", None)
        if cached is not None and cached[0] is env.sim:
            return cached[1], cached[2]
        m = env.sim.model._model
        robot = env.robots[0]
        robot_bodies = [env.sim.model.body_name2id(robot.robot_model.root_body)]
        robot_roots = np.unique(m.body_rootid[robot_bodies])
        scene_bodies = [env.obj_body_id[name] for name in list(env.objects_dict) + list(env.fixtures_dict)]
        scene_roots = np.unique(m.body_rootid[scene_bodies])
        env._peract3d_contact_roots = (env.sim, robot_roots, scene_roots)
        return robot_roots, scene_roots

    def render_frames(self, cameras: Sequence[str] | None = None, size: tuple[int, int] | None = None
                      ) -> dict[str, CameraFrame]:
        h, w = size or self.image_size
        names = tuple(cameras) if cameras is not None else self.cameras
        unknown = [c for c in names if c not in MUJOCO_CAMERAS]
        if unknown:
            raise ValueError(f"unknown cameras {unknown}; this world has {tuple(MUJOCO_CAMERAS)}")
        return render_cameras(self.sim, h, w, {cam: MUJOCO_CAMERAS[cam] for cam in names})

    def close(self) -> None:
        for env in self._envs.values():
            env.close()
        self._envs.clear()
        self._env = None

    # ---- privileged state, for the experts ----
    def _body_id(self, name: str) -> int:
        env = self.robosuite_env
        if name in env.obj_body_id:
            return env.obj_body_id[name]
        return self.sim.model.body_name2id(name)

    def body_pos(self, name: str) -> np.ndarray:
        """World position of an object's or fixture's root body by its BDDL name ("akita_black_bowl_1"), or of
        any body by its MuJoCo name ("flat_stove_1_button")."""
        return np.array(self.sim.data.body_xpos[self._body_id(name)])

    def body_quat_wxyz(self, name: str) -> np.ndarray:
        return np.array(self.sim.data.body_xquat[self._body_id(name)])

    def site_pos(self, site: str) -> np.ndarray:
        return np.array(self.sim.data.site_xpos[self.sim.model.site_name2id(site)])

    def site_mat(self, site: str) -> np.ndarray:
        return np.array(self.sim.data.site_xmat[self.sim.model.site_name2id(site)]).reshape(3, 3)

    def site_size(self, site: str) -> np.ndarray:
        return np.array(self.sim.model.site_size[self.sim.model.site_name2id(site)])

    def geom_boxes(self, body: str) -> list[tuple[np.ndarray, np.ndarray]]:
        """(centre, half extents along world axes) of each colliding box geom of `body`, e.g. a drawer handle."""
        m, d = self.sim.model._model, self.sim.data._data
        bid = self.sim.model.body_name2id(body)
        boxes = []
        for g in np.flatnonzero(m.geom_bodyid == bid):
            if m.geom_type[g] == 6 and (m.geom_contype[g] or m.geom_conaffinity[g]):  # mjGEOM_BOX
                rot = d.geom_xmat[g].reshape(3, 3)
                boxes.append((np.array(d.geom_xpos[g]), np.abs(rot) @ m.geom_size[g]))
        return boxes
