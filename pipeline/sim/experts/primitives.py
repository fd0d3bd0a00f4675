"""Motion primitives shared by every scripted expert: poses in, OSC_POSE actions out.

Actions are LIBERO's 7-d OSC_POSE deltas in the world frame: ``a[:3]`` in [-1, 1] moves the grip
site by up to ``POS_SCALE`` = 5 cm per step, ``a[3:6]`` rotates by up to ``ROT_SCALE`` = 0.5 rad
(axis-angle), ``a[6]`` = -1 opens, +1 closes.  The Panda gripper integrates only the *sign* of
``a[6]`` (~8 steps from open to closed); the ramped label values below are for learnability.

Everything is closed loop: targets are recomputed from the current sim state on every step, so
the expert corrects perturbations such as DART noise.  Pure rotation / hand geometry lives in
``geometry``, privileged sim reads in ``scene``.

Control
    ``pose_action(ee_pos, ee_rot, target_pos, target_rot, gripper, *, max_speed, ...) -> (7,)``
        proportional controller that decelerates near the target (the action is the remaining
        error scaled by a gain and clipped to ``max_speed``)

Skills: generators that ``yield`` one action per step and ``return`` a result.  Compose them
with ``yield from`` inside a ``ScriptedExpert.script`` generator:
    ``move_to(ctx, target, gripper=None, tol=..., max_steps=...) -> bool``  ``target`` is a
        ``Pose`` or a zero-argument callable returning one (re-evaluated every step)
    ``hold(ctx, n, target=None)``               dwell n steps (jittered) holding a pose
    ``set_gripper(ctx, close, n=5, target=None)`` ramp the label -1 -> +1 (or back) over n
        steps while holding a pose, then wait for the fingers to stop
    ``ramp_gripper_moving(ctx, close, n, target)`` ramp the label while moving to a (moving) target
    ``move_along(ctx, axis, distance, gripper=None, speed=..., stall_steps=...) -> float``
        pull/push in a straight line (constant orientation); returns the distance achieved
    ``retreat(ctx, dz=...)``                    open-handed move straight up
    ``back_off(ctx, away, up, out)``            release while lifting, then move away and up
    ``hold_forever(ctx)``                       hold the current pose (after success)

``ExpertContext`` holds the env, the rng, the per-demo timing scale and the current gripper label;
``ScriptedExpert`` (subclass and write ``script``) handles success detection, the post-success
phase (``release, retreat, hold`` for ``DemoConfig.post_success_steps`` steps, then re-checks the
goal: if it no longer holds the script restarts to fix it), the step budget and ``finished``.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field
from typing import Callable, Iterator, Union

import numpy as np

from pipeline.core.config import DemoConfig, EnvConfig
from pipeline.sim.experts.geometry import MAX_GRIPPER_WIDTH, WristJoint, rotation_error
from pipeline.sim.experts.scene import RobotState, in_contact, robot_state, wrist_joint

POS_SCALE = 0.05  #: metres per step at |a| = 1 (OSC_POSE output_max)
ROT_SCALE = 0.5  #: radians per step at |a| = 1
GRIPPER_OPEN = -1.0
GRIPPER_CLOSE = 1.0


# ------------------------------------------------------------------------------------------------
# Control
# ------------------------------------------------------------------------------------------------


def pose_action(
    ee_pos: np.ndarray,
    ee_rot: np.ndarray,
    target_pos: np.ndarray,
    target_rot: np.ndarray | None,
    gripper: float,
    *,
    max_speed: float = 0.6,
    pos_gain: float = 1.0,
    rot_gain: float = 1.0,
    max_rot_speed: float = 0.5,
) -> np.ndarray:
    """One OSC_POSE action toward a pose: proportional, so it decelerates as the error shrinks.

    ``max_speed`` is a fraction of the 5 cm/step scale (0.6 = 3 cm per step); the position part
    keeps its direction when clipped (straight-line motion).  ``target_rot=None`` keeps the
    orientation (zero rotation command).
    """
    err = (np.asarray(target_pos, dtype=np.float64) - np.asarray(ee_pos, dtype=np.float64)) / POS_SCALE
    move = err * pos_gain
    norm = float(np.linalg.norm(move))
    if norm > max_speed:
        move = move * (max_speed / norm)
    action = np.zeros(7)
    action[:3] = move
    if target_rot is not None:
        rot = rotation_error(target_rot, ee_rot) / ROT_SCALE * rot_gain
        rnorm = float(np.linalg.norm(rot))
        if rnorm > max_rot_speed:
            rot = rot * (max_rot_speed / rnorm)
        action[3:6] = rot
    action[6] = float(np.clip(gripper, -1.0, 1.0))
    return action


# ------------------------------------------------------------------------------------------------
# Skills (generators) and the expert base class
# ------------------------------------------------------------------------------------------------


@dataclass
class Pose:
    pos: np.ndarray
    rot: np.ndarray | None = None  #: None keeps the current orientation


PoseLike = Union[Pose, Callable[[], Pose]]


@dataclass
class ExpertContext:
    """What every skill needs: the env, the demo's rng and timing, and the current gripper label."""

    env: object
    rng: np.random.Generator
    cfg: DemoConfig = field(default_factory=DemoConfig)
    #: per-demo speed multiplier (1 +- timing_jitter) and nominal max speed (fraction of 5 cm)
    speed: float = 1.0
    gripper: float = GRIPPER_OPEN
    #: OSC_POSE realises only ~30% of a commanded delta per step, so the proportional gain is > 1
    pos_gain: float = 2.5

    @classmethod
    def create(cls, env, rng: np.random.Generator, cfg: DemoConfig) -> "ExpertContext":
        scale = 1.0 + rng.uniform(-cfg.timing_jitter, cfg.timing_jitter)
        return cls(env=env, rng=rng, cfg=cfg, speed=float(np.clip(1.0 * scale, 0.3, 1.0)))

    def steps(self, n: float) -> int:
        """A nominal step count, jittered by ``timing_jitter`` (at least 1)."""
        j = self.cfg.timing_jitter
        return max(1, int(round(n * (1.0 + self.rng.uniform(-j, j)))))

    def jitter_xy(self) -> np.ndarray:
        """A small horizontal waypoint offset (``waypoint_jitter_m`` std, clipped at 2 std)."""
        s = self.cfg.waypoint_jitter_m
        return np.concatenate([np.clip(self.rng.normal(0.0, s, 2), -2 * s, 2 * s), [0.0]])

    def state(self) -> RobotState:
        return robot_state(self.env)

    def action_to(self, pose: Pose, gripper: float | None = None, max_speed: float | None = None) -> np.ndarray:
        st = self.state()
        if gripper is not None:
            self.gripper = float(gripper)
        return pose_action(
            st.ee_pos,
            st.ee_rot,
            pose.pos,
            pose.rot,
            self.gripper,
            max_speed=min(max_speed or self.speed, self.speed),
            pos_gain=self.pos_gain,
        )

    def wrist(self) -> WristJoint | None:
        """The hand-rolling joint now (``geometry.closer_finger_sign`` keeps it inside its range)."""
        return wrist_joint(self.env)

    def hold_pose(self) -> Pose:
        st = self.state()
        return Pose(st.ee_pos, st.ee_rot)


