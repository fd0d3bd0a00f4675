"""Divergence localisation: the privileged ground truth and the candidate EDC features."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.core.config import ReviewConfig
from pipeline.review.divergence import (
    goal_along,
    goal_bodies,
    keypoints,
    keypoints_along,
    localise,
    relation_distance_curve,
    relations,
    true_divergence_frame,
)
from pipeline.core.errors import UnknownNameError, ValidationError
from pipeline.review.weighting import (
    EDC_FEATURES,
    edc_features,
    edc_summary,
    embedding_distance_curve,
    embedding_distance_matrix,
    separation_segment,
    smooth,
)
from tests.factories import load_benchmark


def pick_and_place(n: int, grasp_at: int, offset=(0.0, 0.0, 0.0)) -> np.ndarray:
    """(n, 3, 3) keypoints: the hand reaches an object by ``grasp_at``, then carries it to a basket.
    ``offset`` shifts the whole scene (another init state's layout)."""
    basket = np.array([0.3, 0.0, 0.0])
    obj0 = np.array([0.0, 0.2, 0.0])
    hand0 = np.array([0.0, 0.0, 0.3])
    kp = np.empty((n, 3, 3))
    for t in range(n):
        if t < grasp_at:
            hand = hand0 + (obj0 - hand0) * t / grasp_at
            obj = obj0
        else:
            s = (t - grasp_at) / max(1, n - 1 - grasp_at)
            obj = obj0 + (basket - obj0) * s
            hand = obj
        kp[t] = [hand, obj, basket]
    return kp + np.asarray(offset)


def test_a_rollout_that_drops_the_object_diverges_where_it_dropped_it():
    demo = pick_and_place(100, grasp_at=40)
    rollout = demo[:70].copy()
    # From frame 70 on the hand rises and the object stays: the relation breaks there.
    for t in range(30):
        frame = rollout[-1].copy()
        frame[0] = frame[0] + np.array([0.0, 0.0, 0.01 * (t + 1)])
        rollout = np.concatenate([rollout, frame[None]])
    curve = relation_distance_curve(relations(demo), relations(rollout))
    t_star = true_divergence_frame(curve, 0.03)
    # The demo's object moves 6 mm a frame, so demo frames up to 3 cm past frame 69 still count
    # as followed: the truth lands 3 cm (5 frames) after the drop.
    assert t_star is not None and 70 <= t_star <= 75
    # Reaching the end of the demo is no divergence.
    assert true_divergence_frame(relation_distance_curve(relations(demo), relations(demo)), 0.03) is None


def test_the_relations_ignore_where_the_init_state_put_the_scene():
    demo = pick_and_place(60, grasp_at=20)
    other_layout = pick_and_place(60, grasp_at=20, offset=(0.05, -0.04, 0.0))
    curve = relation_distance_curve(relations(demo), relations(other_layout))
    np.testing.assert_allclose(curve, 0.0, atol=1e-12)
    assert true_divergence_frame(curve, 0.03) is None
    assert relations(demo).shape == (60, 3)  # hand-object, hand-basket, object-basket


def test_true_divergence_frame_on_known_curves():
    assert true_divergence_frame(np.array([0.0, 0.0, 0.1, 0.0, 0.2, 0.3]), 0.05) == 4
    assert true_divergence_frame(np.array([0.2, 0.3]), 0.05) == 0  # never followed the demo
    assert true_divergence_frame(np.array([0.2, 0.0]), 0.05) is None  # reached the end
    # Up to the demo's goal frame only: a rollout that stopped at success never shows the release.
    assert true_divergence_frame(np.array([0.0, 0.01, 0.02, 0.3, 0.4]), 0.05) == 3
    assert true_divergence_frame(np.array([0.0, 0.01, 0.02, 0.3, 0.4]), 0.05, goal_frame=2) is None
    with pytest.raises(ValidationError, match="goal_frame"):
        true_divergence_frame(np.array([0.0, 0.1]), 0.05, goal_frame=2)
    with pytest.raises(ValidationError):
        true_divergence_frame(np.array([]), 0.05)
    with pytest.raises(ValidationError):
        true_divergence_frame(np.array([0.1]), 0.0)
    with pytest.raises(ValidationError):
        relations(np.zeros((4, 1, 3)))


def follows_then_leaves(n_demo: int = 100, leave_at: int = 40) -> tuple[np.ndarray, np.ndarray]:
    """A demo moving along axis 0 and a rollout following it to ``leave_at``, then moving away on
    axis 1: the EDC is 0 before ``leave_at`` and ``t - leave_at`` after (as in test_weighting)."""
    demo = np.zeros((n_demo, 4))
    demo[:, 0] = np.arange(n_demo)
    rollout = np.zeros((leave_at + 60, 4))
    rollout[: leave_at + 1, 0] = np.arange(leave_at + 1)
    rollout[leave_at + 1 :, 0] = leave_at
    rollout[leave_at + 1 :, 1] = np.arange(1, 60) * 3.0
    return demo, rollout


def test_localise_scores_the_band_against_the_known_divergence_frame():
    demo, rollout = follows_then_leaves()
    r = ReviewConfig()
    edc = smooth(embedding_distance_curve(embedding_distance_matrix(demo, rollout)), r.smooth_window)
    loc = localise(edc, 40, r.low_frac, r.high_frac, r.pad)
    # The band is 1/8..1/3 of max (59): frames ~47..60, the padded segment reaches back over 40.
    assert loc.band and loc.covered and 5 <= loc.start_error <= 9
    block = separation_segment(edc, r.low_frac, r.high_frac, 0, "max")
    assert loc.segment_frac == pytest.approx((min(len(edc), block[1] + r.pad) - max(0, block[0] - r.pad)) / len(edc))
    far = localise(edc, 5, r.low_frac, r.high_frac, r.pad)
    assert far.band and not far.covered and far.start_error > 30
    flat = localise(np.ones(50), 10, r.low_frac, r.high_frac, r.pad)
    assert flat == type(flat)(band=False, covered=False, start_error=None, segment_frac=0.0)
    floor, peak, arg = edc_summary(edc)
    assert floor == pytest.approx(0.0, abs=1e-9) and peak == pytest.approx(edc.max()) and arg == int(edc.argmax())


def test_edc_features_by_name():
    rng = np.random.default_rng(0)
    cams = {"agentview": rng.standard_normal((6, 5)) + 3.0, "eye_in_hand": rng.standard_normal((6, 4))}
    stats = {"agentview": (np.full(5, 3.0), np.full(5, 2.0)), "eye_in_hand": (np.zeros(4), np.ones(4))}
    assert {"agentview", "agentview_std", "agentview_rel", "eye_in_hand", "eye_in_hand_std", "eye_in_hand_rel",
            "both", "both_rel"} <= set(EDC_FEATURES.names())  # fmt: skip
    np.testing.assert_array_equal(edc_features("agentview", cams), cams["agentview"])
    np.testing.assert_allclose(edc_features("agentview_std", cams, stats), (cams["agentview"] - 3.0) / 2.0)
    rel = edc_features("eye_in_hand_rel", cams)
    np.testing.assert_array_equal(rel[0], 0.0)
    np.testing.assert_allclose(rel[3], cams["eye_in_hand"][3] - cams["eye_in_hand"][0])
    both = edc_features("both", cams, stats)
    assert both.shape == (6, 9)
    np.testing.assert_allclose(both[:, 5:], cams["eye_in_hand"])
    np.testing.assert_array_equal(edc_features("both_rel", cams, stats)[0], 0.0)
    with pytest.raises(ValidationError, match="eye_in_hand"):
        edc_features("eye_in_hand", {"agentview": cams["agentview"]})
    with pytest.raises(ValidationError, match="mean, std"):
        edc_features("agentview_std", cams, None)
    with pytest.raises(UnknownNameError, match="EDC feature"):
        edc_features("nope", cams)


@pytest.mark.sim
def test_goal_keypoints_of_a_real_task_follow_the_sim_state():
    from pipeline.sim.envs import LiberoEnv  # local: LIBERO's simulator, only the sim tests need it

    with LiberoEnv("libero_object", 0, cameras=False) as env:
        env.reset(0)
        bodies = goal_bodies(env)
        assert len(bodies) == 2 and bodies[1].startswith("basket")  # (On <object> basket_..._region)
        s0 = env.get_sim_state()
        k0 = keypoints(env)
        for _ in range(5):
            env.step(np.array([0.0, 0.0, 1.0, 0.0, 0.0, 0.0, -1.0]))
        s1 = env.get_sim_state()
        along = keypoints_along(env, np.stack([s0, s1]))
        assert not goal_along(env, np.stack([s0, s1])).any()  # nothing is in the basket yet
        np.testing.assert_allclose(along[0], k0, atol=1e-9)
        assert along[1, 0, 2] > along[0, 0, 2] + 0.005  # the hand rose
        np.testing.assert_allclose(along[1, 1:], along[0, 1:], atol=5e-3)  # the objects did not move


def test_the_localisation_summary_scores_coverage_against_false_bands():
    bench = load_benchmark("divergence_localisation")
    hit = {"band": True, "covered": True, "start_error": 4, "segment_frac": 0.25}
    miss = {"band": False, "covered": False, "start_error": None}
    pairs = [
        {"rollout_success": False, "divergence": 40, "candidates": {"a/max": hit, "b/max": miss}},
        {"rollout_success": False, "divergence": 12, "candidates": {"a/max": {**hit, "start_error": -8}, "b/max": hit}},
        {"rollout_success": False, "divergence": None, "candidates": {"a/max": miss, "b/max": miss}},  # not counted
        {"rollout_success": True, "divergence": None, "candidates": {"a/max": hit, "b/max": miss}},
    ]
    a, b = bench.summarise(pairs, [("a", "max"), ("b", "max")])
    assert (a["n_failed_pairs"], a["covered"], a["median_abs_start_error"], a["success_pairs_with_band"]) == (2, 2, 6.0, 1)
    assert a["score"] == pytest.approx(1.0 - 1.0) and b["score"] == pytest.approx(0.5 - 0.0)
    # chance: the segments' shares of their demos, summed over the counted failed pairs
    assert a["chance_covered"] == pytest.approx(0.5) and b["chance_covered"] == pytest.approx(0.25)
