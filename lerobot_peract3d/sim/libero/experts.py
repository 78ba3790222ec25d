"""Scripted experts for LIBERO-Goal's ten tasks, from privileged state.

Each expert is a waypoint generator `expert(world) -> Iterable[Waypoint]` over a `LiberoWorld`: it reads object
poses, joint states, fixture geoms and BDDL sites, and between waypoints it reads where a grasp left things (the
code after a `yield` runs once that waypoint has been executed). `motion.move_to` joins consecutive stops by
straight lines, so lift and approach waypoints keep those lines clear of the scene, and each stop becomes one of
PerAct's keyframes.

What LIBERO's goals need (libero/envs/object_states, predicates): `Open` a drawer's slide below -0.14 m;
`Turnon` the stove knob's hinge at 0.5 rad or more; `On(a, object)` a's body origin no lower than the object's,
within 3 cm of it in xy, and touching it; `On(a, site)` a's origin in a thin box over the site (10 cm tall) and,
for a fixture's site, touching the fixture; `In(a, site)` a's origin inside the site's box.
"""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
from scipy.spatial.transform import Rotation

from lerobot_peract3d.gripper_symmetry import nearest_mirror
from lerobot_peract3d.sim.demo import Expert
from lerobot_peract3d.sim.motion import GRIPPER_CLOSE, GRIPPER_OPEN, Waypoint

UP = np.array([0.0, 0.0, 1.0])
DOWN = -UP
BOWL, PLATE, CHEESE, BOTTLE = "akita_black_bowl_1", "plate_1", "cream_cheese_1", "wine_bottle_1"
CABINET, STOVE, RACK = "wooden_cabinet_1", "flat_stove_1", "wine_rack_1"
CABINET_TOP_SITE = f"{CABINET}_top_side"
COOK_SITE = f"{STOVE}_cook_region"
STOVE_FRONT_SITE = "main_table_stove_front_region"
RACK_SITE = f"{RACK}_top_region"
TOP_DRAWER_SITE = f"{CABINET}_top_region"
KNOB_BODY, KNOB_JOINT = f"{STOVE}_button", f"{STOVE}_button"
DRAWER_BODY = {"top": f"{CABINET}_cabinet_top", "middle": f"{CABINET}_cabinet_middle"}
DRAWER_JOINT = {"top": f"{CABINET}_top_level", "middle": f"{CABINET}_middle_level"}

