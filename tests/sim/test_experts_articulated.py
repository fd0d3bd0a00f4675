"""Experts for drawers, doors, knobs and pushing: pure geometry (fast) and real-sim episodes.

The default suite runs the geometry tests and one real-sim episode (turn on the stove, ~10 s);
``-m slow`` adds drawer, microwave and dispatch episodes on several init states.
"""

from __future__ import annotations

import math
from types import SimpleNamespace

import mujoco
import numpy as np
import pytest

from pipeline.core.config import DemoConfig, EnvConfig
from pipeline.sim.envs import LiberoEnv
from pipeline.sim.experts import make_expert
from pipeline.sim.experts.articulation import Articulation, articulation, beyond, coast_stop, joint_qpos
from pipeline.sim.experts.geometry import (
    TIP_BELOW_GRIP,
    WristJoint,
    closer_finger_sign,
    grip_for_tip,
    grip_frame,
    horizontal_perpendicular,
    rotate_about_axis,
    rotation_about_axis,
    tilted_approach,
    top_down_rotation,
    wrist_turn,
)
from pipeline.sim.experts.hinge import HingeExpert
from pipeline.sim.experts.push import push_direction, rotate_xy, support_extent

# ------------------------------------------------------------------------------------------------
# Pure geometry
# ------------------------------------------------------------------------------------------------


def test_grip_frame_is_a_rotation_with_the_requested_axes():
    approach = tilted_approach(np.array([0.0, 1.0, 0.0]), 0.6)
    rot = grip_frame(approach, np.array([1.0, 0.0, 0.0]))
    assert np.allclose(rot.T @ rot, np.eye(3), atol=1e-12)
    assert math.isclose(np.linalg.det(rot), 1.0, abs_tol=1e-12)
    assert np.allclose(rot[:, 2], approach / np.linalg.norm(approach))
    assert np.allclose(rot[:, 0], [1.0, 0.0, 0.0])  # already orthogonal to this approach


def test_grip_frame_matches_the_shared_top_down_convention():
    # top_down_rotation(0): pointing down, fingers along world +y
    assert np.allclose(grip_frame([0, 0, -1], [0, 1, 0]), top_down_rotation(0.0))


def test_grip_frame_refuses_a_finger_axis_along_the_approach():
    with pytest.raises(ValueError, match="parallel"):
        grip_frame([0, 0, -1], [0, 0, 2])


def test_tilted_approach_leans_toward_the_direction():
    a = tilted_approach(np.array([3.0, 0.0, 5.0]), 0.5)  # vertical part of the direction ignored
    assert np.isclose(np.linalg.norm(a), 1.0)
    assert np.isclose(a[2], -math.cos(0.5)) and np.isclose(a[0], math.sin(0.5)) and a[1] == 0.0
    assert np.allclose(tilted_approach(np.array([0.0, 1.0, 0.0]), 0.0), [0, 0, -1])


def test_horizontal_perpendicular():
    v = horizontal_perpendicular(np.array([0.0, 2.0, 1.0]))
    assert np.allclose(v, [-1.0, 0.0, 0.0])


def test_rotations_about_an_axis_agree():
    anchor = np.array([0.2, -0.1, 0.9])
    axis = np.array([0.0, 0.0, 2.0])
    p = np.array([0.5, 0.3, 1.0])
    q = rotate_about_axis(p, anchor, axis, 0.7)
    assert np.allclose(q, anchor + rotation_about_axis(axis, 0.7) @ (p - anchor))
    # distance to the axis and height are kept; a quarter turn maps x to y
    assert np.isclose(np.linalg.norm((q - anchor)[:2]), np.linalg.norm((p - anchor)[:2]))
    assert np.isclose(q[2], p[2])
    assert np.allclose(rotate_about_axis([1, 0, 0], np.zeros(3), [0, 0, 1], math.pi / 2), [0, 1, 0], atol=1e-12)


def test_grip_for_tip_puts_the_fingertips_on_the_point():
    rot = grip_frame(tilted_approach(np.array([1.0, 0.0, 0.0]), 0.4), [0, 1, 0])
    tip = np.array([0.1, 0.2, 0.95])
    grip = grip_for_tip(tip, rot)
    assert np.allclose(grip + rot[:, 2] * TIP_BELOW_GRIP, tip)


def test_beyond_respects_the_direction():
    assert beyond(-0.15, -0.14, -1.0) and not beyond(-0.13, -0.14, -1.0)
    assert beyond(0.6, 0.5, 1.0) and not beyond(0.5, 0.5, 1.0)


