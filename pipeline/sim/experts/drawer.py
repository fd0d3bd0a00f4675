"""Drawer experts: ``(Open r)`` / ``(Close r)`` and ``(In obj r)`` where ``r`` carries slide joints.

Dispatch is on the predicate and on the joint type of its argument (a cabinet drawer region),
never on task names:
- ``(Open r)`` / ``(Close r)``: ``DrawerExpert``.  Opening presses the closed fingertips onto the
  top of the drawer's handle bar (the drawer body's collision geom that sticks out furthest along
  the opening axis) with the hand tilted toward the cabinet, and drags the drawer out by friction;
  closing pushes the bar's front.  Why not a pinch grasp: the gap between the bar and the drawer
  front (~1.6 cm) is narrower than a finger, and the drawer above covers the bar from the top, so
  a top-down pinch either hits the cabinet or the bar above.  Measured here: the tilted
  press-and-drag opens top, middle and bottom drawers reliably.
- ``(In obj r)`` where ``r`` is a region inside a closed drawer: ``DrawerThenPlaceExpert`` opens
  the drawer, then runs the pick-and-place expert into the region.

Everything is closed loop: every target is recomputed from the sim each step (so DART-style noise
on executed actions is corrected), motions decelerate into contact, gripper changes ramp over
several steps, and the waypoints and dwell times are jittered from the demo's rng.  The joint
conventions (which sign of qpos opens, the thresholds) are LIBERO's own (``articulation``).
"""

from __future__ import annotations

from typing import Iterator

import numpy as np

from pipeline.sim.experts.articulation import (
    Articulation,
    action_direction,
    articulation,
    beyond,
    first_joint_kind,
    handle_geom,
    joint_qpos,
    moving_corners_at,
    moving_geoms,
)
from pipeline.sim.experts.geometry import (
    TIP_BELOW_GRIP,
    TIP_HALF,
    closer_finger_sign,
    current_yaw,
    grip_for_tip,
    grip_frame,
    horizontal_perpendicular,
    nearest_equivalent_yaw,
    tilted_approach,
    top_down_rotation,
)
from pipeline.sim.experts.goals import GoalPredicate
from pipeline.sim.experts.grasp import grasp_overlap
from pipeline.sim.experts.aside import PlaceAtPointExpert, free_spot
from pipeline.sim.experts.pick_place import PickPlaceExpert
from pipeline.sim.experts.primitives import (
    GRIPPER_CLOSE,
    GRIPPER_OPEN,
    ExpertContext,
    Pose,
    ScriptedExpert,
    back_off,
    hold,
    hold_forever,
    move_to,
    ramp_gripper_moving,
)
from pipeline.sim.experts.registry import register_expert
from pipeline.sim.experts.scene import body_pos, geom_bounds