def _resolve(target: PoseLike) -> Pose:
    return target() if callable(target) else target


def move_to(
    ctx: ExpertContext,
    target: PoseLike,
    gripper: float | None = None,
    *,
    tol: float = 0.006,
    rot_tol: float = 0.08,
    max_steps: int = 80,
    max_speed: float | None = None,
    stall_steps: int = 10,
    stop: Callable[[], bool] | None = None,
) -> Iterator[np.ndarray]:
    """Move until within ``tol`` metres (and ``rot_tol`` rad) of the target; returns whether it got
    there.  Gives up early (returns False) when the hand has been blocked for ``stall_steps``, or
    as soon as ``stop()`` is true."""
    best, since_best = float("inf"), 0
    for _ in range(max_steps):
        if stop is not None and stop():
            return False
        pose = _resolve(target)
        st = ctx.state()
        pos_err = float(np.linalg.norm(pose.pos - st.ee_pos))
        rot_err = 0.0 if pose.rot is None else float(np.linalg.norm(rotation_error(pose.rot, st.ee_rot)))
        if pos_err < tol and rot_err < rot_tol:
            return True
        if pos_err < best - 1e-3:
            best, since_best = pos_err, 0
        else:
            since_best += 1
            if since_best >= stall_steps:
                return False
        yield ctx.action_to(pose, gripper, max_speed)
    return False