# Drawers: the handle is a bar 1.6 cm tall, 1.6 cm in front of the drawer, 7.4 cm below the next one up.
# pre-grasp in front of the handle; at the middle drawer the hand (20 cm tall) is then clear of the plate's rim
HANDLE_STANDOFF_M: dict[str, float | None] = {"top": None, "middle": 0.15}  # None: straight to the handle
HANDLE_PAD_OFFSET_M = 0.004  # grip site this far in front of the bar's centre along the approach
# The middle drawer's grasp presses: its target (the keyframe) lies this far behind the bar's centre along the
# approach, where the bar stops the hand, so a close that lands up to 1.5 cm out still catches the bar
# (benchmarks.keyframe_margin; docs/results/decision_rules/decision_rule_pressed_middle_handle.txt). None: the
# grasp as reached, HANDLE_PAD_OFFSET_M in front (at the top drawer a pressed grasp lost the bowl task 2-3 of 50).
HANDLE_PRESS_DEPTH_M: dict[str, float | None] = {"top": None, "middle": 0.01}
HANDLE_PITCH_DEG = 20.0  # approach pitched down: lifts the hand's lower end over the plate's rim
# LIBERO counts a drawer open past 0.14 m; its slide stops at 0.16 m. The pull starts from the grasp's target, which
# the press puts 1.4 cm nearer the cabinet, and ends past the stop. A pull dragged sideways slips along the bar and
# leaves the drawer short of the stop: the middle drawer's overshoot keeps it past 0.14 m up to ~2.5 cm of drag
# either way, where 0.18 m held to ~2 cm (docs/results/decision_rules/decision_rule_middle_drawer_pull22.txt)
DRAWER_PULL_M = {"top": 0.165, "middle": 0.22}
# Bowl (akita black bowl): its wall spans radius ~3.8-5.6 cm, up to 5.2 cm above the body origin (its bottom).
BOWL_GRASP_RADIUS_M = 0.047
BOWL_GRASP_HEIGHT_M = 0.034  # grip site above the bowl's origin: the pads pinch the wall's faces below its top edge
# (at 0.042 they held the rim's top edge, and 3 of 150 lifts slipped)
BOWL_BOTTOM_M = 0.0016  # lowest collision point above the origin
BOWL_LIFT_M = 0.06
BOWL_RADIUS_M = 0.056
# Bowl into the open top drawer, which overhangs the bowl's place: the rim point grasped (world yaw seen from the
# bowl's centre), the way the bowl leaves the drawer's footprint, and how far it must go to be clear of it
BOWL_DRAWER_GRASP_ANGLE = np.deg2rad(195.0)  # the nearer mirror grasp there keeps the wrist's links off the drawer
BOWL_DRAWER_RETREAT_M = 0.04  # after the pull the fingers back off the handle (along the pull) and up, so the
BOWL_DRAWER_RETREAT_UP_M = 0.02  # straight line to the bowl does not drag the drawer shut
BOWL_DRAWER_DROP_ACROSS_M = 0.035  # the drop point, from the drawer region's centre across the drawer, toward the
# side the bowl comes from (the region's box allows +-10 cm there, the drawer's inside +-4.7 cm for the bowl)
BOWL_ESCAPE_ANGLE = np.deg2rad(135.0)  # toward -x, +y
BOWL_ESCAPE_M = 0.065
BOWL_OVER_WALLS_M = 0.02  # the bowl's bottom this far over the drawer's walls when carried in
DRAWER_DEPTH_M = 0.066  # the top drawer's underside lies this far below its walls' top
DRAWER_HANDLE_TO_INNER_WALL_M = 0.037  # handle bar centre to the inside of the drawer's front wall
BOWL_DRAWER_WALL_GAP_M = 0.012  # the dropped bowl's edge this far inside the drawer's front wall
# Cream cheese box (8.1 x 4.3 x 1.8 cm, origin at its centre)
CHEESE_GRASP_HEIGHT_M = 0.004
CHEESE_HALF_HEIGHT_M = 0.0089
CHEESE_LIFT_M = 0.05  # lifted this far above where it comes to rest on the bowl
# Wine bottle (15.8 cm tall, origin at its bottom): the neck is 1.4 cm wide from 8.8 cm up
BOTTLE_GRASP_HEIGHT_M = 0.133  # grip site on the neck; the hand clears the bottle's top
# The bottle is set down on the rack's top shelf at this angle above level, neck toward the robot, and falls flat
# into the shelf's groove, where LIBERO's region is (the neck the other way puts the wrist facing the robot, which
# the arm reaches only slowly; 65 deg and more, the bottle does not fall along the shelf)
BOTTLE_RACK_TILT_DEG = 50.0
BOTTLE_CARRY_CLEARANCE_M = 0.04  # the carried bottle's bottom this far over the rack's or the cabinet's top
BOTTLE_RACK_DROP_M = 0.035  # its bottom this far over the shelf's region when let go
BOTTLE_RACK_ALONG_M = 0.07  # and this far toward +x of the region's centre: it falls toward -x
# Stove knob: a ridge 2.4 cm wide across a dial; LIBERO counts the stove on at 0.5 rad
KNOB_GRASP_HEIGHT_M = 0.037  # grip site above the knob's body origin (the ridge is 5 cm tall)
KNOB_TURN_RAD = 0.9
KNOB_APPROACH_TILT_DEG = 25.0  # the approach leans toward the robot: the arm is then not folded to its elbow limit
# Plate: a flat centre 6 mm thick, ~8 cm across, and a rim sloping up at 22 deg to 1.6 cm, 14.6 cm across
PLATE_CENTRE_TOP_M = 0.006
PLATE_PRESS_M = 0.016  # the fingertips are sent this far below the centre's top: they press on it
PLATE_DRAG_LEAD_M = 0.025  # the fingers run this far ahead of the plate's centre when dragging it
PLATE_TARGET_OFFSET_M = np.array([0.01, 0.015])  # the plate's goal from the region's centre (the stove is at -x)

