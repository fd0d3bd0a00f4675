"""Motion primitives shared by every scripted expert (privileged sim state in, OSC_POSE actions out).

Actions are LIBERO's 7-d OSC_POSE deltas in the world frame: ``a[:3]`` in [-1, 1] moves the grip
site by up to ``POS_SCALE`` = 5 cm per step, ``a[3:6]`` rotates by up to ``ROT_SCALE`` = 0.5 rad
(axis-angle), ``a[6]`` = -1 opens, +1 closes.  The Panda gripper integrates only the *sign* of
``a[6]`` (~8 steps from open to closed); the ramped label values below are for learnability.

API (helper experts build on this; everything is closed-loop: targets are recomputed from the
current sim state on every step, so the expert corrects perturbations such as DART noise):

Pure functions (numpy in, numpy out; no sim)
    ``top_down_rotation(yaw) -> (3, 3)``        grip-site orientation pointing down; fingers open
                                                along ``(-sin yaw, cos yaw, 0)`` (yaw 0: world y)
    ``finger_axis(rot) -> (3,)``                world direction the fingers open along
    ``yaw_of_finger_axis(direction) -> float``  inverse of the above (mod pi)
    ``nearest_equivalent_yaw(yaw, current)``    yaw or yaw + pi, whichever is closer (grasps are
                                                symmetric under a half turn)
    ``rotation_error(target, current) -> (3,)`` world axis-angle taking current to target
    ``pose_action(ee_pos, ee_rot, target_pos, target_rot, gripper, *, max_speed, ...) -> (7,)``
                                                proportional controller that decelerates near the
                                                target (the action is the remaining error scaled by
                                                a gain and clipped to ``max_speed``)

Reading the sim (``env`` is a ``pipeline.sim.envs.LiberoEnv``)
    ``robot_state(env) -> RobotState``          ee_pos, ee_rot (grip site), gripper qpos/width
    ``body_id(env, name)``, ``body_pos(env, name)``, ``site_pos(env, name)``, ``site_rot``
    ``collision_geoms(env, body_name) -> ids``  collision geoms of a body's subtree (an object)
    ``geom_corners(env, geom_ids) -> (G, 8, 3)`` world corners of the geoms' bounding boxes
    ``aabb(corners) -> (lo, hi)``               axis-aligned bounds of a set of corners
    ``obstacle_corners(env, exclude) -> (G, 8, 3)`` every collision geom except robot, floor,
                                                table tops and the excluded bodies
    ``box_overlap(corners, centre, u, half_u, half_v, z_lo, z_hi) -> float``  overlap volume of
                                                geoms with an oriented box (collision scoring)

Skills: generators that ``yield`` one action per step and ``return`` a result.  Compose them
with ``yield from`` inside a ``ScriptedExpert.script`` generator:
    ``move_to(ctx, target, gripper=None, tol=..., max_steps=...) -> bool``  ``target`` is a
        ``Pose`` or a zero-argument callable returning one (re-evaluated every step)
    ``hold(ctx, n, target=None)``               dwell n steps (jittered) holding a pose
    ``set_gripper(ctx, close, n=None, target=None)`` ramp the label -1 -> +1 (or back) over n
        steps while holding a pose, then wait for the fingers to stop
    ``move_along(ctx, axis, distance, gripper=None, speed=..., stall_steps=...) -> float``
        pull/push in a straight line (constant orientation); returns the distance achieved
    ``retreat(ctx, dz=...)``                    open-handed move straight up

``ExpertContext`` holds the env, the rng, the per-demo timing scale and the current gripper label;
``ScriptedExpert`` (subclass and write ``script``) handles success detection, the post-success
phase (``release, retreat, hold`` for ``DemoConfig.post_success_steps`` steps, then re-checks the
goal: if it no longer holds the script restarts to fix it), the step budget and ``finished``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable, Iterator, Sequence, Union

import numpy as np

from pipeline.core.config import DEFAULT_STEP_CAPS, DemoConfig

POS_SCALE = 0.05  #: metres per step at |a| = 1 (OSC_POSE output_max)
ROT_SCALE = 0.5  #: radians per step at |a| = 1
GRIPPER_OPEN = -1.0
GRIPPER_CLOSE = 1.0
#: Fingers fully open: qpos ~ +-0.039 each, i.e. ~7.8 cm between the pads.
MAX_GRIPPER_WIDTH = 0.078

#: Grip-site orientation at yaw 0 pointing straight down (columns are the site's x, y, z axes):
#: the fingers open along the site's x axis, which is world +y here (measured at LIBERO's home pose).
_DOWN = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])


# ------------------------------------------------------------------------------------------------
# Pure rotation / control maths
# ------------------------------------------------------------------------------------------------


def rotz(yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def top_down_rotation(yaw: float) -> np.ndarray:
    """Grip-site rotation pointing down with the finger axis at ``yaw`` (0 = world +y)."""
    return rotz(yaw) @ _DOWN


def finger_axis(rot: np.ndarray) -> np.ndarray:
    """World direction along which the fingers open (the grip site's x axis)."""
    return np.asarray(rot)[:, 0].copy()


def yaw_of_finger_axis(direction: np.ndarray) -> float:
    """The yaw whose ``top_down_rotation`` opens the fingers along ``direction`` (xy), in (-pi/2, pi/2]."""
    d = np.asarray(direction, dtype=np.float64)
    yaw = math.atan2(-d[0], d[1])
    return wrap_half_turn(yaw)


def wrap_angle(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


def wrap_half_turn(a: float) -> float:
    """Angle modulo pi, in (-pi/2, pi/2]."""
    a = (a + math.pi / 2) % math.pi - math.pi / 2
    return a if a > -math.pi / 2 + 1e-12 else a + math.pi


def current_yaw(rot: np.ndarray) -> float:
    """Yaw of a (roughly top-down) grip-site rotation, in (-pi, pi]."""
    d = finger_axis(rot)
    return math.atan2(-d[0], d[1])


def nearest_equivalent_yaw(yaw: float, current: float) -> float:
    """``yaw`` or ``yaw + pi`` (same parallel-jaw grasp), whichever needs the smaller turn."""
    a = current + wrap_angle(yaw - current)
    b = current + wrap_angle(yaw + math.pi - current)
    return a if abs(a - current) <= abs(b - current) else b


def axis_angle_from_matrix(rot: np.ndarray) -> np.ndarray:
    """Rotation matrix -> axis * angle (3,), robust near 0 and pi."""
    r = np.asarray(rot, dtype=np.float64)
    cos = np.clip((np.trace(r) - 1.0) / 2.0, -1.0, 1.0)
    angle = math.acos(cos)
    if angle < 1e-9:
        return np.zeros(3)
    if math.pi - angle < 1e-6:
        # axis from the symmetric part: R = 2 a a^T - I
        aa = np.sqrt(np.clip((np.diag(r) + 1.0) / 2.0, 0.0, None))
        i = int(np.argmax(aa))
        axis = r[:, i] + (np.eye(3)[:, i])
        axis = axis / np.linalg.norm(axis)
        return axis * angle
    axis = np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]]) / (2.0 * math.sin(angle))
    return axis * angle


