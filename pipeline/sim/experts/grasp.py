"""Grasp planning for the pick-and-place expert: where and at which yaw the hand grasps an object.

``plan_grasp`` picks a top-down grasp from the object's collision-geom corners and the scene:
at the centre for solid objects, on the rim for hollow ones (bowls, mugs: the fingers straddle
the wall), on the thinnest part for objects too wide for the hand (a pan's handle).  The yaw is
the candidate with the least overlap between the hand (two fingers; the palm ~3 cm above the grip
point spanning ~+-10 cm along the finger axis) and the neighbouring objects and fixtures
(``candidate_cost``), plus preferences (a comfortable reach for rims, a small turn, away from
grasps that failed).  ``track_grasp`` moves a plan with the object as it settles or is nudged.
Every function reads the sim and changes nothing.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from pipeline.sim.experts.geometry import (
    MAX_GRIPPER_WIDTH,
    PALM_HALF_U,
    PALM_HALF_V,
    PALM_Z_HI,
    PALM_Z_LO,
    aabb,
    box_overlap,
    nearest_equivalent_yaw,
    width_along,
    yaw_of_finger_axis,
)
from pipeline.sim.experts.scene import body_pos, obstacle_corners, robot_base, surface_height

#: Finger geometry relative to the grip site (measured on LIBERO's Panda): fingertips ~1 cm below
#: it; the palm box is ``geometry.PALM_*``.
FINGER_HALF = 0.012
FINGER_Z_LO = -0.013
#: Rim grasps prefer a grip point at this horizontal distance (m) from the robot's base: the
#: arm reaches down steeply there (near the base it cannot, far away it runs out of reach).
COMFORT_REACH = 0.6
REACH_COST = 3.0
#: Largest object width the open fingers close around comfortably.
GRASPABLE_WIDTH = 0.068
#: Added to the cost of a grasp the open hand cannot close around.
INFEASIBLE_COST = 1e3
#: Height (m) above the grip point from which the hand descends vertically to a grasp (the
#: pick-and-place expert hovers 5-7 cm above it).
APPROACH_HOVER = 0.07
#: Height (m) above the grip point that the palm sweeps while a grasped object is lifted to be
#: carried (``grasp_overlap``: does a fixture about to move get in the way of the whole grasp).
LIFT_SWEEP = 0.25


@dataclass
class GraspPlan:
    pos: np.ndarray  #: grip-site target (3,)
    yaw: float
    rim: bool  #: grasped on a rim (the fingers straddle the wall)
    centre: np.ndarray  #: object centre (3,), for release
    phi: float = 0.0  #: rim grasps: direction from the centre to the grasped wall
    radius: float = 0.0  #: rim grasps: wall radius
    depth: float = 0.0  #: solid grasps: grip point below the object's top
    cost: float = 0.0  #: planning cost (collision overlap * 1e5 + preferences)
    about_origin: bool = False  #: rim planned around the body origin (a handle skews the bounds)
    #: placed on the object to the millimetre (near an end, ``roofed``): no waypoint jitter, and
    #: ``insert_from_side`` slides it in high and sets it down before opening
    steady: bool = False


def rim_top(corners: np.ndarray, centre: np.ndarray, phi: float, radius: float) -> float:
    """Height of a hollow object's wall top in direction ``phi`` (it may be tilted)."""
    pc = corners.mean(axis=1)
    rel = pc[:, :2] - centre[:2]
    ang = np.arctan2(rel[:, 1], rel[:, 0])
    dang = np.abs((ang - phi + np.pi) % (2 * np.pi) - np.pi)
    near = (dang < 0.45) & (np.linalg.norm(rel, axis=1) > 0.5 * radius)
    tops = corners[..., 2].max(axis=1)
    return float(tops[near].max()) if near.any() else float(tops.max())


def _scene_obstacles(env, obj: str, extra: np.ndarray | None) -> np.ndarray:
    """Corners of every obstacle of the hand grasping ``obj``, plus ``extra`` ones (G, 8, 3)."""
    obstacles = obstacle_corners(env, exclude=[obj])
    if extra is None or not len(extra):
        return obstacles
    return np.concatenate([obstacles, extra]) if len(obstacles) else np.asarray(extra)


