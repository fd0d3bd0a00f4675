"""Pure rotation and hand geometry for the scripted experts: numpy in, numpy out, no sim.

Conventions (measured on LIBERO's Panda): a grip-site rotation's columns are the site's (x, y, z)
axes; z is the approach axis, x the axis the fingers open along.  ``top_down_rotation(0)`` points
down with the fingers opening along world +y.

Rotations
    ``rotz(yaw)``, ``top_down_rotation(yaw) -> (3, 3)``  grip site pointing down; fingers open
                                                along ``(-sin yaw, cos yaw, 0)``
    ``finger_axis(rot) -> (3,)``                world direction the fingers open along
    ``yaw_of_finger_axis(direction) -> float``  inverse of the above (mod pi)
    ``current_yaw(rot)``, ``wrap_angle``, ``wrap_half_turn``
    ``nearest_equivalent_yaw(yaw, current)``    yaw or yaw + pi, whichever is closer (grasps are
                                                symmetric under a half turn)
    ``axis_angle_from_matrix(rot)``, ``rotation_error(target, current) -> (3,)`` world axis-angle
                                                taking current to target
    ``grip_frame(approach, finger)``            hand rotation from an approach and a finger axis
    ``tilted_approach(lean_dir, tilt)``         a downward approach leaning toward a direction
    ``closer_finger_sign(finger, approach, current_rot, wrist)``  the finger sign needing the smaller turn (inside the wrist's range)
    ``horizontal_perpendicular``, ``rotate_about_axis``, ``rotation_about_axis``

Hand geometry relative to the grip site
    ``MAX_GRIPPER_WIDTH``                       the open fingers' span
    ``TIP_BELOW_GRIP``, ``TIP_HALF``, ``grip_for_tip(tip, rot)``  fingertips
    ``PALM_HALF_U``, ``PALM_HALF_V``, ``PALM_Z_LO``, ``PALM_Z_HI``  the palm box

Point sets (``corners``: (G, 8, 3) geom bounding-box corners, see ``scene.geom_corners``)
    ``aabb(corners) -> (lo, hi)``               axis-aligned bounds
    ``box_overlap(corners, centre, u, half_u, half_v, z_lo, z_hi) -> float``  overlap volume of
                                                geoms with an oriented box (collision scoring)
    ``width_along(corners, direction) -> float`` horizontal extent along a direction
    ``footprint_widths(corners, n_angles)``     extents along evenly spread directions
    ``thinnest_direction(corners, n_angles)``   the thinnest of those: angle, unit vector, extent
"""

from __future__ import annotations

from dataclasses import dataclass

import math

import numpy as np

#: Grip-site orientation at yaw 0 pointing straight down (columns are the site's x, y, z axes):
#: the fingers open along the site's x axis, which is world +y here (measured at LIBERO's home pose).
_DOWN = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])

#: Fingers fully open: qpos ~ +-0.039 each, i.e. ~7.8 cm between the pads.
MAX_GRIPPER_WIDTH = 0.078
#: Fingertip reach below the grip site along the approach axis (measured on LIBERO's Panda).
TIP_BELOW_GRIP = 0.009
#: Half thickness of the closed fingertips across the finger axis.
TIP_HALF = 0.01
#: The palm box (m): half length along the finger axis, half width across it, and its height range
#: above the grip point (the palm spans ~+-10 cm along the finger axis, ~+-3 cm across).
PALM_HALF_U, PALM_HALF_V = 0.105, 0.035
PALM_Z_LO, PALM_Z_HI = 0.035, 0.16


# ------------------------------------------------------------------------------------------------
# Rotations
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


def grip_frame(approach: np.ndarray, finger: np.ndarray) -> np.ndarray:
    """Grip-site rotation whose z axis is ``approach`` and whose fingers open along ``finger``.

    Columns are the site's (x, y, z) axes: x = finger axis (orthogonalised against the approach),
    y = z cross x, matching ``top_down_rotation``'s convention.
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


@dataclass(frozen=True)
class WristJoint:
    """The arm's last joint, which rolls the hand: position, world axis and range (rad)."""

    q: float
    axis: np.ndarray
    lo: float
    hi: float


#: Distance (rad) from a wrist joint limit that a planned hand orientation keeps.
WRIST_MARGIN = 0.05


def wrist_turn(current_rot: np.ndarray, target_rot: np.ndarray, axis: np.ndarray) -> float:
    """Signed angle (rad) about ``axis`` that turns the current finger axis (column 0) onto the
    target's, both projected onto the plane perpendicular to ``axis``: what the wrist joint
    rolling about that axis has to turn."""
    a = np.asarray(axis, dtype=np.float64) / np.linalg.norm(axis)
    u = current_rot[:, 0] - a * float(current_rot[:, 0] @ a)
    v = target_rot[:, 0] - a * float(target_rot[:, 0] @ a)
    return float(math.atan2(float(np.cross(u, v) @ a), float(u @ v)))


def closer_finger_sign(
    finger: np.ndarray, approach: np.ndarray, current_rot: np.ndarray, wrist: WristJoint | None = None
) -> np.ndarray:
    """``finger`` or ``-finger`` (the same parallel-jaw hand), whichever needs the smaller turn;
    with ``wrist``, one that keeps the wrist joint ``WRIST_MARGIN`` inside its range comes first
    (the smaller turn can be the one past the joint's limit, where the hand then stalls)."""
    best, best_key = None, None
    for sign in (1.0, -1.0):
        rot = grip_frame(approach, sign * np.asarray(finger))
        err = float(np.linalg.norm(rotation_error(rot, current_rot)))
        outside = 0.0
        if wrist is not None:
            q = wrist.q + wrist_turn(current_rot, rot, wrist.axis)
            outside = max(0.0, wrist.lo + WRIST_MARGIN - q, q - (wrist.hi - WRIST_MARGIN))
        key = (outside > 0.0, err)
        if best_key is None or key < best_key:
            best, best_key = sign * np.asarray(finger, dtype=np.float64), key
    assert best is not None
    return best


def grip_for_tip(tip: np.ndarray, rot: np.ndarray) -> np.ndarray:
    """Grip-site position that puts the fingertips at ``tip`` for a hand orientation ``rot``."""
    return np.asarray(tip, dtype=np.float64) - np.asarray(rot)[:, 2] * TIP_BELOW_GRIP


# ------------------------------------------------------------------------------------------------
# Point sets
# ------------------------------------------------------------------------------------------------


def aabb(corners: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    pts = np.asarray(corners).reshape(-1, 3)
    return pts.min(axis=0), pts.max(axis=0)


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


def footprint_widths(corners: np.ndarray, n_angles: int) -> tuple[np.ndarray, np.ndarray]:
    """Horizontal extents of ``corners`` along ``n_angles`` directions evenly spread over [0, pi)."""
    angles = np.linspace(0, math.pi, n_angles, endpoint=False)
    widths = np.array([width_along(corners, np.array([math.cos(a), math.sin(a), 0.0])) for a in angles])
    return angles, widths


def thinnest_direction(corners: np.ndarray, n_angles: int) -> tuple[float, np.ndarray, float]:
    """The horizontal direction, among ``n_angles`` evenly spread over [0, pi), along which
    ``corners`` are thinnest: its angle, its unit vector, and their extent along it."""
    angles, widths = footprint_widths(corners, n_angles)
    k = int(np.argmin(widths))
    return float(angles[k]), np.array([math.cos(angles[k]), math.sin(angles[k]), 0.0]), float(widths[k])
