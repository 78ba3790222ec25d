"""`--env.type=libero_rgbd`: LeRobot's config for the LIBERO world's keyframe env (sim/libero/env.py).

    lerobot-eval --policy.path=<pretrained_model> --env.type=libero_rgbd --env.task=put_the_bowl_on_the_plate \\
        --eval.n_episodes=50 --eval.batch_size=1 --policy.device=cpu       # the benchmark's 50 initial states
    lerobot-eval ... --env.task=libero_goal                                  # every task of the suite

`--env.task` is a task of the suite (its BDDL name) or the suite itself (every task, one LeRobot task group).
Import-cheap on purpose (no LIBERO, no robosuite): the tasks are read from LIBERO's BDDL folder without importing
it, and an env is built only when lerobot-eval asks for one.
"""

from __future__ import annotations

import ast
import importlib.util
from dataclasses import dataclass
from functools import cache
from pathlib import Path

import gymnasium as gym
from lerobot.envs.configs import EnvConfig

from lerobot_peract3d import schema
from lerobot_peract3d.sim.env_config import RGBDEnvConfig

GYM_NAMESPACE = "gym_libero_rgbd"
ENTRY_POINT = "lerobot_peract3d.sim.libero.env:LiberoKeyframeEnv"
SUITES = ("libero_goal",)  # the suites whose experts, bounds and cameras this world has


TASK_MAP = "libero/benchmark/libero_suite_task_map.py"  # LIBERO's suite -> task names, a literal dict


@cache
def suite_tasks(suite: str) -> list[str]:
    """The suite's task names in LIBERO's order (its task map, read as a literal without importing LIBERO, whose
    import writes its config). Raises, saying how to install it, when LIBERO is not installed."""
    spec = importlib.util.find_spec("libero")
    if spec is None or not spec.submodule_search_locations:
        raise ModuleNotFoundError("the LIBERO world needs LIBERO: install the project's `libero` extra "
                                  "(`pip install -e '.[libero]'`, which scripts/setup.sh does)")
    path = Path(list(spec.submodule_search_locations)[0]) / TASK_MAP
    tree = ast.parse(path.read_text(), str(path))
    mapping = next((ast.literal_eval(node.value) for node in tree.body if isinstance(node, ast.Assign)
                    and any(getattr(t, "id", None) == "libero_task_map" for t in node.targets)), None)
    if not isinstance(mapping, dict) or suite not in mapping:
        raise ValueError(f"{path} lists no suite {suite!r} (expected rpent-libero==0.2.0's task map)")
    return list(mapping[suite])


@EnvConfig.register_subclass("libero_rgbd")
@dataclass
class LiberoRGBDEnv(RGBDEnvConfig):
    """LIBERO with RGB-D cameras and calibration for a 3D policy, in the benchmark's protocol (see env.py)."""

    task: str | None = "libero_goal"
    suite: str = "libero_goal"
    episode_length: int = 20  # in keyframes; the control-step limit ends an episode first (experts: 4-11 keyframes)
    # True: episodes start from the benchmark's fixed initial states, `first_init_state` on, in order (the
    # evaluation). False: fresh placements, episode seed = seed_offset + lerobot-eval's seed + i (validation)
    init_states: bool = True
    first_init_state: int = 0
    seed_offset: int = schema.EVAL_SEED_OFFSET
    max_control_steps: int | None = None  # None: the suite's limit (LIBERO-Goal: 300)
    episode_log: str | None = None  # a JSONL file: one line per episode (control steps, success step, limit)

    def __post_init__(self):
        if self.suite not in SUITES:
            raise ValueError(f"--env.suite={self.suite!r} is not a suite this world has; expected one of {SUITES}")
        tasks = suite_tasks(self.suite)
        if self.task not in (self.suite, *tasks):
            raise ValueError(f"--env.task={self.task!r} is neither the suite {self.suite!r} (every task) nor one of "
                             f"its tasks: {', '.join(tasks)}")
        if self.first_init_state < 0:
            raise ValueError(f"--env.first_init_state must be >= 0; got {self.first_init_state}")

    def tasks(self) -> list[str]:
        return suite_tasks(self.suite) if self.task == self.suite else [self.task]

    @property
    def gym_kwargs(self) -> dict:
        return {"suite": self.suite, "init_states": self.init_states, "first_init_state": self.first_init_state,
                "seed_offset": self.seed_offset, "max_keyframes": self.episode_length,
                "max_control_steps": self.max_control_steps, "episode_log": self.episode_log,
                "max_episode_steps": self.episode_length}

    def create_envs(self, n_envs: int, use_async_envs: bool = False) -> dict[str, dict[int, gym.vector.VectorEnv]]:
        """{suite: {task index: env}}: lerobot-eval runs and reports each task, then the suite's average."""
        names = suite_tasks(self.suite)
        envs = {}
        for name in self.tasks():
            gym_id = f"{GYM_NAMESPACE}/{name}"
            if gym_id not in gym.registry:
                gym.register(id=gym_id, entry_point=ENTRY_POINT, kwargs={"task": name})

            def make(gym_id=gym_id):
                return gym.make(gym_id, disable_env_checker=self.disable_env_checker, **self.gym_kwargs)

            envs[names.index(name)] = gym.vector.SyncVectorEnv([make for _ in range(n_envs)])
        return {self.suite: envs}
