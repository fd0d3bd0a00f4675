"""Experts for articulated fixtures: drawers (slide joints), microwave doors and stove knobs (hinges).

Goal predicates handled (dispatch is on the predicate and on the joint type of its argument, never
on task names):
- ``(Open r)`` / ``(Close r)`` where ``r`` carries slide joints (a cabinet drawer region):
  ``DrawerExpert``.  Opening presses the closed fingertips onto the top of the drawer's handle bar
  (the drawer body's collision geom that sticks out furthest along the opening axis) with the hand
  tilted toward the cabinet, and drags the drawer out by friction; closing pushes the bar's front.
  Why not a pinch grasp: the gap between the bar and the drawer front (~1.6 cm) is narrower than a
  finger, and the drawer above covers the bar from the top, so a top-down pinch either hits the
  cabinet or the bar above.  Measured here: the tilted press-and-drag opens top, middle and bottom
  drawers reliably.
- ``(Open x)`` / ``(Close x)`` where ``x`` is a fixture with hinge joints (the microwave) and
  ``(TurnOn x)`` / ``(TurnOff x)`` (the stove knob): ``HingeExpert``.  Closing / turning pushes
  the moving body with the fingertips along the tangent of its arc (following the body as it
  turns); opening a closed door pinches the handle and carries it along the arc, turning the hand
  with the door.
- ``(In obj r)`` where ``r`` is a region inside a closed drawer: ``DrawerThenPlaceExpert`` opens the
  drawer, then runs the pick-and-place expert into the region.

Everything is closed loop: every target is recomputed from the sim each step (so DART-style noise
on executed actions is corrected), motions decelerate into contact, gripper changes ramp over
several steps, and the waypoints and dwell times are jittered from the demo's rng.

The joint conventions (which sign of qpos opens, the open/closed thresholds) are LIBERO's own: they
are read from the fixture's ``object_properties["articulation"]`` ranges.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, Iterator

import mujoco
import numpy as np

from pipeline.core.errors import ValidationError
from pipeline.sim.experts import register_expert
from pipeline.sim.experts.goals import GoalPredicate, predicate_holds
from pipeline.sim.experts.primitives import (
    GRIPPER_CLOSE,
    GRIPPER_OPEN,
    ExpertContext,
    Pose,
    ScriptedExpert,
    aabb,
    current_yaw,
    geom_corners,
    hold,
    move_to,
    nearest_equivalent_yaw,
    rotation_error,
    top_down_rotation,
)

#: Fingertip reach below the grip site along the approach axis (measured on LIBERO's Panda).
TIP_BELOW_GRIP = 0.009
#: Half thickness of the closed fingertips across the finger axis.
TIP_HALF = 0.01

# ------------------------------------------------------------------------------------------------
# Pure geometry
# ------------------------------------------------------------------------------------------------


def grip_frame(approach: np.ndarray, finger: np.ndarray) -> np.ndarray:
    """Grip-site rotation whose z axis is ``approach`` and whose fingers open along ``finger``.

    Columns are the site's (x, y, z) axes: x = finger axis (orthogonalised against the approach),
    y = z cross x, matching ``primitives.top_down_rotation``'s convention.
    """
    z = np.asarray(approach, dtype=np.float64)
    z = z / np.linalg.norm(z)
    x = np.asarray(finger, dtype=np.float64)
    x = x - z * float(x @ z)
    nx = float(np.linalg.norm(x))
    if nx < 1e-9:
        raise ValueError(f"finger axis {finger} is parallel to the approach axis {approach}")
    x = x / nx
    return np.stack([x, np.cross(z, x), z], axis=1)


def tilted_approach(lean_dir: np.ndarray, tilt: float) -> np.ndarray:
    """A downward approach axis leaning by ``tilt`` rad toward the horizontal ``lean_dir``."""
    d = np.asarray(lean_dir, dtype=np.float64).copy()
    d[2] = 0.0
    d = d / np.linalg.norm(d)
    return np.array([0.0, 0.0, -math.cos(tilt)]) + d * math.sin(tilt)


def horizontal_perpendicular(direction: np.ndarray) -> np.ndarray:
    """The horizontal unit vector perpendicular to ``direction`` (rotated +90 degrees about z)."""
    d = np.asarray(direction, dtype=np.float64)
    v = np.array([-d[1], d[0], 0.0])
    return v / np.linalg.norm(v)


def rotate_about_axis(point: np.ndarray, anchor: np.ndarray, axis: np.ndarray, angle: float) -> np.ndarray:
    """``point`` rotated by ``angle`` rad about the line through ``anchor`` along ``axis`` (Rodrigues)."""
    k = np.asarray(axis, dtype=np.float64)
    k = k / np.linalg.norm(k)
    v = np.asarray(point, dtype=np.float64) - anchor
    c, s = math.cos(angle), math.sin(angle)
    return anchor + v * c + np.cross(k, v) * s + k * float(k @ v) * (1 - c)


def rotation_about_axis(axis: np.ndarray, angle: float) -> np.ndarray:
    """3x3 rotation matrix of ``angle`` rad about ``axis``."""
    k = np.asarray(axis, dtype=np.float64)
    k = k / np.linalg.norm(k)
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(angle) * kx + (1 - math.cos(angle)) * kx @ kx


def grip_for_tip(tip: np.ndarray, rot: np.ndarray) -> np.ndarray:
    """Grip-site position that puts the fingertips at ``tip`` for a hand orientation ``rot``."""
    return np.asarray(tip, dtype=np.float64) - np.asarray(rot)[:, 2] * TIP_BELOW_GRIP


def closer_finger_sign(finger: np.ndarray, approach: np.ndarray, current_rot: np.ndarray) -> np.ndarray:
    """``finger`` or ``-finger`` (the same parallel-jaw hand), whichever needs the smaller turn."""
    best, best_err = None, None
    for sign in (1.0, -1.0):
        rot = grip_frame(approach, sign * np.asarray(finger))
        err = float(np.linalg.norm(rotation_error(rot, current_rot)))
        if best_err is None or err < best_err:
            best, best_err = sign * np.asarray(finger, dtype=np.float64), err
    assert best is not None
    return best


#: Horizontal distances (m) from the robot's base beyond which the hand leans its fingertips away
#: from the robot, up to ``REACH_TILT`` rad at ``REACH_MAX`` (the Panda's wrist reaches ~0.8 m).
REACH_EASY, REACH_MAX, REACH_TILT = 0.70, 0.84, 0.6
#: Fraction of the way to the open threshold a door is carried by its handle before pushing.
CARRY_FRACTION = 0.7

# ------------------------------------------------------------------------------------------------
# Reading articulations from the sim
# ------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Articulation:
    """One joint of a fixture and LIBERO's meaning of its positions."""

    fixture: str  #: the fixture object's name (e.g. ``wooden_cabinet_1``)
    joint: str  #: MuJoCo joint name
    joint_id: int
    qpos_adr: int
    kind: str  #: "slide" or "hinge"
    body_id: int  #: the moving body
    #: +1 if the action (open / turn on) increases qpos, -1 if it decreases it
    sign: float
    #: qpos beyond which the action's predicate holds (LIBERO's threshold) and the far end
    act_threshold: float
    act_limit: float
    #: qpos beyond which the reverse predicate (close / turn off) holds, and its far end
    rest_threshold: float
    rest_limit: float