class DrawerExpert(ScriptedExpert):
    """Open (press on the handle bar and drag) or close (push the bar) one drawer."""

    max_attempts = 4
    #: hand tilt toward the cabinet (rad) so the palm clears the drawer above while the fingertips
    #: press on the bar
    tilt = 0.6
    #: how far below the bar's top the fingertips are commanded (the bar stops them: pressing force)
    press_depth = 0.015
    #: carrot distance along the axis while dragging/pushing (sets the pulling force and speed)
    carrot = 0.03

    def __init__(self, env, art: Articulation, open_drawer: bool, ctx: ExpertContext, *, target_q: float | None = None, **kwargs) -> None:
        super().__init__(env, ctx.rng, ctx.cfg, ctx=ctx, **kwargs)
        self.art = art
        self.open_drawer = open_drawer
        if target_q is None:
            # a little past LIBERO's threshold, jittered per demo, never past the joint's range
            lo, hi = (art.act_threshold, art.act_limit) if open_drawer else (art.rest_threshold, art.rest_limit)
            target_q = lo + (hi - lo) * float(ctx.rng.uniform(0.5, 0.8))
        self.target_q = float(target_q)
        self.direction = art.sign if open_drawer else -art.sign
        outward = action_direction(env, art)  # the drawer's opening direction (world)
        self.outward = outward
        self.bar = handle_geom(env, art, outward)
        self.along_bar = horizontal_perpendicular(outward)
        # per-demo variation: where along the bar the fingertips press, the tilt, the hover height
        w = ctx.cfg.waypoint_jitter_m  # 5 mm by default: +-1.2 cm along the bar, 0-1 cm hover
        self._bar_shift = float(ctx.rng.uniform(-2.4, 2.4)) * w
        self._tilt = self.tilt + float(ctx.rng.uniform(-0.08, 0.08))
        self._hover = 0.012 + float(ctx.rng.uniform(0.0, 2.0)) * w
        self._stand_off = 0.05 + float(ctx.rng.uniform(0.0, 4.0)) * w

    # -- geometry, re-read every step --------------------------------------------------------------
    def q(self) -> float:
        return joint_qpos(self.env, self.art)

    def reached(self) -> bool:
        return beyond(self.q(), self.target_q, self.direction)

    def bar_box(self) -> tuple[np.ndarray, np.ndarray]:
        return geom_bounds(self.env, self.bar)

    def rot(self, tilt: float) -> np.ndarray:
        approach = tilted_approach(-self.outward, tilt)
        finger = closer_finger_sign(self.along_bar, approach, self.ctx.state().ee_rot, self.ctx.wrist())
        return grip_frame(approach, finger)

    def _bar_point(self, lo: np.ndarray, hi: np.ndarray, along_out: float, z: float) -> np.ndarray:
        centre = (lo + hi) / 2
        p = centre + self.along_bar * self._bar_shift
        # project ``along_out`` (metres from the bar centre along the opening axis)
        p = p + self.outward * along_out
        p[2] = z
        return p

    # -- the script -------------------------------------------------------------------------------
    def script(self) -> Iterator[np.ndarray]:
        for _ in range(self.max_attempts):
            if self.open_drawer:
                yield from self.drag_open()
            else:
                yield from self.push_closed()
            # the base class notices success; if not, wait a moment and retry from above
            for _ in range(self.ctx.steps(4)):
                yield self.ctx.action_to(self.ctx.hold_pose())
            if self.reached():
                yield from hold_forever(self.ctx)
            yield from back_off(self.ctx, self.outward, up=0.05, out=0.03, open_hand=False)

    def drag_open(self) -> Iterator[np.ndarray]:
        ctx = self.ctx
        rot = self.rot(self._tilt)
        half_depth = 0.5 * float((self.bar_box()[1] - self.bar_box()[0]) @ np.abs(self.outward))

        def tip_on_bar(along_out: float, dz: float) -> Pose:
            lo, hi = self.bar_box()
            # a little behind the bar's centre line (toward the cabinet), on its top face
            tip = self._bar_point(lo, hi, along_out - 0.2 * half_depth, hi[2] + dz)
            return Pose(grip_for_tip(tip, rot), rot)

        def pre() -> Pose:  # in front of and just above the bar
            return tip_on_bar(self._stand_off, self._hover + 0.005)

        def over() -> Pose:
            return tip_on_bar(0.0, self._hover)

        def press() -> Pose:
            return tip_on_bar(0.0, -self.press_depth)

        def drag() -> Pose:
            return tip_on_bar(self.carrot, -self.press_depth)

        yield from ramp_gripper_moving(ctx, close=True, n=6, target=pre)
        yield from move_to(ctx, pre, GRIPPER_CLOSE, tol=0.01, rot_tol=0.12, max_steps=70)
        yield from move_to(ctx, over, GRIPPER_CLOSE, tol=0.006, rot_tol=0.1, max_steps=30, max_speed=0.35)
        yield from hold(ctx, 2, over)
        for _ in range(ctx.steps(5)):
            yield ctx.action_to(press(), GRIPPER_CLOSE, max_speed=0.25)
        stalled = 0
        q_last = self.q()
        for _ in range(160):
            if self.reached():
                return
            yield ctx.action_to(drag(), GRIPPER_CLOSE, max_speed=0.35)
            q = self.q()
            stalled = stalled + 1 if abs(q - q_last) < 5e-4 else 0
            q_last = q
            # the fingertips slipped off the bar (the hand ran ahead of it): start over
            lo, hi = self.bar_box()
            tip = ctx.state().ee_pos + ctx.state().ee_rot[:, 2] * TIP_BELOW_GRIP
            ahead = float((tip - (lo + hi) / 2) @ self.outward)
            if ahead > half_depth + TIP_HALF + 0.012 or stalled > 10:
                return

    def push_closed(self) -> Iterator[np.ndarray]:
        ctx = self.ctx
        rot = self.rot(self._tilt)

        def tip_at_front(gap: float, dz: float = 0.0) -> Pose:
            lo, hi = self.bar_box()
            front = float(max(lo @ self.outward, hi @ self.outward))
            centre = (lo + hi) / 2
            tip = centre + self.along_bar * self._bar_shift + self.outward * (front - centre @ self.outward + TIP_HALF + gap)
            tip[2] = centre[2] + dz
            return Pose(grip_for_tip(tip, rot), rot)

        def above() -> Pose:
            return tip_at_front(self._stand_off * 0.4, 0.07)

        def pre() -> Pose:
            return tip_at_front(self._stand_off * 0.3)

        def push() -> Pose:
            return tip_at_front(-self.carrot)

        yield from ramp_gripper_moving(ctx, close=True, n=6, target=above)
        yield from move_to(ctx, above, GRIPPER_CLOSE, tol=0.012, rot_tol=0.12, max_steps=70)
        yield from move_to(ctx, pre, GRIPPER_CLOSE, tol=0.008, rot_tol=0.1, max_steps=40, max_speed=0.4)
        yield from hold(ctx, 2, pre)
        stalled = 0
        q_last = self.q()
        for _ in range(160):
            if self.reached():
                return
            yield ctx.action_to(push(), GRIPPER_CLOSE, max_speed=0.35)
            q = self.q()
            stalled = stalled + 1 if abs(q - q_last) < 2e-4 else 0
            q_last = q
            if stalled > 12:
                return

    def post_success_script(self) -> Iterator[np.ndarray]:
        yield from back_off(self.ctx, self.outward, up=0.05 + 0.02 * self.rng.random(), out=0.04)
        yield from hold_forever(self.ctx)


