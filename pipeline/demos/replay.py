"""Replay rendering versus live rendering: the check that a recorded demo shows what a live run shows.

``compare_replay_to_live`` steps a camera env live with a demo's executed actions, from its init
state and fixture layout, and reports per-step differences between the demo's stored (replay-
rendered) observations and the live ones (``ReplayComparison``); with a second env it also
re-renders each live state there, to separate physics drift from rendering differences.  The
recorder's two-pass design (``pipeline.demos.record``) holds when every difference is 0.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Iterable

import numpy as np

from pipeline.core.errors import ValidationError
from pipeline.demos.record import apply_model_layout
from pipeline.demos.types import Demo


@dataclass
class ReplayComparison:
    """Per-step differences between stored (replay-rendered) observations and a live camera run."""

    steps: np.ndarray  #: compared step indices
    state_max_abs: np.ndarray  #: |live sim state - recorded state|, max per step
    joint_max_abs: np.ndarray
    gripper_max_abs: np.ndarray
    ee_pos_max_abs: np.ndarray
    #: images: max abs pixel difference and fraction of differing pixel values, per camera
    agentview_max_abs: np.ndarray
    agentview_frac_diff: np.ndarray
    eye_in_hand_max_abs: np.ndarray
    eye_in_hand_frac_diff: np.ndarray
    #: rendering the *live* state through set_sim_state in another env versus the live frame
    #: (0 = the render is a pure function of the state); empty without a render env
    rerender_agentview_max_abs: np.ndarray
    rerender_joint_max_abs: np.ndarray
    live_success: bool

    def summary(self) -> dict[str, float]:
        return {
            name: float(np.max(getattr(self, name))) if len(getattr(self, name)) else float("nan")
            for name in (
                "state_max_abs",
                "joint_max_abs",
                "gripper_max_abs",
                "ee_pos_max_abs",
                "agentview_max_abs",
                "agentview_frac_diff",
                "eye_in_hand_max_abs",
                "eye_in_hand_frac_diff",
                "rerender_agentview_max_abs",
                "rerender_joint_max_abs",
            )
        } | {"live_success": float(self.live_success), "n_steps_compared": float(len(self.steps))}


def compare_replay_to_live(
    demo: Demo, live_env, render_env=None, steps: Iterable[int] | None = None
) -> ReplayComparison:
    """Step ``live_env`` (a camera ``LiberoEnv``) with the demo's executed actions from its init
    state and compare what it shows with the demo's stored observations at ``steps`` (all by
    default); with a ``render_env``, also re-render each live state there to separate physics
    drift from rendering differences."""
    if demo.init_state_index is None or demo.executed_actions is None:
        raise ValidationError("compare_replay_to_live needs a demo with init_state_index and executed_actions")
    wanted = set(range(len(demo)) if steps is None else steps)
    rows: dict[str, list[float]] = {f.name: [] for f in dataclasses.fields(ReplayComparison) if f.name != "live_success"}
    if render_env is live_env:
        raise ValueError("compare_replay_to_live: render_env must be another env than live_env")
    obs = live_env.reset(demo.init_state_index)
    if render_env is not None:
        render_env.reset(demo.init_state_index)  # hides the gripper sites, as in to_demo
    if demo.model_body_pos is not None:
        # Same fixture layout as the recording, and its exact post-settle start state (the
        # settle steps above ran with this reset's own layout).
        for env in (live_env, render_env) if render_env is not None else (live_env,):
            apply_model_layout(env, demo.model_body_pos, demo.model_body_quat)
        obs = live_env.set_sim_state(demo.states[0])
    for t in range(len(demo)):
        if t in wanted:
            state = live_env.get_sim_state()
            rows["steps"].append(t)
            rows["state_max_abs"].append(float(np.max(np.abs(state - demo.states[t]))))
            rows["joint_max_abs"].append(float(np.max(np.abs(obs.joint_states - demo.joint_states[t]))))
            rows["gripper_max_abs"].append(float(np.max(np.abs(obs.gripper_states - demo.gripper_states[t]))))
            rows["ee_pos_max_abs"].append(float(np.max(np.abs(obs.ee_pos - demo.ee_pos[t]))))
            for cam, stored in (("agentview", demo.agentview_rgb[t]), ("eye_in_hand", demo.eye_in_hand_rgb[t])):
                live = getattr(obs, f"{cam}_rgb").astype(np.int16)
                diff = np.abs(live - stored.astype(np.int16))
                rows[f"{cam}_max_abs"].append(float(diff.max()))
                rows[f"{cam}_frac_diff"].append(float(np.mean(diff > 0)))
            if render_env is not None:
                again = render_env.set_sim_state(state)
                rows["rerender_agentview_max_abs"].append(
                    float(np.max(np.abs(again.agentview_rgb.astype(np.int16) - obs.agentview_rgb.astype(np.int16))))
                )
                rows["rerender_joint_max_abs"].append(float(np.max(np.abs(again.joint_states - obs.joint_states))))
        obs = live_env.step(demo.executed_actions[t])
    return ReplayComparison(**{k: np.asarray(v) for k, v in rows.items()}, live_success=live_env.success())