def _ranges(props: dict, action: str) -> tuple[list[float], list[float]]:
    if action in ("open", "close"):
        return list(props.get("default_open_ranges") or []), list(props.get("default_close_ranges") or [])
    return list(props.get("default_turnon_ranges") or []), list(props.get("default_turnoff_ranges") or [])


def articulation_joints(env, name: str) -> tuple[str, list[str]]:
    """(fixture name, joint names) behind a predicate argument: a region site or a fixture."""
    inner = env.raw.env
    if name in inner.object_sites_dict and getattr(inner.object_sites_dict[name], "joints", None):
        state = inner.object_states_dict.get(name)
        parent = getattr(state, "parent_name", None)
        return str(parent), list(inner.object_sites_dict[name].joints)
    if name in inner.fixtures_dict:
        return name, list(getattr(inner.get_object(name), "joints", []) or [])
    return name, []


def joint_kind(env, joint: str) -> str | None:
    model = env.sim.model._model
    jid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, joint)
    if jid < 0:
        return None
    t = int(model.jnt_type[jid])
    return {int(mujoco.mjtJoint.mjJNT_SLIDE): "slide", int(mujoco.mjtJoint.mjJNT_HINGE): "hinge"}.get(t)


def articulation(env, name: str, action: str) -> Articulation:
    """The articulation a predicate ``(action name)`` acts on (``action``: open/close/turnon/turnoff)."""
    fixture, joints = articulation_joints(env, name)
    if not joints:
        raise ValidationError(f"{env.task.suite}/{env.task.name}: {name!r} has no joints to {action}")
    joint = joints[0]
    model = env.sim.model._model
    jid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, joint)
    kind = joint_kind(env, joint)
    if jid < 0 or kind is None:
        raise ValidationError(f"{env.task.suite}/{env.task.name}: joint {joint!r} of {name!r} is not a slide or hinge")
    props = env.raw.env.get_object(fixture).object_properties["articulation"]
    base = "open" if action in ("open", "close") else "turnon"
    act_r, rest_r = _ranges(props, base)
    if not act_r or not rest_r:
        raise ValidationError(f"{env.task.suite}/{env.task.name}: {fixture!r} has no {base} ranges")
    sign = 1.0 if np.mean(act_r) > np.mean(rest_r) else -1.0
    # LIBERO's predicates compare against the range end nearest the other state
    act_threshold = min(act_r) if sign > 0 else max(act_r)
    act_limit = max(act_r) if sign > 0 else min(act_r)
    rest_threshold = max(rest_r) if sign > 0 else min(rest_r)
    rest_limit = min(rest_r) if sign > 0 else max(rest_r)
    return Articulation(
        fixture=fixture,
        joint=joint,
        joint_id=int(jid),
        qpos_adr=int(model.jnt_qposadr[jid]),
        kind=kind,
        body_id=int(model.jnt_bodyid[jid]),
        sign=sign,
        act_threshold=float(act_threshold),
        act_limit=float(act_limit),
        rest_threshold=float(rest_threshold),
        rest_limit=float(rest_limit),
    )