def counted(moves: Iterator[np.ndarray], counter: list[int]) -> Iterator[np.ndarray]:
    """``moves`` passed through, the actions it yields added to ``counter[0]``; returns its value
    (whether a ``move_to`` used all its steps tells running out of them from being blocked)."""
    while True:
        try:
            action = next(moves)
        except StopIteration as done:
            return done.value
        counter[0] += 1
        yield action


class RestingOn:
    """A stop condition for a move down to a grasp (``move_to(stop=...)``): true, and latched, once
    the hand rests on one of ``geoms``: it touches one, it is within ``near`` m (horizontally) of
    the grasp ``target()`` but still more than ``above`` m over it, and over the last ``window``
    steps it came down less than ``drop`` m.  Brushing past such a geom on the way is not resting
    on it.  Samples are keyed by sim time, so a move that ends and the next that starts on the
    same step count once."""

    def __init__(self, ctx: ExpertContext, hand_geoms: set[int], geoms: set[int], target: Callable[[], Pose],
                 window: int = 3, drop: float = 0.003, above: float = 0.02, near: float = 0.02) -> None:
        self.ctx, self.hand_geoms, self.geoms, self.target = ctx, hand_geoms, geoms, target
        self.window, self.drop, self.above, self.near = window, drop, above, near
        self.heights: deque[float] = deque(maxlen=window + 1)  #: the hand's, one per step
        self._sampled_at: float | None = None  #: sim time of the last sample
        self.latched = False

    def __call__(self) -> bool:
        if self.latched or not self.geoms:
            return self.latched
        pos = self.ctx.state().ee_pos
        now = float(self.ctx.env.sim.data.time)
        if now != self._sampled_at:
            self._sampled_at = now
            self.heights.append(float(pos[2]))
        goal = self.target().pos
        self.latched = (
            len(self.heights) == self.window + 1
            and self.heights[0] - self.heights[-1] < self.drop
            and pos[2] > goal[2] + self.above
            and float(np.linalg.norm(pos[:2] - goal[:2])) < self.near
            and in_contact(self.ctx.env, self.hand_geoms, self.geoms)
        )
        return self.latched


def hold(ctx: ExpertContext, n: float, target: PoseLike | None = None) -> Iterator[np.ndarray]:
    """Dwell ``n`` (jittered) steps at a pose (default: where the hand is now)."""
    pose = target if target is not None else ctx.hold_pose()
    for _ in range(ctx.steps(n)):
        yield ctx.action_to(_resolve(pose))


def set_gripper(
    ctx: ExpertContext, close: bool, n: float = 5, target: PoseLike | None = None, settle: int = 12
) -> Iterator[np.ndarray]:
    """Ramp the gripper label to closed (or open) over ``n`` steps holding a pose, then wait until
    the fingers stop moving (at most ``settle`` more steps)."""
    pose = target if target is not None else ctx.hold_pose()
    goal = GRIPPER_CLOSE if close else GRIPPER_OPEN
    start = ctx.gripper
    steps = ctx.steps(n)
    for k in range(1, steps + 1):
        yield ctx.action_to(_resolve(pose), start + (goal - start) * k / steps)
    # wait until the fingers stop: two still steps in a row (the fingers start moving only once the
    # label's sign has flipped, and a squeezing grip first relaxes without changing the width), or
    # fully open
    first = last = ctx.state().gripper_width
    still = 0
    for _ in range(settle):
        yield ctx.action_to(_resolve(pose), goal)
        width = ctx.state().gripper_width
        if not close and width > MAX_GRIPPER_WIDTH - 0.004:
            break
        still = still + 1 if abs(width - last) < 5e-4 else 0
        if still >= 2 and (close or width - first > 0.005):
            break
        last = width


