"""The cabinet: three stacked drawers on slide joints, generated as MJCF, and the paper's appearance variations.

robosuite ships no drawer, so the cabinet is written here. Its local frame: +x points out of the drawer fronts
(a drawer opens along +x), +y to the cabinet's left, +z up, origin at the centre of its footprint on the table.
"""

from __future__ import annotations

import os
import tempfile
from dataclasses import dataclass, replace

import numpy as np

from lerobot_peract3d.schema import CONDITIONS, DRAWERS

TRAY_WALL_HALF_M = 0.004  # half-thickness of a drawer tray's floor and walls
TRAINING_BODY_RGBA = (0.78, 0.72, 0.62, 1.0)  # the training appearance: a beige body
TRAINING_HANDLE_RGBA = (0.25, 0.25, 0.27, 1.0)  # dark grey handles
# Colours the variations draw from; none is close to the training beige.
VARIATION_RGBA: tuple[tuple[float, float, float, float], ...] = (
    (0.80, 0.15, 0.15, 1.0), (0.15, 0.55, 0.20, 1.0), (0.15, 0.30, 0.80, 1.0), (0.90, 0.80, 0.10, 1.0),
    (0.55, 0.20, 0.65, 1.0), (0.10, 0.65, 0.70, 1.0), (0.95, 0.50, 0.10, 1.0), (0.15, 0.15, 0.15, 1.0),
    (0.95, 0.95, 0.95, 1.0), (0.90, 0.45, 0.65, 1.0),
)
# robosuite's bundled textures used by random_texture_frame (file names under models/assets/textures).
VARIATION_TEXTURES: tuple[str, ...] = (
    "dark-wood.png", "red-wood.png", "blue-wood.png", "green-wood.png", "brass-ambra.png", "white-bricks.png",
    "wood-tiles.png", "steel-scratched.png", "gray-woodgrain.png", "pink-plaster.png",
)
SLIDE_RANGE_M = 0.25  # how far a drawer can travel out


@dataclass(frozen=True)
class CabinetSpec:
    """Everything that decides the cabinet's shape and looks. Sizes in metres."""

    width: float = 0.40  # along y
    depth: float = 0.32  # along x
    drawer_height: float = 0.17  # per drawer slot (the Panda hand needs ~0.17 m between handles)
    plinth: float = 0.03  # gap below the bottom drawer, so the hand clears the table
    wall: float = 0.015
    handle_length: float = 0.14
    handle_radius: float = 0.009
    handle_standoff: float = 0.05  # from the drawer front to the bar's axis
    square_handles: bool = False
    frame_rgba: tuple[float, float, float, float] = TRAINING_BODY_RGBA
    drawer_rgba: tuple[float, float, float, float] = TRAINING_BODY_RGBA
    handle_rgba: tuple[float, float, float, float] = TRAINING_HANDLE_RGBA
    frame_texture: str | None = None  # a robosuite texture file name, or None for a flat colour
    condition: str = "open_drawer"

    @property
    def height(self) -> float:
        return self.plinth + 3 * self.drawer_height + 2 * self.wall

    def drawer_centre_z(self, drawer: str) -> float:
        """Height of a drawer slot's centre above the cabinet's base."""
        level = {"bottom": 0, "middle": 1, "top": 2}[drawer]
        return self.plinth + self.wall + (level + 0.5) * self.drawer_height


def spec_for(condition: str, rng: np.random.Generator) -> CabinetSpec:
    """The cabinet of one episode of a test condition; colours and textures are drawn from `rng`."""
    if condition not in CONDITIONS:
        raise ValueError(f"unknown condition {condition!r}; expected one of {CONDITIONS}")
    base = CabinetSpec(condition=condition)
    if condition == "open_drawer":
        return base
    if condition == "random_color_frames":
        return replace(base, frame_rgba=VARIATION_RGBA[rng.integers(len(VARIATION_RGBA))])
    if condition == "random_color_full_body":
        rgba = VARIATION_RGBA[rng.integers(len(VARIATION_RGBA))]
        return replace(base, frame_rgba=rgba, drawer_rgba=rgba, handle_rgba=rgba)
    if condition == "random_texture_frame":
        return replace(base, frame_texture=VARIATION_TEXTURES[rng.integers(len(VARIATION_TEXTURES))],
                       frame_rgba=(1.0, 1.0, 1.0, 1.0))
    if condition == "small_body":
        return replace(base, width=0.28, depth=0.24, drawer_height=0.15, handle_length=0.09, plinth=0.10)
    if condition == "square_handles":
        return replace(base, square_handles=True)
    raise AssertionError(condition)


def _fmt(*values: float) -> str:
    return " ".join(f"{v:.5g}" for v in values)


def _box(name: str, pos, size, material: str, group: int = 0) -> str:
    return f'<geom name="{name}" type="box" pos="{_fmt(*pos)}" size="{_fmt(*size)}" material="{material}" group="{group}"/>'


