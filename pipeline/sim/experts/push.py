"""The pushing expert: ``(On obj region)`` for a flat, wide object and a region on the same table.

A plate (~14 cm across, ~2 cm tall) is too wide for a comfortable top-down grasp and too flat to
grasp by its side, but it slides well.  The expert puts its closed fingertips low behind the object
(on the side away from the goal) and pushes it toward a point in the goal region, steering every
step: the contact point is recomputed from the object's current footprint and the current
direction to the goal, so a drifting object (or DART noise on the executed actions) is corrected.
If the fingertips lose the object (it slid sideways), the hand lifts, moves behind it again and
resumes.  After success: lift, back off, hold.

Dispatch: claimed when the subject is flat (height < ``FLAT_HEIGHT``) and wide (horizontal extent
> ``WIDE``) and the target is a table region (a robosuite ``TargetZone``), never by task name.
"""

from __future__ import annotations

from collections import deque
from typing import Iterator

import numpy as np

from pipeline.sim.experts.geometry import (
    PALM_HALF_U,
    PALM_HALF_V,
    PALM_Z_HI,
    PALM_Z_LO,
    TIP_BELOW_GRIP,
    TIP_HALF,
    aabb,
    box_overlap,
    closer_finger_sign,
    grip_for_tip,
    grip_frame,
    tilted_approach,
)
from pipeline.sim.experts.goals import GoalPredicate
from pipeline.sim.experts.primitives import (
    GRIPPER_CLOSE,
    ExpertContext,
    Pose,
    ScriptedExpert,
    hold,
    hold_forever,
    move_to,
)
from pipeline.sim.experts.registry import register_expert
from pipeline.sim.experts.scene import object_corners, obstacle_corners, site_pos

#: An object lower than this (m) and wider than ``WIDE`` is pushed rather than grasped.
FLAT_HEIGHT = 0.03
WIDE = 0.10


#: Candidate angles (rad) of the hand's finger axis relative to the push direction.
HAND_ANGLES = (0.0, np.pi / 4, np.pi / 2, 3 * np.pi / 4)
#: Distance (m) from the fingertips to the middle of the palm along the hand's axis.
PALM_MID = 0.08
#: A push that has moved the object less than ``STALL_MOVE`` (m) over ``STALL_STEPS`` steps
#: has stalled and starts over from above.
STALL_STEPS, STALL_MOVE = 25, 0.003


def rotate_xy(direction: np.ndarray, angle: float) -> np.ndarray:
    """A horizontal direction rotated by ``angle`` rad about the vertical."""
    c, s = np.cos(angle), np.sin(angle)
    d = np.asarray(direction, dtype=np.float64)
    return np.array([c * d[0] - s * d[1], s * d[0] + c * d[1], 0.0])


def support_extent(corners: np.ndarray, centre: np.ndarray, direction: np.ndarray) -> float:
    """How far the footprint reaches from ``centre`` along the horizontal ``direction`` (>= 0)."""
    d = np.asarray(direction, dtype=np.float64)[:2]
    d = d / np.linalg.norm(d)
    rel = np.asarray(corners).reshape(-1, 3)[:, :2] - np.asarray(centre)[:2]
    return float(max(0.0, (rel @ d).max()))


def push_direction(obj_xy: np.ndarray, goal_xy: np.ndarray) -> np.ndarray:
    """Unit horizontal (3,) direction from the object to the goal."""
    v = np.zeros(3)
    v[:2] = np.asarray(goal_xy)[:2] - np.asarray(obj_xy)[:2]
    n = float(np.linalg.norm(v))
    if n < 1e-9:
        raise ValueError("the object is already at the goal point")
    return v / n


