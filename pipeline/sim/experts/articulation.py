"""Fixture joints as data: which joint a predicate acts on and what LIBERO means by its positions.

``articulation(env, name, action)`` reads the joint behind a predicate argument (a drawer region
site or a fixture) for ``action`` in open/close/turnon/turnoff: its kind (slide or hinge), its
moving body, and the sign and thresholds of LIBERO's own predicates, taken from the fixture's
``object_properties["articulation"]`` ranges.  The other functions read the joint's current state
from the sim (qpos, world anchor and axis, the moving body's collision geoms and handle).
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from pipeline.core.errors import ValidationError
from pipeline.sim.experts.scene import geom_corners, subtree_collision_geoms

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


def first_joint_kind(env, name: str) -> str | None:
    """The kind of the first joint behind a predicate argument (what an expert claims by); None
    when it has no (slide or hinge) joint."""
    _, joints = articulation_joints(env, name)
    return joint_kind(env, joints[0]) if joints else None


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


def joint_qpos(env, art: Articulation) -> float:
    return float(env.sim.data.qpos[art.qpos_adr])


def joint_qvel(env, art: Articulation) -> float:
    """The joint's velocity (rad/s or m/s)."""
    return float(env.sim.data.qvel[int(env.sim.model.jnt_dofadr[art.joint_id])])


def coast_stop(env, art: Articulation) -> float:
    """Where the joint comes to rest if nothing touches it from now on: a damped joint (no spring)
    loses its velocity with time constant ``inertia / damping`` (its diagonal of the mass matrix
    over ``dof_damping``) and travels ``qvel * inertia / damping`` further.  Joints with friction
    stop sooner (the estimate is then an upper bound); an undamped joint gives its position
    plus one second of its velocity."""
    model, data = env.sim.model._model, env.sim.data._data
    dof = int(model.jnt_dofadr[art.joint_id])
    mass_matrix = np.zeros((model.nv, model.nv))
    try:
        mujoco.mj_fullM(model, data, mass_matrix)  # mujoco 3.3+: (model, data, dst)
    except TypeError:
        mujoco.mj_fullM(model, mass_matrix, data.qM)  # earlier 3.x: (model, dst, qM)
    inertia = float(mass_matrix[dof, dof])
    damping = float(model.dof_damping[dof])
    tau = inertia / damping if damping > 1e-9 else 1.0
    return float(data.qpos[art.qpos_adr]) + float(data.qvel[dof]) * tau


def joint_anchor_axis(env, art: Articulation) -> tuple[np.ndarray, np.ndarray]:
    data = env.sim.data._data
    return np.array(data.xanchor[art.joint_id]), np.array(data.xaxis[art.joint_id])


def action_direction(env, art: Articulation) -> np.ndarray:
    """For a slide joint: the world direction the body moves when the action (open) proceeds."""
    _, axis = joint_anchor_axis(env, art)
    return art.sign * axis / np.linalg.norm(axis)


def moving_geoms(env, art: Articulation) -> np.ndarray:
    """Collision geoms of the joint's moving body and everything attached below it."""
    return subtree_collision_geoms(env, art.body_id)


def moving_corners_at(env, art: Articulation, q: float) -> np.ndarray:
    """Corners (G, 8, 3) of the moving body's collision geoms with a slide joint moved to ``q``
    (a drawer pulled out): the current corners shifted along the joint's world axis."""
    if art.kind != "slide":
        raise ValidationError(f"{art.joint!r} is a {art.kind} joint: only slide joints are shifted")
    axis = np.array(env.sim.data._data.xaxis[art.joint_id])
    return geom_corners(env, moving_geoms(env, art)) + axis * (q - joint_qpos(env, art))


def handle_geom(env, art: Articulation, outward: np.ndarray) -> int:
    """The moving body's collision geom that sticks out furthest along ``outward`` (a handle bar)."""
    geoms = moving_geoms(env, art)
    if geoms.size == 0:
        raise ValidationError(f"{env.task.suite}/{env.task.name}: joint {art.joint!r} moves no collision geoms")
    corners = geom_corners(env, geoms)
    reach = (corners @ np.asarray(outward)).max(axis=1)
    return int(geoms[int(np.argmax(reach))])


def beyond(q: float, threshold: float, sign: float) -> bool:
    """Whether ``q`` is past ``threshold`` in the direction ``sign``."""
    return (q - threshold) * sign > 0