# Common clearances and Panda hand geometry
PREGRASP_M = 0.08  # above a top-down grasp
DROP_M = 0.012  # an object is let go this far above where it comes to rest
FINGERTIP_BELOW_SITE_M = 0.009  # the Panda's fingertips reach this far past the grip site


# ---- orientations and poses ----
def rotation_from_axes(closing: np.ndarray, approach: np.ndarray) -> Rotation:
    """Grip-site orientation with its x axis (the fingers' closing direction) and z axis (approach) as given."""
    z = approach / np.linalg.norm(approach)
    x = closing - np.dot(closing, z) * z
    x /= np.linalg.norm(x)
    return Rotation.from_matrix(np.stack([x, np.cross(z, x), z], axis=1))


def top_down(closing_xy: np.ndarray, current: Rotation) -> Rotation:
    """Pointing down, closing along the horizontal `closing_xy`; of the two mirror grasps the one nearer the wrist."""
    closing = np.array([closing_xy[0], closing_xy[1], 0.0])
    return nearest_mirror(rotation_from_axes(closing, DOWN), current)


def yaw_axis(quat_wxyz: np.ndarray, axis: int) -> np.ndarray:
    """A body axis (0 x, 1 y) of an object projected on the table plane, unit length."""
    w, x, y, z = quat_wxyz
    v = Rotation.from_quat([x, y, z, w]).as_matrix()[:, axis]
    v = np.array([v[0], v[1], 0.0])
    return v / np.linalg.norm(v)


def carried_target(world, obj: str, obj_target: np.ndarray) -> np.ndarray:
    """Grip position that puts the held object's origin at `obj_target`, keeping the grip's orientation."""
    grip, _ = world.grip_pose()
    return grip + (obj_target - world.body_pos(obj))


def carried_pose(world, obj: str, obj_target_pos: np.ndarray, obj_target_rot: Rotation
                 ) -> tuple[np.ndarray, Rotation]:
    """Grip pose that puts the held object at the target pose, given how it sits in the fingers now."""
    grip_pos, grip_rot = world.grip_pose()
    w, x, y, z = world.body_quat_wxyz(obj)
    obj_rot = Rotation.from_quat([x, y, z, w])
    obj_pos = world.body_pos(obj)
    grip_in_obj_rot = obj_rot.inv() * grip_rot
    grip_in_obj_pos = obj_rot.inv().apply(grip_pos - obj_pos)
    return obj_target_pos + obj_target_rot.apply(grip_in_obj_pos), obj_target_rot * grip_in_obj_rot


# ---- drawers ----
def drawer_handle(world, drawer: str) -> tuple[np.ndarray, np.ndarray]:
    """(centre of the drawer's handle bar, unit pull direction): the bar is the drawer's box geom farthest out."""
    axis = np.array(world.sim.data.xaxis[world.sim.model.joint_name2id(DRAWER_JOINT[drawer])])
    pull = -axis  # LIBERO's cabinets open toward negative slide positions
    boxes = world.geom_boxes(DRAWER_BODY[drawer])
    centre, _ = max(boxes, key=lambda box: float(np.dot(box[0], pull)))
    return centre, pull


