"""Rendering a robosuite world's cameras: RGB, metric depth and calibration, each frame checked before use.

Every world renders through `render_cameras`, so calibration and validation exist once; where a world's cameras
sit is the world's own (sim/drawer/world.py, sim/libero/world.py).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

WRIST_CAMERA_MJ = "robot0_eye_in_hand"  # robosuite's Panda hand camera, in every robosuite world


def look_at_quat_wxyz(pos, target) -> np.ndarray:
    """MuJoCo camera orientation (looks along its -z, +y up) pointing from `pos` at `target`."""
    pos, target = np.asarray(pos, float), np.asarray(target, float)
    z_cam = pos - target
    z_cam /= np.linalg.norm(z_cam)
    x_cam = np.cross([0.0, 0.0, 1.0], z_cam)
    x_cam /= np.linalg.norm(x_cam)
    y_cam = np.cross(z_cam, x_cam)
    xyzw = Rotation.from_matrix(np.stack([x_cam, y_cam, z_cam], axis=1)).as_quat()
    return np.array([xyzw[3], xyzw[0], xyzw[1], xyzw[2]])


def add_look_at_cameras(arena, cameras: dict[str, tuple[tuple[float, float, float], tuple[float, float, float], float]]
                        ) -> None:
    """Put cameras into a robosuite arena: name -> (position, look-at point, vertical field of view in degrees)."""
    for name, (pos, target, fovy) in cameras.items():
        arena.set_camera(camera_name=name, pos=list(pos), quat=list(look_at_quat_wxyz(pos, target)),
                         camera_attribs={"fovy": str(fovy)})


class InvalidFrameError(RuntimeError):
    """A rendered frame that must not be used (unwritten buffer, NaN or out-of-range depth)."""


@dataclass
class CameraFrame:
    rgb: np.ndarray  # (H, W, 3) uint8, rows in image order (top row first)
    depth: np.ndarray  # (H, W, 1) float32 metres
    intrinsics: np.ndarray  # (3, 3) float32
    extrinsics: np.ndarray  # (4, 4) float32 camera-to-world, OpenCV axes (x right, y down, z forward)


def validate_frame(cam: str, rgb: np.ndarray, depth_normalized: np.ndarray) -> None:
    """Reject a frame that robosuite's renderer did not fully write.

    A cold numba cache leaves parts of the render buffers unwritten (depth around -1e38): every frame is checked
    here, so none of them reaches a dataset or a policy.
    """
    if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
        raise InvalidFrameError(f"camera {cam!r}: RGB must be (H, W, 3) uint8, got {rgb.shape} {rgb.dtype}")
    if depth_normalized.shape[:2] != rgb.shape[:2]:
        raise InvalidFrameError(f"camera {cam!r}: depth {depth_normalized.shape} does not match RGB {rgb.shape}")
    bad = ~np.isfinite(depth_normalized) | (depth_normalized < 0.0) | (depth_normalized > 1.0)
    if bad.any():
        raise InvalidFrameError(
            f"camera {cam!r}: {int(bad.sum())} depth pixels are unwritten or out of [0, 1] "
            f"(min {np.nanmin(depth_normalized):.3g}); a cold numba cache does this: run `python -m lerobot_peract3d.sim.prime`")


def make_render_context_current(sim) -> None:
    """Bind OpenGL and make `sim`'s own GL context current. robosuite renders into, and frees its GL objects
    from, whichever context is current: with several sims in one process (lerobot-eval holds an env per task)
    that is the last one made, so another sim's render reads a foreign scene and its close deletes this sim's
    framebuffers; freeing an EGL context also releases the thread's EGL state, its API binding included. Call it
    before rendering and before closing a sim."""
    if sim is None or getattr(sim, "_render_context_offscreen", None) is None:
        return
    context = sim._render_context_offscreen.gl_ctx
    if type(context).__module__.endswith("egl_context"):
        from OpenGL import EGL

        EGL.eglBindAPI(EGL.EGL_OPENGL_API)
    context.make_current()


class FreesItsOwnRenderer:
    """A robosuite env mixin: its sim's GL objects are freed from its own context (see
    `make_render_context_current`), on close and on a hard reset alike."""

    def _destroy_sim(self):
        make_render_context_current(self.sim)
        super()._destroy_sim()


def render_cameras(sim, height: int, width: int, mujoco_names: dict[str, str]) -> dict[str, CameraFrame]:
    """Render RGB and metric depth from each camera (our name -> the MuJoCo camera's) with its calibration at this
    instant."""
    from robosuite.utils import camera_utils

    make_render_context_current(sim)
    frames = {}
    for cam, mj_name in mujoco_names.items():
        rgb, depth = sim.render(width=width, height=height, camera_name=mj_name, depth=True)
        rgb, depth = np.flipud(rgb), np.flipud(depth)  # OpenGL rows run bottom-up
        validate_frame(cam, rgb, depth)
        metres = camera_utils.get_real_depth_map(sim, depth).astype(np.float32)
        frames[cam] = CameraFrame(
            rgb=np.ascontiguousarray(rgb),
            depth=np.ascontiguousarray(metres.reshape(height, width, 1)),
            intrinsics=camera_utils.get_camera_intrinsic_matrix(sim, mj_name, height, width).astype(np.float32),
            extrinsics=camera_utils.get_camera_extrinsic_matrix(sim, mj_name).astype(np.float32),
        )
    return frames

