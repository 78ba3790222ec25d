"""One place that spells every camera name, feature key, shape and unit.

The world, the recorder, the dataset reader, the policy and the eval env all import this module, so a key is
written once. Nothing here imports torch, robosuite or lerobot: the plugin's registration must stay cheap.
"""

from __future__ import annotations

import math

CAMERAS: tuple[str, ...] = ("front", "left_shoulder", "right_shoulder", "wrist")
IMAGE_HEIGHT = 128
IMAGE_WIDTH = 128
FPS = 20  # robosuite control frequency; one dataset frame per control step

# Depth beyond this many metres is treated as "no return" (sky, far wall): never voxelized.
MAX_DEPTH_M = 3.0

# PerAct's workspace: a 1.0 m cube, 100^3 voxels of 1 cm, around the cabinet and the gripper's reach.
# (x_min, y_min, z_min, x_max, y_max, z_max) in world metres; the table top is at z = 0.8.
WORKSPACE_BOUNDS: tuple[float, float, float, float, float, float] = (-0.35, -0.5, 0.75, 0.65, 0.5, 1.75)

# The six test conditions of the paper's Table I; the first is the training appearance.
CONDITIONS: tuple[str, ...] = (
    "open_drawer",
    "random_color_frames",
    "random_color_full_body",
    "random_texture_frame",
    "small_body",
    "square_handles",
)
DRAWERS: tuple[str, ...] = ("top", "middle", "bottom")
# how an episode's drawer is chosen when none is named: drawn with its pose, or top, middle, bottom in turn by
# seed (balanced demos: 10 random draws gave 1 top drawer in 10)
DRAWER_MODES: tuple[str, ...] = ("random", "cycle")
DRAWER_CHOICES: tuple[str, ...] = DRAWERS + DRAWER_MODES


def check_drawer(drawer: str, flag: str) -> str:
    """`drawer` if it is a drawer or a drawer mode; else a ValueError that names the flag."""
    if drawer not in DRAWER_CHOICES:
        raise ValueError(f"{flag}={drawer!r} is unknown; expected one of {DRAWER_CHOICES}")
    return drawer


def instruction(drawer: str) -> str:
    """RLBench open_drawer's instruction for a drawer name."""
    if drawer not in DRAWERS:
        raise ValueError(f"unknown drawer {drawer!r}; expected one of {DRAWERS}")
    return f"open the {drawer} drawer"


# ---- feature keys (LeRobot naming) ----
def rgb_key(cam: str) -> str:
    return f"observation.images.{cam}"


def depth_key(cam: str) -> str:
    return f"observation.images.{cam}_depth"


def intrinsics_key(cam: str) -> str:
    return f"observation.{cam}_intrinsics"


def extrinsics_key(cam: str) -> str:
    return f"observation.{cam}_extrinsics"


def check_scene_bounds(bounds, name: str) -> list[float]:
    """`bounds` as 6 floats (x_min, y_min, z_min, x_max, y_max, z_max), each max above its min."""
    values = [float(x) for x in bounds]
    if len(values) != 6 or not all(math.isfinite(x) for x in values) or any(
            values[i + 3] <= values[i] for i in range(3)):
        raise ValueError(f"{name} must be 6 finite numbers (x_min, y_min, z_min, x_max, y_max, z_max) with each max "
                         f"above its min; got {list(bounds)}")
    return values


def rgbd_cameras(features) -> list[str]:
    """The cameras, in the features' order, that have RGB, depth and both calibration keys (a dict keyed by
    feature key: dataset features or policy features alike)."""
    prefix = rgb_key("")
    names = [k[len(prefix):] for k in features if k.startswith(prefix) and not k.endswith("_depth")]
    return [c for c in names if all(k in features for k in (depth_key(c), intrinsics_key(c), extrinsics_key(c)))]


# A batch may declare its depth maps' unit itself, in metres per unit ((B, 1) or (1,)): the eval env does, so a
# policy trained on depth read in millimetres still reads the env's metres right
DEPTH_SCALE_KEY = "observation.depth_scale_m"

