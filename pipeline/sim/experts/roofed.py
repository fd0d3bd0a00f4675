"""Goal regions under a board (a shelf's layers): found from the scene, entered from the side.

``roofed_region`` says whether a region has a board over it and which side is open;
``insert_from_side`` is the pick-and-place expert's transport for such a region (the expert is
passed in: ``SidePlacer`` lists what it uses).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Iterator, Protocol

import numpy as np

from pipeline.sim.experts.geometry import rotz
from pipeline.sim.experts.goals import TargetInfo
from pipeline.sim.experts.primitives import GRIPPER_CLOSE, GRIPPER_OPEN, ExpertContext, Pose, hold, move_to, retreat, set_gripper
from pipeline.sim.experts.scene import body_pos, collision_geoms, geom_corners, robot_base, site_pos, site_rot, surface_height


@dataclass
class RoofedRegion:
    """A goal region under a structure's board (a shelf's layer): it is entered from its open side."""

    centre: np.ndarray  #: region centre (3,)
    half: np.ndarray  #: world half extents (3,)
    out: np.ndarray  #: unit horizontal direction out of the open side (3,)
    floor: float  #: height of the surface inside
    roof: float  #: height of the board above


class SidePlacer(Protocol):
    """What ``insert_from_side`` uses of the pick-and-place expert holding the object."""

    env: object
    ctx: ExpertContext
    obj: str
    rest_height: float | None
    lowered: bool

    def obj_bounds(self) -> tuple[np.ndarray, np.ndarray]: ...

    def obj_corners(self) -> np.ndarray: ...

    def clear_height(self, start_xy: np.ndarray, goal_xy: np.ndarray, margin: float) -> float: ...


def roofed_region(env, t: TargetInfo, exclude_geoms: set[int]) -> RoofedRegion | None:
    """Region ``t`` as a ``RoofedRegion`` when a board of the structure it belongs to lies over it
    (its underside above the region's centre and at most 5 cm above its top, covering half its
    footprint) and one of its four sides has no
    wall; the open side facing the robot most is used.  None otherwise (or for a target that is
    not a region).  ``exclude_geoms`` (the held object) are ignored when finding the floor."""
    if t.kind != "site" or t.half_size is None or t.body is None:
        return None
    centre = site_pos(env, t.name)
    half = np.abs(site_rot(env, t.name) @ t.half_size)
    per_geom = geom_corners(env, collision_geoms(env, t.body))
    g_lo, g_hi = per_geom.min(axis=1), per_geom.max(axis=1)
    r_lo, r_hi = centre - half, centre + half

    def overlap(axis: int) -> np.ndarray:
        """Each piece's overlap with the region along one world axis."""
        return np.clip(np.minimum(g_hi[:, axis], r_hi[axis]) - np.maximum(g_lo[:, axis], r_lo[axis]), 0, None)

    cover = overlap(0) * overlap(1)
    area = float(4 * half[0] * half[1])
    roofs = (cover > 0.5 * area) & (g_lo[:, 2] > centre[2]) & (g_lo[:, 2] < r_hi[2] + 0.05)
    if not roofs.any():
        return None
    roof = float(g_lo[roofs, 2].min())
    floor = surface_height(env, centre[:2], roof - 0.005, exclude_geoms)
    if floor is None:
        return None
    base = robot_base(env)
    best: tuple[float, np.ndarray] | None = None
    for axis in range(2):
        for sign in (-1.0, 1.0):
            out = np.zeros(3)
            out[axis] = sign
            other = 1 - axis
            face = centre[axis] + sign * half[axis]
            # a wall: a piece just beyond the face, across most of it, between floor and roof
            beyond_lo = np.minimum(g_lo[:, axis] * sign, g_hi[:, axis] * sign)
            beyond_hi = np.maximum(g_lo[:, axis] * sign, g_hi[:, axis] * sign)
            near_face = (beyond_hi > face * sign - 0.01) & (beyond_lo < face * sign + 0.04)
            across = overlap(other)
            tall = (g_hi[:, 2] > floor + 0.02) & (g_lo[:, 2] < roof - 0.02)
            if (near_face & (across > half[other]) & tall).any():
                continue
            towards_robot = float(out[:2] @ (base[:2] - centre[:2]))
            if best is None or towards_robot > best[0]:
                best = (towards_robot, out)
    if best is None:
        return None
    return RoofedRegion(centre, half, best[1], float(floor), roof)


