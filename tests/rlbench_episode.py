"""Writes small RLBench-format episodes for the importer's tests, so they need no ../shared: the synthetic box
scene rendered into PyRep's conventions (negative focal lengths, x-left/y-up camera axes, 24-bit packed depth),
and the pickles written as RLBench writes them (classes named rlbench.demo.Demo and
rlbench.backend.observation.Observation)."""

from __future__ import annotations

import pickle
import sys
import types
from pathlib import Path

import numpy as np
from PIL import Image

from synthetic_scene import render

NEAR, FAR = 0.01, 4.5
PYREP_FROM_OPENCV = np.diag([-1.0, -1.0, 1.0, 1.0])
# camera -> (eye, (height, width)): two sizes, as real rigs mix them
CAMERAS = {"front": ((1.4, 0.0, 1.5), (32, 32)), "wrist": ((0.5, 0.3, 1.6), (24, 40))}
GRIP_CLOSE_AT, STOP_AT = 6, (3, 4, 5)  # frames: the arm rests at 3-5, the gripper closes at 6
NUM_FRAMES = 10
ALL_CAMERAS = ("front", "left_shoulder", "right_shoulder", "wrist", "overhead")


def pack_depth(depth_m: np.ndarray) -> np.ndarray:
    """(H, W) metres (0 = no return, stored as the far plane) -> (H, W, 3) uint8, RLBench's packing."""
    d = np.where(depth_m > 0, depth_m, FAR)
    v = np.round((d - NEAR) / (FAR - NEAR) * (2**24 - 1)).astype(np.uint32)
    return np.stack([(v >> 16) & 255, (v >> 8) & 255, v & 255], -1).astype(np.uint8)


class _Modules:
    """rlbench.demo and rlbench.backend.observation as importable modules while pickling."""

    def __enter__(self):
        self.mods = {name: types.ModuleType(name) for name in
                     ("rlbench", "rlbench.demo", "rlbench.backend", "rlbench.backend.observation")}
        for module, cls in (("rlbench.demo", "Demo"), ("rlbench.backend.observation", "Observation")):
            t = type(cls, (), {"__module__": module})
            setattr(self.mods[module], cls, t)
        self.saved = {k: sys.modules.get(k) for k in self.mods}
        sys.modules.update(self.mods)
        return self.mods

    def __exit__(self, *exc):
        for k, v in self.saved.items():
            if v is None:
                sys.modules.pop(k, None)
            else:
                sys.modules[k] = v


def write_episode(folder: Path, variation: int = 0, box=(0.2, 0.05, 0.9), cameras=CAMERAS) -> Path:
    """One episode folder, NUM_FRAMES frames; returns it."""
    folder.mkdir(parents=True)
    with _Modules() as mods:
        observations = []
        for t in range(NUM_FRAMES):
            obs = mods["rlbench.backend.observation"].Observation()
            moving = t not in STOP_AT and t < NUM_FRAMES - 1
            obs.joint_velocities = np.full(7, 0.5 if moving else 0.01)
            obs.gripper_open = 1.0 if t < GRIP_CLOSE_AT else 0.0
            obs.gripper_pose = np.array([0.1 + 0.01 * t, 0.0, 1.0 - 0.01 * t, 0.0, 1.0, 0.0, 0.0])
            obs.gripper_joint_positions = np.array([0.04, 0.04]) * obs.gripper_open
            obs.ignore_collisions = np.array(float(t >= GRIP_CLOSE_AT))
            obs.misc = {}
            for cam, (eye, (h, w)) in cameras.items():
                rgb, depth, k, cam_to_world = render(cam, box, 0.08, h=h, w=w, eye=eye)
                raw_k = k.copy()
                raw_k[0, 0], raw_k[1, 1] = -k[0, 0], -k[1, 1]
                obs.misc.update({f"{cam}_camera_intrinsics": raw_k, f"{cam}_camera_extrinsics": cam_to_world @ PYREP_FROM_OPENCV,
                                 f"{cam}_camera_near": NEAR, f"{cam}_camera_far": FAR})
                for kind, img in (("rgb", rgb), ("depth", pack_depth(depth[..., 0]))):
                    (folder / f"{cam}_{kind}").mkdir(exist_ok=True)
                    Image.fromarray(img).save(folder / f"{cam}_{kind}" / f"{t}.png")
            observations.append(obs)
        demo = mods["rlbench.demo"].Demo()
        demo._observations = observations
        demo.random_seed = None
        demo.variation_number = variation
        (folder / "low_dim_obs.pkl").write_bytes(pickle.dumps(demo))
    (folder / "variation_number.pkl").write_bytes(pickle.dumps(variation))
    (folder / "variation_descriptions.pkl").write_bytes(pickle.dumps([f"open the drawer number {variation}", "pull"]))
    return folder