def handle_grasp_rotation(pull: np.ndarray, current: Rotation) -> Rotation:
    """Facing the cabinet along -pull, pitched HANDLE_PITCH_DEG down, fingers closing in the vertical plane across
    the bar: the upper finger hooks over the bar's top and back when pulling. Level, the hand (20 cm along the
    closing axis) would reach down onto the plate's rim; pitched, the upper finger's knuckle rises toward the
    handle above (at the middle drawer it grazes the top drawer's handle at 20 deg, harmlessly: that drawer is
    shut against its stop)."""
    pitch = np.deg2rad(HANDLE_PITCH_DEG)
    out = pull / np.linalg.norm(pull)
    approach = -np.cos(pitch) * out - np.sin(pitch) * UP
    closing = np.cross(np.cross(approach, UP), approach)  # the plane's "up" direction, across the bar
    return nearest_mirror(rotation_from_axes(closing, approach), current)


def open_drawer(world, drawer: str) -> Iterator[Waypoint]:
    """Grasp the drawer's handle from the front, pull it out to its stop, let go."""
    bar, pull = drawer_handle(world, drawer)
    rot = handle_grasp_rotation(pull, world.grip_pose()[1])
    approach = rot.as_matrix()[:, 2]
    depth = HANDLE_PRESS_DEPTH_M[drawer]
    grasp = bar - HANDLE_PAD_OFFSET_M * approach if depth is None else bar + depth * approach
    standoff = HANDLE_STANDOFF_M[drawer]
    if standoff is not None:
        yield Waypoint("pregrasp handle", grasp + standoff * pull, rot, GRIPPER_OPEN)
    yield Waypoint("grasp handle", grasp, rot, GRIPPER_OPEN, then_gripper=GRIPPER_CLOSE, press=depth is not None)
    yield Waypoint("pull", grasp + DRAWER_PULL_M[drawer] * pull, rot, GRIPPER_CLOSE, then_gripper=GRIPPER_OPEN)


# ---- the bowl ----
def bowl_rim_grasp(world, angle: float) -> tuple[np.ndarray, Rotation]:
    """Top-down grip pose pinching the bowl's wall at `angle` (world yaw of the rim point seen from the bowl's
    centre), fingers closing radially; of the two mirror grasps the one nearer the wrist, as the keyframe
    executor picks it (the demo's keyframes then replay as recorded)."""
    centre = world.body_pos(BOWL)
    radial = np.array([np.cos(angle), np.sin(angle)])
    pos = centre + BOWL_GRASP_RADIUS_M * np.array([*radial, 0.0]) + BOWL_GRASP_HEIGHT_M * UP
    return pos, top_down(radial, world.grip_pose()[1])


def pick_bowl(world, angle: float, lift_to_z: float) -> Iterator[Waypoint]:
    """Above the rim, down, pinch, straight up until the grip is at lift_to_z."""
    pos, rot = bowl_rim_grasp(world, angle)
    yield Waypoint("above bowl", pos + PREGRASP_M * UP, rot, GRIPPER_OPEN)
    yield Waypoint("grasp bowl", pos, rot, GRIPPER_OPEN, then_gripper=GRIPPER_CLOSE)
    yield Waypoint("lift bowl", np.array([pos[0], pos[1], lift_to_z]), rot, GRIPPER_CLOSE)


def place_held(world, obj: str, rest_origin: np.ndarray, name: str, carry_z: float | None = None
               ) -> Iterator[Waypoint]:
    """Carry the held object (orientation kept) over its resting place, at `carry_z` for the grip if given, then
    let go DROP_M above where its origin comes to rest."""
    _, rot = world.grip_pose()
    release = carried_target(world, obj, rest_origin + DROP_M * UP)
    if carry_z is not None:
        yield Waypoint(f"over {name}", np.array([release[0], release[1], carry_z]), rot, GRIPPER_CLOSE)
    yield Waypoint(f"release on {name}", release, rot, GRIPPER_CLOSE, then_gripper=GRIPPER_OPEN)


