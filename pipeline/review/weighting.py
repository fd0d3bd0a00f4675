"""Selective weighting of retrieved demonstrations (RWLA, the paper's appendix).

For one retrieved demo and one failed rollout of the base policy:

1. **EDM** (embedding distance matrix): L2 distance between every demo frame (rows) and every
   rollout frame (columns), on the agentview embeddings.
2. **EDC** (embedding distance curve): the row-wise minimum of the EDM, i.e. how far each demo frame
   is from anything the failed rollout ever saw.  While the rollout still follows the demo the EDC is
   near 0; after the rollout diverged it grows.
3. The EDC is smoothed with a centred moving average of ``ReviewConfig.smooth_window`` frames.
4. **Separation segment**: the *last* contiguous block of frames whose smoothed distance lies in
   ``[low_frac * max, high_frac * max]`` of the smoothed curve's maximum -- the frames where the
   rollout is starting to lose the demo -- padded by ``pad`` frames on each side and clipped to the
   demo.

Weights start at 1 per frame, get ``+seg_bonus`` inside the segment once per failed rollout (at most
``max_failed_rollouts`` of them), are clipped to ``clip_max`` and normalised per demo (see
:func:`normalise_weights`).  Without any failed rollout the weights are uniform (RULA); a pair whose
curve has no frame inside the band contributes nothing and is counted (``n_no_band``).

Everything here is pure numpy and takes milliseconds for demo and rollout lengths of a few hundred.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, Sequence

import numpy as np

from pipeline.core.config import BAND_REFERENCES, ReviewConfig
from pipeline.core.errors import ValidationError
from pipeline.core.registry import Registry

#: A segment of demo frames as a half-open range ``[start, stop)``.
Segment = tuple[int, int]


def _as_embeddings(x: np.ndarray, what: str) -> np.ndarray:
    arr = np.asarray(x)
    if arr.ndim != 2 or arr.shape[0] == 0:
        raise ValidationError(f"{what} must be a non-empty (T, D) array; got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValidationError(f"{what} contains NaN or inf")
    return arr.astype(np.float64, copy=False)


def embedding_distance_matrix(demo_emb: np.ndarray, rollout_emb: np.ndarray) -> np.ndarray:
    """L2 distances, shape ``(Td, Tr)``: row t = demo frame t, column s = rollout frame s."""
    demo = _as_embeddings(demo_emb, "demo embeddings")
    roll = _as_embeddings(rollout_emb, "rollout embeddings")
    if demo.shape[1] != roll.shape[1]:
        raise ValidationError(
            f"demo embeddings have dim {demo.shape[1]} but rollout embeddings dim {roll.shape[1]}"
        )
    # |a-b|^2 = |a|^2 + |b|^2 - 2ab in float64 (a (Td, Tr, D) difference tensor would not fit for
    # real lengths).  Its round-off is ~1e-16 * (|a|^2 + |b|^2); zero everything below a safe multiple
    # of that so identical frames are exactly 0 apart (else a rollout that saw every demo frame would
    # produce a "separation band" made of round-off).
    norms = (demo**2).sum(1)[:, None] + (roll**2).sum(1)[None, :]
    sq = norms - 2.0 * demo @ roll.T
    sq[sq <= 1e-12 * norms] = 0.0
    return np.sqrt(sq)


def embedding_distance_curve(edm: np.ndarray) -> np.ndarray:
    """The EDC: for every demo frame, the distance to the closest rollout frame, shape ``(Td,)``."""
    edm = np.asarray(edm)
    if edm.ndim != 2 or 0 in edm.shape:
        raise ValidationError(f"EDM must be a non-empty 2-D array; got shape {edm.shape}")
    return edm.min(axis=1)


def smooth(curve: np.ndarray, window: int) -> np.ndarray:
    """Centred moving average of ``window`` frames that keeps the curve's length.

    Frame t averages frames ``t - (window-1)//2 .. t + window//2`` that exist: at the ends the
    window shrinks to the frames inside the demo (no zero padding, which would pull the ends towards
    0, and no wrap-around).  ``window = 1`` returns the curve unchanged.

    Default window (``ReviewConfig.smooth_window = 5``): 5 frames are 0.25 s at LIBERO's 20 Hz --
    wide enough to remove frame-to-frame jitter of the image embeddings (encoder noise, a flickering
    contact) that would otherwise split one separation block into several, and narrow enough that the
    block moves by at most 2 frames, far below the 15-frame padding that follows.
    """
    curve = np.asarray(curve, dtype=np.float64)
    if curve.ndim != 1:
        raise ValidationError(f"curve must be 1-D; got shape {curve.shape}")
    if window < 1:
        raise ValidationError(f"smooth_window must be >= 1; got {window}")
    n = len(curve)
    before, after = (window - 1) // 2, window // 2
    csum = np.concatenate([[0.0], np.cumsum(curve)])
    idx = np.arange(n)
    lo = np.clip(idx - before, 0, n)
    hi = np.clip(idx + after + 1, 0, n)
    return (csum[hi] - csum[lo]) / (hi - lo)


def separation_segment(
    edc_smoothed: np.ndarray, low_frac: float, high_frac: float, pad: int, reference: str = "max"
) -> Segment | None:
    """The padded separation segment as a half-open range ``[start, stop)`` of demo frames.

    The block is the last maximal run of consecutive frames t with
    ``low_frac * max <= edc_smoothed[t] <= high_frac * max`` (max over the whole smoothed curve;
    the paper).  With ``reference="range"`` the band is ``min + frac * (max - min)`` instead, i.e.
    fractions of the curve's rise, for encoders whose EDC never comes near 0.
    It is widened by ``pad`` frames on each side and clipped to ``[0, len)``.  Returns None when no
    frame lies in the band (including a flat curve: e.g. the rollout saw every demo frame).
    """
    edc = np.asarray(edc_smoothed, dtype=np.float64)
    if edc.ndim != 1 or len(edc) == 0:
        raise ValidationError(f"smoothed EDC must be a non-empty 1-D array; got shape {edc.shape}")
    if not 0.0 <= low_frac <= high_frac:
        raise ValidationError(f"need 0 <= low_frac <= high_frac; got {low_frac}, {high_frac}")
    if pad < 0:
        raise ValidationError(f"pad must be >= 0; got {pad}")
    if reference not in BAND_REFERENCES:
        raise ValidationError(f"unknown band reference {reference!r}; known: {BAND_REFERENCES}")
    peak = float(edc.max())
    floor = float(edc.min()) if reference == "range" else 0.0
    if peak - floor <= 0.0:
        return None
    lo, hi = floor + low_frac * (peak - floor), floor + high_frac * (peak - floor)
    in_band = (edc >= lo) & (edc <= hi)
    if not in_band.any():
        return None
    last = int(np.flatnonzero(in_band)[-1])
    first = last
    while first > 0 and in_band[first - 1]:
        first -= 1
    return max(0, first - pad), min(len(edc), last + 1 + pad)


def normalise_weights(weights: np.ndarray, norm: str = "mean") -> np.ndarray:
    """Scale a demo's weights so that their mean is exactly 1: ``w * T / sum(w)`` (``norm="mean"``),
    or so that they sum to 1: ``w / sum(w)`` (``norm="l1"``, the paper's wording).

    Every demo therefore carries a total weight equal to its number of frames, exactly as with
    uniform weights, whatever its length: selective weighting redistributes emphasis *within* a demo
    and never changes how much a demo counts relative to the others, so the loss scale (and hence
    the effective learning rate) of the local adaptation stays that of training.  Because the weights
    are >= 1 before normalisation their mean is >= 1, so normalising never raises a weight above
    ``clip_max``.
    """
    weights = np.asarray(weights, dtype=np.float64)
    total = weights.sum()
    if total <= 0:
        raise ValidationError(f"weights must have a positive sum; got {total}")
    if norm == "l1":
        return weights / total
    if norm != "mean":
        raise ValidationError(f"unknown weight normalisation {norm!r}; known: mean, l1")
    return weights * (len(weights) / total)


@dataclass
class WeightingResult:
    """Weights of one demo and what produced them (for reports and plots)."""

    weights: np.ndarray  #: (Td,) float64, mean 1 (or sum 1 with ``weight_norm="l1"``)
    segments: list[Segment | None] = field(default_factory=list)  #: one per failed rollout used
    edcs: list[np.ndarray] = field(default_factory=list)  #: smoothed EDC per failed rollout used
    n_failed_used: int = 0
    n_no_band: int = 0  #: failed rollouts whose curve had no frame inside the band


WEIGHTINGS: Registry[Callable[[np.ndarray, Sequence[np.ndarray], ReviewConfig], WeightingResult]] = (
    Registry("weighting")
)


@WEIGHTINGS.register("rwla")
def selective_weighting(
    demo_emb: np.ndarray, failed_rollout_embs: Sequence[np.ndarray], cfg: ReviewConfig
) -> WeightingResult:
    """RWLA's selective weights of one demo from the first ``max_failed_rollouts`` failed rollouts."""
    demo = _as_embeddings(demo_emb, "demo embeddings")
    raw = np.ones(len(demo), dtype=np.float64)
    result = WeightingResult(weights=raw)
    for rollout_emb in list(failed_rollout_embs)[: cfg.max_failed_rollouts]:
        edc = smooth(embedding_distance_curve(embedding_distance_matrix(demo, rollout_emb)), cfg.smooth_window)
        segment = separation_segment(edc, cfg.low_frac, cfg.high_frac, cfg.pad, cfg.band_reference)
        result.edcs.append(edc)
        result.segments.append(segment)
        result.n_failed_used += 1
        if segment is None:
            result.n_no_band += 1
            continue
        raw[segment[0] : segment[1]] += cfg.seg_bonus
    result.weights = normalise_weights(np.minimum(raw, cfg.clip_max), cfg.weight_norm)
    return result


@WEIGHTINGS.register("rula")
def uniform_weighting(
    demo_emb: np.ndarray, failed_rollout_embs: Sequence[np.ndarray], cfg: ReviewConfig
) -> WeightingResult:
    """RULA: every frame of a retrieved demo weighs 1 (the rollouts are ignored)."""
    demo = _as_embeddings(demo_emb, "demo embeddings")
    return WeightingResult(weights=normalise_weights(np.ones(len(demo), dtype=np.float64), cfg.weight_norm))


# ------------------------------------------------------------------------------------------------
# What the EDM compares: per-frame feature sequences built from the camera embeddings
# ------------------------------------------------------------------------------------------------

#: Per-camera (mean, std) of the embeddings, e.g. the policy's input standardisation.
FeatureStats = dict[str, tuple[np.ndarray, np.ndarray]]

EDC_FEATURES: Registry[Callable[[dict[str, np.ndarray], "FeatureStats | None"], np.ndarray]] = Registry("EDC feature")


def _camera(cams: dict[str, np.ndarray], name: str) -> np.ndarray:
    if name not in cams or cams[name] is None:
        raise ValidationError(f"the EDC features need the {name!r} embeddings; have {sorted(k for k, v in cams.items() if v is not None)}")
    return _as_embeddings(cams[name], f"{name} embeddings")


def _standardised(cams: dict[str, np.ndarray], name: str, stats: FeatureStats | None) -> np.ndarray:
    if not stats or name not in stats:
        raise ValidationError(f"standardised EDC features need (mean, std) of the {name!r} embeddings")
    mean, std = (np.asarray(a, dtype=np.float64) for a in stats[name])
    return (_camera(cams, name) - mean) / std


def _register_camera_features() -> None:
    """``<camera>`` (raw pooled embeddings; ``agentview`` is the paper's reading), ``<camera>_std``
    (standardised per dimension like the policy's inputs) and ``<camera>_rel`` (each sequence minus
    its own first frame: what changed since the episode began, not the scene's layout), for the
    agentview and eye-in-hand cameras and both concatenated (``both``: each camera standardised,
    so neither dominates by scale)."""
    for cam in ("agentview", "eye_in_hand"):
        EDC_FEATURES.register(cam)(lambda cams, stats, cam=cam: _camera(cams, cam))
        EDC_FEATURES.register(f"{cam}_std")(lambda cams, stats, cam=cam: _standardised(cams, cam, stats))
        EDC_FEATURES.register(f"{cam}_rel")(lambda cams, stats, cam=cam: _camera(cams, cam) - _camera(cams, cam)[:1])

    def both(cams: dict[str, np.ndarray], stats: FeatureStats | None) -> np.ndarray:
        return np.concatenate([_standardised(cams, c, stats) for c in ("agentview", "eye_in_hand")], axis=1)

    EDC_FEATURES.register("both")(both)
    EDC_FEATURES.register("both_rel")(lambda cams, stats: both(cams, stats) - both(cams, stats)[:1])


_register_camera_features()


def edc_features(name: str, cams: dict[str, np.ndarray], stats: FeatureStats | None = None) -> np.ndarray:
    """The ``(T, D)`` sequence that EDM rows (demo) or columns (rollout) are built from.

    ``cams`` maps camera name -> ``(T, D_cam)`` embeddings of one demo or rollout; ``stats`` the
    per-camera (mean, std) the ``*_std`` and ``both*`` features standardise with.
    """
    return EDC_FEATURES.get(name)(cams, stats)


def edc_summary(edc_smoothed: np.ndarray) -> tuple[float, float, int]:
    """(floor / max, max, argmax) of a smoothed EDC: how close the rollout ever came to the demo
    relative to how far it got (the paper's band assumes the floor is near 0)."""
    edc = np.asarray(edc_smoothed, dtype=np.float64)
    peak = float(edc.max())
    return (float(edc.min()) / peak if peak > 0 else 0.0), peak, int(edc.argmax())


def demo_weighting(
    demo_emb: np.ndarray, failed_rollout_embs: Sequence[np.ndarray], cfg: ReviewConfig
) -> WeightingResult:
    """The weighting selected by ``cfg.weighting`` ("rwla" or "rula")."""
    return WEIGHTINGS.get(cfg.weighting)(demo_emb, failed_rollout_embs, cfg)


def selective_weights(
    demo_emb: np.ndarray, failed_rollout_embs: Sequence[np.ndarray], cfg: ReviewConfig
) -> np.ndarray:
    """Per-frame weights ``(Td,)`` of one demo under ``cfg.weighting`` (mean 1; uniform without failures)."""
    return demo_weighting(demo_emb, failed_rollout_embs, cfg).weights
