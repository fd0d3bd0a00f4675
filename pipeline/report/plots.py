"""The report's plots (matplotlib, Agg backend), each written to a PNG path it returns.

- ``plot_edm``: the EDM heatmap of one demo / failed-rollout pair with its smoothed EDC, the band
  and the separation segment (``pipeline.review.weighting``) under a ``ReviewConfig``.
- ``plot_weights``: the per-frame weights of the retrieved demos of one scenario.
- ``plot_asr_bars``: ASR per method and suite with std error bars, from Table 1's records.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from pipeline.core.config import ReviewConfig
from pipeline.report.rows import method_order
from pipeline.review.weighting import embedding_distance_curve, separation_segment, smooth


def _pyplot():
    """pyplot on the Agg backend."""
    import matplotlib  # local: a heavy import only plotting needs

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # local: after choosing the backend

    return plt


def plot_edm(edm: np.ndarray, cfg: ReviewConfig, path: Path, title: str = "") -> Path:
    """EDM heatmap (demo frames x rollout frames) with the smoothed EDC and its separation segment."""
    plt = _pyplot()
    edc = smooth(embedding_distance_curve(edm), cfg.smooth_window)
    seg = separation_segment(edc, cfg.low_frac, cfg.high_frac, cfg.pad, cfg.band_reference)
    fig, (ax0, ax1) = plt.subplots(1, 2, figsize=(11, 4.5), gridspec_kw={"width_ratios": [1.3, 1]})
    im = ax0.imshow(edm, aspect="auto", origin="lower", cmap="viridis")
    ax0.set_xlabel("failed rollout frame")
    ax0.set_ylabel("retrieved demo frame")
    ax0.set_title("embedding distance matrix (L2)")
    fig.colorbar(im, ax=ax0, fraction=0.046)
    frames = np.arange(len(edc))
    ax1.plot(frames, embedding_distance_curve(edm), color="0.6", lw=1, label="EDC (row min)")
    ax1.plot(frames, edc, color="C0", lw=2, label=f"EDC smoothed (w={cfg.smooth_window})")
    peak = edc.max()
    floor = edc.min() if cfg.band_reference == "range" else 0.0
    what = "rise" if cfg.band_reference == "range" else "max"
    ax1.axhline(floor + cfg.low_frac * (peak - floor), color="C2", ls="--", lw=1, label=f"{cfg.low_frac:.3f} x {what}")
    ax1.axhline(floor + cfg.high_frac * (peak - floor), color="C3", ls="--", lw=1, label=f"{cfg.high_frac:.3f} x {what}")
    if seg is not None:
        ax1.axvspan(seg[0], seg[1] - 1, color="C1", alpha=0.25, label=f"segment [{seg[0]}, {seg[1]}) incl. pad {cfg.pad}")
        for y in (seg[0], seg[1] - 1):
            ax0.axhline(y, color="white", ls="--", lw=1.2)
    else:
        ax1.text(0.5, 0.9, "no frame in the band", transform=ax1.transAxes, ha="center")
    ax1.set_xlabel("retrieved demo frame")
    ax1.set_ylabel("distance to the closest rollout frame")
    ax1.set_title("embedding distance curve")
    ax1.legend(fontsize=8, loc="upper left")
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_weights(weights: dict[str, np.ndarray], path: Path, title: str = "") -> Path:
    """Per-frame weights of the retrieved demos of one scenario (one line each)."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(9, 4))
    for n, (demo_id, w) in enumerate(sorted(weights.items())):
        ax.plot(np.arange(len(w)), w, lw=1.5, label=f"{demo_id[:10]} (T={len(w)})", color=f"C{n % 10}")
    ax.axhline(1.0, color="0.5", ls=":", lw=1)
    ax.set_xlabel("demo frame")
    ax.set_ylabel("weight (mean 1 per demo)")
    ax.set_title(title or "selective weights of the retrieved demos")
    ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_asr_bars(records: Sequence[dict[str, Any]], path: Path) -> Path:
    """ASR per method (bars) and suite (groups) with std error bars over seeds."""
    plt = _pyplot()
    suites = sorted({r["suite"] for r in records})
    methods = method_order(r["method"] for r in records)
    width = 0.8 / max(1, len(methods))
    fig, ax = plt.subplots(figsize=(max(6, 1.8 * len(suites) * max(1, len(methods)) / 2), 4.5))
    lookup = {(r["suite"], r["method"]): r for r in records}
    for j, m in enumerate(methods):
        xs, ys, es = [], [], []
        for i, s in enumerate(suites):
            r = lookup.get((s, m))
            if r is None:
                continue
            xs.append(i + (j - (len(methods) - 1) / 2) * width)
            ys.append(r["asr_mean"])
            es.append(0.0 if math.isnan(r["asr_std"]) else r["asr_std"])
        ax.bar(xs, ys, width=width * 0.95, yerr=es, capsize=3, label=m, color=f"C{j % 10}")
    ax.set_xticks(range(len(suites)))
    ax.set_xticklabels(suites)
    ax.set_ylabel("ASR (%)")
    ax.set_ylim(0, 105)
    ax.set_title("average success rate (mean ± std over seeds)")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