STATE_KEY = "observation.state"
ACTION_KEY = "action"
IS_KEYFRAME_KEY = "keyframe.is_keyframe"
NEXT_KEYFRAME_KEY = "keyframe.next_index"
CONTROLLER_KEY = "controller.command"
SIM_TIME_KEY = "sim.time_s"  # seconds since the episode began, in simulation (timestamps count stored rows)
# per-frame episode labels: the seed the world drew the episode from, the condition and drawer as indices into
# CONDITIONS and DRAWERS
EPISODE_SEED_KEY = "episode.seed"
EPISODE_CONDITION_KEY = "episode.condition"
EPISODE_DRAWER_KEY = "episode.drawer"
EPISODE_LABEL_KEYS = (EPISODE_SEED_KEY, EPISODE_CONDITION_KEY, EPISODE_DRAWER_KEY)

# Our own metadata file in a dataset: the schema's name and version, source, cameras, bounds, frame selection
METADATA_FILE = "meta/peract3d.json"
SCHEMA_NAME = "peract3d-drawer"
# 2 added SIM_TIME_KEY and the features' info (calibration convention, schema, frame selection); 3 added the
# source, per-camera image sizes, the depth unit and the scene bounds in the features' info
SCHEMA_VERSION = 3
READABLE_SCHEMA_VERSIONS = (1, 2, 3)
FEATURES_SINCE = {SIM_TIME_KEY: 2}  # features a dataset of an older version lacks

# Where a dataset's episodes come from: our recorder in the drawer world or in LIBERO, or PerAct's / RLBench's
# stored demos
SOURCE_ROBOSUITE = "robosuite_drawer"
SOURCE_LIBERO = "libero"
SOURCE_RLBENCH = "rlbench"
SOURCES = (SOURCE_ROBOSUITE, SOURCE_LIBERO, SOURCE_RLBENCH)
SIMULATED_SOURCES = (SOURCE_ROBOSUITE, SOURCE_LIBERO)  # their frames carry the controller command and sim time
# per-frame labels of an imported RLBench episode: its episode folder's number and its variation
EPISODE_SOURCE_INDEX_KEY = "episode.source_index"
EPISODE_VARIATION_KEY = "episode.variation"
RLBENCH_LABEL_KEYS = (EPISODE_SOURCE_INDEX_KEY, EPISODE_VARIATION_KEY)
# per-frame labels of a LIBERO episode: the seed of its placement and its task's index in the suite
EPISODE_TASK_KEY = "episode.task_index"
LIBERO_LABEL_KEYS = (EPISODE_SEED_KEY, EPISODE_TASK_KEY)
LABEL_KEYS = {SOURCE_ROBOSUITE: EPISODE_LABEL_KEYS, SOURCE_LIBERO: LIBERO_LABEL_KEYS, SOURCE_RLBENCH: RLBENCH_LABEL_KEYS}
# An eval env may declare its world's workspace in the batch ((B, 6) or (6,)): a policy whose scene bounds differ
# (trained in another world) refuses it rather than voxelize the wrong box
SCENE_BOUNDS_KEY = "observation.scene_bounds"

# Depth units LeRobot knows (its `depth_unit` feature info and `depth_output_unit` reader option)
DEPTH_UNITS: dict[str, float] = {"m": 1.0, "mm": 1e-3}  # metres per unit
SCENE_BOUNDS_INFO = "scene_bounds"  # the action feature's info entry that records the workspace

# An unlabeled dataset (frames for self-supervised reconstruction, no expert): its frames mode, and the entry of
# its state feature's info that says so. It has no action column: nothing in it can be read as an action label.
UNLABELED_FRAMES = "unlabeled"
LABELS_INFO = "labels"
UNLABELED_MEANING = "scenes with the arm at sampled poses: no expert, no action"


def is_labeled(features: dict) -> bool:
    """Whether a dataset's (or policy's) features carry the keyframe action."""
    return ACTION_KEY in features