def insert_from_side(expert: "SidePlacer", region: RoofedRegion) -> Iterator[np.ndarray]:
    """Carry the held object in front of the region's open side, turned so that its body leads
    and low enough to pass under the board, slide it in until its origin is inside (its far end
    1 cm short of the back), set it down, release and withdraw the way it came.  Nothing happens
    when it does not fit under the board standing as it was (``expert.rest_height``)."""
    ctx = expert.ctx
    out = region.out
    st = ctx.state()
    origin = body_pos(expert.env, expert.obj)
    # turn the hand so that the object's origin lies ahead of it (into the region)
    lead = origin[:2] - st.ee_pos[:2]
    turn = 0.0
    if float(np.linalg.norm(lead)) > 0.02:
        turn = math.remainder(math.atan2(-out[1], -out[0]) - math.atan2(lead[1], lead[0]), 2 * math.pi)
    rot = rotz(turn) @ st.ee_rot
    lo, hi = expert.obj_bounds()
    # its height as it stood before the grasp (held by one end it droops and looks taller)
    height = expert.rest_height if expert.rest_height is not None else float(hi[2] - lo[2])
    if region.floor + 0.01 + height > region.roof - 0.005:
        return  # it does not fit under the board standing as it is
    offset_z = float(st.ee_pos[2] - lo[2])  # grip site above the object's bottom (now)

    def rotated_offsets() -> tuple[np.ndarray, float]:
        """(hand - origin) in xy once turned, and how far the object reaches ahead of its origin."""
        o = body_pos(expert.env, expert.obj)[:2]
        rel_hand = ctx.state().ee_pos[:2] - o
        c, s_ = math.cos(turn), math.sin(turn)
        r2 = np.array([[c, -s_], [s_, c]])
        corners = expert.obj_corners().reshape(-1, 3)[:, :2] - ctx.state().ee_pos[:2]
        ahead = float(((r2 @ corners.T).T @ -out[:2]).max() - (r2 @ -rel_hand) @ -out[:2])
        return r2 @ rel_hand, ahead

    hand_rel, ahead = rotated_offsets()
    # origin target: the region centre, moved toward the open side so the far end stays inside
    far_face = float(region.centre[:2] @ -out[:2] + region.half[:2] @ np.abs(out[:2]))
    depth = min(float(region.centre[:2] @ -out[:2]), far_face - ahead - 0.01)
    target_origin = region.centre[:2] + (-out[:2]) * (depth - float(region.centre[:2] @ -out[:2]))
    open_face = float(region.centre[:2] @ out[:2] + region.half[:2] @ np.abs(out[:2]))
    entry_origin = target_origin + out[:2] * (open_face - float(target_origin @ out[:2]) + ahead + 0.04)
    # the object's bottom clears the corridor by 5 cm (at most 1.35 m, as the top-down carry)
    carry = min(max(expert.clear_height(st.ee_pos[:2], entry_origin + hand_rel, 0.1), region.floor + 0.012) + 0.05, 1.35) + offset_z

    def at(xy: np.ndarray, z: float) -> Pose:
        return Pose(np.array([xy[0], xy[1], z]), rot)

    def bottom_at(xy: np.ndarray, bottom: float):
        # closed loop on the object's lowest point: held by one end (a pan by its handle) it
        # droops more the further it is carried
        def pose() -> Pose:
            now = ctx.state().ee_pos[2] - expert.obj_bounds()[0][2]
            return at(xy, bottom + now)

        return pose

    slide_bottom = region.floor + 0.015
    yield from move_to(ctx, Pose(np.array([st.ee_pos[0], st.ee_pos[1], carry]), st.ee_rot), GRIPPER_CLOSE, tol=0.02, max_steps=40)
    yield from move_to(ctx, at(entry_origin + hand_rel, carry), GRIPPER_CLOSE, tol=0.015, rot_tol=0.08, max_steps=90)
    yield from move_to(ctx, bottom_at(entry_origin + hand_rel, slide_bottom), GRIPPER_CLOSE, tol=0.01, rot_tol=0.08, max_steps=60, max_speed=0.6)
    yield from move_to(ctx, bottom_at(target_origin + hand_rel, slide_bottom), GRIPPER_CLOSE, tol=0.01, rot_tol=0.08, max_steps=90, max_speed=0.4)
    yield from move_to(ctx, bottom_at(target_origin + hand_rel, region.floor + 0.004), GRIPPER_CLOSE, tol=0.006, max_steps=20, max_speed=0.3)
    expert.lowered = True
    yield from hold(ctx, 2)
    st = ctx.state()
    yield from set_gripper(ctx, close=False, n=4, target=Pose(st.ee_pos.copy(), st.ee_rot), settle=12)
    back = Pose(np.array([*(st.ee_pos[:2] + out[:2] * (ahead + 0.06)), st.ee_pos[2] + 0.01]), st.ee_rot)
    yield from move_to(ctx, back, GRIPPER_OPEN, tol=0.01, max_steps=40, max_speed=0.4)
    yield from retreat(ctx, dz=0.08, max_steps=20)