def rotation_error(target: np.ndarray, current: np.ndarray) -> np.ndarray:
    """World-frame axis-angle ``e`` with ``exp(e) @ current = target``."""
    return axis_angle_from_matrix(np.asarray(target) @ np.asarray(current).T)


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
# Reading privileged state from the sim
# ------------------------------------------------------------------------------------------------


@dataclass
class RobotState:
    ee_pos: np.ndarray  #: grip-site position (3,), the point OSC_POSE moves
    ee_rot: np.ndarray  #: grip-site rotation (3, 3)
    gripper_qpos: np.ndarray  #: (2,) finger joints (+open, -open)

    @property
    def gripper_width(self) -> float:
        return float(self.gripper_qpos[0] - self.gripper_qpos[1])


def _robot(env):
    return env.raw.env.robots[0]


def robot_state(env) -> RobotState:
    sim = env.sim
    robot = _robot(env)
    sid = robot.eef_site_id
    qpos = np.array([sim.data.qpos[i] for i in robot._ref_gripper_joint_pos_indexes])
    return RobotState(
        ee_pos=np.array(sim.data.site_xpos[sid]),
        ee_rot=np.array(sim.data.site_xmat[sid]).reshape(3, 3),
        gripper_qpos=qpos,
    )


def body_id(env, name: str) -> int:
    """Body id of an object/fixture name (LIBERO's ``obj_body_id``) or a raw MuJoCo body name."""
    ids = env.raw.env.obj_body_id
    if name in ids:
        return int(ids[name])
    return int(env.sim.model.body_name2id(name))


def body_pos(env, name: str) -> np.ndarray:
    return np.array(env.sim.data.body_xpos[body_id(env, name)])


def body_rot(env, name: str) -> np.ndarray:
    return np.array(env.sim.data.body_xmat[body_id(env, name)]).reshape(3, 3)


def site_pos(env, name: str) -> np.ndarray:
    return np.array(env.sim.data.get_site_xpos(name))


def site_rot(env, name: str) -> np.ndarray:
    return np.array(env.sim.data.get_site_xmat(name)).reshape(3, 3)


def _subtree_bodies(model, root: int) -> list[int]:
    out = [root]
    for b in range(root + 1, model.nbody):
        p = int(model.body_parentid[b])
        if p in out:
            out.append(b)
    return out