class PushExpert(ScriptedExpert):
    max_attempts = 4
    #: carrot ahead of the contact point (m): sets the pushing speed and force
    carrot = 0.03
    #: fingertip height above the object's bottom (m)
    tip_height = 0.012
    #: lean of the hand (rad) against the push direction
    lean = 0.3

    def __init__(self, env, pred: GoalPredicate, ctx: ExpertContext, **kwargs) -> None:
        super().__init__(env, ctx.rng, ctx.cfg, ctx=ctx, **kwargs)
        self.pred = pred
        self.obj = pred.subject
        self.region = pred.target
        # aim inside the region, a little off its centre per demo
        w = ctx.cfg.waypoint_jitter_m
        self._goal_offset = np.concatenate([ctx.rng.uniform(-2.0, 2.0, 2) * w, [0.0]])
        self._hand_angle = 0.0
        self._stand_off = 0.015 + float(ctx.rng.uniform(0.0, 2.0)) * w

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        return aabb(object_corners(self.env, self.obj))

    def goal_xy(self) -> np.ndarray:
        return site_pos(self.env, self.region) + self._goal_offset

    def geometry(self) -> tuple[np.ndarray, np.ndarray, float, float]:
        """(object centre, push direction, footprint reach behind the centre, bottom z)."""
        corners = object_corners(self.env, self.obj)
        lo, hi = aabb(corners)
        centre = (lo + hi) / 2
        d = push_direction(centre, self.goal_xy())
        return centre, d, support_extent(corners, centre, -d), float(lo[2])

    def pusher_pose(self, behind: float, up: float = 0.0) -> Pose:
        """Fingertips ``behind`` metres behind the object's trailing edge (negative: into it)."""
        centre, d, reach, bottom = self.geometry()
        tip = centre - d * (reach + TIP_HALF + behind)
        tip[2] = bottom + self.tip_height + up
        # lean the fingertips back against the push: the palm rides over the (flat) object instead
        # of hanging behind it, where a cabinet or its handles may stand
        approach = tilted_approach(-d, self.lean)
        finger = rotate_xy(d, self._hand_angle)
        rot = grip_frame(approach, closer_finger_sign(finger, approach, self.ctx.state().ee_rot, self.ctx.wrist()))
        return Pose(grip_for_tip(tip, rot), rot)

    def choose_hand_angle(self) -> float:
        """Angle of the hand's long (finger) axis from the push direction with the least palm
        overlap with the neighbours, where the push starts and where it ends."""
        obstacles = obstacle_corners(self.env, exclude=[self.obj])
        centre, d, reach, bottom = self.geometry()
        goal = self.goal_xy()
        starts = [centre - d * (reach + TIP_HALF + self._stand_off), goal - d * (reach + TIP_HALF)]
        z_tip = bottom + self.tip_height  # the palm box's heights are taken above the fingertips here
        best, best_cost = 0.0, None
        for angle in HAND_ANGLES:
            u = rotate_xy(d, angle)
            shift = d * PALM_MID * np.sin(self.lean)  # the leaning palm sits over the object
            cost = sum(
                box_overlap(obstacles, p + shift, u, PALM_HALF_U, PALM_HALF_V, z_tip + PALM_Z_LO, z_tip + PALM_Z_HI)
                for p in starts
            )
            if best_cost is None or cost < best_cost - 1e-9:
                best, best_cost = angle, cost
        return best

    def script(self) -> Iterator[np.ndarray]:
        ctx = self.ctx
        for _ in range(self.max_attempts):
            self._hand_angle = self.choose_hand_angle()
            above = lambda: self.pusher_pose(self._stand_off, 0.06)  # noqa: E731
            pre = lambda: self.pusher_pose(self._stand_off)  # noqa: E731
            st = ctx.state()
            centre, _, _, bottom = self.geometry()
            if st.ee_pos[2] < bottom + 0.05:
                yield from move_to(ctx, Pose(st.ee_pos + np.array([0, 0, 0.06]), st.ee_rot), GRIPPER_CLOSE, tol=0.015, max_steps=15)
            steps = ctx.steps(6)
            for k in range(1, steps + 1):  # close the hand gradually on the way
                yield ctx.action_to(above(), -1.0 + 2.0 * k / steps)
            yield from move_to(ctx, above, GRIPPER_CLOSE, tol=0.012, rot_tol=0.15, max_steps=60)
            yield from move_to(ctx, pre, GRIPPER_CLOSE, tol=0.006, rot_tol=0.1, max_steps=40, max_speed=0.35)
            yield from hold(ctx, 2, pre)
            top = float(self.bounds()[1][2])
            since: deque[np.ndarray] = deque(maxlen=STALL_STEPS)  # object centres, the latest last
            for _ in range(200):
                tip = ctx.state().ee_pos + ctx.state().ee_rot[:, 2] * TIP_BELOW_GRIP
                if tip[2] > top - 0.003:
                    # not down behind the edge yet (pushing now would ride over the rim)
                    yield ctx.action_to(pre(), GRIPPER_CLOSE, max_speed=0.3)
                else:
                    yield ctx.action_to(self.pusher_pose(-self.carrot), GRIPPER_CLOSE, max_speed=0.3)
                # off the object's trailing edge (it slid away sideways): go around again
                centre, d, reach, _ = self.geometry()
                rel = tip[:2] - centre[:2]
                lateral = abs(float(rel @ np.array([-d[1], d[0]])))
                if lateral > 0.5 * reach + 0.02 or float(rel @ d[:2]) > 0.0:
                    break
                # the object has not moved for a while (the fingertips rode over its rim, or it is
                # pushed against something): start over from above
                since.append(centre)
                if len(since) == STALL_STEPS and float(np.linalg.norm(since[-1][:2] - since[0][:2])) < STALL_MOVE:
                    break
            for _ in range(ctx.steps(3)):
                yield ctx.action_to(ctx.hold_pose())

    def post_success_script(self) -> Iterator[np.ndarray]:
        ctx = self.ctx
        st = ctx.state()
        _, d, _, _ = self.geometry()
        back = Pose(st.ee_pos - d * (0.03 + 0.02 * float(self.rng.random())) + np.array([0, 0, 0.02]), st.ee_rot)
        yield from move_to(ctx, back, GRIPPER_CLOSE, tol=0.01, max_steps=10, max_speed=0.4)
        st = ctx.state()
        up = Pose(st.ee_pos + np.array([0, 0, 0.06]), st.ee_rot)
        steps = ctx.steps(4)
        for k in range(1, steps + 1):  # open the hand gradually while lifting
            yield ctx.action_to(up, 1.0 - 2.0 * k / steps)
        yield from move_to(ctx, up, -1.0, tol=0.01, max_steps=15)
        yield from hold_forever(ctx)


def _claims_push(env, pred: GoalPredicate) -> bool:
    inner = env.raw.env
    if pred.name != "on" or pred.target is None or pred.subject not in inner.objects_dict:
        return False
    site = inner.object_sites_dict.get(pred.target)
    if site is None or type(site).__name__ != "TargetZone":
        return False
    lo, hi = aabb(object_corners(env, pred.subject))
    size = hi - lo
    return bool(size[2] < FLAT_HEIGHT and max(size[0], size[1]) > WIDE)


@register_expert("push", claims=_claims_push, priority=10)
def build_push(env, pred: GoalPredicate, ctx: ExpertContext, **kwargs) -> PushExpert:
    return PushExpert(env, pred, ctx, **kwargs)
