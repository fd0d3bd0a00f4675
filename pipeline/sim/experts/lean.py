"""Leaning a thin object on a low wall of its ``In`` region (a book in a caddy's compartment).

LIBERO's ``In`` test reads the object's body origin as a point and lowers the region's bottom by
1 cm.  Where the region's accepted box starts above the origin of the object standing on the
floor (a book's origin lies just under its bottom face), tilting it across its thickness raises
that origin.  Between a low wall and a tall one, an object that leans on the low wall's top edge,
its toe on the floor and its heel against the tall wall, is wedged at one angle (``wedge_angle``).
``lean_plan`` finds that pose when the object standing would not be inside and leaning it would;
``lean_place`` carries the object there tilted with the hand, brings it against the low wall
and lets go.  Measurements: docs/experts.md ("A book leaned on the low wall").
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Iterator, Protocol

import numpy as np

from pipeline.sim.experts.geometry import rotation_about_axis, rotz, thinnest_direction
from pipeline.sim.experts.goals import TargetInfo
from pipeline.sim.experts.primitives import GRIPPER_CLOSE, ExpertContext, Pose, hold, move_to, set_gripper
from pipeline.sim.experts.scene import body_pos, collision_geoms, geom_corners, in_contact, site_pos, surface_height

#: How far (m) LIBERO's ``In`` test lowers a region's bottom (``SiteObject.in_box``).
IN_BOX_LOWERING = 0.01
#: Margin (m) inside the accepted box that the leaning origin must keep.
ORIGIN_MARGIN = 0.001
#: The widest tilt (rad) ``wedge_angle`` considers, and its bisection's iterations.
MAX_WEDGE_ANGLE, WEDGE_BISECTIONS = math.radians(60.0), 60
#: A wall counts when its face is this close (m) to the region's face, and it spans this much of
#: the region's other side.
WALL_GAP, WALL_SPAN = 0.015, 0.5
#: The low wall's top must be this far (m) above the floor and below the object's top.
LEDGE_ABOVE_FLOOR, LEDGE_BELOW_TOP = 0.03, 0.02
#: Where the object is let go: its toe this far (m) above the floor and toward the low wall from
#: the wedged pose's, and its tilt this much (rad) shallower, so that it falls onto the low wall's
#: edge (steeper, its face would be inside that wall).
RELEASE_ABOVE, RELEASE_TOWARD, RELEASE_SHALLOWER = 0.004, 0.004, math.radians(3.0)
#: From there the hand moves toward the low wall in steps this long (m), at most this many, until the
#: object touches it: let go a millimetre or two short of the edge, a book rights itself on its toe.
SEEK_STEP, SEEK_STEPS = 0.002, 6


@dataclass(frozen=True)
class LeanPlan:
    direction: np.ndarray  #: (3,) horizontal unit vector from the tall wall toward the low one
    angle: float  #: the wedged tilt (rad) from upright, its top toward ``direction``
    toe: np.ndarray  #: (3,) where the object's bottom edge on the low wall's side rests, wedged
    low_wall: int  #: the collision geom id of the low wall the object leans on


class Leaner(Protocol):
    """What ``lean_plan`` and ``lean_place`` use of the pick-and-place expert holding the object."""

    env: object
    ctx: ExpertContext
    obj: str
    target: TargetInfo | None
    rest_height: float | None
    _obj_geom_set: set[int]

    def obj_corners(self) -> np.ndarray: ...

    def obj_bounds(self) -> tuple[np.ndarray, np.ndarray]: ...

    def _narrow_region_half(self) -> np.ndarray | None: ...

    def clear_height(self, start_xy: np.ndarray, goal_xy: np.ndarray, margin: float) -> float: ...


def wedge_angle(gap: float, ledge: float, thickness: float) -> float | None:
    """The tilt (rad) at which a box ``thickness`` thick, its toe on the floor and its heel against
    a wall, leans on the top edge of a wall ``ledge`` high standing ``gap`` from it:
    ``gap = ledge * tan(a) + thickness * cos(a)``.  None when no tilt below ``MAX_WEDGE_ANGLE`` fits."""
    f = lambda a: ledge * math.tan(a) + thickness * math.cos(a) - gap  # noqa: E731
    lo, hi = 0.0, MAX_WEDGE_ANGLE
    if f(lo) >= 0 or f(hi) <= 0:
        return None
    for _ in range(WEDGE_BISECTIONS):
        mid = (lo + hi) / 2
        lo, hi = (mid, hi) if f(mid) < 0 else (lo, mid)
    return (lo + hi) / 2


def lean_plan(expert: Leaner) -> LeanPlan | None:
    """The wedged leaning pose of the held object in its ``In`` region (see the module), or None:
    not an ``In`` region, the object standing on its floor would be inside, no low wall with a
    tall one across the region along the object's thinnest direction, the lean would not rest
    on the low wall (the centre of mass short of the toe) or would not bring the origin inside."""
    half = expert._narrow_region_half()
    if half is None or expert.target is None or expert.target.body is None:
        return None
    centre = site_pos(expert.env, expert.target.name)
    bottom, top = float(centre[2] - half[2] - IN_BOX_LOWERING), float(centre[2] + half[2])
    lo, hi = expert.obj_bounds()
    height = expert.rest_height if expert.rest_height is not None else float(hi[2] - lo[2])
    below = float(body_pos(expert.env, expert.obj)[2] - lo[2])  # the origin above its bottom (< 0 for a book)
    floor = surface_height(expert.env, centre[:2], top, expert._obj_geom_set)
    if floor is None or floor + below > bottom + ORIGIN_MARGIN:
        return None  # standing on the floor it would be inside (or nothing to stand on)
    corners = expert.obj_corners()
    _, _, thickness = thinnest_direction(corners, 90)
    axis = int(np.argmin(half[:2]))  # its thinnest direction is turned onto the region's narrow axis
    other = 1 - axis
    geoms = collision_geoms(expert.env, expert.target.body)
    pieces = geom_corners(expert.env, geoms)
    p_lo, p_hi = pieces.min(axis=1), pieces.max(axis=1)
    span = np.clip(np.minimum(p_hi[:, other], centre[other] + half[other]) - np.maximum(p_lo[:, other], centre[other] - half[other]), 0, None)
    walls: dict[float, tuple[float, float, int]] = {}  # side -> (face coordinate, top, geom id)
    for side in (-1.0, 1.0):
        face = float(centre[axis] + side * half[axis])
        near = side * p_lo[:, axis] if side > 0 else -p_hi[:, axis]  # the pieces' faces toward the region
        beyond = (near > side * face - WALL_GAP) & (near < side * face + WALL_GAP)
        standing = beyond & (span > WALL_SPAN * 2 * half[other]) & (p_hi[:, 2] > floor + LEDGE_ABOVE_FLOOR)
        if standing.any():
            k = int(np.flatnonzero(standing)[np.argmin(near[standing])])
            walls[side] = (float(p_lo[k, axis] if side > 0 else p_hi[k, axis]), float(p_hi[k, 2]), int(geoms[k]))
    if len(walls) < 2:
        return None
    low_side = min(walls, key=lambda sd: walls[sd][1])
    ledge = walls[low_side][1] - floor
    if not LEDGE_ABOVE_FLOOR < ledge < height - LEDGE_BELOW_TOP:
        return None
    gap = abs(walls[low_side][0] - walls[-low_side][0])
    angle = wedge_angle(gap, ledge, thickness)
    if angle is None or math.tan(angle) <= thickness / height:
        return None  # it would fall back upright
    origin_z = floor + thickness / 2 * math.sin(angle) + below * math.cos(angle)
    if not bottom + ORIGIN_MARGIN < origin_z < top - ORIGIN_MARGIN:
        return None
    direction = np.zeros(3)
    direction[axis] = low_side
    toe = np.array(centre, dtype=np.float64)
    toe[axis] = walls[low_side][0] - low_side * ledge * math.tan(angle)
    toe[2] = floor
    return LeanPlan(direction, angle, toe, walls[low_side][2])


def lean_place(expert: Leaner, plan: LeanPlan) -> Iterator[np.ndarray]:
    """Turn the held object's thinnest direction onto the plan's, carry it above the region, tilt
    it (the hand pitches with it) and lower it until its toe is just above the wedged pose's, a
    little shallower; move it toward the low wall until it touches it (``SEEK_STEPS`` at most);
    then open and rise."""
    ctx = expert.ctx
    d = plan.direction
    st = ctx.state()
    corners = expert.obj_corners()
    a, _, thickness = thinnest_direction(corners, 90)
    turn = math.remainder(math.atan2(d[1], d[0]) - a, math.pi)
    rot_turned = rotz(turn) @ st.ee_rot
    lo, hi = expert.obj_bounds()
    mid = (lo + hi) / 2
    # the object's toe edge (its bottom edge on the low wall's side, once turned) relative to the hand
    hand_to_toe_now = np.array([mid[0], mid[1], lo[2]]) - st.ee_pos
    hand_to_toe = rotz(turn) @ hand_to_toe_now + d * thickness / 2
    tilt = rotation_about_axis(np.cross([0.0, 0.0, 1.0], d), plan.angle - RELEASE_SHALLOWER)
    toe = plan.toe + d * RELEASE_TOWARD + np.array([0.0, 0.0, RELEASE_ABOVE])
    grip = toe + tilt @ (-hand_to_toe)
    rot = tilt @ rot_turned
    carry = max(expert.clear_height(st.ee_pos[:2], grip[:2], 0.1) + 0.05 + float(st.ee_pos[2] - lo[2]), float(st.ee_pos[2]))
    yield from move_to(ctx, Pose(np.array([st.ee_pos[0], st.ee_pos[1], carry]), st.ee_rot), GRIPPER_CLOSE, tol=0.02, max_steps=40)
    yield from move_to(ctx, Pose(np.array([grip[0], grip[1], carry]), rot_turned), GRIPPER_CLOSE, tol=0.01, rot_tol=0.05, max_steps=90)
    # tilted above the walls, then straight down: tilting inside, its bottom swings into the tall
    # wall and the object turns in the pinch
    yield from move_to(ctx, Pose(np.array([grip[0], grip[1], carry]), rot), GRIPPER_CLOSE, tol=0.008, rot_tol=0.03, max_steps=60, max_speed=0.4)
    yield from move_to(ctx, Pose(grip + np.array([0.0, 0.0, 0.03]), rot), GRIPPER_CLOSE, tol=0.006, rot_tol=0.03, max_steps=60, max_speed=0.4)
    yield from move_to(ctx, Pose(grip, rot), GRIPPER_CLOSE, tol=0.003, rot_tol=0.03, max_steps=60, max_speed=0.2)
    yield from hold(ctx, 3, Pose(grip, rot))
    # let go a millimetre or two short of the low wall's edge, the object lands on its toe and
    # rights itself
    for _ in range(SEEK_STEPS):
        if in_contact(expert.env, expert._obj_geom_set, {plan.low_wall}):
            break
        grip = grip + d * SEEK_STEP
        yield from move_to(ctx, Pose(grip, rot), GRIPPER_CLOSE, tol=0.002, rot_tol=0.03, max_steps=5, max_speed=0.2)
    yield from set_gripper(ctx, close=False, n=4, target=Pose(grip, rot), settle=10)
    st = ctx.state()
    yield from move_to(ctx, Pose(st.ee_pos + np.array([0.0, 0.0, 0.08]), st.ee_rot), tol=0.015, max_steps=25)
