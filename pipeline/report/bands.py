"""How often the selective weighting's separation band exists between same-task demos.

A diagnostic of an encoder (``lifelong report --band-stats``): every ordered pair of demos of one
task (metrics-only ground-truth labels) is compared like a demo and a failed rollout, with the
paper's ``max`` band reference and with ``range`` (``pipeline.review.weighting``).
"""

from __future__ import annotations

import itertools
from typing import Any

import numpy as np

from pipeline.core.config import ReviewConfig
from pipeline.review.adapt import per_demo_embeddings
from pipeline.review.weighting import embedding_distance_curve, embedding_distance_matrix, separation_segment, smooth


def band_statistics(embs: dict[str, np.ndarray], labels: dict[str, str], cfg: ReviewConfig) -> dict[str, Any]:
    """How often the separation band exists between demos of the same task (a proxy for a rollout
    that followed the demo), with the paper's ``max`` reference and with ``range``.

    ``labels`` are metrics-only ground-truth tasks.  Returns counts and the median EDC min/max ratio.
    """
    n = found_max = found_range = 0
    ratios = []
    for a, b in itertools.permutations(sorted(embs), 2):
        if labels[a] != labels[b]:
            continue
        edc = smooth(embedding_distance_curve(embedding_distance_matrix(embs[a], embs[b])), cfg.smooth_window)
        n += 1
        found_max += separation_segment(edc, cfg.low_frac, cfg.high_frac, cfg.pad, "max") is not None
        found_range += separation_segment(edc, cfg.low_frac, cfg.high_frac, cfg.pad, "range") is not None
        ratios.append(float(edc.min() / edc.max()) if edc.max() > 0 else float("nan"))
    return {"pairs": n, "band_max": found_max, "band_range": found_range,
            "median_min_over_max": float(np.nanmedian(ratios)) if ratios else float("nan")}  # fmt: skip


def store_band_statistics(store, cfg: ReviewConfig, max_demos: int = 40) -> dict[str, Any]:
    """``band_statistics`` over (up to ``max_demos`` of) a store's demos."""
    ids = store.demo_ids()[:max_demos]
    labels = dict(zip(ids, store.gt_tasks_for_metrics(ids)))
    return band_statistics(per_demo_embeddings(store.load_frames(ids), ids), labels, cfg)
