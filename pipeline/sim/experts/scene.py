"""Privileged reads of the sim for the scripted experts (``env`` is a ``pipeline.sim.envs.LiberoEnv``).

Every function reads the current sim state and changes nothing:

    ``robot_state(env) -> RobotState``          ee_pos, ee_rot (grip site), gripper qpos/width
    ``robot_base(env) -> (3,)``                 the robot's base (its reach is measured from here)
    ``body_id(env, name)``, ``body_pos``, ``body_rot``, ``site_pos``, ``site_rot``
    ``collision_geoms(env, body_name) -> ids``  collision geoms of a body's subtree (an object)
    ``subtree_collision_geoms(env, body_id)``   the same from a MuJoCo body id (a joint's moving body)
    ``geom_corners(env, geom_ids) -> (G, 8, 3)`` world corners of the geoms' bounding boxes
    ``geom_bounds(env, geom)``, ``object_corners(env, name)``
    ``obstacle_corners(env, exclude) -> (G, 8, 3)`` every collision geom except robot, floor,
                                                table tops and the excluded bodies
    ``surface_height(env, xy, z_from, exclude_geoms)``  first surface below a point (ray cast)
    ``corridor_height(env, exclude, start_xy, goal_xy, margin)``  highest obstacle top between two points
    ``contact_geom_pairs(env)``, ``in_contact(env, geoms_a, geoms_b) -> bool``  contacts now
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Iterator, Sequence

import mujoco
import numpy as np

from pipeline.sim.experts.geometry import WristJoint, aabb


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


def robot_base(env) -> np.ndarray:
    """World position of the robot's base (its reach is measured from here)."""
    robot = _robot(env)
    return np.array(env.sim.data.body_xpos[env.sim.model.body_name2id(robot.robot_model.root_body)])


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


def subtree_collision_geoms(env, root_body_id: int) -> np.ndarray:
    """Collision geom ids of a body (MuJoCo id) and everything attached below it."""
    model = env.sim.model
    bodies = set(_subtree_bodies(model, root_body_id))
    return np.array(
        [
            g
            for g in range(model.ngeom)
            if int(model.geom_bodyid[g]) in bodies and (model.geom_contype[g] or model.geom_conaffinity[g])
        ],
        dtype=int,
    )


def collision_geoms(env, body_name: str) -> np.ndarray:
    """Collision geom ids of a body and everything attached below it (an object or fixture)."""
    return subtree_collision_geoms(env, body_id(env, body_name))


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


def geom_bounds(env, geom: int) -> tuple[np.ndarray, np.ndarray]:
    return aabb(geom_corners(env, [geom]))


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


def corridor_height(env, exclude: Sequence[str], start_xy: np.ndarray, goal_xy: np.ndarray, margin: float) -> float:
    """Highest obstacle top (``obstacle_corners`` without ``exclude``) in the corridor of half-width
    ``margin`` between two points (xy); 0.9 (the tables' height) when the corridor is empty."""
    obstacles = obstacle_corners(env, exclude=exclude)
    if len(obstacles) == 0:
        return 0.9
    seg = goal_xy - start_xy
    length = float(np.linalg.norm(seg))
    u = seg / length if length > 1e-6 else np.array([1.0, 0.0])
    rel = obstacles[..., :2] - (start_xy + goal_xy) / 2
    cu, cv = rel @ u, rel @ np.array([-u[1], u[0]])
    inside = (cu.max(1) > -length / 2 - margin) & (cu.min(1) < length / 2 + margin) & (cv.max(1) > -margin) & (cv.min(1) < margin)
    return float(obstacles[inside][..., 2].max()) if inside.any() else 0.9


def surface_height(env, xy: np.ndarray, z_from: float, exclude_geoms: set[int]) -> float | None:
    """Height of the first surface below (xy, z_from), ignoring the robot and ``exclude_geoms``."""
    model, data = env.sim.model._model, env.sim.data._data
    pnt = np.array([xy[0], xy[1], z_from], dtype=np.float64)
    vec = np.array([0.0, 0.0, -1.0])
    geomid = np.zeros(1, dtype=np.int32)
    for _ in range(12):
        dist = mujoco.mj_ray(model, data, pnt, vec, None, 1, -1, geomid)
        if dist < 0:
            return None
        g = int(geomid[0])
        hit = pnt + vec * dist
        body = model.body(int(model.geom_bodyid[g])).name
        if g in exclude_geoms or body.startswith(("robot", "gripper")) or (
            model.geom_contype[g] == 0 and model.geom_conaffinity[g] == 0
        ):
            pnt = hit + vec * 1e-4
            continue
        return float(hit[2])
    return None


#: The joint that rolls the hand (LIBERO's Panda).
WRIST_JOINT = "robot0_joint7"


def wrist_joint(env) -> WristJoint | None:
    """The arm's hand-rolling joint as it is now (None if the robot has no such joint)."""
    model, data = env.sim.model, env.sim.data
    try:
        j = int(model.joint_name2id(WRIST_JOINT))
    except ValueError:
        return None
    lo, hi = (float(x) for x in model.jnt_range[j])
    return WristJoint(float(data.qpos[model.jnt_qposadr[j]]), np.array(data._data.xaxis[j]), lo, hi)


def contact_geom_pairs(env) -> Iterator[tuple[int, int]]:
    """The (geom1, geom2) ids of every contact now."""
    data = env.sim.data
    for i in range(data.ncon):
        c = data.contact[i]
        yield int(c.geom1), int(c.geom2)


def in_contact(env, geoms_a: set[int], geoms_b: set[int]) -> bool:
    """Whether any geom of ``geoms_a`` is in contact with any geom of ``geoms_b`` now."""
    return any((g1 in geoms_a and g2 in geoms_b) or (g2 in geoms_a and g1 in geoms_b) for g1, g2 in contact_geom_pairs(env))
