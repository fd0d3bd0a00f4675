"""Where a failed rollout left a demo, from privileged sim state: the ground truth that the EDC's
separation band tries to find from camera embeddings alone (issue 17, section 2).

The review's selective weighting guesses, from image embeddings, the demo frames around which a
failed rollout stopped following the demo.  In simulation the truth is measurable: the positions
of the gripper and of the objects the task's goal predicates name (its *keypoints*), in metres.

- ``goal_bodies(env)``: the scene bodies the goal predicates name (a region's owning body for a
  region argument), in BDDL order; read from the goal, never from the task's name.
- ``keypoints(env)``: ``(K, 3)`` = the grip site, then each goal body's position.
- ``keypoints_along(env, states)``: ``(T, K, 3)`` for a sequence of flattened MuJoCo states (a
  demo's ``states``, a rollout's ``EpisodeResult.sim_states``); sets each state on an env of the
  same task (no cameras needed) and reads the keypoints.
- ``relations(kp)``: ``(T, K(K-1)/2)`` pairwise distances between the keypoints (gripper to each
  object, object to target): the task's object/gripper relation, unchanged by where an init state
  put the objects (two init states' layouts differ by centimetres, which raw positions would
  count as divergence from frame 0).
- ``relation_distance_curve(demo_rel, rollout_rel)``: for each demo frame, how far the closest
  rollout frame's relations are (largest absolute difference): the privileged twin of the EDC
  (time alignment by nearest frame, as the EDC's row minimum does).
- ``true_divergence_frame(curve, threshold_m, goal_frame)``: the first demo frame after which the
  rollout never again comes within ``threshold_m`` of the demo, up to the demo's first goal frame
  (``goal_along``; None when the rollout reached it, i.e. did not diverge).
- ``localise(edc, divergence, ...)``: how a candidate EDC's band relates to that frame: did it find
  a band, does the padded segment cover the frame, and by how many frames is the band's start off.

Limitation: keypoints are body positions.  For goals on articulated fixtures (open a drawer, turn a
knob) the fixture body does not move; their joint state is not a keypoint here, so those tasks'
divergence reads only the gripper and the movable goal objects.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.core.errors import ValidationError
from pipeline.sim.experts.goals import describe_target, goal_of
from pipeline.sim.experts.scene import body_pos, robot_state
from pipeline.review.weighting import separation_segment

#: Default distance (metres) beyond which a rollout frame no longer "follows" a demo frame: a few
#: centimetres is a missed grasp or an object knocked off its path; the experts' waypoint jitter is
#: 5 mm and the DART noise moves the hand by ~1 cm.
DEFAULT_DIVERGENCE_THRESHOLD_M = 0.03


def goal_bodies(env) -> list[str]:
    """The bodies the goal predicates name (an object, a fixture, or a region's owner), unique, in order."""
    out: list[str] = []
    for pred in goal_of(env):
        for arg in pred.args:
            info = describe_target(env, arg)
            if info.body is not None and info.body not in out:
                out.append(info.body)
    return out


def keypoints(env, bodies: list[str] | None = None) -> np.ndarray:
    """``(K, 3)``: the grip site's position, then each of ``bodies`` (default ``goal_bodies``)."""
    bodies = goal_bodies(env) if bodies is None else bodies
    return np.stack([robot_state(env).ee_pos, *[body_pos(env, b) for b in bodies]]).astype(np.float64)


def keypoints_along(env, states: np.ndarray) -> np.ndarray:
    """``(T, K, 3)`` keypoints of every flattened MuJoCo state of ``states`` (``(T, S)``).

    ``env`` must be an env of the task the states came from; its cameras are not used.  The env's
    state is left at the last of ``states``.
    """
    states = np.asarray(states, dtype=np.float64)
    if states.ndim != 2 or len(states) == 0:
        raise ValidationError(f"states must be a non-empty (T, S) array; got shape {states.shape}")
    bodies = goal_bodies(env)
    out = np.empty((len(states), len(bodies) + 1, 3))
    for t, state in enumerate(states):
        env.raw.set_state(state)
        env.sim.forward()
        out[t] = keypoints(env, bodies)
    return out


def goal_along(env, states: np.ndarray) -> np.ndarray:
    """``(T,)`` bool: whether the task's goal (the env's own predicate) holds in each state.

    A demo goes on for ``DemoConfig.post_success_steps`` after its goal first holds (release,
    retreat) while a rollout stops at success, so the truth compares a rollout with the demo up to
    the demo's first goal frame (``true_divergence_frame(..., goal_frame)``)."""
    states = np.asarray(states, dtype=np.float64)
    out = np.zeros(len(states), dtype=bool)
    for t, state in enumerate(states):
        env.raw.set_state(state)
        env.sim.forward()
        out[t] = env.success()
    return out


def relations(kp: np.ndarray) -> np.ndarray:
    """``(T, K(K-1)/2)``: the distance between every pair of keypoints of every frame of ``(T, K, 3)``."""
    kp = np.asarray(kp, np.float64)
    if kp.ndim != 3 or kp.shape[1] < 2 or kp.shape[2] != 3:
        raise ValidationError(f"keypoints must be a (T, K >= 2, 3) array; got shape {kp.shape}")
    i, j = np.triu_indices(kp.shape[1], k=1)
    return np.linalg.norm(kp[:, i] - kp[:, j], axis=-1)


def relation_distance_curve(demo_rel: np.ndarray, rollout_rel: np.ndarray) -> np.ndarray:
    """``(Td,)``: for each demo frame, min over rollout frames of the largest relation difference."""
    demo, roll = np.asarray(demo_rel, np.float64), np.asarray(rollout_rel, np.float64)
    if demo.ndim != 2 or roll.ndim != 2 or demo.shape[1] != roll.shape[1] or 0 in (len(demo), len(roll)):
        raise ValidationError(f"relations must be non-empty (T, R) arrays of equal R; got {demo.shape} and {roll.shape}")
    return np.abs(demo[:, None] - roll[None, :]).max(axis=-1).min(axis=1)


def true_divergence_frame(
    curve: np.ndarray, threshold_m: float = DEFAULT_DIVERGENCE_THRESHOLD_M, goal_frame: int | None = None
) -> int | None:
    """The first demo frame from which ``curve`` stays above ``threshold_m`` to the end, or None
    if the last frame is within the threshold (the rollout reached the demo's end state).

    ``goal_frame``: the demo's first frame in which its goal holds; frames after it (the demo's
    release and retreat, which a rollout that stops at success never shows) are not compared."""
    curve = np.asarray(curve, dtype=np.float64)
    if curve.ndim != 1 or len(curve) == 0:
        raise ValidationError(f"curve must be a non-empty 1-D array; got shape {curve.shape}")
    if threshold_m <= 0:
        raise ValidationError(f"threshold_m must be > 0; got {threshold_m}")
    if goal_frame is not None:
        if not 0 <= goal_frame < len(curve):
            raise ValidationError(f"goal_frame {goal_frame} is outside the demo's {len(curve)} frames")
        curve = curve[: goal_frame + 1]
    within = np.flatnonzero(curve <= threshold_m)
    if len(within) and within[-1] == len(curve) - 1:
        return None
    return int(within[-1] + 1) if len(within) else 0


@dataclass(frozen=True)
class Localisation:
    """How one candidate EDC's band relates to the true divergence frame of one pair."""

    band: bool  #: the band found a block
    covered: bool  #: the padded segment contains the true divergence frame
    start_error: int | None  #: (band block's first frame) - (true divergence frame); None without a band
    #: share of the demo's frames inside the padded segment (0 without a band): the chance that the
    #: segment covers a divergence frame drawn uniformly from the demo, the baseline for ``covered``
    segment_frac: float = 0.0


def localise(
    edc_smoothed: np.ndarray, divergence: int, low_frac: float, high_frac: float, pad: int, reference: str = "max"
) -> Localisation:
    """Compare the separation band of ``edc_smoothed`` (the weighting's own rule) with ``divergence``."""
    block = separation_segment(edc_smoothed, low_frac, high_frac, 0, reference)
    if block is None:
        return Localisation(band=False, covered=False, start_error=None)
    start, stop = max(0, block[0] - pad), min(len(edc_smoothed), block[1] + pad)
    return Localisation(band=True, covered=start <= divergence < stop, start_error=int(block[0] - divergence),
                        segment_frac=(stop - start) / len(edc_smoothed))


__all__ = [
    "DEFAULT_DIVERGENCE_THRESHOLD_M",
    "Localisation",
    "goal_along",
    "goal_bodies",
    "keypoints",
    "keypoints_along",
    "localise",
    "relation_distance_curve",
    "relations",
    "true_divergence_frame",
]