def bowl_on(world, target_xy: np.ndarray, surface_z: float, name: str) -> Iterator[Waypoint]:
    """Pick the bowl by the rim's side toward the robot (the hand is then clear of the plate, the stove and the
    cabinet when the bowl is set down), lift it BOWL_LIFT_M over the higher of its place and its goal, and set it
    down centred on target_xy, its bottom on a surface at surface_z: the last line descends toward the goal."""
    bowl_z = world.body_pos(BOWL)[2]
    rest = np.array([target_xy[0], target_xy[1], surface_z - BOWL_BOTTOM_M])
    yield from pick_bowl(world, np.pi, max(rest[2], bowl_z) + BOWL_GRASP_HEIGHT_M + BOWL_LIFT_M)
    yield from place_held(world, BOWL, rest, name)


def surface_top(world, name: str) -> float:
    """Highest point of the colliding geoms of an object or fixture (by its BDDL name) or of a body's subtree."""
    m, d = world.sim.model._model, world.sim.data._data
    env = world.robosuite_env
    root = env.obj_body_id[name] if name in env.obj_body_id else world.sim.model.body_name2id(name)
    top = -np.inf
    for g in range(m.ngeom):
        b = m.geom_bodyid[g]
        while b not in (0, root):
            b = m.body_parentid[b]
        if b == root and (m.geom_contype[g] or m.geom_conaffinity[g]):
            rot = d.geom_xmat[g].reshape(3, 3)
            lo, half = m.geom_aabb[g][:3], m.geom_aabb[g][3:]
            corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]) * half + lo
            top = max(top, float((corners @ rot.T + d.geom_xpos[g])[:, 2].max()))
    return top


# ---- the ten tasks ----
def open_the_middle_drawer(world) -> Iterator[Waypoint]:
    """LIBERO counts the drawer open once its slide is past 0.14 m."""
    yield from open_drawer(world, "middle")


def put_the_bowl_on_the_stove(world) -> Iterator[Waypoint]:
    """Bowl centred on the cook region (LIBERO: over the region's box and touching the stove)."""
    cook = world.site_pos(COOK_SITE)
    yield from bowl_on(world, cook[:2], surface_top(world, f"{STOVE}_burner"), "stove")


def put_the_bowl_on_the_plate(world) -> Iterator[Waypoint]:
    """Bowl centred on the plate (LIBERO: its origin within 3 cm of the plate's in xy, touching it)."""
    plate = world.body_pos(PLATE)
    yield from bowl_on(world, plate[:2], surface_top(world, PLATE), "plate")


def put_the_bowl_on_top_of_the_cabinet(world) -> Iterator[Waypoint]:
    """Bowl centred on the cabinet's top (LIBERO: over the top-side site's box and touching the cabinet)."""
    top = world.site_pos(CABINET_TOP_SITE)
    yield from bowl_on(world, top[:2], surface_top(world, CABINET), "cabinet")


def put_the_cream_cheese_in_the_bowl(world) -> Iterator[Waypoint]:
    """Pinch the cheese box across its short side and drop it centred on the bowl: it is longer than the bowl is
    wide inside, so it comes to rest across the rim (LIBERO's `On` needs contact and 3 cm in xy)."""
    cheese = world.body_pos(CHEESE)
    across = yaw_axis(world.body_quat_wxyz(CHEESE), 1)  # the box's short side
    rot = top_down(across, world.grip_pose()[1])
    grasp = cheese + CHEESE_GRASP_HEIGHT_M * UP
    yield Waypoint("above cheese", grasp + PREGRASP_M * UP, rot, GRIPPER_OPEN)
    yield Waypoint("grasp cheese", grasp, rot, GRIPPER_OPEN, then_gripper=GRIPPER_CLOSE)
    bowl = world.body_pos(BOWL)
    rim = surface_top(world, BOWL)
    rest = np.array([bowl[0], bowl[1], rim + CHEESE_HALF_HEIGHT_M])
    yield Waypoint("lift cheese", grasp + (rest[2] - cheese[2] + CHEESE_LIFT_M) * UP, rot, GRIPPER_CLOSE)
    yield from place_held(world, CHEESE, rest, "bowl")


