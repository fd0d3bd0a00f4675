"""The pick-and-place expert: ``(On obj target)`` / ``(In obj region)`` for a movable object.

Plan, re-evaluated from the sim every step (closed loop):
1. Grasp choice (``grasp.plan_grasp``): top-down, at the object's centre for solid objects, on the
   rim for hollow ones (bowls, mugs: the fingers straddle the wall), on the thinnest part for
   objects too wide for the hand (a pan's handle), at the yaw with the least hand overlap with
   the neighbouring objects and fixtures.
2. Approach above the grasp point, descend decelerating, close the gripper over several steps,
   lift; if the object did not rise with the hand, open and re-grasp.
3. Transport at a height that clears everything between here and the target, lower until the
   object's bottom is just above the support (ray cast) under the place point, release where the
   hand is (freeing the fingers if the object clings to them), retreat.
4. If the goal does not hold after release, grasp and place again (``ScriptedExpert`` restarts).
"""

from __future__ import annotations

import math
from typing import Iterator

import numpy as np

from pipeline.sim.experts.geometry import (MAX_GRIPPER_WIDTH, aabb, current_yaw, finger_axis, footprint_widths, rotz, thinnest_direction,
                                           top_down_rotation, width_along)
from pipeline.sim.experts.goals import GoalPredicate, TargetInfo, describe_target
from pipeline.sim.experts.grasp import FINGER_Z_LO, GraspPlan, HeldBy, overhead_escape, plan_grasp, track_grasp
from pipeline.sim.experts.primitives import (
    GRIPPER_CLOSE,
    GRIPPER_OPEN,
    ExpertContext,
    Pose,
    RestingOn,
    ScriptedExpert,
    counted,
    hold,
    move_to,
    retreat,
    set_gripper,
)
from pipeline.sim.experts.lean import lean_place, lean_plan
from pipeline.sim.experts.registry import register_expert
from pipeline.sim.experts.roofed import (RoofedRegion, grip_for_side_insertion, insert_from_side, lay_down_for_side_insertion,
                                         roofed_region)
from pipeline.sim.experts.scene import (body_pos, collision_geoms, contact_geom_pairs, corridor_height, geom_corners, obstacle_corners,
                                        site_pos, site_rot, surface_height)
from pipeline.sim.experts.tip import tip_over, tip_plan


#: Spare width (m, both sides together) below which an object is aligned with the walls of the
#: ``In`` region it goes into (``PickPlaceExpert.fit_yaw_change``).
FIT_CLEARANCE = 0.015
#: Regions whose two horizontal half extents differ by less than this (m) count as square.
SQUARE_REGION_TOLERANCE = 0.005
#: Heights (m) above an ``On`` site's top face, along its own z axis, of the aim point of the
#: object's origin: for the release height and for the horizontal place (``_under_point``); on a
#: tilted site a higher point also lies further out sideways (the wine rack's, 62 degrees).
UNDER_AIM_Z = 0.03
UNDER_AIM_XY_Z = 0.015
UNHELD_CONFIRM_STEPS = 2  #: steps in a row on which ``post_ready`` must find a held object let go