def cabinet_xml(spec: CabinetSpec, textures_dir: str) -> str:
    """MJCF text of the cabinet in robosuite's object layout (body "object", the three sites)."""
    w, d, t = spec.width, spec.depth, spec.wall
    hw, hd, ht = w / 2, d / 2, spec.height / 2
    frame_mat_attr = 'texture="frame_tex" texrepeat="2 2"' if spec.frame_texture else ""
    assets = []
    if spec.frame_texture:
        assets.append(f'<texture name="frame_tex" type="cube" file="{os.path.join(textures_dir, spec.frame_texture)}"/>')
    assets += [
        f'<material name="frame_mat" rgba="{_fmt(*spec.frame_rgba)}" specular="0.2" shininess="0.1" {frame_mat_attr}/>',
        f'<material name="drawer_mat" rgba="{_fmt(*spec.drawer_rgba)}" specular="0.2" shininess="0.1"/>',
        f'<material name="handle_mat" rgba="{_fmt(*spec.handle_rgba)}" specular="0.5" shininess="0.4"/>',
    ]
    # The carcass: sides, top, bottom, back, dividers. Welded to the world (no joint on the root body).
    frame = [
        _box("side_left", (0, hw - t / 2, ht), (hd, t / 2, ht), "frame_mat"),
        _box("side_right", (0, -hw + t / 2, ht), (hd, t / 2, ht), "frame_mat"),
        _box("top", (0, 0, spec.height - t / 2), (hd, hw, t / 2), "frame_mat"),
        _box("base", (0, 0, spec.plinth / 2), (hd, hw, spec.plinth / 2), "frame_mat"),
        _box("back", (-hd + t / 2, 0, ht), (t / 2, hw, ht), "frame_mat"),
    ]
    for i in (1, 2):
        z = spec.plinth + t + i * spec.drawer_height
        frame.append(_box(f"divider{i}", (0, 0, z), (hd - t, hw - t, 0.002), "frame_mat"))
    drawers = []
    clear = 0.004  # clearance between a drawer and its slot
    for name in DRAWERS:
        zc = spec.drawer_centre_z(name)
        fh = spec.drawer_height / 2 - clear  # half-height of the drawer front
        fw = hw - t - clear  # half-width
        box_depth = d - 2 * t  # tray depth
        hx = hd + spec.handle_standoff
        half_len = spec.handle_length / 2
        r = spec.handle_radius
        post_x = (hd + hx) / 2
        post_half = spec.handle_standoff / 2
        if spec.square_handles:
            bar = f'<geom name="{name}_bar" type="box" pos="{_fmt(hx, 0, 0)}" size="{_fmt(r * 1.2, half_len, r * 1.2)}" material="handle_mat" group="0"/>'
            posts = "".join(
                f'<geom name="{name}_post{k}" type="box" pos="{_fmt(post_x, s * (half_len - r), 0)}" size="{_fmt(post_half, r, r)}" material="handle_mat" group="0"/>'
                for k, s in ((0, 1), (1, -1)))
        else:
            bar = f'<geom name="{name}_bar" type="capsule" fromto="{_fmt(hx, -half_len, 0, hx, half_len, 0)}" size="{_fmt(r)}" material="handle_mat" group="0"/>'
            posts = "".join(
                f'<geom name="{name}_post{k}" type="cylinder" fromto="{_fmt(hd, s * (half_len - r), 0, hx, s * (half_len - r), 0)}" size="{_fmt(r * 0.8)}" material="handle_mat" group="0"/>'
                for k, s in ((0, 1), (1, -1)))
        tray_h = fh * 0.8
        w = TRAY_WALL_HALF_M
        drawers.append(f"""
      <body name="{name}_drawer" pos="0 0 {zc:.5g}">
        <inertial pos="0 0 0" mass="1.0" diaginertia="0.01 0.01 0.01"/>
        <joint name="{name}_slide" type="slide" axis="1 0 0" range="0 {SLIDE_RANGE_M}" limited="true" damping="8" frictionloss="1" armature="0.01"/>
        {_box(f"{name}_front", (hd - t / 2, 0, 0), (t / 2, fw, fh), "drawer_mat")}
        {_box(f"{name}_floor", (hd - t - box_depth / 2, 0, -fh + w), (box_depth / 2, fw - w, w), "drawer_mat")}
        {_box(f"{name}_wall_l", (hd - t - box_depth / 2, fw - w, -fh + tray_h), (box_depth / 2, w, tray_h), "drawer_mat")}
        {_box(f"{name}_wall_r", (hd - t - box_depth / 2, -fw + w, -fh + tray_h), (box_depth / 2, w, tray_h), "drawer_mat")}
        {_box(f"{name}_wall_b", (hd - t - box_depth + w, 0, -fh + tray_h), (w, fw - 2 * w, tray_h), "drawer_mat")}
        {bar}{posts}
        <site name="{name}_handle" pos="{_fmt(hx, 0, 0)}" size="0.005" rgba="1 0 0 0"/>
      </body>""")
    return f"""<mujoco model="cabinet">
  <asset>
    {''.join(assets)}
  </asset>
  <worldbody>
    <body>
      <body name="object">
        {''.join(frame)}
        {''.join(drawers)}
      </body>
      <site name="bottom_site" pos="0 0 0" rgba="0 0 0 0" size="0.005"/>
      <site name="top_site" pos="0 0 {spec.height:.5g}" rgba="0 0 0 0" size="0.005"/>
      <site name="horizontal_radius_site" pos="{hd:.5g} {hw:.5g} 0" rgba="0 0 0 0" size="0.005"/>
    </body>
  </worldbody>
</mujoco>
"""


def write_cabinet_xml(spec: CabinetSpec) -> str:
    """Write the MJCF to a temporary file (robosuite loads objects from files) and return its path."""
    import robosuite

    textures_dir = os.path.join(os.path.dirname(robosuite.__file__), "models", "assets", "textures")
    fd, path = tempfile.mkstemp(prefix="peract3d_cabinet_", suffix=".xml")
    with os.fdopen(fd, "w") as f:
        f.write(cabinet_xml(spec, textures_dir))
    return path
