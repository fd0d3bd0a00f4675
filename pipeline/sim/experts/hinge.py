"""The hinge expert: ``(Open x)`` / ``(Close x)`` / ``(TurnOn x)`` / ``(TurnOff x)`` for a fixture
whose first joint is a hinge (the microwave door, the stove knob).

Dispatch is on the predicate and on the joint type of its argument, never on task names.
Closing / turning pushes the moving body with the fingertips along the tangent of its arc
(following the body as it turns); opening a closed door pinches the handle and carries it along
the arc, turning the hand with the door, then pushes the rest of the way.  Near the edge of the
arm's reach the hand leans its fingertips away from the robot.

Everything is closed loop: every target is recomputed from the sim each step (so DART-style noise
on executed actions is corrected), motions decelerate into contact, gripper changes ramp over
several steps, and the waypoints and dwell times are jittered from the demo's rng.  The joint
conventions (which sign of qpos opens or turns on, the thresholds) are LIBERO's own
(``articulation``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Iterator

import numpy as np

from pipeline.sim.experts.articulation import (
    Articulation,
    articulation,
    beyond,
    coast_stop,
    first_joint_kind,
    handle_geom,
    joint_anchor_axis,
    joint_qpos,
    joint_qvel,
    moving_geoms,
)
from pipeline.sim.experts.geometry import (
    TIP_HALF,
    closer_finger_sign,
    grip_for_tip,
    grip_frame,
    rotate_about_axis,
    rotation_about_axis,
    tilted_approach,
)
from pipeline.sim.experts.goals import GoalPredicate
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
from pipeline.sim.experts.scene import geom_bounds, geom_corners, robot_base

#: Horizontal distances (m) from the robot's base beyond which the hand leans its fingertips away
#: from the robot, up to ``REACH_TILT`` rad at ``REACH_MAX`` (the Panda's wrist reaches ~0.8 m).
REACH_EASY, REACH_MAX, REACH_TILT = 0.70, 0.84, 0.6
#: Fraction of the way to the open threshold a door is carried by its handle before pushing.
CARRY_FRACTION = 0.7
#: The hand leaves a body that reached its goal only once the body has turned slower than
#: ``REST_SPEED`` (rad/s) for ``REST_STILL_STEPS`` steps in a row, or after ``REST_WAIT_STEPS``
#: steps: a heavy knob (LIBERO's stove knob: 1 kg m^2, damping 1) coasts on for ~1 s after a push
#: and bounces off its joint limit.
REST_SPEED, REST_STILL_STEPS, REST_WAIT_STEPS = 0.005, 5, 40
#: Goal windows (rad or m) narrower than this are aimed at 90 % of the way to their far end
#: (``coast_target``).
NARROW_WINDOW = 0.05


@dataclass
class BodyPoint:
    """A point (and optionally a hand orientation) fixed in a moving body's frame."""

    body_id: int
    local: np.ndarray  #: (3,) in the body frame
    local_rot: np.ndarray | None = None  #: (3, 3) hand rotation in the body frame

    @classmethod
    def at(cls, env, body_id: int, world: np.ndarray, rot: np.ndarray | None = None) -> "BodyPoint":
        data = env.sim.data._data
        r = np.array(data.xmat[body_id]).reshape(3, 3)
        x = np.array(data.xpos[body_id])
        return cls(body_id, r.T @ (np.asarray(world) - x), None if rot is None else r.T @ np.asarray(rot))

    def world(self, env) -> tuple[np.ndarray, np.ndarray | None]:
        data = env.sim.data._data
        r = np.array(data.xmat[self.body_id]).reshape(3, 3)
        x = np.array(data.xpos[self.body_id])
        return x + r @ self.local, None if self.local_rot is None else r @ self.local_rot