def test_support_extent_and_push_direction():
    square = np.array([[x, y, z] for x in (-0.05, 0.05) for y in (-0.02, 0.02) for z in (0.9, 0.92)])
    centre = np.array([0.0, 0.0, 0.91])
    assert np.isclose(support_extent(square, centre, np.array([1.0, 0.0, 0.0])), 0.05)
    assert np.isclose(support_extent(square, centre, np.array([0.0, -3.0, 0.0])), 0.02)
    d = push_direction(np.array([0.0, 0.0, 0.9]), np.array([0.3, 0.4, 0.0]))
    assert np.allclose(d, [0.6, 0.8, 0.0])
    with pytest.raises(ValueError):
        push_direction(np.zeros(3), np.zeros(3))
    assert np.allclose(rotate_xy(np.array([1.0, 0.0, 0.0]), math.pi / 2), [0.0, 1.0, 0.0], atol=1e-12)


# ------------------------------------------------------------------------------------------------
# Real simulation
# ------------------------------------------------------------------------------------------------


def run_expert_episode(env, init: int, seed: int = 0):
    """One expert episode under the suite's step cap: (expert, steps, first success step, actions)."""
    cap = EnvConfig().step_cap(env.task.suite)
    env.reset(init)
    expert = make_expert(env, np.random.default_rng([seed, init]), DemoConfig(), max_steps=cap)
    first, actions = None, []
    while not expert.finished and expert.n_steps < cap:
        action = expert.act()
        actions.append(action)
        env.step(action)
        if first is None and env.success():
            first = expert.n_steps
    return expert, expert.n_steps, first, np.array(actions)


@pytest.fixture(scope="module")
def stove_env():
    env = LiberoEnv("libero_goal", "turn_on_the_stove", cameras=False)
    yield env
    env.close()


@pytest.mark.sim
def test_stove_knob_expert_turns_the_stove_on_and_keeps_acting(stove_env):
    art = articulation(stove_env, "flat_stove_1", "turnon")
    assert art.kind == "hinge" and art.sign == 1.0 and art.act_threshold == 0.5  # LIBERO's ranges
    expert, steps, first, actions = run_expert_episode(stove_env, 0)
    assert isinstance(expert, HingeExpert)
    assert expert.succeeded and stove_env.success(), f"stove not on after {steps} steps"
    assert joint_qpos(stove_env, art) >= 0.5
    assert steps <= EnvConfig().step_cap("libero_goal")
    # the demo goes on after success (release, retreat, hold), and actions are valid OSC deltas
    assert first is not None and steps - first >= DemoConfig().post_success_steps - 1
    assert np.all(np.abs(actions) <= 1.0 + 1e-9)
    # the gripper closes over several steps (a ramp, not a single switch)
    grip = actions[:, 6]
    assert len(np.unique(np.round(grip[grip > -1.0], 3))) >= 3


SLOW_CASES = [
    ("libero_goal", 0, "DrawerExpert"),  # open the middle drawer
    ("libero_different_scenes", 1, "DrawerExpert"),  # open the bottom drawer
    ("libero_different_scenes", 4, "DrawerExpert"),  # close the bottom drawer
    ("libero_different_scenes", 6, "HingeExpert"),  # close the microwave
    ("libero_different_scenes", 7, "HingeExpert"),  # open the microwave
]


@pytest.mark.slow
@pytest.mark.sim
@pytest.mark.parametrize("suite,task,expert_name", SLOW_CASES)
def test_articulated_expert_succeeds_on_init_states(suite, task, expert_name):
    env = LiberoEnv(suite, task, cameras=False)
    try:
        for init in (0, 1):
            expert, steps, first, _ = run_expert_episode(env, init)
            assert type(expert).__name__ == expert_name
            assert expert.succeeded and env.success(), f"{suite}/{task} init {init}: no success in {steps} steps"
            assert steps <= EnvConfig().step_cap(suite)
    finally:
        env.close()


@pytest.mark.slow
@pytest.mark.sim
def test_dispatch_follows_goal_predicates():
    """Composite and push goals get the composite and push experts (picked from the BDDL goal)."""
    for task, name in ((3, "DrawerThenPlaceExpert"), (5, "PushExpert"), (0, "DrawerExpert")):
        env = LiberoEnv("libero_goal", task, cameras=False)
        try:
            env.reset(0)
            assert type(make_expert(env, np.random.default_rng(0), DemoConfig())).__name__ == name
        finally:
            env.close()