def candidate_cost(obstacles, grip: np.ndarray, u: np.ndarray, opening: float, sweep: float = APPROACH_HOVER) -> float:
    """Overlap volume with the obstacles of the hand (fingers and palm) at a grasp and on its way
    down to it: the hand descends vertically from ``sweep`` above the grip point, so the
    palm sweeps that much higher than where it ends (an open drawer's handle above an object
    blocks the descent, not the final pose)."""
    cost = 0.0
    for side in (-1.0, 1.0):
        tip = grip + side * u * (opening / 2 + FINGER_HALF)
        cost += box_overlap(obstacles, tip, u, FINGER_HALF, FINGER_HALF * 1.5, grip[2] + FINGER_Z_LO, grip[2] + PALM_Z_LO)
    cost += box_overlap(obstacles, grip, u, PALM_HALF_U, PALM_HALF_V, grip[2] + PALM_Z_LO, grip[2] + sweep + PALM_Z_HI)
    return cost


def _near(angle: float, others: Sequence[float], period: float, tol: float) -> int:
    """How many of ``others`` lie within ``tol`` rad of ``angle``, angles taken modulo ``period``."""
    return sum(1 for b in others if abs(math.remainder(angle - b, period)) < tol)


def plan_grasp(
    env,
    obj: str,
    corners: np.ndarray,
    cur: float,
    failed: Sequence[float],
    extra_obstacles: np.ndarray | None = None,
    sweep: float = APPROACH_HOVER,
    blocked: Sequence[float] = (),
) -> GraspPlan:
    """The grasp of object ``obj`` (collision-geom ``corners``, hand yaw now ``cur``) with the least
    hand overlap with its neighbours, avoiding the yaws / rim directions of ``failed`` grasps:
    on the rim of a hollow object, on the thin part of one too wide for the hand, else solid
    (top-down at the centre).  Rim and solid grasps near a ``blocked`` direction (a fixture held
    the hand up there; within 0.5 rad of a rim direction, 0.3 rad of a yaw) are ruled out unless
    nothing else is left; a handle grasp does not look at either list.  ``extra_obstacles`` (G, 8, 3) are added to the scene's
    (where a fixture is about to move, ``grasp_overlap``)."""
    lo, hi = aabb(corners)
    centre = (lo + hi) / 2
    height = hi[2] - lo[2]
    obstacles = _scene_obstacles(env, obj, extra_obstacles)
    surface = surface_height(env, centre[:2], hi[2] + 0.05, set())
    hollow = (
        surface is not None
        and height > 0.025
        and hi[2] - surface > 0.55 * height
        and min(hi[0] - lo[0], hi[1] - lo[1]) > 0.05
    )
    best: tuple[float, GraspPlan] | None = None
    wide = max(hi[0] - lo[0], hi[1] - lo[1]) > 0.16
    if hollow and wide:
        # too wide for a bowl-like rim grasp (a pan): take its handle if the hand fits there
        plan = thin_part_grasp(env, obj, corners, obstacles, cur, sweep)
        if plan is not None and plan.cost < 1.0:
            return plan
    if hollow:
        # rim: pieces whose top is near the top of the body; wall radius from their centres
        tops = corners[..., 2].max(axis=1)
        if wide:  # centre on the body's origin (a handle skews the bounding box)
            origin = body_pos(env, obj)
            centre = np.array([origin[0], origin[1], centre[2]])
            near = np.linalg.norm(corners.mean(axis=1)[:, :2] - centre[:2], axis=1) < 0.13
            rim_pieces = corners[near & (tops > tops[near].max() - 0.015)]
        else:
            rim_pieces = corners[tops > hi[2] - 0.015]
        piece_centres = rim_pieces.mean(axis=1)
        radii = np.linalg.norm(piece_centres[:, :2] - centre[:2], axis=1)
        radius = float(np.median(radii)) if len(radii) else 0.5 * min(hi[0] - lo[0], hi[1] - lo[1]) - 0.01
        # the object's own parts outside the wall (a mug's handle) are obstacles for the fingers
        all_centres = corners.mean(axis=1)
        outside = np.linalg.norm(all_centres[:, :2] - centre[:2], axis=1) > radius + 0.015
        rim_obstacles = np.concatenate([obstacles, corners[outside]]) if outside.any() else obstacles
        base = robot_base(env)
        for k in range(16):
            phi = 2 * math.pi * k / 16
            d = np.array([math.cos(phi), math.sin(phi), 0.0])
            z = rim_top(corners, centre, phi, radius) - 0.012
            grip = np.array([centre[0], centre[1], z]) + d * radius
            cost = candidate_cost(rim_obstacles, grip, d, 0.05, sweep) * 1e5
            # prefer a grip point at a comfortable reach from the robot's base (the side
            # facing the robot for most objects, the far side for one close to the base,
            # where the hand cannot come down steeply) and a small turn from now
            cost += REACH_COST * abs(float(np.linalg.norm(grip[:2] - base[:2])) - COMFORT_REACH)
            yaw = nearest_equivalent_yaw(yaw_of_finger_axis(d), cur)
            cost += 0.05 * abs(yaw - cur)
            cost += _near(phi, failed, 2 * math.pi, 0.5) + INFEASIBLE_COST * _near(phi, blocked, 2 * math.pi, 0.5)
            if best is None or cost < best[0]:
                best = (cost, GraspPlan(grip, yaw, True, centre, phi=phi, radius=radius, about_origin=wide))
        assert best is not None
        return best[1]
    depth = float(np.clip(0.5 * height, 0.008, 0.03))
    grip_centre = np.array([centre[0], centre[1], hi[2] - depth])
    for k in range(18):
        yaw = math.pi * k / 18 - math.pi / 2
        u = np.array([-math.sin(yaw), math.cos(yaw), 0.0])
        width = width_along(corners, u)
        cost = candidate_cost(obstacles, grip_centre, u, min(MAX_GRIPPER_WIDTH, width + 0.02), sweep) * 1e5
        cost += max(0.0, width - GRASPABLE_WIDTH) * 100 + 0.5 * width
        if width > MAX_GRIPPER_WIDTH - 0.004:
            cost += INFEASIBLE_COST  # wider than the open hand: never better than one that fits
        yaw_c = nearest_equivalent_yaw(yaw, cur)
        cost += 0.02 * abs(yaw_c - cur)
        cost += _near(yaw, failed, math.pi, 0.3) + INFEASIBLE_COST * _near(yaw, blocked, math.pi, 0.3)
        if best is None or cost < best[0]:
            best = (cost, GraspPlan(grip_centre, yaw_c, False, centre, depth=depth))
    assert best is not None
    plan = best[1]
    u = np.array([-math.sin(plan.yaw), math.cos(plan.yaw), 0.0])
    if width_along(corners, u) > GRASPABLE_WIDTH:
        plan = thin_part_grasp(env, obj, corners, obstacles, cur, sweep) or plan
    return plan


