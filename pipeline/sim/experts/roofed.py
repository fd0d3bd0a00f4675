"""Goal regions under a board (a shelf's layers): found from the scene, entered from the side.

``roofed_region`` says whether a region has a board over it and which side is open;
``insert_from_side`` is the pick-and-place expert's transport for such a region (the expert is
passed in: ``SidePlacer`` lists what it uses), and ``grip_for_side_insertion`` moves a top-down
grasp so that the hand can stay in front of the board while the object goes under it.
``lay_down_for_side_insertion`` first lays down a standing object that fits the layer only on
its edge (toppled by a push) or lying flat (pushed over, then pushed in along the floor).

The hand must never pass under the board: a board is thin, so a palm carried above it may
overhang it, but the fingers, which reach down to the object, stay in front of its edge
(``hand_reach``).  A standing object taller than the hand's reach into the layer (a book on a
shelf: the grip is above its top) is therefore grasped near its end that will face the open
side, low enough under its top for the palm to pass over the board.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, Generator, Iterator, Protocol

import numpy as np

from pipeline.sim.experts.geometry import (MAX_GRIPPER_WIDTH, PALM_HALF_U, PALM_HALF_V, PALM_Z_HI, aabb, box_overlap, finger_axis,
                                           nearest_equivalent_yaw, rotz, thinnest_direction, width_along, yaw_of_finger_axis)
from pipeline.sim.experts.goals import GoalPredicate, TargetInfo
from pipeline.sim.experts.grasp import GRASPABLE_WIDTH, GraspPlan, pinched_extent
from pipeline.sim.experts.primitives import GRIPPER_CLOSE, GRIPPER_OPEN, ExpertContext, Pose, hold, move_to, retreat, set_gripper
from pipeline.sim.experts.scene import (body_pos, collision_geoms, geom_corners, obstacle_corners, robot_base, site_pos,
                                        site_rot, surface_height)
from pipeline.sim.experts.push import PushExpert
from pipeline.sim.experts.tip import TipPlan, tip_over


@dataclass
class RoofedRegion:
    """A goal region under a structure's board (a shelf's layer): it is entered from its open side."""

    centre: np.ndarray  #: region centre (3,)
    half: np.ndarray  #: world half extents (3,)
    out: np.ndarray  #: unit horizontal direction out of the open side (3,)
    floor: float  #: height of the surface inside
    roof: float  #: height of the board above (its underside)
    roof_top: float = math.inf  #: height of that board's top face
    #: how far along the insertion direction (-``out``) the board's edge nearest the open side is
    roof_edge: float = math.inf


#: Hand geometry for passing a board (the Panda's collision geoms in the grip site's frame): the
#: palm's underside above the grip site, the fingers' half width across the finger axis, and
#: their reach along it beyond the object they close on.
PALM_UNDERSIDE, FINGER_HALF_V, FINGER_BEYOND = 0.026, 0.011, 0.03
#: Clearance (m) kept between the hand and the board.
BOARD_CLEARANCE = 0.004
#: Least room (m) between the floor and the board beyond a standing object's height for it to be
#: slid in; the gap kept below it while it slides (at most), and above it (at least: the higher
#: it is held, the higher the palm passes over the board).
MIN_SLIDE_SLACK, SLIDE_GAP, TOP_GAP = 0.008, 0.015, 0.004
#: Room (m) kept around where a toppled object will lie; where the hand pushes it (fraction of its
#: height) and how much it rises while it pushes (``tip.TipPlan``).
TOPPLE_ROOM, TOPPLE_AT, TOPPLE_RISE = 0.01, 0.9, 0.03
#: Shifts (m) tried to make room for an object to be laid flat and pushed, and the room the
#: pushing hand needs beyond its far end.
FLAT_SHIFTS, PUSH_ROOM = (0.02, 0.04, 0.06, 0.08, 0.10, 0.12), 0.03
#: How close (m) to the region's floor an object must lie to be pushed in along it.
FLOOR_TOLERANCE = 0.01
#: How far (m) inside the region's open face a released origin must be.
ORIGIN_INSIDE = 0.007
#: An origin further than this (m) from the centre along the length is at one end (a book's is
#: at its bottom face: lying on its edge, at one end): the grasp goes to the other end.
ORIGIN_OFF_CENTRE = 0.01
#: Shallowest and deepest grip (m) below an object's top, what is kept between a finger and its
#: end, and the grip's height error allowed for (the fingers close a little lower than planned).
MIN_GRIP_DEPTH, MAX_GRIP_DEPTH, END_MARGIN, GRIP_ERROR = 0.008, 0.03, 0.003, 0.002


class SidePlacer(Protocol):
    """What ``insert_from_side``, ``grip_for_side_insertion`` and ``lay_down_for_side_insertion``
    use of the pick-and-place expert."""

    env: object
    ctx: ExpertContext
    obj: str
    rest_height: float | None
    lowered: bool
    plan: GraspPlan | None
    pred: GoalPredicate
    goal_check: Callable[[], bool]
    max_steps: int
    n_steps: int
    _obj_geom_set: set[int]

    def grasp(self) -> Generator[np.ndarray, None, bool]: ...

    def plan_grasp(self) -> GraspPlan: ...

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
    board = int(np.flatnonzero(roofs)[np.argmin(g_lo[roofs, 2])])
    roof = float(g_lo[board, 2])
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
    out = best[1]
    edge = float((per_geom[board][:, :2] @ -out[:2]).min())
    return RoofedRegion(centre, half, out, float(floor), roof, float(g_hi[board, 2]), edge)


def slide_bottom(region: RoofedRegion, height: float, high: bool = False) -> float | None:
    """Height of the object's bottom while it slides under the board (None: a standing object of
    that ``height`` does not fit under it): ``SLIDE_GAP`` above the floor at most, or, ``high``
    (held near its top, the palm passing over the board), as near the board as ``TOP_GAP``."""
    slack = region.roof - region.floor - height
    if slack < MIN_SLIDE_SLACK:
        return None
    return region.floor + (slack - TOP_GAP if high else min(SLIDE_GAP, slack - TOP_GAP))


def topple_plan(env, obj: str, corners: np.ndarray, region: RoofedRegion) -> TipPlan | None:
    """How to lay a standing object down before it goes under ``region``'s board: onto its long
    edge when it fits under the board that way but not standing (a book on its spine: the length
    of its footprint becomes its height), pushed along its length toward the side where less
    stands in the way of its fall; else flat, pushed across its thinnest direction out of the
    region's open side, when it fits only lying flat (a bottom layer: a book's origin, at its
    bottom face, then stays on the region's side and leads the push in).  None when it fits
    standing, is not standing, or fits no way."""
    lo, hi = aabb(corners)
    height = float(hi[2] - lo[2])
    # its length lies across its thinnest direction (the widest is a diagonal of the footprint)
    _, thin, thickness = thinnest_direction(corners, 180)
    along = np.array([-thin[1], thin[0], 0.0])
    length = width_along(corners, along)
    if height <= length or slide_bottom(region, height) is not None:
        return None
    if slide_bottom(region, length, high=True) is not None:
        obstacles = obstacle_corners(env, exclude=[obj])
        mid = (lo + hi) / 2
        best: tuple[float, np.ndarray] | None = None
        for d in (along, -along):
            # it pivots on its far bottom edge and comes to lie beyond it, as long as it stood tall
            fallen = mid + d * (length + height) / 2
            blocked = box_overlap(obstacles, fallen, d, height / 2 + TOPPLE_ROOM, thickness / 2 + TOPPLE_ROOM,
                                  float(lo[2]) + 0.005, float(lo[2]) + length)
            if best is None or blocked < best[0]:
                best = (blocked, d)
        # its centre of mass passes over the pivot once the pushed point has moved about its length
        return TipPlan(best[1], height, push=length + TOPPLE_ROOM, at=TOPPLE_AT, rise=TOPPLE_RISE, reach=length / 2)
    if slide_bottom(region, thickness) is not None:
        d = thin if float(thin[:2] @ region.out[:2]) >= 0 else -thin
        # a short push across its thickness: the hand keeps its height (rising, it would pass over the top)
        return TipPlan(d, height, push=thickness + TOPPLE_ROOM, reach=thickness / 2, across=True)
    return None


def room_to_lie_flat(env, obj: str, corners: np.ndarray, plan: TipPlan) -> float | None:
    """How far (m) to move the standing object back from ``plan.direction`` first so that, laid
    flat along it, it and the hand that then pushes it from its far end are clear of everything
    else (0: there is room already; None: no shift in ``FLAT_SHIFTS`` makes room)."""
    obstacles = obstacle_corners(env, exclude=[obj])
    lo, hi = aabb(corners)
    mid, d = (lo + hi) / 2, plan.direction
    across = width_along(corners, np.array([-d[1], d[0], 0.0])) / 2
    for shift in (0.0, *FLAT_SHIFTS):
        at = mid - d * shift
        # lying, it reaches a height beyond the near face; the hand needs room past its far end
        lying = at + d * (plan.reach + (plan.height + PUSH_ROOM) / 2)
        standing = box_overlap(obstacles, at, d, plan.reach, across, float(lo[2]) + 0.005, float(hi[2])) if shift else 0.0
        flat = box_overlap(obstacles, lying, d, (plan.height + PUSH_ROOM) / 2, across + TOPPLE_ROOM,
                           float(lo[2]) + 0.005, float(lo[2]) + 2 * plan.reach + 0.05)
        if standing + flat <= 0.0:
            return shift
    return None


def set_down_shifted(expert: "SidePlacer", offset: np.ndarray) -> Iterator[np.ndarray]:
    """Carry the just-grasped object by ``offset`` (xy) and set it down there, 3 mm above the
    surface under it, upright; then open and rise."""
    ctx = expert.ctx
    st = ctx.state()
    yield from move_to(ctx, Pose(st.ee_pos + offset, st.ee_rot), GRIPPER_CLOSE, tol=0.006, max_steps=40, max_speed=0.4)
    lo, hi = expert.obj_bounds()
    support = surface_height(expert.env, (lo[:2] + hi[:2]) / 2, float(lo[2]), expert._obj_geom_set)
    if support is not None:
        st = ctx.state()
        down = Pose(st.ee_pos - np.array([0.0, 0.0, max(0.0, float(lo[2]) - support - 0.003)]), st.ee_rot)
        yield from move_to(ctx, down, GRIPPER_CLOSE, tol=0.004, max_steps=30, max_speed=0.3)
    yield from set_gripper(ctx, close=False, n=4, settle=8)
    yield from retreat(ctx, dz=0.08, max_steps=20)


def lay_down_for_side_insertion(expert: "SidePlacer", region: RoofedRegion) -> Generator[np.ndarray, None, bool]:
    """Lay the object down when it goes under the board only lying (``topple_plan``); then, if as
    it lies now it fits under the board, lies on the floor the region has and no top-down grasp
    fits it (a book lying flat, wider than the open hand), push it in along that floor
    (``push.PushExpert``, up to the expert's step budget).  Returns whether it pushed."""
    plan = topple_plan(expert.env, expert.obj, expert.obj_corners(), region)
    if plan is not None and plan.across:
        # laid flat (pushed across its thickness), it must then be pushed from its far end: make room first
        shift = room_to_lie_flat(expert.env, expert.obj, expert.obj_corners(), plan)
        if shift and (yield from expert.grasp()):  # (no shift makes room: laid down where it is)
            yield from set_down_shifted(expert, -plan.direction * shift)
            plan = topple_plan(expert.env, expert.obj, expert.obj_corners(), region)
    if plan is not None:
        yield from tip_over(expert, plan)
    lo, hi = expert.obj_bounds()
    if slide_bottom(region, float(hi[2] - lo[2])) is None or abs(float(lo[2]) - region.floor) > FLOOR_TOLERANCE:
        return False
    grasp = expert.plan_grasp()
    pinched_lo, pinched_hi, _ = pinched_extent(expert.obj_corners(), grasp.pos, np.array([-math.sin(grasp.yaw), math.cos(grasp.yaw), 0.0]))
    if pinched_lo <= pinched_hi and pinched_hi - pinched_lo < MAX_GRIPPER_WIDTH - 0.004:
        return False  # the hand closes around it as it lies (a pan by its handle): carried in, not pushed
    pusher = PushExpert(expert.env, expert.pred, expert.ctx, goal_check=expert.goal_check,
                        max_steps=max(1, expert.max_steps - expert.n_steps))
    while not pusher.finished:
        yield pusher.act()
    return True


def hand_reach(region: RoofedRegion, u: np.ndarray, opening: float, grip_z: float) -> float:
    """Deepest position along the insertion direction (-``out``) of the grip site, at height
    ``grip_z`` with the finger axis ``u`` opened to ``opening``, at which the hand stays in front of
    the board: the fingers when the palm passes over it, else the palm."""
    din = -region.out[:2]
    cu = abs(float(np.asarray(u)[:2] @ din))
    cv = math.sqrt(max(0.0, 1.0 - cu * cu))
    if grip_z + PALM_Z_HI < region.roof - BOARD_CLEARANCE:
        return math.inf  # the whole hand fits under the board
    if grip_z + PALM_UNDERSIDE >= region.roof_top + BOARD_CLEARANCE:
        extent = cu * (opening / 2 + FINGER_BEYOND) + cv * FINGER_HALF_V
    else:
        extent = cu * PALM_HALF_U + cv * PALM_HALF_V
    return region.roof_edge - extent - BOARD_CLEARANCE


def needed_depth(region: RoofedRegion) -> float:
    """Least position of a released origin along the insertion direction (inside the open face)."""
    din = -region.out[:2]
    return float(region.centre[:2] @ din - region.half[:2] @ np.abs(din)) + ORIGIN_INSIDE


def grip_for_side_insertion(region: RoofedRegion, plan: GraspPlan, corners: np.ndarray, origin: np.ndarray) -> GraspPlan:
    """The grasp of an object (bounding-box ``corners``, body ``origin``) to be slid under
    ``region``'s board: ``plan`` (the planner's) when, held that way, it gets far enough in with
    the hand in front of the board (``hand_reach``); else a top-down grasp across its thinnest
    direction near one end of its length, shallow enough under its top for the palm to pass over
    the board.  Turned with its length pointing in, the origin then leads: the end away from an
    origin that sits at one end (a book's bottom face, the book lying on its edge), else the end
    needing the smaller turn (the planner may take a book on its edge for a hollow object and
    plan a rim grasp).  ``plan`` is kept when nothing reaches: an object that does not fit under
    the board, one too thick for the hand (a pan, a mug) or too short."""
    lo, hi = aabb(corners)
    height = float(hi[2] - lo[2])
    bottom = slide_bottom(region, height)
    if bottom is None:
        return plan
    din = -region.out[:2]
    needed = needed_depth(region)
    u = np.array([-math.sin(plan.yaw), math.cos(plan.yaw), 0.0])
    if hand_reach(region, u, width_along(corners, u), bottom + float(plan.pos[2] - lo[2])) + float((origin[:2] - plan.pos[:2]) @ din) >= needed:
        return plan
    _, thin, thickness = thinnest_direction(corners, 180)
    if thickness > GRASPABLE_WIDTH:
        return plan
    v = np.array([-thin[1], thin[0], 0.0])  # its length
    high = slide_bottom(region, height, high=True)
    depth = min(MAX_GRIP_DEPTH, high + height + PALM_UNDERSIDE - region.roof_top - BOARD_CLEARANCE - GRIP_ERROR)
    if depth < MIN_GRIP_DEPTH:
        return plan  # the palm cannot pass over the board
    # once turned its length lies along the insertion direction, across the finger axis
    reach = hand_reach(region, np.array([-din[1], din[0], 0.0]), thickness, high + height - depth)
    shift = width_along(corners, v) / 2 - FINGER_HALF_V - END_MARGIN  # as near the end as the fingers allow
    centre = (lo + hi) / 2
    off = float((origin - centre)[:2] @ v[:2])  # the origin along the length from the centre
    if abs(off) > ORIGIN_OFF_CENTRE:
        toward = -v if off > 0 else v  # the end away from the origin, which then leads
    else:
        toward = -v if float(v[:2] @ din) > 0 else v  # the end whose way in needs the smaller turn
    if shift < 0 or needed - reach > shift + abs(off):
        return plan  # the fingers would have to grip beyond its end
    pos = centre + toward * shift
    pos[2] = hi[2] - depth
    yaw = nearest_equivalent_yaw(yaw_of_finger_axis(thin), plan.yaw)
    return GraspPlan(pos, yaw, False, centre, depth=depth, cost=plan.cost, steady=True)


def length_in_turn(lead: np.ndarray, u: np.ndarray, din: np.ndarray) -> float:
    """The smallest yaw turn (rad) of the hand that sets its finger axis ``u`` (xy) across the
    direction ``din`` (xy) with the held object's origin, ``lead`` (xy) from the hand, ahead."""
    best: tuple[float, float] | None = None
    for sign in (-1.0, 1.0):
        want = sign * np.array([-din[1], din[0]])
        turn = math.remainder(math.atan2(want[1], want[0]) - math.atan2(u[1], u[0]), 2 * math.pi)
        ahead = float((rotz(turn)[:2, :2] @ lead) @ din)
        if ahead > 0 and (best is None or abs(turn) < abs(best[1])):
            best = (ahead, turn)
    return 0.0 if best is None else best[1]


def insert_from_side(expert: "SidePlacer", region: RoofedRegion) -> Iterator[np.ndarray]:
    """Carry the held object in front of the region's open side, turned so that its body leads
    and low enough to pass under the board, slide it in until its origin is inside (its far end
    1 cm short of the back), set it down, release and withdraw the way it came.  A grasp placed
    to the millimetre (``GraspPlan.steady``: an end grasp) slides in high, turns by the object's
    length and sets the object down before opening.  Nothing happens when it does not fit under
    the board standing as it was (``expert.rest_height``), or when the hand cannot reach far
    enough in to bring the origin inside (``hand_reach``)."""
    ctx = expert.ctx
    out = region.out
    st = ctx.state()
    origin = body_pos(expert.env, expert.obj)
    # turn the hand so that the object's origin lies ahead of it (into the region); held near an
    # end (``grip_for_side_insertion``), so that its length, across the fingers, points in
    lead = origin[:2] - st.ee_pos[:2]
    steady = expert.plan is not None and expert.plan.steady
    turn = 0.0
    if steady:
        turn = length_in_turn(lead, finger_axis(st.ee_rot)[:2], -out[:2])
    elif float(np.linalg.norm(lead)) > 0.02:
        turn = math.remainder(math.atan2(-out[1], -out[0]) - math.atan2(lead[1], lead[0]), 2 * math.pi)
    rot = rotz(turn) @ st.ee_rot
    lo, hi = expert.obj_bounds()
    # its height as it stood before the grasp (held by one end it droops and looks taller)
    height = expert.rest_height if expert.rest_height is not None else float(hi[2] - lo[2])
    slide_at = slide_bottom(region, height, high=steady)
    if slide_at is None:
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
    # and the hand in front of the board
    far_face = float(region.centre[:2] @ -out[:2] + region.half[:2] @ np.abs(out[:2]))
    reach = hand_reach(region, finger_axis(rot), st.gripper_width, slide_at + offset_z) - float(hand_rel @ -out[:2])
    depth = min(float(region.centre[:2] @ -out[:2]), far_face - ahead - 0.01, reach)
    if depth < needed_depth(region):
        return  # held as it is, the hand would have to pass under the board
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

    yield from move_to(ctx, Pose(np.array([st.ee_pos[0], st.ee_pos[1], carry]), st.ee_rot), GRIPPER_CLOSE, tol=0.02, max_steps=40)
    yield from move_to(ctx, at(entry_origin + hand_rel, carry), GRIPPER_CLOSE, tol=0.015, rot_tol=0.08, max_steps=90)
    yield from move_to(ctx, bottom_at(entry_origin + hand_rel, slide_at), GRIPPER_CLOSE, tol=0.01, rot_tol=0.08, max_steps=60, max_speed=0.6)
    yield from move_to(ctx, bottom_at(target_origin + hand_rel, slide_at), GRIPPER_CLOSE, tol=0.01, rot_tol=0.08, max_steps=90, max_speed=0.4)
    if steady:
        # held near its end, it overhangs the open side: set it down on the floor, not dropped
        yield from move_to(ctx, bottom_at(target_origin + hand_rel, region.floor + 0.001), GRIPPER_CLOSE, tol=0.002, max_steps=30, max_speed=0.2)
    else:
        yield from move_to(ctx, bottom_at(target_origin + hand_rel, region.floor + 0.004), GRIPPER_CLOSE, tol=0.006, max_steps=20, max_speed=0.3)
    expert.lowered = True
    yield from hold(ctx, 2)
    st = ctx.state()
    yield from set_gripper(ctx, close=False, n=4, target=Pose(st.ee_pos.copy(), st.ee_rot), settle=12)
    back = Pose(np.array([*(st.ee_pos[:2] + out[:2] * (ahead + 0.06)), st.ee_pos[2] + 0.01]), st.ee_rot)
    yield from move_to(ctx, back, GRIPPER_OPEN, tol=0.01, max_steps=40, max_speed=0.4)
    yield from retreat(ctx, dz=0.08, max_steps=20)