def _claims_drawer(env, pred: GoalPredicate) -> bool:
    return pred.name in ("open", "close") and first_joint_kind(env, pred.subject) == "slide"


@register_expert("drawer", claims=_claims_drawer, priority=10)
def build_drawer(env, pred: GoalPredicate, ctx: ExpertContext, **kwargs) -> DrawerExpert:
    art = articulation(env, pred.subject, pred.name)
    return DrawerExpert(env, art, pred.name == "open", ctx, **kwargs)


# ------------------------------------------------------------------------------------------------
# A drawer to open before placing something inside it
# ------------------------------------------------------------------------------------------------


#: Growth of the best grasp's overlap (``grasp.grasp_overlap`` units, 1e-5 m^3) beyond which a
#: drawer about to be opened is said to block the object (it is moved aside first).
BLOCKED_OVERLAP = 0.5
#: Clearances (m) from the opened drawer tried in turn for the spot an object is moved aside to.
ASIDE_MARGINS = (0.1, 0.07, 0.05)
#: Steps an object moved aside, the drawer opened and the object placed take together (~110 +
#: ~130 + ~150 traced on libero_goal 3 and libero_90 5); with fewer left the object stays where it
#: is and is grasped under the opened drawer, and taken out from under it before it is lifted
#: (``grasp.overhead_escape``).
ASIDE_BUDGET = 400