def pinched_extent(corners: np.ndarray, grip: np.ndarray, u: np.ndarray) -> tuple[float, float, np.ndarray]:
    """What closing fingers at ``grip`` (finger axis ``u``) would close on: the object's pieces in
    the slab the fingers sweep (+-1.5 finger half widths across ``u``, from the fingertips up to
    the palm, between the open fingers), and their extent along ``u`` (min, max, relative to
    ``grip``).  Returns ``(lo, hi, mask)``; ``lo > hi`` when no piece lies in the slab."""
    v = np.array([-u[1], u[0]])
    rel = corners[..., :2] - grip[:2]
    cu, cv, cz = rel @ u[:2], rel @ v, corners[..., 2]
    half_u, half_v = MAX_GRIPPER_WIDTH / 2, FINGER_HALF * 1.5
    mask = (
        (cu.max(1) > -half_u) & (cu.min(1) < half_u)
        & (cv.max(1) > -half_v) & (cv.min(1) < half_v)
        & (cz.max(1) > grip[2] + FINGER_Z_LO) & (cz.min(1) < grip[2] + PALM_Z_LO)
    )
    if not mask.any():
        return 1.0, -1.0, mask
    return float(cu[mask].min()), float(cu[mask].max()), mask


def thin_part_grasp(
    env, obj: str, corners: np.ndarray, obstacles: np.ndarray, cur: float, sweep: float = APPROACH_HOVER
) -> GraspPlan | None:
    """For objects wider than the hand: grasp a thin part that sticks out of the bulk (a pan's
    handle, a moka pot's), a little toward the bulk from the piece's middle.

    A handle is often several collision pieces in a row, and a wall of a box-built body is a thin
    piece too; what decides is what the fingers would close on at the grip point: the object's
    pieces in the slab between the fingers (``pinched_extent``) must be narrower than the hand,
    the grip point is centred on them, and the object's other pieces count as obstacles for the
    fingers and the palm (a finger must not land on the pot's body)."""
    lo, hi = aabb(corners)
    centre = (lo + hi) / 2
    origin = body_pos(env, obj)
    best = None
    for piece in corners:
        plo, phi_ = aabb(piece)
        pc = (plo + phi_) / 2
        for k in range(12):
            yaw = math.pi * k / 12 - math.pi / 2
            u = np.array([-math.sin(yaw), math.cos(yaw), 0.0])
            width = width_along(piece, u)
            length = width_along(piece, np.array([-u[1], u[0], 0.0]))
            if width > GRASPABLE_WIDTH - 0.015 or length < 0.025:
                continue
            along = np.array([-u[1], u[0], 0.0])
            if (origin - pc)[:2] @ along[:2] < 0:
                along = -along
            xy = pc[:2] + along[:2] * 0.2 * length
            grip = np.array([xy[0], xy[1], phi_[2] - float(np.clip(0.5 * (phi_[2] - plo[2]), 0.008, 0.02))])
            p_lo, p_hi, pinched = pinched_extent(corners, grip, u)
            if p_hi - p_lo > GRASPABLE_WIDTH - 0.015:
                continue  # the fingers would close on more than this piece (a wall of the body)
            grip = grip + u * 0.5 * (p_lo + p_hi)
            opening = p_hi - p_lo + 0.03
            hand_obstacles = np.concatenate([obstacles, corners[~pinched]]) if (~pinched).any() else obstacles
            overlap = candidate_cost(hand_obstacles, grip, u, opening, sweep) * 1e5
            # prefer long pieces far from the bulk (handles), then a small turn
            cost = overlap - 1.0 * float(np.linalg.norm(pc[:2] - origin[:2])) - 0.5 * length
            yaw_c = nearest_equivalent_yaw(yaw, cur)
            cost += 0.02 * abs(yaw_c - cur)
            if best is None or cost < best[0]:
                best = (cost, GraspPlan(grip, yaw_c, False, centre, cost=overlap))
    return None if best is None else best[1]


