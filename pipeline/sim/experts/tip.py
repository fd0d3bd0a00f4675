"""Laying down an object too tall for the ``In`` region it stands in (a push on its upper part).

LIBERO's ``In`` test reads the object's body origin as a point: a bottle whose origin sits at half
its height can stand on a drawer's bottom and still be above the region's top (libero_90's
"put the ketchup in the top drawer": origin 1.137 against a top of 1.121).  Lying down, its origin
is a few cm above the bottom.  ``tip_plan`` says when that is the case for an object resting in
its region after a place, and ``tip_over`` pushes the object's upper part with the closed hand so
that it falls over along the region's longer horizontal axis, toward the side with more room.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Iterator, Protocol

import numpy as np

from pipeline.sim.experts.geometry import current_yaw, nearest_equivalent_yaw, top_down_rotation, yaw_of_finger_axis
from pipeline.sim.experts.goals import TargetInfo
from pipeline.sim.experts.primitives import GRIPPER_CLOSE, ExpertContext, Pose, hold, move_to, set_gripper
from pipeline.sim.experts.scene import body_pos, site_pos, surface_height

#: Height (fraction of the object's height, from its bottom) at which the hand pushes.
PUSH_AT = 0.8
#: Margin (m) below the region's top that an origin must be under to count as inside (every test
#: of ``tip_plan``: now, standing on the floor, lying down).
ORIGIN_MARGIN = 0.005
#: How far (m) the hand starts behind the object's trailing face, and the push's length (in
#: object heights, past that face).
START_BEHIND, PUSH_LENGTH = 0.03, 0.6
#: How far (m) the hand moves in one control step during the push (``max_speed=0.4``: measured).
PUSH_STEP_LENGTH = 0.0025


class Placer(Protocol):
    """What ``tip_plan`` and ``tip_over`` use of the pick-and-place expert."""

    env: object
    ctx: ExpertContext
    obj: str
    target: TargetInfo | None
    _obj_geom_set: set[int]

    def obj_bounds(self) -> tuple[np.ndarray, np.ndarray]: ...

    def holding(self) -> bool: ...

    def _narrow_region_half(self) -> np.ndarray | None: ...


@dataclass(frozen=True)
class TipPlan:
    direction: np.ndarray  #: (3,) horizontal unit vector the object falls toward
    height: float  #: the object's standing height (m)
    #: how far (m) the hand pushes past the trailing face (None: ``PUSH_LENGTH`` heights); an
    #: object long along ``direction`` must be pushed further before it falls
    push: float | None = None
    #: where it pushes (fraction of the height), and how much (m) it rises on the way: held at one
    #: height on a long push, the hand rides up the tilting face and presses it back down
    at: float = PUSH_AT
    rise: float = 0.0
    #: the object's extent (m) from its centre back to its trailing face (None: its axis-aligned
    #: bounds' along ``direction``, which overstate it for a thin object turned on the table)
    reach: float | None = None
    #: turn the finger axis across ``direction`` first (the palm's long side out of the way of
    #: what stands beyond the object); otherwise the hand keeps its yaw
    across: bool = False


def tip_plan(expert: Placer) -> TipPlan | None:
    """A plan to lay the object down when it rests upright inside its ``In`` region's footprint
    with its origin above the region's top, standing on the region's floor it would be too (a
    book caught on a compartment's wall is placed again instead), and lying down it would be
    below it; else None."""
    half = expert._narrow_region_half()  # LIBERO's own world half extent of the In region
    if half is None or expert.holding():
        return None
    centre = site_pos(expert.env, expert.target.name)
    lo, hi = expert.obj_bounds()
    origin = body_pos(expert.env, expert.obj)
    mid = (lo + hi) / 2
    top = centre[2] + half[2]
    inside = np.all(np.abs(mid[:2] - centre[:2]) < half[:2])
    height, widths = float(hi[2] - lo[2]), hi[:2] - lo[:2]
    if not inside or origin[2] < top - ORIGIN_MARGIN or height <= float(widths.max()):
        return None  # not in the region, not too high, or not standing
    floor = surface_height(expert.env, centre[:2], top, expert._obj_geom_set)
    if floor is not None and floor + float(origin[2] - lo[2]) < top - ORIGIN_MARGIN:
        return None  # standing on the region's floor it would be inside: placed again, not tipped
    if lo[2] + float(widths.min()) / 2 > top - ORIGIN_MARGIN:
        return None  # lying down it would still be too high
    axis = int(np.argmax(half[:2]))
    room = (centre[axis] + half[axis] - hi[axis], lo[axis] - (centre[axis] - half[axis]))
    direction = np.zeros(3)
    direction[axis] = 1.0 if room[0] >= room[1] else -1.0
    return TipPlan(direction, height)


def tip_over(expert: Placer, plan: TipPlan) -> Iterator[np.ndarray]:
    """Close the hand, come down behind the object's upper part (``plan.at`` of its height) and
    push it along ``plan.direction`` (``plan.push`` long, rising ``plan.rise``); the hand keeps its
    yaw unless ``plan.across`` turns its finger axis across the push."""
    ctx = expert.ctx
    lo, hi = expert.obj_bounds()
    mid = (lo + hi) / 2
    d = plan.direction
    behind = (float(np.abs((hi - lo)[:2]) @ np.abs(d[:2])) / 2 if plan.reach is None else plan.reach) + START_BEHIND
    push_z = lo[2] + plan.at * plan.height
    st = ctx.state()
    # the closed fingertips push as a 2 cm block at any yaw, so by default the hand keeps its own
    # (a turn of the wrist on the way threw the hand off its path); across a thin object's push
    # the fingers are turned so that their width spans it
    yaw = current_yaw(st.ee_rot)
    if plan.across:
        yaw = nearest_equivalent_yaw(yaw_of_finger_axis(np.array([-d[1], d[0], 0.0])), yaw)
    rot = top_down_rotation(yaw)
    start = np.array([*(mid[:2] - d[:2] * behind), push_z])
    yield from set_gripper(ctx, close=True, n=3, settle=3)
    above = Pose(np.array([st.ee_pos[0], st.ee_pos[1], max(st.ee_pos[2], hi[2] + 0.05)]), rot)
    yield from move_to(ctx, above, GRIPPER_CLOSE, tol=0.02, rot_tol=0.15, max_steps=25)
    yield from move_to(ctx, Pose(start + np.array([0.0, 0.0, hi[2] + 0.05 - push_z]), rot), GRIPPER_CLOSE,
                       tol=0.012, rot_tol=0.1, max_steps=40)
    yield from move_to(ctx, Pose(start, rot), GRIPPER_CLOSE, tol=0.008, max_steps=30, max_speed=0.5)
    push = (PUSH_LENGTH * plan.height if plan.push is None else plan.push) + START_BEHIND
    # a push of a given length gets the steps it needs at this speed
    steps = 40 if plan.push is None else max(40, int(push / PUSH_STEP_LENGTH))
    end = start + d * push + np.array([0.0, 0.0, plan.rise])
    yield from move_to(ctx, Pose(end, rot), GRIPPER_CLOSE, tol=0.01, max_steps=steps, max_speed=0.4)
    yield from hold(ctx, 6)
    st = ctx.state()
    yield from move_to(ctx, Pose(st.ee_pos + np.array([0.0, 0.0, 0.08]), st.ee_rot), GRIPPER_CLOSE, tol=0.015, max_steps=20)
