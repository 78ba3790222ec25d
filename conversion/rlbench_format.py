"""One RLBench demo as PerAct and RLBench store it: its folder layout, pickles, depth PNGs and camera conventions.

    episodeN/<cam>_rgb/<t>.png, <cam>_depth/<t>.png   t = 0..T-1
    episodeN/low_dim_obs.pkl                           rlbench.demo.Demo: T Observations (poses, gripper, misc)
    episodeN/variation_descriptions.pkl, variation_number.pkl

Facts it encodes (tested against ../shared/data/rlbench): depth is 24 bits packed in a PNG's RGB, red high, linear
between the camera's clip planes; the intrinsics have negative focal lengths (PyRep), so in OpenCV's convention
K takes |fx|, |fy| and the camera-to-world extrinsics T become T @ diag(-1, -1, 1, 1). Everything is checked
before a frame is used: a bad file is an `RLBenchFormatError` naming the episode, frame and file.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from lerobot_peract3d.safe_pickle import load_restricted

CAMERAS: tuple[str, ...] = ("front", "left_shoulder", "right_shoulder", "wrist", "overhead")
PERACT_CAMERAS: tuple[str, ...] = ("front", "left_shoulder", "right_shoulder", "wrist")  # what PerAct fuses
# PerAct's RLBench workspace (x_min, y_min, z_min, x_max, y_max, z_max), world metres
PERACT_SCENE_BOUNDS: tuple[float, ...] = (-0.3, -0.5, 0.6, 0.7, 0.5, 1.6)
FPS = 20  # RLBench's control rate: a 0.05 s simulation step per observation
DEPTH_SCALE = 2**24 - 1
OPENCV_FROM_PYREP = np.diag([-1.0, -1.0, 1.0, 1.0])  # camera axes: PyRep's (x left, y up) -> OpenCV's

# The observation fields the importer reads, with their shapes
POSE_FIELDS = {"gripper_pose": (7,), "gripper_joint_positions": (2,), "joint_velocities": (7,)}


class RLBenchFormatError(ValueError):
    """An RLBench episode that cannot be read right; the message names the episode, frame and file."""


class Demo:
    """Stand-in for rlbench.demo.Demo: its pickled attributes (`_observations`, ...) and nothing else."""


class Observation:
    """Stand-in for rlbench.backend.observation.Observation: its pickled attributes and nothing else."""


def _numpy_globals() -> dict[tuple[str, str], object]:
    from numpy._core import multiarray, numeric

    out: dict[tuple[str, str], object] = {}
    for package in ("numpy.core", "numpy._core"):  # pickles written by numpy 1.x and 2.x
        out[(f"{package}.multiarray", "_reconstruct")] = multiarray._reconstruct
        out[(f"{package}.multiarray", "scalar")] = multiarray.scalar
        out[(f"{package}.numeric", "_frombuffer")] = numeric._frombuffer
    out[("numpy", "ndarray")] = np.ndarray
    out[("numpy", "dtype")] = np.dtype
    return out


# Every global an RLBench episode's pickles may name
ALLOWED_GLOBALS: dict[tuple[str, str], object] = {
    **_numpy_globals(),
    ("builtins", "set"): set, ("builtins", "frozenset"): frozenset, ("builtins", "complex"): complex,
    ("rlbench.demo", "Demo"): Demo,
    ("rlbench.backend.observation", "Observation"): Observation,
}


@dataclass
class EpisodeSource:
    folder: Path  # .../episodeN
    index: int  # N
    variation_folder: int | None  # K of RLBench's variationK/episodes layout; None in PerAct's all_variations


def find_episodes(src: Path) -> list[EpisodeSource]:
    """Every episode folder under `src`: an `episodes` folder (PerAct's `<task>/all_variations/episodes`,
    RLBench's `<task>/variationK/episodes`), or a task folder holding either layout."""
    src = Path(src)
    if not src.is_dir():
        raise RLBenchFormatError(f"--src {src} is not a folder")
    direct = _episode_folders(src)
    if direct:
        k = _variation_of(src.parent)
        return [EpisodeSource(f, i, k) for i, f in direct]
    found = []
    if (src / "all_variations" / "episodes").is_dir():
        found += [EpisodeSource(f, i, None) for i, f in _episode_folders(src / "all_variations" / "episodes")]
    for var in sorted(src.glob("variation*"), key=lambda p: _variation_of(p) if _variation_of(p) is not None else -1):
        k = _variation_of(var)
        if k is not None and (var / "episodes").is_dir():
            found += [EpisodeSource(f, i, k) for i, f in _episode_folders(var / "episodes")]
    if not found:
        raise RLBenchFormatError(f"no RLBench episodes under {src}: expected episodeN folders, "
                                 f"all_variations/episodes/episodeN or variationK/episodes/episodeN")
    return found


def _episode_folders(folder: Path) -> list[tuple[int, Path]]:
    out = [(int(m.group(1)), p) for p in folder.iterdir() if p.is_dir() and (m := re.fullmatch(r"episode(\d+)", p.name))]
    return sorted(out)


def _variation_of(folder: Path) -> int | None:
    m = re.fullmatch(r"variation(\d+)", folder.name)
    return int(m.group(1)) if m else None


@dataclass
class RLBenchEpisode:
    """One demo's low-dimensional data, checked; images are read per frame (`rgb`, `depth`)."""

    source: EpisodeSource
    variation: int
    descriptions: list[str]
    cameras: tuple[str, ...]
    image_sizes: dict[str, tuple[int, int]]  # camera -> (height, width)
    gripper_pose: np.ndarray  # (T, 7) tip position (m) and xyzw quaternion, world frame
    gripper_open: np.ndarray  # (T,) 1 open, 0 closed
    finger_joints: np.ndarray  # (T, 2) metres
    joint_velocities: np.ndarray  # (T, 7)
    ignore_collisions: np.ndarray  # (T,) 0 or 1
    misc: list[dict]  # (T) per-frame camera calibration and clip planes

    @property
    def num_frames(self) -> int:
        return len(self.gripper_open)

    @property
    def name(self) -> str:
        k = self.source.variation_folder
        return (f"variation{k}/" if k is not None else "") + self.source.folder.name

    def png(self, cam: str, kind: str, t: int) -> Path:
        return self.source.folder / f"{cam}_{kind}" / f"{t}.png"

    def rgb(self, cam: str, t: int) -> np.ndarray:
        """(H, W, 3) uint8."""
        return _read_png(self.png(cam, "rgb", t), self.name, t)

    def depth(self, cam: str, t: int) -> np.ndarray:
        """(H, W, 1) float32 metres: the 24-bit packed value, linear between the camera's clip planes."""
        near, far = (float(self.misc[t][f"{cam}_camera_{p}"]) for p in ("near", "far"))
        return decode_depth(_read_png(self.png(cam, "depth", t), self.name, t), near, far)[..., None]

    def calibration(self, cam: str, t: int) -> tuple[np.ndarray, np.ndarray]:
        """(3, 3) intrinsics and (4, 4) camera-to-world extrinsics of frame t, in the project's OpenCV convention."""
        return opencv_calibration(self.misc[t][f"{cam}_camera_intrinsics"], self.misc[t][f"{cam}_camera_extrinsics"])


def decode_depth(png: np.ndarray, near: float, far: float) -> np.ndarray:
    """(H, W, 3) uint8 packed depth -> (H, W) float32 metres: v = (R 2^16 + G 2^8 + B) / (2^24 - 1) in [0, 1],
    metres = near + v (far - near)."""
    rgb = png.astype(np.uint32)
    v = ((rgb[..., 0] << 16) | (rgb[..., 1] << 8) | rgb[..., 2]).astype(np.float64) / DEPTH_SCALE
    return (near + v * (far - near)).astype(np.float32)


def opencv_calibration(intrinsics, extrinsics) -> tuple[np.ndarray, np.ndarray]:
    """PyRep's K (negative focal lengths) and camera-to-world T -> OpenCV's K (|fx|, |fy|) and
    T @ diag(-1, -1, 1, 1): both back-project pixel (u, v) at depth z to the same world point."""
    k = np.array(intrinsics, dtype=np.float64).reshape(3, 3).copy()
    k[0, 0], k[1, 1] = abs(k[0, 0]), abs(k[1, 1])
    t = np.array(extrinsics, dtype=np.float64).reshape(4, 4) @ OPENCV_FROM_PYREP
    return k, t


def _read_png(path: Path, episode: str, t: int) -> np.ndarray:
    from PIL import Image

    try:
        with Image.open(path) as im:
            if im.mode != "RGB":
                raise RLBenchFormatError(f"episode {episode}, frame {t}: {path} is a {im.mode} PNG; RLBench stores "
                                         f"RGB and packed depth as 8-bit RGB")
            return np.asarray(im)
    except FileNotFoundError:
        raise RLBenchFormatError(f"episode {episode}, frame {t}: {path} is missing") from None
    except OSError as e:
        raise RLBenchFormatError(f"episode {episode}, frame {t}: {path} is unreadable ({e})") from None


def load_episode(source: EpisodeSource, cameras: tuple[str, ...] | list[str]) -> RLBenchEpisode:
    """Read and check one episode's pickles and file list: frame counts, cameras, finite poses and calibration,
    every PNG present, of the right mode and one size per camera. Pixels are read later, per frame."""
    folder = source.folder
    name = (f"variation{source.variation_folder}/" if source.variation_folder is not None else "") + folder.name
    demo = _load_pickle(folder / "low_dim_obs.pkl", name)
    observations = getattr(demo, "_observations", None)
    if not isinstance(demo, Demo) or not isinstance(observations, list) or not observations:
        raise RLBenchFormatError(f"episode {name}: {folder / 'low_dim_obs.pkl'} holds no rlbench Demo with observations")
    variation = _load_pickle(folder / "variation_number.pkl", name) if (folder / "variation_number.pkl").is_file() \
        else source.variation_folder
    if variation is None:
        raise RLBenchFormatError(f"episode {name}: {folder / 'variation_number.pkl'} is missing, and the folder is in "
                                 f"no variationK folder: the variation is unknown")
    variation = int(variation)
    if source.variation_folder is not None and variation != source.variation_folder:
        raise RLBenchFormatError(f"episode {name}: variation_number.pkl says {variation}, its folder says "
                                 f"{source.variation_folder}")
    descriptions = _load_pickle(folder / "variation_descriptions.pkl", name)
    if not isinstance(descriptions, list) or not descriptions or not all(isinstance(d, str) for d in descriptions):
        raise RLBenchFormatError(f"episode {name}: {folder / 'variation_descriptions.pkl'} holds no list of instructions")
    n = len(observations)
    fields: dict[str, list] = {f: [] for f in POSE_FIELDS}
    grip, ignore, misc = [], [], []
    for t, obs in enumerate(observations):
        if not isinstance(obs, Observation):
            raise RLBenchFormatError(f"episode {name}, frame {t}: low_dim_obs.pkl holds a {type(obs).__name__}, "
                                     f"not an Observation")
        for f, shape in POSE_FIELDS.items():
            fields[f].append(_finite(getattr(obs, f, None), shape, f"episode {name}, frame {t}: {f}"))
        grip.append(float(_finite(getattr(obs, "gripper_open", None), (), f"episode {name}, frame {t}: gripper_open")))
        ignore.append(float(_finite(getattr(obs, "ignore_collisions", 0.0), (),
                                    f"episode {name}, frame {t}: ignore_collisions")))
        m = getattr(obs, "misc", None)
        if not isinstance(m, dict):
            raise RLBenchFormatError(f"episode {name}, frame {t}: the observation has no misc dict (camera calibration)")
        for cam in cameras:
            for key, shape in ((f"{cam}_camera_intrinsics", (3, 3)), (f"{cam}_camera_extrinsics", (4, 4)),
                               (f"{cam}_camera_near", ()), (f"{cam}_camera_far", ())):
                if key not in m:
                    have = sorted({k[: -len("_camera_intrinsics")] for k in m if k.endswith("_camera_intrinsics")})
                    raise RLBenchFormatError(f"episode {name}, frame {t}: no camera {cam!r} (misc lacks {key}); "
                                             f"this episode has cameras {have}")
                _finite(m[key], shape, f"episode {name}, frame {t}: misc[{key!r}]")
        misc.append(m)
    sizes = {cam: _check_pngs(folder, cam, n, name) for cam in cameras}
    for cam, (h, w) in sizes.items():
        k, _ = opencv_calibration(misc[0][f"{cam}_camera_intrinsics"], misc[0][f"{cam}_camera_extrinsics"])
        if not (0 < k[0, 2] < w and 0 < k[1, 2] < h):
            raise RLBenchFormatError(f"episode {name}: {cam}'s intrinsics put the principal point at "
                                     f"({k[0, 2]:g}, {k[1, 2]:g}), outside its {w}x{h} images")
    return RLBenchEpisode(source=source, variation=variation, descriptions=list(descriptions), cameras=tuple(cameras),
                          image_sizes=sizes, gripper_pose=np.stack(fields["gripper_pose"]),
                          gripper_open=np.asarray(grip), finger_joints=np.stack(fields["gripper_joint_positions"]),
                          joint_velocities=np.stack(fields["joint_velocities"]), ignore_collisions=np.asarray(ignore),
                          misc=misc)


def _load_pickle(path: Path, episode: str):
    import pickle

    if not path.is_file():
        raise RLBenchFormatError(f"episode {episode}: {path} is missing")
    try:
        return load_restricted(path, ALLOWED_GLOBALS)
    except pickle.UnpicklingError as e:
        raise RLBenchFormatError(f"episode {episode}: {e}") from None


def _finite(value, shape: tuple[int, ...], what: str) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise RLBenchFormatError(f"{what} is not numeric ({type(value).__name__})") from None
    if arr.shape != shape:
        raise RLBenchFormatError(f"{what} has shape {arr.shape}, expected {shape}")
    if not np.isfinite(arr).all():
        raise RLBenchFormatError(f"{what} holds non-finite values (NaN or inf)")
    return arr


def _check_pngs(folder: Path, cam: str, n: int, episode: str) -> tuple[int, int]:
    """Both of a camera's PNG folders hold exactly frames 0..n-1, all 8-bit RGB of one size; returns (H, W)."""
    from PIL import Image

    size = None
    for kind in ("rgb", "depth"):
        sub = folder / f"{cam}_{kind}"
        if not sub.is_dir():
            raise RLBenchFormatError(f"episode {episode}: {sub} is missing (camera {cam!r})")
        names = {p.name for p in sub.iterdir()}
        expected = {f"{t}.png" for t in range(n)}
        if names != expected:
            missing = sorted(expected - names, key=lambda s: int(s.split(".")[0]))
            extra = sorted(names - expected)
            raise RLBenchFormatError(
                f"episode {episode}: {sub} holds {len(names)} files for the pickle's {n} frames"
                + (f"; missing {missing[:5]}" if missing else "") + (f"; unexpected {extra[:5]}" if extra else ""))
        for t in range(n):
            path = sub / f"{t}.png"
            try:
                with Image.open(path) as im:  # the header only: mode and size
                    mode, (w, h) = im.mode, im.size
            except OSError as e:
                raise RLBenchFormatError(f"episode {episode}, frame {t}: {path} is unreadable ({e})") from None
            if mode != "RGB":
                raise RLBenchFormatError(f"episode {episode}, frame {t}: {path} is a {mode} PNG; RLBench stores RGB "
                                         f"and packed depth as 8-bit RGB")
            if size is None:
                size = (h, w)
            elif (h, w) != size:
                raise RLBenchFormatError(f"episode {episode}, frame {t}: {path} is {w}x{h}, but camera {cam!r}'s other "
                                         f"images are {size[1]}x{size[0]}")
    return size