def grasp_overlap(env, obj: str, corners: np.ndarray, cur: float, extra_obstacles: np.ndarray | None = None) -> float:
    """The hand's overlap (``candidate_cost`` x 1e5) with the scene, plus ``extra_obstacles``, at
    the best grasp of ``obj`` planned with them, over the whole column the hand sweeps coming down
    and lifting the object (``LIFT_SWEEP``): how much those obstacles would get in the way."""
    plan = plan_grasp(env, obj, corners, cur, (), extra_obstacles, LIFT_SWEEP)
    obstacles = _scene_obstacles(env, obj, extra_obstacles)
    u = np.array([-math.sin(plan.yaw), math.cos(plan.yaw), 0.0])
    opening = min(MAX_GRIPPER_WIDTH, width_along(corners, u) + 0.02) if not plan.rim else 0.05
    return candidate_cost(obstacles, plan.pos, u, opening, LIFT_SWEEP) * 1e5


def track_grasp(env, obj: str, plan: GraspPlan, corners: np.ndarray) -> GraspPlan:
    """``plan`` moved with the object (it may settle, tilt or be nudged while the hand
    approaches): same yaw and grasp side, grip point recomputed from the current geometry."""
    lo, hi = aabb(corners)
    centre = (lo + hi) / 2
    if plan.rim:
        if plan.about_origin:  # wide object: keep tracking the body origin
            origin = body_pos(env, obj)
            centre = np.array([origin[0], origin[1], centre[2]])
        d = np.array([math.cos(plan.phi), math.sin(plan.phi), 0.0])
        z = rim_top(corners, centre, plan.phi, plan.radius) - 0.012
        pos = np.array([centre[0], centre[1], z]) + d * plan.radius
    else:
        shift = centre - plan.centre
        pos = plan.pos + shift
        if plan.depth > 0:
            pos[2] = hi[2] - plan.depth
    return GraspPlan(pos, plan.yaw, plan.rim, centre, plan.phi, plan.radius, plan.depth, plan.cost, plan.about_origin, plan.steady)