def robot_base(env) -> np.ndarray:
    """World position of the robot's base (its reach is measured from here)."""
    robot = env.raw.env.robots[0]
    return np.array(env.sim.data.body_xpos[env.sim.model.body_name2id(robot.robot_model.root_body)])


def joint_qpos(env, art: Articulation) -> float:
    return float(env.sim.data.qpos[art.qpos_adr])


def joint_anchor_axis(env, art: Articulation) -> tuple[np.ndarray, np.ndarray]:
    data = env.sim.data._data
    return np.array(data.xanchor[art.joint_id]), np.array(data.xaxis[art.joint_id])


def action_direction(env, art: Articulation) -> np.ndarray:
    """For a slide joint: the world direction the body moves when the action (open) proceeds."""
    _, axis = joint_anchor_axis(env, art)
    return art.sign * axis / np.linalg.norm(axis)


def moving_geoms(env, art: Articulation) -> np.ndarray:
    """Collision geoms of the joint's moving body and everything attached below it."""
    model = env.sim.model._model
    bodies = {art.body_id}
    for b in range(art.body_id + 1, model.nbody):
        if int(model.body_parentid[b]) in bodies:
            bodies.add(b)
    return np.array(
        [
            g
            for g in range(model.ngeom)
            if int(model.geom_bodyid[g]) in bodies and (model.geom_contype[g] or model.geom_conaffinity[g])
        ],
        dtype=int,
    )


def handle_geom(env, art: Articulation, outward: np.ndarray) -> int:
    """The moving body's collision geom that sticks out furthest along ``outward`` (a handle bar)."""
    geoms = moving_geoms(env, art)
    if geoms.size == 0:
        raise ValidationError(f"{env.task.suite}/{env.task.name}: joint {art.joint!r} moves no collision geoms")
    corners = geom_corners(env, geoms)
    reach = (corners @ np.asarray(outward)).max(axis=1)
    return int(geoms[int(np.argmax(reach))])


def geom_bounds(env, geom: int) -> tuple[np.ndarray, np.ndarray]:
    return aabb(geom_corners(env, [geom]))


def beyond(q: float, threshold: float, sign: float) -> bool:
    """Whether ``q`` is past ``threshold`` in the direction ``sign``."""
    return (q - threshold) * sign > 0


# ------------------------------------------------------------------------------------------------
# Skills shared by the articulated experts
# ------------------------------------------------------------------------------------------------


def ramp_gripper_moving(ctx: ExpertContext, close: bool, n: float, target: Callable[[], Pose]) -> Iterator[np.ndarray]:
    """Ramp the gripper label over ``n`` (jittered) steps while moving toward a (moving) target."""
    goal = GRIPPER_CLOSE if close else GRIPPER_OPEN
    start = ctx.gripper
    steps = ctx.steps(n)
    for k in range(1, steps + 1):
        yield ctx.action_to(target(), start + (goal - start) * k / steps)


def back_off(ctx: ExpertContext, away: np.ndarray, up: float, out: float, open_hand: bool = True) -> Iterator[np.ndarray]:
    """Release (ramping the gripper open while lifting), then move away from the fixture and up."""
    st = ctx.state()
    lift = Pose(st.ee_pos + np.array([0.0, 0.0, up]), st.ee_rot)
    if open_hand and ctx.gripper > GRIPPER_OPEN:
        yield from ramp_gripper_moving(ctx, close=False, n=4, target=lambda: lift)
    yield from move_to(ctx, lift, None, tol=0.01, max_steps=15, max_speed=0.5)
    st = ctx.state()
    away = np.asarray(away, dtype=np.float64).copy()
    away[2] = 0.0
    n = float(np.linalg.norm(away))
    if n > 1e-9 and out > 0:
        target = Pose(st.ee_pos + away / n * out + np.array([0.0, 0.0, 0.02]), st.ee_rot)
        yield from move_to(ctx, target, None, tol=0.01, max_steps=15, max_speed=0.5)


