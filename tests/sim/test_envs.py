"""The LIBERO env adapter on the real simulator: cameras, reset, step, sim state, errors."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.core.config import DemoConfig
from pipeline.sim.envs import LiberoEnv, Observation, quat_xyzw_to_axis_angle, to_upright
from pipeline.core.errors import InitStateOutOfRangeError, UnknownSuiteError, UnknownTaskError, ValidationError
from pipeline.sim.experts import make_expert


def test_to_upright_flips_both_image_axes():
    images = np.arange(2 * 3 * 4 * 3, dtype=np.uint8).reshape(2, 3, 4, 3)
    up = to_upright(images)
    assert up.shape == images.shape
    np.testing.assert_array_equal(up[1, 0, 0], images[1, 2, 3])
    np.testing.assert_array_equal(to_upright(up), images)
    with pytest.raises(ValidationError, match="shape"):
        to_upright(np.zeros((4, 4)))


def test_quat_to_axis_angle_matches_known_rotations():
    np.testing.assert_allclose(quat_xyzw_to_axis_angle([0, 0, 0, 1]), 0.0)
    half = np.sin(np.pi / 4)
    np.testing.assert_allclose(quat_xyzw_to_axis_angle([0, 0, half, half]), [0, 0, np.pi / 2], atol=1e-12)
    # q and -q are one rotation
    np.testing.assert_allclose(quat_xyzw_to_axis_angle([0, 0, -half, -half]), [0, 0, np.pi / 2], atol=1e-12)


def test_unknown_suite_and_task_are_named():
    with pytest.raises(UnknownSuiteError, match="libero_nope"):
        LiberoEnv("libero_nope", 0, cameras=False)
    with pytest.raises(UnknownTaskError, match="0..9; got index 10"):
        LiberoEnv("libero_object", 10, cameras=False)
    with pytest.raises(UnknownTaskError, match="no_such_task"):
        LiberoEnv("libero_goal", "no_such_task", cameras=False)


@pytest.fixture(scope="module")
def camera_env():
    env = LiberoEnv("libero_object", 0)
    yield env
    env.close()


def _check_image(img: np.ndarray) -> None:
    assert img.shape == (128, 128, 3) and img.dtype == np.uint8
    # non-blank: a real scene has many distinct grey levels and spread
    assert img.std() > 10 and len(np.unique(img)) > 50


@pytest.mark.sim
def test_camera_env_resets_steps_and_renders_both_cameras(camera_env):
    obs = camera_env.reset(0)
    assert isinstance(obs, Observation)
    _check_image(obs.agentview_rgb)
    _check_image(obs.eye_in_hand_rgb)
    assert obs.joint_states.shape == (7,) and obs.gripper_states.shape == (2,)
    assert obs.ee_pos.shape == (3,) and obs.ee_ori.shape == (3,)
    start = obs.ee_pos.copy()
    for _ in range(5):
        obs = camera_env.step(np.array([0, 0, 1.0, 0, 0, 0, -1]))  # up, gripper open
    _check_image(obs.agentview_rgb)
    _check_image(obs.eye_in_hand_rgb)
    assert obs.ee_pos[2] > start[2] + 0.02, "five full +z actions should lift the hand a few cm"
    assert not camera_env.success()
    # set_sim_state reproduces the observation of a state (what demo replay relies on)
    state = camera_env.get_sim_state()
    again = camera_env.set_sim_state(state)
    np.testing.assert_allclose(again.joint_states, obs.joint_states)
    assert np.abs(again.agentview_rgb.astype(int) - obs.agentview_rgb).mean() < 1.0
    with pytest.raises(ValidationError, match="sim state must have shape"):
        camera_env.set_sim_state(state[:-1])
    with pytest.raises(ValidationError, match="7 entries"):
        camera_env.step(np.zeros(6))
    with pytest.raises(InitStateOutOfRangeError, match="0..49; got 50"):
        camera_env.reset(50)


@pytest.mark.sim
def test_env_without_cameras_is_deterministic_and_matches_camera_env(camera_env):
    with LiberoEnv("libero_object", 0, cameras=False) as bare:
        obs = bare.reset(3)
        assert obs.agentview_rgb is None and obs.eye_in_hand_rgb is None
        actions = [np.array([0.3, -0.2, -0.5, 0, 0, 0.1, 1.0])] * 8
        for a in actions:
            bare.step(a)
        bare_state = bare.get_sim_state()
        bare.reset(3)
        for a in actions:
            bare.step(a)
        np.testing.assert_array_equal(bare.get_sim_state(), bare_state)
    # The same actions in a camera env reach the same state: experts plan without cameras.
    camera_env.reset(3)
    for a in actions:
        camera_env.step(a)
    np.testing.assert_allclose(camera_env.get_sim_state(), bare_state, atol=1e-9)


@pytest.mark.sim
def test_fixture_layout_is_fixed_per_init_state_and_leaves_numpy_rng_alone():
    """LIBERO samples fixture poses from numpy's global RNG at reset; ours are fixed per init state."""
    def layout(env):
        model = env.sim.model
        return np.array(model.body_pos).copy(), np.array(model.body_quat).copy()

    np.random.seed(123)
    with LiberoEnv("libero_goal", 0, cameras=False) as first, LiberoEnv("libero_goal", 0, cameras=False) as second:
        state_before = np.random.get_state()[1].copy()
        first.reset(1)
        # the caller's global RNG is restored after the seeded fixture draw
        np.testing.assert_array_equal(np.random.get_state()[1], state_before)
        np.random.rand(5)  # and a caller's own draws must not change the layout
        second.reset(1)
        np.testing.assert_array_equal(layout(first)[0], layout(second)[0])
        np.testing.assert_array_equal(layout(first)[1], layout(second)[1])
        np.testing.assert_array_equal(first.get_sim_state(), second.get_sim_state())
        before = layout(first)[0]
        first.reset(2)  # another init state gets its own layout
        assert not np.array_equal(layout(first)[0], before)


@pytest.mark.sim
def test_substep_skips_keep_every_state_bit_identical():
    """110 steps of an expert episode, through the grasp, with and without the substep skips: the
    same sim state after every step; one forward per physics substep was skipped."""
    def episode(skip: bool) -> tuple[np.ndarray, LiberoEnv]:
        env = LiberoEnv("libero_object", 0, cameras=False, settle_steps=4, skip_redundant_substep_work=skip)
        env.reset(0)
        expert = make_expert(env, np.random.default_rng(0), DemoConfig(), max_steps=110)
        states = []
        for _ in range(110):
            env.step(expert.act())
            states.append(env.get_sim_state())
        env.close()
        return np.array(states), env

    plain, plain_env = episode(False)
    skipped, skip_env = episode(True)
    assert plain_env.substep_skips is None
    np.testing.assert_array_equal(skipped, plain)
    # 110 steps of 25 substeps (plus the settle steps): every substep's repeat was skipped
    assert skip_env.substep_skips.skipped >= 110 * 25