def put_the_wine_bottle_on_top_of_the_cabinet(world) -> Iterator[Waypoint]:
    """Take the bottle by its neck, lift it over the cabinet and stand it on the cabinet's top."""
    bottle = world.body_pos(BOTTLE)
    rot = top_down(np.array([1.0, 0.0]), world.grip_pose()[1])  # the hand (20 cm) along x, clear of the rack
    grasp = bottle + BOTTLE_GRASP_HEIGHT_M * UP
    yield Waypoint("above bottle", grasp + PREGRASP_M * UP, rot, GRIPPER_OPEN)
    yield Waypoint("grasp bottle", grasp, rot, GRIPPER_OPEN, then_gripper=GRIPPER_CLOSE)
    top = world.site_pos(CABINET_TOP_SITE)
    top_z = surface_top(world, CABINET)
    carry = top_z + BOTTLE_CARRY_CLEARANCE_M + BOTTLE_GRASP_HEIGHT_M
    yield Waypoint("lift bottle", np.array([grasp[0], grasp[1], carry]), rot, GRIPPER_CLOSE)
    yield from place_held(world, BOTTLE, np.array([top[0], top[1], top_z]), "cabinet", carry_z=carry)


def put_the_wine_bottle_on_the_rack(world) -> Iterator[Waypoint]:
    """Take the bottle by its neck, lift it over the rack and set it down tilted on the top shelf: LIBERO's region
    there is a strip along the shelf's groove, which a bottle lying along the shelf fills."""
    bottle = world.body_pos(BOTTLE)
    rot = top_down(np.array([1.0, 0.0]), world.grip_pose()[1])
    grasp = bottle + BOTTLE_GRASP_HEIGHT_M * UP
    yield Waypoint("above bottle", grasp + PREGRASP_M * UP, rot, GRIPPER_OPEN)
    yield Waypoint("grasp bottle", grasp, rot, GRIPPER_OPEN, then_gripper=GRIPPER_CLOSE)
    rack_top = surface_top(world, RACK)
    yield Waypoint("lift bottle", np.array([grasp[0], grasp[1], rack_top + BOTTLE_CARRY_CLEARANCE_M + BOTTLE_GRASP_HEIGHT_M]),
                   rot, GRIPPER_CLOSE)
    site = world.site_pos(RACK_SITE)
    normal = world.site_mat(RACK_SITE)[:, 2]  # the region's "up", tilted with the shelf
    bottom = site + BOTTLE_RACK_DROP_M * normal + np.array([BOTTLE_RACK_ALONG_M, 0.0, 0.0])
    tilt = Rotation.from_rotvec(-np.deg2rad(90.0 - BOTTLE_RACK_TILT_DEG) * np.array([0.0, 1.0, 0.0]))
    w, x, y, z = world.body_quat_wxyz(BOTTLE)
    pos, rot = carried_pose(world, BOTTLE, bottom, tilt * Rotation.from_quat([x, y, z, w]))
    yield Waypoint("over rack", pos + 0.06 * UP, rot, GRIPPER_CLOSE)
    yield Waypoint("release on rack", pos, rot, GRIPPER_CLOSE, then_gripper=GRIPPER_OPEN)