def hold_forever(ctx: ExpertContext) -> Iterator[np.ndarray]:
    pose = ctx.hold_pose()
    while True:
        yield ctx.action_to(pose)


# ------------------------------------------------------------------------------------------------
# Drawers
# ------------------------------------------------------------------------------------------------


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
        finger = closer_finger_sign(self.along_bar, approach, self.ctx.state().ee_rot)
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
    if pred.name not in ("open", "close"):
        return False
    _, joints = articulation_joints(env, pred.subject)
    return bool(joints) and joint_kind(env, joints[0]) == "slide"


@register_expert("drawer", claims=_claims_drawer, priority=10)
def build_drawer(env, pred: GoalPredicate, ctx: ExpertContext, **kwargs) -> DrawerExpert:
    art = articulation(env, pred.subject, pred.name)
    return DrawerExpert(env, art, pred.name == "open", ctx, **kwargs)


# ------------------------------------------------------------------------------------------------
# A drawer to open before placing something inside it
# ------------------------------------------------------------------------------------------------


class DrawerThenPlaceExpert(ScriptedExpert):
    """``(In obj r)`` with ``r`` inside a closed drawer: open the drawer, then pick and place."""

    def __init__(self, env, pred: GoalPredicate, ctx: ExpertContext, **kwargs) -> None:
        super().__init__(env, ctx.rng, ctx.cfg, ctx=ctx, **kwargs)
        from pipeline.sim.experts.pick_place import PickPlaceExpert

        self.pred = pred
        self.art = articulation(env, pred.target, "open")
        # open well past the threshold: the object needs the room
        lo, hi = self.art.act_threshold, self.art.act_limit
        self.open_q = lo + (hi - lo) * float(ctx.rng.uniform(0.6, 0.85))
        self.place = PickPlaceExpert(env, pred, ctx, goal_check=self.goal_check, max_steps=self.max_steps)

    def drawer_open(self) -> bool:
        return beyond(joint_qpos(self.env, self.art), self.open_q, self.art.sign)

    def script(self) -> Iterator[np.ndarray]:
        if not self.drawer_open():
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
    _, joints = articulation_joints(env, pred.target)
    return bool(joints) and joint_kind(env, joints[0]) == "slide"


@register_expert("drawer_then_place", claims=_claims_in_drawer, priority=10)
def build_drawer_then_place(env, pred: GoalPredicate, ctx: ExpertContext, **kwargs) -> DrawerThenPlaceExpert:
    return DrawerThenPlaceExpert(env, pred, ctx, **kwargs)


# ------------------------------------------------------------------------------------------------
# Hinged fixtures: doors and knobs
# ------------------------------------------------------------------------------------------------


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
        self.direction = art.sign if act else -art.sign
        self._radius_jitter = float(ctx.rng.uniform(-0.05, 0.05))
        self._stand_off = 0.035 + float(ctx.rng.uniform(0.0, 3.0)) * ctx.cfg.waypoint_jitter_m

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
        finger = closer_finger_sign(radial, approach, self.ctx.state().ee_rot)
        return grip_frame(approach, finger)

    # -- the script -------------------------------------------------------------------------------
    def script(self) -> Iterator[np.ndarray]:
        for _ in range(self.max_attempts):
            if self.grasp_handle and not beyond(self.q(), self.art.rest_threshold, -self.direction):
                # a door that is already ajar: pushing from behind its free edge is easier
                self.grasp_handle = False
            if self.grasp_handle:
                yield from self.carry_handle()
            else:
                yield from self.push_along_arc()
            for _ in range(self.ctx.steps(4)):
                yield self.ctx.action_to(self.ctx.hold_pose())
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
        for _ in range(200):
            if self.reached():
                return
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

    def post_success_script(self) -> Iterator[np.ndarray]:
        yield from back_off(self.ctx, self.away(), up=0.05 + 0.02 * self.rng.random(), out=0.04)
        yield from hold_forever(self.ctx)


def _claims_hinge(env, pred: GoalPredicate) -> bool:
    if pred.name not in ("open", "close", "turnon", "turnoff"):
        return False
    _, joints = articulation_joints(env, pred.subject)
    return bool(joints) and joint_kind(env, joints[0]) == "hinge"


@register_expert("hinge", claims=_claims_hinge, priority=10)
def build_hinge(env, pred: GoalPredicate, ctx: ExpertContext, **kwargs) -> HingeExpert:
    act = pred.name in ("open", "turnon")
    art = articulation(env, pred.subject, pred.name)
    # a closed door is opened by its handle; knobs and closing are pushes
    return HingeExpert(env, art, act, ctx, grasp=pred.name == "open", **kwargs)