class HingeExpert(ScriptedExpert):
    """Turn a hinged body (door, knob) to the goal: push it along its arc with the fingertips, or,
    to open a closed door, pinch its handle and carry it along the arc turning the hand with it."""

    max_attempts = 4
    #: where along the body (fraction of its reach from the hinge) a push is applied
    push_radius = 0.75
    #: carrot ahead of the contact along the arc (metres of arc)
    carrot = 0.03

    def __init__(self, env, art: Articulation, act: bool, ctx: ExpertContext, *, grasp: bool, **kwargs) -> None:
        super().__init__(env, ctx.rng, ctx.cfg, ctx=ctx, **kwargs)
        self.art = art
        self.grasp_handle = grasp
        lo, hi = (art.act_threshold, art.act_limit) if act else (art.rest_threshold, art.rest_limit)
        self.target_q = lo + (hi - lo) * float(ctx.rng.uniform(0.1, 0.3) if act else ctx.rng.uniform(0.4, 0.8))
        #: where a push lets the body coast to: the target, or, for a goal window (LIBERO's range,
        #: threshold to far end) narrower than ``NARROW_WINDOW``, 90 % of the way to its far end
        #: (the stove knob's "off" range ends at its joint limit: hitting it bounces the knob back,
        #: and the hand leaving nudges it a little)
        self.coast_target = lo + 0.9 * (hi - lo) if abs(hi - lo) < NARROW_WINDOW else self.target_q
        self.direction = art.sign if act else -art.sign
        self._radius_jitter = float(ctx.rng.uniform(-0.05, 0.05))
        self._stand_off = 0.035 + float(ctx.rng.uniform(0.0, 3.0)) * ctx.cfg.waypoint_jitter_m
        #: steps the goal has held while waiting for the body to come to rest (``post_ready``)
        self._waited_for_rest = 0
        self._still_steps = 0  #: consecutive steps the body has been still (``at_rest``)
        self._rest_checked_at = -1  #: the step ``_still_steps`` was last counted at

    def q(self) -> float:
        return joint_qpos(self.env, self.art)

    def reached(self) -> bool:
        return beyond(self.q(), self.target_q, self.direction)

    # -- geometry ---------------------------------------------------------------------------------
    def hinge(self) -> tuple[np.ndarray, np.ndarray]:
        anchor, axis = joint_anchor_axis(self.env, self.art)
        return anchor, axis / np.linalg.norm(axis)

    def tangent(self, point: np.ndarray) -> np.ndarray:
        """Unit direction ``point`` moves in as the joint turns toward the goal."""
        anchor, axis = self.hinge()
        t = np.cross(axis, np.asarray(point) - anchor) * self.direction
        return t / np.linalg.norm(t)

    def plan_push(self) -> tuple[BodyPoint, np.ndarray]:
        """Contact point on the face the push acts on, at ``push_radius`` of the body's reach, and
        the body's vertical extent there."""
        anchor, axis = self.hinge()
        per_geom = geom_corners(self.env, moving_geoms(self.env, self.art))  # (G, 8, 3)
        # only the parts reaching (nearly) the body's top can be caught by a fingertip: a knob's
        # grip ridge, not its low round rim (pushing a round rim along its tangent turns nothing)
        tops = per_geom[..., 2].max(axis=1)
        per_geom = per_geom[tops >= tops.max() - 0.012]
        corners = per_geom.reshape(-1, 3)
        rel = corners - anchor
        radial = rel - np.outer(rel @ axis, axis)
        dist = np.linalg.norm(radial, axis=1)
        u = radial[int(np.argmax(dist))] / dist.max()
        r = float(dist.max()) * (self.push_radius + self._radius_jitter)
        point = anchor + u * r
        t = self.tangent(point)
        # geoms spanning that radius: the face behind them (against the push direction)
        along = (per_geom - anchor) @ u  # (G, 8)
        spans = (along.min(axis=1) <= r + 0.01) & (along.max(axis=1) >= r - 0.01)
        near = per_geom[spans].reshape(-1, 3)
        face = float(((near - point) @ t).min())
        z_lo, z_hi = float(near[:, 2].min()), float(near[:, 2].max())
        contact = point + t * face
        contact[2] = max(z_lo + 0.012, z_hi - 0.025)
        return BodyPoint.at(self.env, self.art.body_id, contact), np.array([z_lo, z_hi])

    def hand_rot(self, contact: np.ndarray, *, lean: bool = False) -> np.ndarray:
        """Fingers along the radius (the closed fingertips' thin side pushes), pointing down, or,
        with ``lean``, leaning away from the robot where the contact is near the arm's reach (the
        fingertips then reach ~10 cm beyond the wrist)."""
        anchor, axis = self.hinge()
        radial = np.asarray(contact) - anchor
        radial = radial - axis * float(radial @ axis)
        approach = np.array([0.0, 0.0, -1.0])
        if lean:
            out = np.asarray(contact) - robot_base(self.env)
            out[2] = 0.0
            reach = float(np.linalg.norm(out))
            tilt = REACH_TILT * float(np.clip((reach - REACH_EASY) / (REACH_MAX - REACH_EASY), 0.0, 1.0))
            if tilt > 0:
                approach = tilted_approach(out, tilt)
        finger = closer_finger_sign(radial, approach, self.ctx.state().ee_rot, self.ctx.wrist())
        return grip_frame(approach, finger)

    # -- the script -------------------------------------------------------------------------------
    def script(self) -> Iterator[np.ndarray]:
        self._waited_for_rest = 0  # a restart (the goal was lost) waits for rest afresh
        for _ in range(self.max_attempts):
            if self.grasp_handle and not beyond(self.q(), self.art.rest_threshold, -self.direction):
                # a door that is already ajar: pushing from behind its free edge is easier
                self.grasp_handle = False
            if self.grasp_handle:
                yield from self.carry_handle()
            else:
                yield from self.push_along_arc()
            # let the body coast to rest (``push_along_arc`` stops early for that), the hand still
            still = self.ctx.hold_pose()
            self._still_steps = 0
            for _ in range(REST_WAIT_STEPS):
                if self.at_rest():
                    break
                yield self.ctx.action_to(still)
            if self.reached():
                yield from hold_forever(self.ctx)
            yield from back_off(self.ctx, self.away(), up=0.05, out=0.03)

    def push_along_arc(self) -> Iterator[np.ndarray]:
        ctx = self.ctx
        contact, _ = self.plan_push()
        anchor, axis = self.hinge()
        r = float(np.linalg.norm((contact.world(self.env)[0] - anchor) - axis * ((contact.world(self.env)[0] - anchor) @ axis)))
        carrot_angle = self.carrot / max(r, 0.02)

        def tip_pose(back: float, up: float = 0.0, ahead: float = 0.0) -> Pose:
            p, _ = contact.world(self.env)
            a, k = self.hinge()
            if ahead:
                p = rotate_about_axis(p, a, k, self.direction * ahead)
            t = self.tangent(p)
            tip = p - t * (TIP_HALF + back) + np.array([0.0, 0.0, up])
            rot = self.hand_rot(p, lean=True)
            return Pose(grip_for_tip(tip, rot), rot)

        # near the edge of the arm's reach (a leaning hand) come in low: a high hover is out of reach
        p0, _ = contact.world(self.env)
        far = float(np.linalg.norm((p0 - robot_base(self.env))[:2])) > REACH_EASY
        hover = 0.03 if far else 0.07
        above = lambda: tip_pose(self._stand_off, hover)  # noqa: E731
        pre = lambda: tip_pose(self._stand_off)  # noqa: E731
        yield from ramp_gripper_moving(ctx, close=True, n=6, target=above)
        yield from move_to(ctx, above, GRIPPER_CLOSE, tol=0.012, rot_tol=0.15, max_steps=70)
        yield from move_to(ctx, pre, GRIPPER_CLOSE, tol=0.007, rot_tol=0.1, max_steps=40, max_speed=0.4)
        yield from hold(ctx, 2, pre)
        stalled, q_last = 0, self.q()
        coasting: Pose | None = None
        for _ in range(300):
            if self.reached():
                return
            # hold the hand still while the body would coast to the goal by itself (a heavy body
            # pushed until it reaches the goal runs past it into the joint limit, and rebounds);
            # push on once it has slowed short of the goal
            if beyond(coast_stop(self.env, self.art), self.coast_target, self.direction):
                coasting = coasting or ctx.hold_pose()
                yield ctx.action_to(coasting, GRIPPER_CLOSE)
                q_last, stalled = self.q(), 0
                continue
            coasting = None
            yield ctx.action_to(tip_pose(0.0, ahead=carrot_angle), GRIPPER_CLOSE, max_speed=0.35)
            q = self.q()
            st = ctx.state()
            p, _ = contact.world(self.env)
            gap = float((st.ee_pos - p) @ self.tangent(p)) + TIP_HALF
            # stalled only counts once the fingertips are at the face (not while closing in)
            stalled = stalled + 1 if abs(q - q_last) < 1e-3 and gap > -0.006 else 0
            q_last = q
            # lost contact: the hand passed the body (slipped over or around it)
            if gap > 0.03 or stalled > 15:
                return

    def carry_handle(self) -> Iterator[np.ndarray]:
        ctx = self.ctx
        probe = self.tangent(self.plan_push()[0].world(self.env)[0])  # the way the handle side moves
        bar = handle_geom(self.env, self.art, probe)
        lo, hi = geom_bounds(self.env, bar)
        centre = (lo + hi) / 2
        grip = np.array([centre[0], centre[1], hi[2] - 0.015 - 0.004 * float(ctx.rng.random())])
        rot = self.hand_rot(grip)
        handle = BodyPoint.at(self.env, self.art.body_id, grip, rot)

        def at_handle(back: float = 0.0, up: float = 0.0, ahead: float = 0.0) -> Pose:
            p, r = handle.world(self.env)
            a, k = self.hinge()
            if ahead:
                turn = rotation_about_axis(k, self.direction * ahead)
                p = a + turn @ (p - a)
                r = turn @ r
            t = self.tangent(p)
            return Pose(p + t * back + np.array([0.0, 0.0, up]), r)

        above = lambda: at_handle(0.0, 0.07)  # noqa: E731
        at = lambda: at_handle()  # noqa: E731
        if ctx.gripper > GRIPPER_OPEN or ctx.state().gripper_width < 0.06:
            yield from ramp_gripper_moving(ctx, close=False, n=4, target=above)
        yield from move_to(ctx, above, GRIPPER_OPEN, tol=0.01, rot_tol=0.12, max_steps=70)
        yield from move_to(ctx, at, GRIPPER_OPEN, tol=0.005, rot_tol=0.08, max_steps=40, max_speed=0.3)
        yield from hold(ctx, 2, at)
        yield from ramp_gripper_moving(ctx, close=True, n=6, target=at)
        for _ in range(ctx.steps(4)):
            yield ctx.action_to(at(), GRIPPER_CLOSE)
        anchor, axis = self.hinge()
        p0, _ = handle.world(self.env)
        r = float(np.linalg.norm((p0 - anchor) - axis * ((p0 - anchor) @ axis)))
        carrot_angle = self.carrot / max(r, 0.02)
        stalled, q_last = 0, self.q()
        # carry only part of the way: a door handle swings out of the arm's reach well before a
        # door is open; the rest is a push on the door's inner face (``push_along_arc``)
        carry_q = self.art.rest_limit + CARRY_FRACTION * (self.art.act_threshold - self.art.rest_limit)
        for _ in range(220):
            if self.reached() or beyond(self.q(), carry_q, self.direction):
                return
            yield ctx.action_to(at_handle(ahead=carrot_angle), GRIPPER_CLOSE, max_speed=0.35)
            q = self.q()
            stalled = stalled + 1 if abs(q - q_last) < 1e-3 else 0
            q_last = q
            p, _ = handle.world(self.env)
            if float(np.linalg.norm(ctx.state().ee_pos - p)) > 0.04 or stalled > 15:
                return  # the handle slipped out of the hand

    def away(self) -> np.ndarray:
        """Direction that leaves the body alone: behind a pushed face (against the push), but in
        front of a carried handle (it sticks out on the side the door moves toward)."""
        t = self.tangent(self.ctx.state().ee_pos)
        return t if self.grasp_handle else -t

    def at_rest(self) -> bool:
        """Whether the body has been still for ``REST_STILL_STEPS`` steps (counted once per step,
        however often it is asked)."""
        if self._rest_checked_at != self.n_steps:
            self._rest_checked_at = self.n_steps
            self._still_steps = self._still_steps + 1 if abs(joint_qvel(self.env, self.art)) < REST_SPEED else 0
        return self._still_steps >= REST_STILL_STEPS

    def post_ready(self) -> bool:
        self._waited_for_rest += 1
        return self.at_rest() or self._waited_for_rest > REST_WAIT_STEPS

    def post_success_script(self) -> Iterator[np.ndarray]:
        # a pushing fingertip first leaves the face it pushed (``back_off(separate=...)``)
        separate = 0.0 if self.grasp_handle else 0.02
        yield from back_off(self.ctx, self.away(), up=0.05 + 0.02 * self.rng.random(), out=0.04, separate=separate)
        yield from hold_forever(self.ctx)


def _claims_hinge(env, pred: GoalPredicate) -> bool:
    return pred.name in ("open", "close", "turnon", "turnoff") and first_joint_kind(env, pred.subject) == "hinge"


@register_expert("hinge", claims=_claims_hinge, priority=10)
def build_hinge(env, pred: GoalPredicate, ctx: ExpertContext, **kwargs) -> HingeExpert:
    act = pred.name in ("open", "turnon")
    art = articulation(env, pred.subject, pred.name)
    # a closed door is opened by its handle; knobs and closing are pushes
    return HingeExpert(env, art, act, ctx, grasp=pred.name == "open", **kwargs)