def bounds_feature(features: dict) -> str:
    """The feature whose info records a dataset's scene bounds and source: the action, or an unlabeled dataset's
    state."""
    return ACTION_KEY if is_labeled(features) else STATE_KEY


def bounds_info(features: dict) -> dict:
    """That feature's info."""
    return (features.get(bounds_feature(features)) or {}).get("info") or {}

# observation.state layout (11 floats)
STATE_NAMES: tuple[str, ...] = (
    "eef_x", "eef_y", "eef_z",
    "eef_qx", "eef_qy", "eef_qz", "eef_qw",  # grip site orientation, xyzw
    "gripper_open",  # 1 open, 0 closed (the last commanded state)
    "finger_left", "finger_right",  # finger joints, metres, left >= 0 and right <= 0 (robot0_gripper_qpos's signs)
    "time",  # episode progress scaled to [-1, 1] as PerAct's proprio
)
STATE_DIM = len(STATE_NAMES)
STATE_SLICES = {"eef_pos": slice(0, 3), "eef_quat": slice(3, 7), "gripper_open": slice(7, 8),
                "fingers": slice(8, 10), "time": slice(10, 11)}
FINGER_TRAVEL_M = 0.04  # the Panda's finger joints: left in [0, 0.04] m, right in [-0.04, 0]
FINGER_SCALE = 1.0 / FINGER_TRAVEL_M  # the proprio's finger positions: metres scaled to ~[0, 1]

# The keyframe action: absolute world-frame grip-site pose of the next keyframe.
ACTION_NAMES: tuple[str, ...] = ("x", "y", "z", "qx", "qy", "qz", "qw", "gripper_open", "ignore_collision")
ACTION_DIM = len(ACTION_NAMES)
ACTION_SLICES = {"position": slice(0, 3), "quaternion": slice(3, 7), "gripper_open": 7, "ignore_collision": 8}
# PerAct's proprio, which the policy forms from the state: gripper open, the two fingers (scaled), time
PROPRIO_SLICES = {"gripper_open": 0, "fingers": slice(1, 3), "time": 3}
PROPRIO_DIM = 4
# a keyframe quaternion whose norm is off 1 by more than this is a bug upstream (a wrong layout, a zero), not
# rounding: the codec and the eval env refuse it rather than normalize it into some rotation
QUAT_NORM_TOLERANCE = 0.1
CONTROLLER_NAMES: tuple[str, ...] = ("dx", "dy", "dz", "dax", "day", "daz", "gripper")  # robosuite OSC delta

# Eval episodes use seeds from here on; the recorder refuses them, so eval and training episodes never coincide.
EVAL_SEED_OFFSET = 100_000

# Episodes the policy is run for at most, in keyframes (an expert demo has about 6).
MAX_KEYFRAMES = 10
# The expert's keyframes, in order, as the benchmarks name them ("release": the gripper opens on the pulled drawer)
EXPERT_KEYFRAME_NAMES: tuple[str, ...] = ("pregrasp", "grasp", "close", "pull", "release", "retreat")


def env_obs_key(feature_key: str) -> str:
    """The top-level key the eval env uses so that LeRobot's preprocess_observation yields `feature_key`.

    preprocess_observation maps an unknown top-level array key K to `observation.K`; RGB goes through `pixels`.
    """
    prefix = "observation."
    if not feature_key.startswith(prefix):
        raise ValueError(f"{feature_key!r} is not an observation key")
    return feature_key[len(prefix):]


INTRINSICS_CONVENTION = "row-major 3x3 pinhole K; pixel (u, v) = (column, row), no +0.5 offset"
EXTRINSICS_CONVENTION = "camera-to-world, OpenCV camera axes (x right, y down, z forward), row-major 4x4, metres"


def default_cameras() -> dict[str, tuple[int, int]]:
    """The recorder's rig: schema.CAMERAS at IMAGE_HEIGHT x IMAGE_WIDTH."""
    return {cam: (IMAGE_HEIGHT, IMAGE_WIDTH) for cam in CAMERAS}