def move_along(
    ctx: ExpertContext,
    axis: np.ndarray,
    distance: float,
    gripper: float | None = None,
    *,
    speed: float = 0.25,
    stall_steps: int = 8,
    max_steps: int = 120,
    rot: np.ndarray | None = None,
) -> Iterator[np.ndarray]:
    """Pull or push ``distance`` metres along ``axis`` in a straight line; returns the distance
    actually travelled (stops early when progress stalls for ``stall_steps`` steps)."""
    axis = np.asarray(axis, dtype=np.float64)
    axis = axis / np.linalg.norm(axis)
    st = ctx.state()
    start = st.ee_pos.copy()
    keep_rot = st.ee_rot.copy() if rot is None else rot
    best, since_best = 0.0, 0
    for _ in range(max_steps):
        st = ctx.state()
        done = float((st.ee_pos - start) @ axis)
        if done >= distance - 0.004:
            return done
        if done > best + 1e-3:
            best, since_best = done, 0
        else:
            since_best += 1
            if since_best >= stall_steps:
                return done
        # carrot a little ahead of the hand, on the line (keeps the motion straight and slow)
        ahead = min(distance, done + speed * POS_SCALE * 1.5)
        target = start + axis * ahead
        yield ctx.action_to(Pose(target, keep_rot), gripper, max_speed=speed)
    return float((ctx.state().ee_pos - start) @ axis)


def retreat(ctx: ExpertContext, dz: float = 0.08, max_steps: int = 30) -> Iterator[np.ndarray]:
    """Open the hand (if closed) and move straight up by ``dz``."""
    if ctx.gripper > GRIPPER_OPEN:
        yield from set_gripper(ctx, close=False, n=3, settle=4)
    st = ctx.state()
    target = Pose(st.ee_pos + np.array([0.0, 0.0, dz]), st.ee_rot)
    yield from move_to(ctx, target, GRIPPER_OPEN, tol=0.01, max_steps=max_steps)


def ramp_gripper_moving(ctx: ExpertContext, close: bool, n: float, target: Callable[[], Pose]) -> Iterator[np.ndarray]:
    """Ramp the gripper label over ``n`` (jittered) steps while moving toward a (moving) target."""
    goal = GRIPPER_CLOSE if close else GRIPPER_OPEN
    start = ctx.gripper
    steps = ctx.steps(n)
    for k in range(1, steps + 1):
        yield ctx.action_to(target(), start + (goal - start) * k / steps)


def back_off(
    ctx: ExpertContext, away: np.ndarray, up: float, out: float, open_hand: bool = True, separate: float = 0.0
) -> Iterator[np.ndarray]:
    """Release (ramping the gripper open while lifting), then move away from the fixture and up.

    ``separate`` > 0 first moves that far along ``away`` at the current height: a fingertip that
    pushed a face leaves it before rising, since rising along the face drags it by friction (a
    stove knob turned to its limit is turned back out of LIBERO's 5 mrad "off" window)."""
    away = np.asarray(away, dtype=np.float64).copy()
    away[2] = 0.0
    n = float(np.linalg.norm(away))
    away = away / n if n > 1e-9 else None  # the horizontal unit direction, if there is one
    if away is not None and separate > 0:
        st = ctx.state()
        yield from move_to(ctx, Pose(st.ee_pos + away * separate, st.ee_rot), None, tol=0.004, max_steps=10, max_speed=0.3)
    st = ctx.state()
    lift = Pose(st.ee_pos + np.array([0.0, 0.0, up]), st.ee_rot)
    if open_hand and ctx.gripper > GRIPPER_OPEN:
        yield from ramp_gripper_moving(ctx, close=False, n=4, target=lambda: lift)
    yield from move_to(ctx, lift, None, tol=0.01, max_steps=15, max_speed=0.5)
    st = ctx.state()
    if away is not None and out > 0:
        target = Pose(st.ee_pos + away * out + np.array([0.0, 0.0, 0.02]), st.ee_rot)
        yield from move_to(ctx, target, None, tol=0.01, max_steps=15, max_speed=0.5)