def collision_geoms(env, body_name: str) -> np.ndarray:
    """Collision geom ids of a body and everything attached below it (an object or fixture)."""
    model = env.sim.model
    bodies = set(_subtree_bodies(model, body_id(env, body_name)))
    return np.array(
        [
            g
            for g in range(model.ngeom)
            if int(model.geom_bodyid[g]) in bodies and (model.geom_contype[g] or model.geom_conaffinity[g])
        ],
        dtype=int,
    )


_UNIT_CORNERS = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=np.float64)


def geom_corners(env, geom_ids: Sequence[int]) -> np.ndarray:
    """World coordinates of the 8 corners of each geom's local bounding box: (G, 8, 3)."""
    model, data = env.sim.model, env.sim.data
    ids = np.asarray(geom_ids, dtype=int)
    if ids.size == 0:
        return np.zeros((0, 8, 3))
    box = np.asarray(model.geom_aabb)[ids]  # (G, 6): local centre, half sizes
    centre, half = box[:, :3], box[:, 3:]
    local = centre[:, None, :] + _UNIT_CORNERS[None] * half[:, None, :]
    rot = np.asarray(data.geom_xmat)[ids].reshape(-1, 3, 3)
    pos = np.asarray(data.geom_xpos)[ids]
    return np.einsum("gij,gkj->gki", rot, local) + pos[:, None, :]


def aabb(corners: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    pts = np.asarray(corners).reshape(-1, 3)
    return pts.min(axis=0), pts.max(axis=0)


def object_corners(env, name: str) -> np.ndarray:
    return geom_corners(env, collision_geoms(env, name))


def _table_like(model, g: int) -> bool:
    name = model.geom_id2name(g) or ""
    body = model.body_id2name(int(model.geom_bodyid[g])) or ""
    return "floor" in name or "table" in body or "table" in name or body == "world"


def obstacle_corners(env, exclude: Sequence[str] = ()) -> np.ndarray:
    """Corners of every collision geom that the hand could hit: objects and fixtures, not the
    robot, the floor or the table, nor the bodies in ``exclude`` (e.g. the object being grasped)."""
    model = env.sim.model
    skip: set[int] = set()
    for name in exclude:
        skip.update(int(g) for g in collision_geoms(env, name))
    robot_bodies = {
        b
        for b in range(model.nbody)
        if (model.body_id2name(b) or "").startswith(("robot", "gripper", "mount"))
    }
    ids = [
        g
        for g in range(model.ngeom)
        if (model.geom_contype[g] or model.geom_conaffinity[g])
        and g not in skip
        and int(model.geom_bodyid[g]) not in robot_bodies
        and not _table_like(model, g)
    ]
    return geom_corners(env, ids)


def box_overlap(
    corners: np.ndarray,
    centre: np.ndarray,
    u: np.ndarray,
    half_u: float,
    half_v: float,
    z_lo: float,
    z_hi: float,
) -> float:
    """Summed overlap volume (m^3) of geoms (their bounds in the box's frame) with an oriented box.

    The box is centred at ``centre`` (xy), spans ``+-half_u`` along the horizontal unit vector
    ``u``, ``+-half_v`` across it and ``[z_lo, z_hi]`` vertically.
    """
    if len(corners) == 0:
        return 0.0
    u = np.asarray(u, dtype=np.float64)[:2]
    u = u / np.linalg.norm(u)
    v = np.array([-u[1], u[0]])
    rel = corners[..., :2] - np.asarray(centre)[:2]
    cu, cv, cz = rel @ u, rel @ v, corners[..., 2]
    ou = np.clip(np.minimum(cu.max(1), half_u) - np.maximum(cu.min(1), -half_u), 0, None)
    ov = np.clip(np.minimum(cv.max(1), half_v) - np.maximum(cv.min(1), -half_v), 0, None)
    oz = np.clip(np.minimum(cz.max(1), z_hi) - np.maximum(cz.min(1), z_lo), 0, None)
    return float((ou * ov * oz).sum())


def width_along(corners: np.ndarray, direction: np.ndarray) -> float:
    """Extent of a set of corners along a horizontal direction."""
    d = np.asarray(direction, dtype=np.float64)[:2]
    d = d / np.linalg.norm(d)
    proj = np.asarray(corners)[..., :2].reshape(-1, 2) @ d
    return float(proj.max() - proj.min())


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
) -> Iterator[np.ndarray]:
    """Move until within ``tol`` metres (and ``rot_tol`` rad) of the target; returns whether it got
    there.  Gives up early (returns False) when the hand has been blocked for ``stall_steps``."""
    best, since_best = float("inf"), 0
    for _ in range(max_steps):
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
        self.max_steps = int(max_steps if max_steps is not None else DEFAULT_STEP_CAPS.get(suite, 400))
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