def push_the_plate_to_the_front_of_the_stove(world) -> Iterator[Waypoint]:
    """Drag the plate straight into the stove-front region by its middle: the closed fingers press down into its
    flat centre and push the inside of its rim; the cream cheese, in the way, is pushed along ahead of it.

    The plate is a dish, a flat centre and a thin rim sloping up at 22 deg to 1.6 cm, and weighs 11 g. Fingers
    pushing the slope from inside ride up it unless they press down, so the drag's target lies PLATE_PRESS_M
    below where they touch: both waypoints press, so their keyframes are the poses as sent, which carry that force
    (the poses the arm stops at do not, and replayed they ride over the rim). Pushing the rim from outside puts
    the 20 cm wide hand into the drawer handles behind the plate or the bowl beside it, and fingertips high enough
    to clear them ride over the rim; pinching the rim does not hold (the slope is too shallow for a level
    squeeze); a detour around the cheese is out of the arm's reach at table height. The hand's long axis lies
    along the drag, clear of the bowl."""
    plate = world.body_pos(PLATE)
    site = world.site_pos(STOVE_FRONT_SITE)
    target = site[:2] + PLATE_TARGET_OFFSET_M
    u = (target - plate[:2]) / np.linalg.norm(target - plate[:2])
    rot = top_down(u, world.grip_pose()[1])
    z = plate[2] + PLATE_CENTRE_TOP_M + FINGERTIP_BELOW_SITE_M - PLATE_PRESS_M
    yield Waypoint("above plate", np.array([plate[0], plate[1], z + PREGRASP_M]), rot, GRIPPER_OPEN,
                   then_gripper=GRIPPER_CLOSE)
    yield Waypoint("into plate", np.array([plate[0], plate[1], z]), rot, GRIPPER_CLOSE, press=True)
    yield Waypoint("drag plate", np.array([*(target + PLATE_DRAG_LEAD_M * u), z]), rot, GRIPPER_CLOSE, press=True)


def knob_ridge_axis(world) -> np.ndarray:
    """Horizontal unit vector along the stove knob's grip ridge: the long axis of the knob's largest box."""
    m, d = world.sim.model._model, world.sim.data._data
    bid = world.sim.model.body_name2id(KNOB_BODY)
    boxes = [g for g in np.flatnonzero(m.geom_bodyid == bid) if m.geom_type[g] == 6 and m.geom_contype[g]]
    ridge = max(boxes, key=lambda g: float(np.prod(m.geom_size[g])))
    rot = d.geom_xmat[ridge].reshape(3, 3)
    horizontal = [i for i in range(3) if abs(rot[2, i]) < 0.5]  # the box's axes that lie in the table plane
    axis = rot[:, max(horizontal, key=lambda i: m.geom_size[ridge][i])]
    axis = np.array([axis[0], axis[1], 0.0])
    return axis / np.linalg.norm(axis)


def turn_on_the_stove(world) -> Iterator[Waypoint]:
    """Pinch the knob's ridge and turn it about its hinge. The approach leans KNOB_APPROACH_TILT_DEG toward the
    robot: straight down, the arm folds against its elbow limit this close to its base and swings its wrist."""
    axis = np.array(world.sim.data.xanchor[world.sim.model.joint_name2id(KNOB_JOINT)])
    ridge = knob_ridge_axis(world)
    across = np.array([-ridge[1], ridge[0], 0.0])
    tilt = np.deg2rad(KNOB_APPROACH_TILT_DEG)
    toward_robot = -np.array([1.0, 0.0, 0.0])
    approach = np.cos(tilt) * DOWN + np.sin(tilt) * toward_robot
    rot = nearest_mirror(rotation_from_axes(across, approach), world.grip_pose()[1])
    grasp = np.array([axis[0], axis[1], world.body_pos(KNOB_BODY)[2] + KNOB_GRASP_HEIGHT_M])
    yield Waypoint("above knob", grasp - PREGRASP_M * approach, rot, GRIPPER_OPEN)
    yield Waypoint("grasp knob", grasp, rot, GRIPPER_OPEN, then_gripper=GRIPPER_CLOSE)
    turned = Rotation.from_rotvec(KNOB_TURN_RAD * UP) * rot
    yield Waypoint("turn knob", grasp, turned, GRIPPER_CLOSE, then_gripper=GRIPPER_OPEN)