def hold_forever(ctx: ExpertContext) -> Iterator[np.ndarray]:
    pose = ctx.hold_pose()
    while True:
        yield ctx.action_to(pose)


class ScriptedExpert:
    """Base of every scripted expert: runs ``script()`` step by step until the goal holds, then the
    post-success phase, and reports ``finished``.

    Subclasses implement ``script()`` (a generator of actions that should bring the goal about from
    *any* state; it is restarted if the goal stops holding after the post-success phase) and may
    override ``post_success_script()``.
    """

    #: restarts of ``script()`` after a post-success check failed, before giving up
    max_restarts = 3

    def __init__(
        self,
        env,
        rng: np.random.Generator,
        cfg: DemoConfig | None = None,
        *,
        goal_check: Callable[[], bool] | None = None,
        max_steps: int | None = None,
        post_success_steps: int | None = None,
        ctx: ExpertContext | None = None,
    ) -> None:
        self.env = env
        self.cfg = cfg or DemoConfig()
        self.ctx = ctx or ExpertContext.create(env, rng, self.cfg)
        self.rng = self.ctx.rng
        self.goal_check = goal_check or env.success
        suite = env.task.suite
        self.max_steps = int(max_steps if max_steps is not None else EnvConfig().step_cap(suite))
        self.post_success_steps = int(
            self.cfg.post_success_steps if post_success_steps is None else post_success_steps
        )
        self.n_steps = 0
        self.succeeded = False
        self.gave_up = False
        self._finished = False
        self._in_post = False
        self._post_count = 0
        self._restarts = 0
        self._gen: Iterator[np.ndarray] | None = None
        self._post_gen: Iterator[np.ndarray] | None = None

    # -- to implement ----------------------------------------------------------------------------
    def script(self) -> Iterator[np.ndarray]:
        raise NotImplementedError

    def post_ready(self) -> bool:
        """Whether the post-success phase may start now that the goal holds (default: at once).
        An expert that is still finishing a motion that keeps the goal (lowering a held object
        that has just entered the goal region) returns False until it is done."""
        return True

    def post_success_script(self) -> Iterator[np.ndarray]:
        """Default after success: release, retreat up, hold still (the demo keeps recording)."""
        yield from retreat(self.ctx, dz=0.06 + 0.02 * self.rng.random(), max_steps=20)
        while True:
            yield self.ctx.action_to(self.ctx.hold_pose(), GRIPPER_OPEN)

    # -- the Expert protocol ----------------------------------------------------------------------
    @property
    def finished(self) -> bool:
        return self._finished

    def _idle(self) -> np.ndarray:
        return np.concatenate([np.zeros(6), [self.ctx.gripper]])

    def act(self) -> np.ndarray:
        if self._finished:
            return self._idle()
        if self.n_steps >= self.max_steps:
            self._finish(success=False)
            return self._idle()
        if not self._in_post and self.goal_check() and self.post_ready():
            self._in_post = True
            self._post_count = 0
            self._post_gen = self.post_success_script()
        action = None
        if self._in_post:
            action = next(self._post_gen, None)
            self._post_count += 1
            if self._post_count >= self.post_success_steps:
                if self.goal_check():
                    self._finish(success=True)
                else:  # the goal stopped holding while releasing: fix it
                    self._in_post = False
                    self._gen = None
                    self._restarts += 1
                    if self._restarts > self.max_restarts:
                        self._finish(success=False)
        else:
            if self._gen is None:
                self._gen = self.script()
            action = next(self._gen, None)
            if action is None:
                self._finish(success=False)
        self.n_steps += 1
        return self._idle() if action is None else np.asarray(action, dtype=np.float64)

    def _finish(self, success: bool) -> None:
        self._finished = True
        self.succeeded = success
        self.gave_up = not success