def test_coast_stop_predicts_where_a_damped_hinge_comes_to_rest():
    """A heavy damped wheel (LIBERO's stove knob is 1 kg m^2 with damping 1) set spinning
    coasts ``qvel * inertia / damping`` further; the prediction matches the simulated rest."""
    xml = """<mujoco><option timestep="0.002"/><worldbody><body name="wheel">
      <joint name="axle" type="hinge" axis="0 0 1" damping="1"/>
      <geom type="cylinder" size="0.05 0.01" mass="3"/>
      <inertial pos="0 0 0" mass="3" diaginertia="1 1 1"/></body></worldbody></mujoco>"""
    model = mujoco.MjModel.from_xml_string(xml)
    data = mujoco.MjData(model)
    env = SimpleNamespace(sim=SimpleNamespace(model=SimpleNamespace(_model=model), data=SimpleNamespace(_data=data)))
    art = Articulation("wheel", "axle", 0, 0, "hinge", 1, 1.0, 0.5, 2.0, 0.0, -0.1)
    data.qvel[0] = -0.6
    mujoco.mj_forward(model, data)
    predicted = coast_stop(env, art)
    assert predicted == pytest.approx(-0.6, rel=1e-6)  # inertia 1 / damping 1: tau = 1 s
    for _ in range(10_000):  # 20 s: twenty time constants
        mujoco.mj_step(model, data)
    assert float(data.qpos[0]) == pytest.approx(predicted, abs=0.01)


@pytest.mark.slow
@pytest.mark.ci
@pytest.mark.sim
def test_the_stove_stays_off_after_the_hand_leaves():
    """LIBERO's "off" window is the last 5 mrad before the knob's joint limit, and the knob is a
    heavy damped wheel: pushed until it is off, it coasted on, bounced off the limit and came to
    rest on again (0 of 10 init states).  The push now stops where the knob will coast into the
    window, the hand waits for it to rest and leaves the face sideways first; the knob must still
    be off after a long post-success phase."""
    env = LiberoEnv("libero_90", "KITCHEN_SCENE8_turn_off_the_stove", cameras=False)
    try:
        env.reset(0)
        expert = make_expert(env, np.random.default_rng(0), DemoConfig(post_success_steps=40), max_steps=600)
        while not expert.finished:
            env.step(expert.act())
        art = articulation(env, "flat_stove_1", "turnoff")
        assert expert.succeeded and env.success()
        assert joint_qpos(env, art) < art.rest_threshold
    finally:
        env.close()


def test_wrist_turn_and_a_finger_sign_that_keeps_the_wrist_in_range():
    """The two finger signs of a parallel-jaw hand are half a turn apart about the approach axis;
    the smaller turn is preferred unless it takes the hand-rolling joint past its limit (a
    drawer-closing push stalled there, 5 cm short of the bar)."""
    down = np.array([0.0, 0.0, -1.0])
    current = grip_frame(down, np.array([1.0, 0.0, 0.0]))
    quarter = grip_frame(down, np.array([0.0, 1.0, 0.0]))
    assert wrist_turn(current, quarter, down) == pytest.approx(-math.pi / 2)  # about -z: clockwise from above
    assert wrist_turn(current, current, down) == pytest.approx(0.0)
    finger = np.array([math.cos(0.3), math.sin(0.3), 0.0])  # 0.3 rad from the current finger axis
    free = WristJoint(q=0.0, axis=down, lo=-2.9, hi=2.9)
    assert np.allclose(closer_finger_sign(finger, down, current, free), finger)
    # the small turn (-0.3 about -z) would take the joint to -2.95, past -2.9 + margin
    at_limit = WristJoint(q=-2.65, axis=down, lo=-2.9, hi=2.9)
    assert np.allclose(closer_finger_sign(finger, down, current, at_limit), -finger)
    assert np.allclose(closer_finger_sign(finger, down, current), finger)  # no wrist given: the smaller turn


@pytest.mark.slow
@pytest.mark.sim
def test_a_push_that_stalls_starts_over_from_above():
    """libero_goal 5, init 1 (the benchmark's seed): the fingertips rode over the plate's rim and
    the hand sat there, the plate still, until the step cap.  A push that has not moved the plate
    for ``STALL_STEPS`` steps now starts over from above."""
    with LiberoEnv("libero_goal", "push_the_plate_to_the_front_of_the_stove", cameras=False) as env:
        env.reset(1)
        expert = make_expert(env, np.random.default_rng([0, 5, 1]), DemoConfig())
        while not expert.finished:
            env.step(expert.act())
        assert expert.succeeded and env.success()  # make_expert's budget is the 300-step cap