def camera_features(cameras: dict[str, tuple[int, int]], use_videos: bool = False) -> dict[str, dict]:
    """RGB, metric depth and calibration features for each camera (name -> (height, width)), as LeRobot expects
    image shapes (HWC). Depth declares LeRobot's `is_depth_map` and `depth_unit`, so readers convert it right."""
    marker = {"schema": SCHEMA_NAME, "schema_version": SCHEMA_VERSION}
    rgb_dtype = "video" if use_videos else "image"
    feats: dict[str, dict] = {}
    for cam, (h, w) in cameras.items():
        feats[rgb_key(cam)] = {"dtype": rgb_dtype, "shape": (h, w, 3), "names": ["height", "width", "channels"]}
        # depth as lossless float32 images (metres): exact, and cheaper to decode than 12-bit HEVC
        feats[depth_key(cam)] = {"dtype": "image", "shape": (h, w, 1), "names": ["height", "width", "channels"],
                                 "info": {"is_depth_map": True, "depth_unit": "m"}}
        feats[intrinsics_key(cam)] = {"dtype": "float32", "shape": (9,), "names": [f"K{i}{j}" for i in range(3) for j in range(3)],
                                      "info": {"convention": INTRINSICS_CONVENTION, **marker}}
        feats[extrinsics_key(cam)] = {"dtype": "float32", "shape": (16,), "names": [f"T{i}{j}" for i in range(4) for j in range(4)],
                                      "info": {"convention": EXTRINSICS_CONVENTION, **marker}}
    return feats


def dataset_features(use_videos: bool = False, frames: str = "all", every: int | None = None, *,
                     cameras: dict[str, tuple[int, int]] | None = None,
                     scene_bounds=WORKSPACE_BOUNDS, source: str = SOURCE_ROBOSUITE) -> dict[str, dict]:
    """LeRobotDataset v3 feature spec of a peract3d dataset: the cameras (default: the recorder's rig), state,
    next-keyframe action, keyframe bookkeeping and the source's per-episode labels. With frames UNLABELED_FRAMES:
    no action, keyframe or controller column at all (the state's info then records the bounds and source).

    The calibration convention, our schema's name, the scene bounds and the frame selection ride in the features'
    `info`, which LeRobot's own tools (lerobot-edit-dataset, aggregate) carry over into the datasets they write,
    and which the policy reads when it is built for a dataset."""
    if source not in SOURCES:
        raise ValueError(f"unknown source {source!r}; expected one of {SOURCES}")
    feats = camera_features(default_cameras() if cameras is None else cameras, use_videos)
    feats[STATE_KEY] = {"dtype": "float32", "shape": (STATE_DIM,), "names": list(STATE_NAMES)}
    where = {SCENE_BOUNDS_INFO: [float(x) for x in scene_bounds], "source": source}
    if frames == UNLABELED_FRAMES:
        feats[STATE_KEY]["info"] = {**where, LABELS_INFO: "none", "frames": UNLABELED_MEANING}
    else:
        feats[ACTION_KEY] = {"dtype": "float32", "shape": (ACTION_DIM,), "names": list(ACTION_NAMES),
                             "info": {"frame": "world, metres; xyzw quaternion", **where}}
        feats[IS_KEYFRAME_KEY] = {"dtype": "int64", "shape": (1,), "names": None,
                                  "info": {"frames": frames, "every": every if frames != "all" else None}}
        feats[NEXT_KEYFRAME_KEY] = {"dtype": "int64", "shape": (1,), "names": None}
    if source in SIMULATED_SOURCES:
        feats[SIM_TIME_KEY] = {"dtype": "float32", "shape": (1,), "names": None,
                               "info": {"unit": "s", "meaning": "simulation time of the frame (frame index / fps); "
                                        "timestamps count stored rows, which --frames keyframes thins"}}
        if frames != UNLABELED_FRAMES:
            feats[CONTROLLER_KEY] = {"dtype": "float32", "shape": (len(CONTROLLER_NAMES),),
                                     "names": list(CONTROLLER_NAMES)}
    for key in LABEL_KEYS[source]:
        feats[key] = {"dtype": "int64", "shape": (1,), "names": None}
    return feats