#: Horizontal shifts (m) tried, nearest first, to bring a held object out from under an overhang.
ESCAPE_DISTANCES = (0.02, 0.04, 0.06, 0.08, 0.10, 0.12)
#: Overlap volume (m^3) below which a box counts as clear of the obstacles.
CLEAR_VOLUME = 1e-7


@dataclass(frozen=True)
class HeldBy:
    """The hand holding an object, for ``overhead_escape``: its grip point (3,), its finger axis
    (horizontal unit vector) and the height the grip point rises to."""

    grip: np.ndarray
    u: np.ndarray
    grip_z_top: float


def overhead_escape(
    overhead: np.ndarray, obstacles: np.ndarray, lo: np.ndarray, hi: np.ndarray, z_top: float, margin: float = 0.01,
    hand: HeldBy | None = None,
) -> np.ndarray | None:
    """The shortest horizontal shift (3,) that brings a held object (bounds ``lo``, ``hi``) out
    from under ``overhead`` (G, 8, 3: the pieces of a fixture that can overhang it; those whose
    bottom is above the object's top count), so it can rise to ``z_top``: the column above its
    footprint (grown by ``margin``) is clear of them, and the object, slid there at its height
    with ``margin`` around it for the fingers, touches none of ``obstacles`` on the way.  Zeros
    when nothing overhangs it; None when no shift of ``ESCAPE_DISTANCES`` in eight directions
    clears it (an opened drawer over a bowl: lifted straight up, the bowl hits its bottom).

    With ``hand``, the column above the palm box (``geometry.PALM_*``) on its way up to
    ``hand.grip_z_top`` must be clear too: the palm spans 21 cm along the finger axis, far past
    a small object's footprint (libero_90 5: the palm rose under an opened drawer's handle, and
    the carry then pushed the drawer half shut)."""
    overhead = np.asarray(overhead).reshape(-1, 8, 3)
    obstacles = np.asarray(obstacles).reshape(-1, 8, 3)
    above = overhead[overhead[..., 2].min(axis=1) > hi[2] + 0.002]
    centre = (np.asarray(lo) + np.asarray(hi)) / 2
    half = (np.asarray(hi) - np.asarray(lo))[:2] / 2 + margin
    x = np.array([1.0, 0.0, 0.0])

    palm_lo = None if hand is None else float(hand.grip[2]) + PALM_Z_LO
    over_palm = overhead[:0] if hand is None else overhead[overhead[..., 2].min(axis=1) > palm_lo + 0.002]

    def column(shift: np.ndarray) -> float:
        volume = box_overlap(above, centre + shift, x, half[0], half[1], hi[2], z_top)
        if hand is not None:
            volume += box_overlap(over_palm, hand.grip + shift, hand.u, PALM_HALF_U, PALM_HALF_V, palm_lo,
                                  hand.grip_z_top + PALM_Z_HI)
        return volume

    def slide(shift: np.ndarray) -> float:
        n = max(1, int(np.ceil(float(np.linalg.norm(shift)) / 0.02)))
        return sum(box_overlap(obstacles, centre + shift * (k / n), x, half[0], half[1], lo[2] + 0.003, hi[2]) for k in range(1, n + 1))

    if column(np.zeros(3)) < CLEAR_VOLUME:
        return np.zeros(3)
    for d in ESCAPE_DISTANCES:
        for k in range(8):
            shift = d * np.array([math.cos(math.pi * k / 4), math.sin(math.pi * k / 4), 0.0])
            if column(shift) < CLEAR_VOLUME and slide(shift) < CLEAR_VOLUME:
                return shift
    return None