def open_the_top_drawer_and_put_the_bowl_inside(world) -> Iterator[Waypoint]:
    """Open the top drawer, back off the handle, take the bowl, which the open drawer now overhangs, out from
    under it while rising, carry it over the drawer and drop it in.

    LIBERO's open top drawer reaches over the bowl's place, 10 cm above its rim, and the wrist's links sit 5-15
    cm above the fingers: the grasp is on the rim's west side, where the nearer mirror grasp (the one the
    keyframe executor takes) turns those links away from the drawer; it comes straight from the backed-off hand
    (no pre-grasp: the demo stays near 250 control steps). The lift climbs slowly enough that the bowl has left
    the drawer's footprint before its top reaches the drawer's underside. The drawer's opening is read again
    before the drop (a brush of the hand can push it back a little), and the bowl is dropped from just over the
    walls into the part of the drawer that is out from under the cabinet's top."""
    yield from open_drawer(world, "top")
    grip, grip_rot = world.grip_pose()
    _, pull = drawer_handle(world, "top")
    yield Waypoint("back off handle", grip + BOWL_DRAWER_RETREAT_M * pull + BOWL_DRAWER_RETREAT_UP_M * UP, grip_rot,
                   GRIPPER_OPEN)
    pos, rot = bowl_rim_grasp(world, BOWL_DRAWER_GRASP_ANGLE)
    yield Waypoint("grasp bowl", pos, rot, GRIPPER_OPEN, then_gripper=GRIPPER_CLOSE)
    walls_top = surface_top(world, DRAWER_BODY["top"])
    bowl = world.body_pos(BOWL)
    over_z = walls_top + BOWL_OVER_WALLS_M - BOWL_BOTTOM_M  # bowl origin with its bottom clear of the walls
    escape = np.array([np.cos(BOWL_ESCAPE_ANGLE), np.sin(BOWL_ESCAPE_ANGLE), 0.0])
    # the bowl's disk leaves the drawer's footprint after BOWL_ESCAPE_M along `escape` while rising less than
    # the gap under the drawer: stretch the climbing line so that holds
    gap = (walls_top - DRAWER_DEPTH_M) - surface_top(world, BOWL) - 0.005
    run = BOWL_ESCAPE_M * (over_z - bowl[2]) / gap
    out = bowl + run * escape
    yield Waypoint("lift bowl out", carried_target(world, BOWL, np.array([out[0], out[1], over_z])), rot,
                   GRIPPER_CLOSE)
    region = world.site_pos(TOP_DRAWER_SITE)
    _, pull = drawer_handle(world, "top")
    # the drawer's open part: its front wall's inside back to the cabinet's front (the top plate above the rest)
    front_inner = np.dot(drawer_handle(world, "top")[0], pull) - DRAWER_HANDLE_TO_INNER_WALL_M
    centre = region.copy()
    along = np.dot(centre, pull)
    centre += (front_inner - BOWL_RADIUS_M - BOWL_DRAWER_WALL_GAP_M - along) * pull
    centre += BOWL_DRAWER_DROP_ACROSS_M * np.cross(UP, pull)
    yield Waypoint("over drawer", carried_target(world, BOWL, np.array([centre[0], centre[1], over_z])), rot,
                   GRIPPER_CLOSE, then_gripper=GRIPPER_OPEN)


EXPERTS: dict[str, Expert] = {  # LIBERO-Goal's task name -> its expert
    "open_the_middle_drawer_of_the_cabinet": open_the_middle_drawer,
    "put_the_bowl_on_the_stove": put_the_bowl_on_the_stove,
    "put_the_wine_bottle_on_top_of_the_cabinet": put_the_wine_bottle_on_top_of_the_cabinet,
    "open_the_top_drawer_and_put_the_bowl_inside": open_the_top_drawer_and_put_the_bowl_inside,
    "put_the_bowl_on_top_of_the_cabinet": put_the_bowl_on_top_of_the_cabinet,
    "push_the_plate_to_the_front_of_the_stove": push_the_plate_to_the_front_of_the_stove,
    "put_the_cream_cheese_in_the_bowl": put_the_cream_cheese_in_the_bowl,
    "turn_on_the_stove": turn_on_the_stove,
    "put_the_bowl_on_the_plate": put_the_bowl_on_the_plate,
    "put_the_wine_bottle_on_the_rack": put_the_wine_bottle_on_the_rack,
}
