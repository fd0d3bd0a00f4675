"""Selective weighting on synthetic embeddings whose divergence point is known."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from pipeline.core.config import ReviewConfig
from pipeline.core.errors import ValidationError
from pipeline.review.weighting import (
    demo_weighting,
    embedding_distance_curve,
    embedding_distance_matrix,
    normalise_weights,
    selective_weights,
    separation_segment,
    smooth,
)
from tests.factories import EMBED_DIM, diverging_rollout, straight_demo


def test_distance_matrix_and_curve_match_brute_force():
    rng = np.random.default_rng(1)
    a, b = rng.standard_normal((7, 5)), rng.standard_normal((9, 5))
    edm = embedding_distance_matrix(a, b)
    brute = np.linalg.norm(a[:, None, :] - b[None, :, :], axis=-1)
    np.testing.assert_allclose(edm, brute, atol=1e-10)
    np.testing.assert_allclose(embedding_distance_curve(edm), brute.min(1))
    with pytest.raises(ValidationError, match="dim"):
        embedding_distance_matrix(a, rng.standard_normal((3, 4)))


def test_smooth_keeps_length_and_handles_edges():
    curve = np.array([0.0, 0.0, 3.0, 0.0, 0.0, 6.0])
    out = smooth(curve, 3)
    assert out.shape == curve.shape
    np.testing.assert_allclose(out, [0.0, 1.0, 1.0, 1.0, 2.0, 3.0])  # ends average the frames present
    np.testing.assert_array_equal(smooth(curve, 1), curve)
    np.testing.assert_allclose(smooth(np.full(10, 2.5), 5), 2.5)  # a constant stays constant
    with pytest.raises(ValidationError):
        smooth(curve, 0)


def test_segment_lands_after_the_known_divergence_point():
    demo = straight_demo(120)
    diverge = 40
    rollout = diverging_rollout(demo, diverge, 150)
    edc = smooth(embedding_distance_curve(embedding_distance_matrix(demo, rollout)), 5)
    # EDC after divergence is t - 40, max 79: band [79/8, 79/3] = frames 40 + [~10, ~26].
    unpadded = separation_segment(edc, 1 / 8, 1 / 3, pad=0)
    assert unpadded is not None
    start, stop = unpadded
    assert diverge + 8 <= start <= diverge + 12
    assert diverge + 24 <= stop - 1 <= diverge + 28
    padded = separation_segment(edc, 1 / 8, 1 / 3, pad=15)
    assert padded == (start - 15, stop + 15)
    assert padded[0] <= diverge + 12 - 15 < diverge  # padding reaches back over the divergence point


def test_padding_clips_at_both_ends():
    # Band from frame 2 to 5 of a 10-frame curve: padding 15 must stop at 0 and 10.
    curve = np.array([0.0, 0.0, 2.0, 2.0, 2.0, 2.0, 9.0, 9.0, 9.0, 10.0])
    assert separation_segment(curve, 1 / 8, 1 / 3, pad=0) == (2, 6)
    assert separation_segment(curve, 1 / 8, 1 / 3, pad=15) == (0, 10)
    assert separation_segment(curve, 1 / 8, 1 / 3, pad=1) == (1, 7)


def test_last_block_is_taken():
    curve = np.array([0, 2, 2, 0, 0, 2, 2, 2, 0, 10], dtype=float)
    assert separation_segment(curve, 1 / 8, 1 / 3, pad=0) == (5, 8)


def test_no_band_and_flat_curves_give_none():
    assert separation_segment(np.zeros(20), 1 / 8, 1 / 3, 15) is None
    jump = np.array([0.0] * 10 + [10.0] * 10)  # jumps straight past the band
    assert separation_segment(jump, 1 / 8, 1 / 3, 15) is None


def test_weights_bonus_clip_and_normalisation():
    cfg = ReviewConfig()
    demo = straight_demo(120)
    rollouts = [diverging_rollout(demo, 40, 150) for _ in range(7)]
    res = demo_weighting(demo, rollouts, cfg)
    assert res.n_failed_used == cfg.max_failed_rollouts == 5
    assert res.n_no_band == 0
    w = res.weights
    assert w.shape == (120,)
    np.testing.assert_allclose(w.mean(), 1.0)
    # 5 identical failures: 1 + 5*0.3 = 2.5 clipped to 2 inside, 1 outside, then mean-normalised.
    seg = res.segments[0]
    inside = np.zeros(120, bool)
    inside[seg[0] : seg[1]] = True
    raw = np.where(inside, 2.0, 1.0)
    np.testing.assert_allclose(w, raw * 120 / raw.sum())
    assert w.max() <= cfg.clip_max
    # One failure: bonus 0.3 only.
    w1 = selective_weights(demo, rollouts[:1], cfg)
    raw1 = np.where(inside, 1.3, 1.0)
    np.testing.assert_allclose(w1, raw1 * 120 / raw1.sum())


def test_normalisation_is_mean_one_whatever_the_length():
    cfg = ReviewConfig()
    for length in (60, 120, 250):
        demo = straight_demo(length)
        w = selective_weights(demo, [diverging_rollout(demo, length // 3, length + 20)], cfg)
        assert len(w) == length
        assert w.sum() == pytest.approx(length)
    np.testing.assert_allclose(normalise_weights(np.array([1.0, 3.0])), [0.5, 1.5])


def test_no_failure_and_no_band_are_uniform():
    cfg = ReviewConfig()
    demo = straight_demo(80)
    np.testing.assert_array_equal(selective_weights(demo, [], cfg), np.ones(80))
    # A "failed" rollout that saw every demo frame: EDC ~0 everywhere (noise only) -> any band is
    # pure noise; make it exactly zero to test the no-band path deterministically.
    res = demo_weighting(demo, [demo.copy()], cfg)
    assert res.n_no_band == 1
    np.testing.assert_array_equal(res.weights, np.ones(80))


def test_rula_switch_is_uniform_and_unknown_weighting_fails():
    cfg = dataclasses.replace(ReviewConfig(), weighting="rula")
    demo = straight_demo(50)
    w = selective_weights(demo, [diverging_rollout(demo, 10, 60)], cfg)
    np.testing.assert_array_equal(w, np.ones(50))
    with pytest.raises(ValueError, match="review.weighting must be one of rwla, rula"):
        dataclasses.replace(cfg, weighting="nope")  # refused when the config is built


def test_weights_do_not_depend_on_rollout_length():
    cfg = ReviewConfig()
    demo = straight_demo(120)
    base = diverging_rollout(demo, 40, 100)
    # Stuck after failing: the last frame repeated up to the step cap.
    stuck = np.concatenate([base, np.repeat(base[-1:], 180, axis=0)])
    # Truncated tail: the rollout stopped 20 frames after it started to drift away.
    far = diverging_rollout(demo, 40, 200)
    truncated = far[:61]
    w_base = selective_weights(demo, [base], cfg)
    np.testing.assert_array_equal(selective_weights(demo, [stuck], cfg), w_base)
    np.testing.assert_array_equal(selective_weights(demo, [far], cfg), selective_weights(demo, [truncated], cfg))
    np.testing.assert_array_equal(selective_weights(demo, [truncated], cfg), w_base)


def test_invalid_inputs_name_the_problem():
    with pytest.raises(ValidationError, match="demo embeddings"):
        embedding_distance_matrix(np.zeros((0, 3)), np.zeros((2, 3)))
    with pytest.raises(ValidationError, match="NaN"):
        embedding_distance_matrix(np.full((2, 3), np.nan), np.zeros((2, 3)))
    with pytest.raises(ValidationError, match="low_frac"):
        separation_segment(np.ones(3), 0.5, 0.2, 0)


def test_range_band_reference_measures_the_rise_above_the_floor():
    # A curve that never comes near 0 (floor 10, rising to 22): no band of the max, a band of the rise.
    curve = np.concatenate([np.full(30, 10.0), np.linspace(10.0, 22.0, 40)])
    assert separation_segment(curve, 1 / 8, 1 / 3, 0) is None
    seg = separation_segment(curve, 1 / 8, 1 / 3, 0, reference="range")
    assert seg is not None
    rise = (curve - 10.0) / 12.0
    inside = np.flatnonzero((rise >= 1 / 8) & (rise <= 1 / 3))
    assert seg == (inside[0], inside[-1] + 1)
    # On a curve starting at 0, "range" and "max" agree.
    zero_start = np.concatenate([np.zeros(10), np.linspace(0, 9, 30)])
    assert separation_segment(zero_start, 1 / 8, 1 / 3, 5, "range") == separation_segment(zero_start, 1 / 8, 1 / 3, 5)
    with pytest.raises(ValidationError, match="band reference"):
        separation_segment(curve, 1 / 8, 1 / 3, 0, reference="median")
    cfg = dataclasses.replace(ReviewConfig(), band_reference="range")
    demo = straight_demo(100)
    offset = diverging_rollout(demo, 40, 120) + np.eye(EMBED_DIM)[5] * 30.0  # a constant scene difference > max/3
    assert demo_weighting(demo, [offset], ReviewConfig()).n_no_band == 1
    assert demo_weighting(demo, [offset], cfg).n_no_band == 0