class PickPlaceExpert(ScriptedExpert):
    """Grasp ``pred.subject`` and put it on / in ``pred.target`` (an object, fixture or region)."""

    #: attempts at grasp-and-place before giving up
    max_attempts = 5

    def __init__(self, env, pred: GoalPredicate, ctx: ExpertContext, **kwargs) -> None:
        super().__init__(env, ctx.rng, ctx.cfg, ctx=ctx, **kwargs)
        self.pred = pred
        self.obj = pred.subject
        self.target: TargetInfo | None = self._describe_target(env, pred)
        self.obj_geoms = collision_geoms(env, self.obj)
        self._obj_geom_set = set(int(g) for g in self.obj_geoms)
        self.plan: GraspPlan | None = None
        self._finger_geoms = self._gripper_geoms()
        self._place_jitter = ctx.jitter_xy()
        #: yaws (solid) / rim directions (hollow) of grasps that failed, avoided on the next try
        self._failed_yaws: list[float] = []
        #: those among them that a kept-off fixture blocked (``keep_off_geoms``): ruled out
        self._blocked_yaws: list[float] = []
        #: lowered to its release height; since which step ``post_ready`` found it not held in a
        #: row (None: held when last checked), and the step it last checked
        self.lowered, self._unheld_since, self._unheld_checked = False, None, -2
        #: the object's height when last grasped from rest (``insert_from_side``)
        self.rest_height: float | None = None
        #: collision geoms of a fixture that can overhang the object (an opened drawer, ``DrawerThenPlaceExpert``):
        #: a hand resting on them ends the grasp, that side is ruled out, a held object slides out before rising
        self.keep_off_geoms: set[int] = set()

    # ------------------------------------------------------------------ state
    def _describe_target(self, env, pred: GoalPredicate) -> TargetInfo | None:
        """What the object goes on / in (None: a point on the table, ``PlaceAtPointExpert``)."""
        return describe_target(env, pred.target)

    def _gripper_geoms(self) -> set[int]:
        model = self.env.sim.model
        return {
            g
            for g in range(model.ngeom)
            if (model.body_id2name(int(model.geom_bodyid[g])) or "").startswith("gripper0_")
        }

    def obj_corners(self) -> np.ndarray:
        return geom_corners(self.env, self.obj_geoms)

    def obj_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        return aabb(self.obj_corners())

    def touching(self) -> tuple[bool, bool]:
        """Whether the left / right finger touches the object."""
        model = self.env.sim.model
        left = right = False
        for g1, g2 in contact_geom_pairs(self.env):
            for a, b in ((g1, g2), (g2, g1)):
                if a in self._finger_geoms and b in self._obj_geom_set:
                    name = model.body_id2name(int(model.geom_bodyid[a])) or ""
                    if "left" in name or "joint1" in name:
                        left = True
                    else:
                        right = True
        return left, right

    def holding(self) -> bool:
        st = self.ctx.state()
        left, right = self.touching()
        return self.ctx.gripper > 0 and st.gripper_width > 0.004 and (left or right) and (left and right or st.gripper_width < 0.07)

    # ------------------------------------------------------------------ grasp planning
    def plan_grasp(self) -> GraspPlan:
        """The grasp for the object as it lies now (``grasp.plan_grasp``), avoiding failed ones; for a
        region under a board, moved so that the hand can stay in front of it (``roofed``)."""
        corners = self.obj_corners()
        plan = plan_grasp(self.env, self.obj, corners, current_yaw(self.ctx.state().ee_rot), self._failed_yaws,
                          blocked=self._blocked_yaws)
        roofed = self.roofed_target()
        return plan if roofed is None else grip_for_side_insertion(roofed, plan, corners, body_pos(self.env, self.obj))

    # ------------------------------------------------------------------ place planning
    def _under_point(self, above: float = UNDER_AIM_Z) -> np.ndarray | None:
        """For ``(On obj site)``: a point where LIBERO's ``under`` test wants the object's origin:
        ``above`` the site's top face along the site's own z axis (some regions, like a wine
        rack's slots, are tilted)."""
        t = self.target
        if t is None or t.kind != "site" or self.pred.name != "on" or t.half_size is None:
            return None
        rot = site_rot(self.env, t.name)
        # LIBERO evaluates ``rot @ (p - site)``, so the valid set is ``site + rot^T q``
        return site_pos(self.env, t.name) + rot.T @ np.array([0.0, 0.0, t.half_size[2] + above])

    def place_xy(self) -> np.ndarray:
        t = self.target
        under = self._under_point(UNDER_AIM_XY_Z)
        if under is not None:
            p = under
        elif t.kind == "site":
            p = site_pos(self.env, t.name)
        else:
            p = body_pos(self.env, t.name)
        return p[:2] + self._place_jitter[:2]

    def place_bottom_z(self, xy: np.ndarray, from_z: float) -> float:
        """Height at which the object's bottom should be released over ``xy``."""
        support = surface_height(self.env, xy, from_z, self._obj_geom_set)
        if support is None:
            support = 0.9
        z = support + 0.012
        under = self._under_point()
        if under is not None:
            origin_above_bottom = body_pos(self.env, self.obj)[2] - self.obj_bounds()[0][2]
            z = max(z, under[2] - origin_above_bottom)
        return z

    def _narrow_region_half(self) -> np.ndarray | None:
        """World half extent (LIBERO's own) of the ``In`` site region the object goes into; None
        for any other target."""
        t = self.target
        if t is None or t.kind != "site" or self.pred.name != "in" or t.half_size is None:
            return None
        return np.abs(site_rot(self.env, t.name) @ t.half_size)

    def _yaw_onto_narrow_axis(self, half: np.ndarray, n_angles: int) -> float:
        """Yaw (rad, resolution pi / ``n_angles``) that turns the held object's thinnest horizontal
        direction onto the narrow axis of a region of world half extent ``half`` (onto the nearer
        axis of a square one)."""
        thin, _, _ = thinnest_direction(self.obj_corners(), n_angles)
        if abs(half[0] - half[1]) < SQUARE_REGION_TOLERANCE:
            return math.remainder(-thin, math.pi / 2)
        narrow_axis = 0.0 if half[0] < half[1] else math.pi / 2
        return math.remainder(narrow_axis - thin, math.pi)

    def fit_yaw_change(self) -> float:
        """Yaw turn (rad) of the held object that fits its footprint into a narrow ``In`` region
        (a book into a caddy compartment); 0 when it fits as it is with ``FIT_CLEARANCE`` to spare
        on both axes, or the target is not a region.  A footprint that fits only just (a book in a
        square compartment) is aligned with the walls as well: at its grasp yaw it catches them."""
        half = self._narrow_region_half()
        if half is None:
            return 0.0
        corners = self.obj_corners()
        w_x = width_along(corners, np.array([1.0, 0.0, 0.0]))
        w_y = width_along(corners, np.array([0.0, 1.0, 0.0]))
        if w_x < 2 * half[0] - FIT_CLEARANCE and w_y < 2 * half[1] - FIT_CLEARANCE:
            return 0.0
        return self._yaw_onto_narrow_axis(half, 36)

    def fit_yaw_error(self) -> float:
        """Remaining yaw (rad, 1 degree resolution) that turns the held object's thinnest
        horizontal direction onto the narrow axis of an ``In`` region (0 for other targets);
        re-read every step while the object is carried and lowered (it can turn in the hand)."""
        half = self._narrow_region_half()
        return 0.0 if half is None else self._yaw_onto_narrow_axis(half, 180)

    def fit_clearance(self) -> float:
        """Smallest gap (m) per side between the aligned object's footprint and a narrow ``In``
        region (its world extent), used to keep the place jitter inside it."""
        half = np.sort(self._narrow_region_half()[:2])
        _, widths = footprint_widths(self.obj_corners(), 90)
        k = int(np.argmin(widths))
        thin, long_ = float(widths[k]), float(widths[(k + 45) % 90])
        return float(max(0.0, min(half[0] - thin / 2, half[1] - long_ / 2)))

    def roofed_target(self) -> RoofedRegion | None:
        """The goal region as a ``roofed.RoofedRegion`` (a shelf layer), or None."""
        return None if self.target is None else roofed_region(self.env, self.target, self._obj_geom_set)

    def clear_height(self, start_xy: np.ndarray, goal_xy: np.ndarray, margin: float) -> float:
        """Highest obstacle top in the corridor between two points (xy) of half-width ``margin``."""
        return corridor_height(self.env, [self.obj], start_xy, goal_xy, margin)

    # ------------------------------------------------------------------ the script
    def script(self) -> Iterator[np.ndarray]:
        for _ in range(self.max_attempts):
            if not self.holding():
                if (roofed := self.roofed_target()) is not None and (yield from lay_down_for_side_insertion(self, roofed)):
                    continue  # laid down for the layer (on its edge, or flat and pushed in)
                grasped = yield from self.grasp()
                if not grasped:
                    continue
            yield from self.transport_and_place()
            yield from hold(self.ctx, 4)  # let the object settle; the base class notices success
            if (tip := tip_plan(self)) is not None:  # standing, too tall for its region: lay it down
                yield from tip_over(self, tip)

    def grasp(self) -> Iterator[np.ndarray]:
        ctx = self.ctx
        if ctx.gripper > GRIPPER_OPEN or ctx.state().gripper_width < 0.06:
            yield from set_gripper(ctx, close=False, n=3, settle=6)
        st = ctx.state()
        lo, hi = self.obj_bounds()
        # rise first if the hand is low near the object (after a failed grasp or a release)
        if st.ee_pos[2] < hi[2] + 0.04:
            yield from move_to(ctx, Pose(st.ee_pos + np.array([0, 0, hi[2] + 0.06 - st.ee_pos[2]]), st.ee_rot), GRIPPER_OPEN, tol=0.015, max_steps=20)
        self.plan = self.plan_grasp()
        self.rest_height = float(hi[2] - lo[2])
        jitter = ctx.jitter_xy() * (0.0 if self.plan.steady else 1.0)
        hover = 0.05 + 0.02 * ctx.rng.random()

        def above() -> Pose:
            plan = self.plan_grasp_tracked()
            return Pose(plan.pos + jitter + np.array([0, 0, hover]), top_down_rotation(plan.yaw))

        def at() -> Pose:
            plan = self.plan_grasp_tracked()
            return Pose(plan.pos + jitter, top_down_rotation(plan.yaw))

        resting = RestingOn(ctx, self._finger_geoms, self.keep_off_geoms, at)
        yield from move_to(ctx, above, GRIPPER_OPEN, tol=0.02, rot_tol=0.2, max_steps=60, stop=resting)
        reached = yield from move_to(ctx, at, GRIPPER_OPEN, tol=0.006, rot_tol=0.1, max_steps=50, max_speed=0.6, stop=resting)
        if not reached and float(np.linalg.norm(at().pos - ctx.state().ee_pos)) > 0.012:
            side = self._note_failed_grasp()  # blocked on the way down (a finger on the object or a neighbour)
            if resting.latched and side is not None:  # on a kept-off fixture: never this side again
                self._blocked_yaws.append(side)
                st = ctx.state()
                yield from move_to(ctx, Pose(st.ee_pos + np.array([0, 0, 0.04]), st.ee_rot), GRIPPER_OPEN, tol=0.01, max_steps=12)
            return False
        yield from hold(ctx, 2, at)
        yield from set_gripper(ctx, close=True, n=5, target=at)
        if ctx.state().gripper_width < 0.004:
            self._note_failed_grasp()
            return False  # closed on nothing
        # lift a little and check the object came along
        z0 = self.obj_bounds()[0][2]
        st = ctx.state()
        lift_target = Pose(st.ee_pos + np.array([0, 0, 0.06]), st.ee_rot)
        yield from move_to(ctx, lift_target, GRIPPER_CLOSE, tol=0.01, max_steps=15, max_speed=0.4)
        rose = self.obj_bounds()[0][2] - z0
        if rose < 0.025 or not self.holding():
            self._note_failed_grasp()
            yield from set_gripper(ctx, close=False, n=3, settle=6)
            return False
        return True

    def _note_failed_grasp(self) -> float | None:
        """Record the failed plan's side (rim direction or yaw) and return it."""
        if self.plan is None:
            return None
        side = self.plan.phi if self.plan.rim else self.plan.yaw
        self._failed_yaws.append(side)
        return side

    def plan_grasp_tracked(self) -> GraspPlan:
        """The grasp plan moved with the object (``grasp.track_grasp``)."""
        assert self.plan is not None
        return track_grasp(self.env, self.obj, self.plan, self.obj_corners())

    def transport_and_place(self) -> Iterator[np.ndarray]:
        ctx = self.ctx
        self.lowered = False  # a failed attempt's place must not count for this one
        roofed = self.roofed_target()
        if roofed is not None:
            yield from insert_from_side(self, roofed)
            return
        if (lean := lean_plan(self)) is not None:  # standing on the floor it would not be inside
            yield from lean_place(self, lean)
            return
        lo, hi = self.obj_bounds()
        fit = abs(self.fit_yaw_change()) > 1e-6  # a narrow region the object must be turned into
        rot0 = ctx.state().ee_rot
        descend_speed = 0.7
        if fit:
            # closed loop on the object's own yaw (it may turn in the hand), a place jitter kept
            # well inside the clearance, and a slower insertion
            c = self.fit_clearance()
            self._place_jitter = np.clip(self._place_jitter, -0.3 * c, 0.3 * c)
            descend_speed = 0.35

        def rot_now() -> np.ndarray:
            if not fit:
                return rot0
            return rotz(self.fit_yaw_error()) @ ctx.state().ee_rot

        radius = 0.5 * float(max(hi[0] - lo[0], hi[1] - lo[1]))

        def offset() -> float:  # grip site above the object's bottom
            return float(ctx.state().ee_pos[2] - self.obj_bounds()[0][2])

        start_xy = ctx.state().ee_pos[:2].copy()
        goal_obj_xy = self.place_xy()
        # grip site offset from the object's centre (xy) so that the object lands on the target
        def ref_xy() -> np.ndarray:
            # LIBERO's predicates test the object's body origin, not its bounding box; into a
            # narrow region, though, the walls constrain the footprint: centre that (the origin
            # of a book lies off its middle) and the origin stays inside with the footprint
            if fit:
                blo, bhi = self.obj_bounds()
                return (blo[:2] + bhi[:2]) / 2
            return body_pos(self.env, self.obj)[:2]

        def hand_xy() -> np.ndarray:
            return self.place_xy() + (ctx.state().ee_pos[:2] - ref_xy())

        carry_bottom = max(self.clear_height(start_xy, goal_obj_xy, radius + 0.04), self.place_bottom_z(goal_obj_xy, 1.6)) + 0.05
        carry_bottom = min(carry_bottom, 1.35)

        def up() -> Pose:
            st = ctx.state()
            return Pose(np.array([st.ee_pos[0], st.ee_pos[1], carry_bottom + offset()]), rot_now())

        def over() -> Pose:
            xy = hand_xy()
            return Pose(np.array([xy[0], xy[1], carry_bottom + offset()]), rot_now())

        grip_offset: list[np.ndarray] = []

        def down() -> Pose:
            # the hand-object offset is taken once the descent starts and may then change by at
            # most ~1 cm: when the object catches on something (a compartment wall) and pivots in
            # the hand, re-reading it every step makes the hand chase the object's origin away
            now = ctx.state().ee_pos[:2] - ref_xy()
            if not grip_offset:
                grip_offset.append(now)
            off = grip_offset[0] + np.clip(now - grip_offset[0], -0.01, 0.01)
            xy = self.place_xy() + off
            bottom = self.place_bottom_z(self.place_xy(), carry_bottom - 0.005)
            z = bottom + offset()
            if fit and abs(self.fit_yaw_error()) > 0.06:  # not aligned yet: do not go lower
                z = max(z, ctx.state().ee_pos[2])
            return Pose(np.array([xy[0], xy[1], z]), rot_now())

        # out from under a kept-off fixture first (an opened drawer over the object): straight up hits it
        held_lo, held_hi = self.obj_bounds()
        st = ctx.state()
        escape = None if not self.keep_off_geoms else overhead_escape(
            geom_corners(self.env, sorted(self.keep_off_geoms)), obstacle_corners(self.env, exclude=[self.obj]),
            held_lo, held_hi, carry_bottom + held_hi[2] - held_lo[2],
            hand=HeldBy(st.ee_pos.copy(), finger_axis(st.ee_rot), carry_bottom + offset()))
        if escape is not None and np.any(escape):
            yield from move_to(ctx, Pose(st.ee_pos + escape, st.ee_rot), GRIPPER_CLOSE, tol=0.008, max_steps=30, max_speed=0.5)
        if ctx.state().ee_pos[2] < carry_bottom + offset() - 0.02:
            yield from move_to(ctx, up, GRIPPER_CLOSE, tol=0.02, max_steps=40)
        yield from move_to(ctx, over, GRIPPER_CLOSE, tol=0.012, rot_tol=0.05 if fit else 0.08, max_steps=80)
        descent_steps, used = (50 if not fit else 80), [0]
        reached = yield from counted(move_to(ctx, down, GRIPPER_CLOSE, tol=0.008, max_steps=descent_steps, max_speed=descend_speed), used)
        if (not reached and used[0] >= descent_steps and self.pred.name == "on" and self.holding()
                and self.obj_bounds()[0][2] > self.place_bottom_z(self.place_xy(), carry_bottom - 0.005) + 0.02):
            # the descent ran out of steps well above the release height (a long way down from a
            # high carry, slowed where the arm is stretched far out): released there, the object
            # drops and can tip off its target (libero_goal 8, init 1: a bowl 4 cm above the plate).
            # Only for ``On``: an object caught on a container's walls drops in when let go; and
            # only when the steps ran out (a blocked descent is not pushed on).
            yield from move_to(ctx, down, GRIPPER_CLOSE, tol=0.008, max_steps=40, max_speed=descend_speed)
        self.lowered = True
        if not self.holding():
            return
        yield from hold(ctx, 2)
        yield from self.release()

    def release(self) -> Iterator[np.ndarray]:
        """Open the hand where it is, free the fingers if the object clings to them, retreat up.

        (Rim grasps used to move toward the object's centre while opening; the fingers release
        only a few steps after the label flips, so that dragged a bowl ~2 cm off its place.)"""
        ctx = self.ctx
        st = ctx.state()
        target = Pose(st.ee_pos.copy(), st.ee_rot)
        yield from set_gripper(ctx, close=False, n=4, target=target, settle=12)
        yield from self.free_fingers()
        yield from retreat(ctx, dz=0.07 + 0.02 * ctx.rng.random(), max_steps=20)

    def free_fingers(self, tries: int = 3) -> Iterator[np.ndarray]:
        """After opening: make sure the object stays behind when the hand rises.

        A finger pad can stay pressed against the object after opening (or hook under an
        overhang, such as a milk carton's gable roof), and then friction carries the object up
        with the open hand and drops it outside the target.  While a finger still touches the
        object, centre the open fingers on it along the finger axis; then lift a little and, if
        the object came along, go back down and centre again."""
        ctx = self.ctx
        for _ in range(tries):
            if any(self.touching()):
                # a pad's top edge can sit under an overhang (the object hangs on it): lower the
                # open hand until the object rests on its support and the hand slides down past it
                # (fingertips stay above the object's bottom), then centre the fingers on it
                yield from self._slide_down()
                yield from self._centre_fingers()
            z0 = self.obj_bounds()[0][2]
            st = ctx.state()
            up = Pose(st.ee_pos + np.array([0.0, 0.0, 0.025]), st.ee_rot)
            yield from move_to(ctx, up, GRIPPER_OPEN, tol=0.006, max_steps=10, max_speed=0.3)
            if self.obj_bounds()[0][2] - z0 < 0.008 and not any(self.touching()):
                return
            # the object rose with the hand (or still touches it): back down and centre again
            st = ctx.state()
            down = Pose(st.ee_pos - np.array([0.0, 0.0, 0.02]), st.ee_rot)
            yield from move_to(ctx, down, GRIPPER_OPEN, tol=0.006, max_steps=8, max_speed=0.3)

    def _slide_down(self, slip: float = 0.006, max_steps: int = 14) -> Iterator[np.ndarray]:
        ctx = self.ctx
        st = ctx.state()
        rot = st.ee_rot
        gap0 = st.ee_pos[2] - self.obj_bounds()[0][2]
        for _ in range(max_steps):
            st = ctx.state()
            bottom = self.obj_bounds()[0][2]
            gap = st.ee_pos[2] - bottom
            if gap0 - gap > slip or st.ee_pos[2] + FINGER_Z_LO < bottom + 0.01:
                return
            target = Pose(np.array([st.ee_pos[0], st.ee_pos[1], st.ee_pos[2] - 0.01]), rot)
            yield ctx.action_to(target, GRIPPER_OPEN, max_speed=0.25)

    def _centre_fingers(self) -> Iterator[np.ndarray]:
        ctx = self.ctx
        st = ctx.state()
        u = st.ee_rot[:, 0].copy()
        u[2] = 0.0
        n = float(np.linalg.norm(u))
        if n < 1e-6:
            return
        u /= n
        # the object's extent along the finger axis at the pads' height
        corners = self.obj_corners()
        z = st.ee_pos[2]
        near = (corners[..., 2].min(axis=1) < z + 0.03) & (corners[..., 2].max(axis=1) > z - 0.015)
        pts = corners[near] if near.any() else corners
        proj = pts[..., :2].reshape(-1, 2) @ u[:2]
        mid = 0.5 * (float(proj.max()) + float(proj.min()))
        shift = mid - float(st.ee_pos[:2] @ u[:2])
        target = Pose(st.ee_pos + u * shift, st.ee_rot)

        yield from move_to(ctx, target, GRIPPER_OPEN, tol=0.003, max_steps=8, max_speed=0.2)

    def post_ready(self) -> bool:
        # the goal region is often entered on the way down (a basket, a bowl): finish lowering first
        # (a tall object dropped from there tips over); a one-step contact flicker is no release (libero_90
        # 77 dropped a book on one); count steps, not calls (a SequenceExpert and its part both ask)
        if self.lowered or self.holding():
            self._unheld_since = None
            return self.lowered
        if self._unheld_since is None or self.n_steps - self._unheld_checked > 1:
            self._unheld_since = self.n_steps  # a new run: the last check was not the step before
        self._unheld_checked = self.n_steps
        return self.n_steps - self._unheld_since >= UNHELD_CONFIRM_STEPS - 1

    def post_success_script(self) -> Iterator[np.ndarray]:
        # the goal often starts to hold while the hand is opening (the object settles onto its
        # support as the grip relaxes): the label is open then but the fingers are not, and
        # rising at once carries the object up with them
        opening = self.ctx.state().gripper_width < MAX_GRIPPER_WIDTH - 0.01
        if self.ctx.gripper > GRIPPER_OPEN or opening or any(self.touching()):  # (holding implies touching)
            yield from self.release()
        else:
            yield from retreat(self.ctx, dz=0.05, max_steps=15)
        while True:
            yield self.ctx.action_to(self.ctx.hold_pose(), GRIPPER_OPEN)


def _claims(env, pred: GoalPredicate) -> bool:
    """A movable object to be put on/in something (objects, fixtures or regions)."""
    if pred.name not in ("on", "in") or pred.target is None:
        return False
    inner = env.raw.env
    return pred.subject in inner.objects_dict and (
        pred.target in inner.objects_dict or pred.target in inner.fixtures_dict or pred.target in inner.object_sites_dict
    )


@register_expert("pick_place", claims=_claims, priority=0)
def build_pick_place(env, pred: GoalPredicate, ctx: ExpertContext, **kwargs) -> PickPlaceExpert:
    return PickPlaceExpert(env, pred, ctx, **kwargs)