class DrawerThenPlaceExpert(ScriptedExpert):
    """``(In obj r)`` with ``r`` inside a closed drawer: open the drawer, then pick and place."""

    def __init__(self, env, pred: GoalPredicate, ctx: ExpertContext, **kwargs) -> None:
        super().__init__(env, ctx.rng, ctx.cfg, ctx=ctx, **kwargs)
        self.pred = pred
        self.art = articulation(env, pred.target, "open")
        # open well past the threshold: the object needs the room
        lo, hi = self.art.act_threshold, self.art.act_limit
        self.open_q = lo + (hi - lo) * float(ctx.rng.uniform(0.6, 0.85))
        self.place = PickPlaceExpert(env, pred, ctx, goal_check=self.goal_check, max_steps=self.max_steps)
        # the opened drawer can overhang the object: a grasp whose hand comes to rest on it is
        # given up at once, not after stalling there (libero_goal 3 ran out of its 300 steps)
        self.place.keep_off_geoms = set(int(g) for g in moving_geoms(env, self.art))

    def drawer_open(self) -> bool:
        return beyond(joint_qpos(self.env, self.art), self.open_q, self.art.sign)

    def drawer_would_block(self) -> np.ndarray | None:
        """The pulled-out drawer's corners if, opened to ``open_q``, it would get in the way of the
        hand grasping the object (the best grasp's overlap grows by more than
        ``BLOCKED_OVERLAP``), else None: a drawer pulled out over or next to the object blocks
        the hand's way down or up (libero_goal's "open the top drawer and put the bowl inside")."""
        drawer = moving_corners_at(self.env, self.art, self.open_q)
        corners = self.place.obj_corners()
        yaw = current_yaw(self.ctx.state().ee_rot)
        now = grasp_overlap(self.env, self.pred.subject, corners, yaw)
        opened = grasp_overlap(self.env, self.pred.subject, corners, yaw, drawer)
        return drawer if opened - now > BLOCKED_OVERLAP else None

    def move_aside(self, keep_out: np.ndarray) -> Iterator[np.ndarray]:
        """Put the object down on a free spot clear of where the drawer will be."""
        # as far from the drawer as the table allows: 10 cm where there is room, else less
        spot = None
        for margin in ASIDE_MARGINS:
            spot = free_spot(self.env, self.pred.subject, keep_out, keep_out_margin=margin)
            if spot is not None:
                break
        if spot is None:
            return
        obj = self.pred.subject

        aside = PlaceAtPointExpert(self.env, obj, spot, self.ctx, max_steps=max(1, self.max_steps - self.n_steps),
                                   post_success_steps=8)
        aside.goal_check = lambda: float(np.linalg.norm(body_pos(self.env, obj)[:2] - spot)) < 0.04 and not aside.holding()
        while not aside.finished:
            yield aside.act()

    def script(self) -> Iterator[np.ndarray]:
        if not self.drawer_open():
            blocking = self.drawer_would_block()
            if blocking is not None and self.max_steps - self.n_steps >= ASIDE_BUDGET:
                yield from self.move_aside(blocking)
            drawer = DrawerExpert(
                self.env,
                self.art,
                True,
                self.ctx,
                target_q=self.open_q,
                goal_check=self.drawer_open,
                max_steps=max(1, self.max_steps - self.n_steps),
                post_success_steps=8,
            )
            while not drawer.finished:
                yield drawer.act()
            yield from self.clear_drawer(drawer)
        yield from self.place.script()

    def clear_drawer(self, drawer: "DrawerExpert") -> Iterator[np.ndarray]:
        """Rise well above the pulled-out drawer and turn the hand back to top-down, so the way to
        the object does not sweep the palm across the handle bar (that pushes the drawer back)."""
        ctx = self.ctx
        st = ctx.state()
        lo, hi = drawer.bar_box()
        up = max(st.ee_pos[2], hi[2] + 0.12 + 0.02 * float(ctx.rng.random()))
        rot = top_down_rotation(nearest_equivalent_yaw(current_yaw(st.ee_rot), current_yaw(st.ee_rot)))
        target = Pose(np.array([st.ee_pos[0], st.ee_pos[1], up]) + drawer.outward * 0.03, rot)
        yield from move_to(ctx, target, GRIPPER_OPEN, tol=0.015, rot_tol=0.15, max_steps=30, max_speed=0.6)

    def post_ready(self) -> bool:
        return self.place.post_ready()

    def post_success_script(self) -> Iterator[np.ndarray]:
        yield from self.place.post_success_script()


def _claims_in_drawer(env, pred: GoalPredicate) -> bool:
    if pred.name != "in" or pred.target is None or pred.subject not in env.raw.env.objects_dict:
        return False
    return first_joint_kind(env, pred.target) == "slide"


def _opens_the_drawer(pred: GoalPredicate) -> tuple[GoalPredicate, ...]:
    return (GoalPredicate("open", (pred.target,)),)


@register_expert("drawer_then_place", claims=_claims_in_drawer, priority=10, brings_about=_opens_the_drawer)
def build_drawer_then_place(env, pred: GoalPredicate, ctx: ExpertContext, **kwargs) -> DrawerThenPlaceExpert:
    return DrawerThenPlaceExpert(env, pred, ctx, **kwargs)
