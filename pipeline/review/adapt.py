"""Steps 3-4 of a review: the retrieved demos' per-frame weights and the local adaptation of theta.

- Per-demo features: ``per_demo_cameras`` / ``per_demo_embeddings`` split FrameArrays into each
  demo's embeddings in frame order; ``feature_stats`` gives the standardisation of the EDC features.
- Weights: ``compute_weights`` weighs every retrieved demo from the review's failed rollouts under
  a ``ReviewConfig`` (``pipeline.review.weighting``); ``band_note`` says how many pairs had no band.
- Adaptation: ``adapt`` fine-tunes a deep copy of theta with the per-frame weighted loss through
  ``pipeline.lifelong.train.train_epochs`` (the lifelong phase's loop and optimiser settings; there
  is no second loop), starting its optimiser as ``ReviewConfig.adapt_start`` says
  (``adaptation_train_config``).  theta itself is never modified.
- Identity: ``scenario_seed`` fixes one scenario's adaptation seed; ``adaptation_key`` is what
  decides an adaptation bit for bit, so variants with equal keys can share one.
"""

from __future__ import annotations

import copy
import dataclasses
import hashlib
from dataclasses import dataclass, field
from typing import Any, Sequence

import numpy as np
import torch

from pipeline.core.config import ReviewConfig, RunConfig
from pipeline.core.errors import StoreError, ValidationError
from pipeline.lifelong.data import WindowDataset
from pipeline.lifelong.train import dataset_nll, prewarm_moments, train_epochs
from pipeline.review.results import ReviewData, Scenario
from pipeline.review.weighting import WeightingResult, demo_weighting, edc_features


def per_demo_cameras(frames, demo_ids: Sequence[str]) -> dict[str, dict[str, np.ndarray]]:
    """Both cameras' embeddings of each demo, in frame order, from FrameArrays."""
    ids = np.asarray(frames.demo_id).astype(str)
    order = np.lexsort((np.asarray(frames.frame_index), ids))
    out = {}
    for demo_id in demo_ids:
        rows = order[ids[order] == demo_id]
        if len(rows) == 0:
            raise StoreError(f"retrieved demo {demo_id!r} has no frames in the store")
        out[demo_id] = {cam: np.asarray(getattr(frames, cam)[rows], dtype=np.float32) for cam in ("agentview", "eye_in_hand")}
    return out


def per_demo_embeddings(frames, demo_ids: Sequence[str]) -> dict[str, np.ndarray]:
    """Agentview embeddings of each demo, in frame order, from FrameArrays."""
    return {d: cams["agentview"] for d, cams in per_demo_cameras(frames, demo_ids).items()}


def feature_stats(policy, frames) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Per-camera (mean, std) for standardised EDC features: the policy's own input
    standardisation when it has one (what the policy sees), else the retrieved frames' own."""
    out: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    for cam in ("agentview", "eye_in_hand"):
        mean, std = getattr(policy, f"{cam}_mean", None), getattr(policy, f"{cam}_std", None)
        if mean is not None and std is not None and bool((std != 1).any() or (mean != 0).any()):
            out[cam] = (mean.detach().cpu().numpy().astype(np.float64), std.detach().cpu().numpy().astype(np.float64))
        else:
            values = np.asarray(getattr(frames, cam), dtype=np.float64)
            out[cam] = (values.mean(0), np.maximum(values.std(0), 1e-3))
    return out


def compute_weights(data: ReviewData, review_cfg: ReviewConfig) -> dict[str, WeightingResult]:
    """Weights of every retrieved demo under ``review_cfg`` from the review's failed rollouts,
    on the EDC features ``review_cfg.edc_features`` names."""
    name = review_cfg.edc_features
    if data.demo_cams:
        failed = [edc_features(name, cams, data.stats) for cams in data.failed_cams]
        demos = {d: edc_features(name, cams, data.stats) for d, cams in data.demo_cams.items()}
    elif name == "agentview":  # review data built without the other camera (tests, old callers)
        failed, demos = data.failed_embs, data.demo_embs
    else:
        raise ValidationError(f"EDC features {name!r} need both cameras of the retrieved demos (ReviewData.demo_cams)")
    return {d: demo_weighting(emb, failed, review_cfg) for d, emb in demos.items()}


def band_note(weighting: dict[str, WeightingResult]) -> str:
    """How many compared demo/rollout pairs had no band, for the review log.  Derived from what
    the weighting did, not from its name: one that compared no pair (RULA, or RWLA without a
    failed rollout) computed no band that could be missing."""
    pairs = sum(w.n_failed_used for w in weighting.values())
    if not pairs:
        return "uniform weights (no demo/rollout pair compared)"
    return f"{sum(w.n_no_band for w in weighting.values())}/{pairs} demo/rollout pairs without a band"


@dataclass
class Adaptation:
    """What ``adapt`` returns: the adapted copy and how its loss went."""

    policy: Any
    losses: list[float]  #: mean train-mode loss per epoch (weighted, with dropout)
    theta_nll: float  #: eval-mode NLL of theta on the retrieved demos
    nll_first_epoch: float  #: eval-mode NLL of the copy after epoch 1
    nll_last_epoch: float  #: ... after the last epoch
    step_losses: list[float] = field(default_factory=list)  #: train-mode loss of every step's batch


def adaptation_train_config(cfg: RunConfig):
    """The ``TrainConfig`` of a local adaptation under ``cfg.review.adapt_start``."""
    r, train = cfg.review, cfg.train
    if r.adapt_start == "warmup":
        return dataclasses.replace(train, warmup_steps=r.adapt_warmup_steps)
    if r.adapt_start == "low_lr":
        return dataclasses.replace(train, lr=r.adapt_low_lr, lr_min=min(train.lr_min, r.adapt_low_lr))
    return train


def adapt(
    base_policy, frames, weights: dict[str, np.ndarray], cfg: RunConfig, epochs: int, seed: int,
    progress: bool = False, carried_optimizer_state: dict[str, Any] | None = None,
) -> Adaptation:  # fmt: skip
    """Fine-tune a deep copy of ``base_policy`` on ``frames`` with per-frame ``weights``.

    Uses the lifelong phase's ``train_epochs``; the optimiser starts as ``cfg.review.adapt_start``
    says (``adaptation_train_config``; "prewarmed" fills Adam's moments first, "carried" needs
    ``carried_optimizer_state``, the lifelong run's).  ``base_policy`` is left untouched.
    """
    start = cfg.review.adapt_start
    train_cfg = adaptation_train_config(cfg)
    adapted = copy.deepcopy(base_policy)
    adapted.train()
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    dataset = WindowDataset.for_policy(frames, base_policy.cfg, weights)
    theta_nll = dataset_nll(adapted, dataset)
    state = None
    if start == "prewarmed":
        state = prewarm_moments(adapted, dataset, train_cfg, cfg.review.adapt_prewarm_steps, rng)
    elif start == "carried":
        if carried_optimizer_state is None:
            raise ValidationError("review.adapt_start='carried' needs the lifelong run's optimiser state (its resume.pt)")
        state = carried_optimizer_state
    first: list[float] = []

    def after_epoch(epoch: int, _loss: float) -> None:
        if epoch == 1:
            first.append(dataset_nll(adapted, dataset))

    result = train_epochs(adapted, dataset, train_cfg, epochs, rng, progress=progress, desc="adapt",
                          optimizer_state=state, on_epoch_end=after_epoch)  # fmt: skip
    adapted.eval()
    last = dataset_nll(adapted, dataset)
    return Adaptation(adapted, [float(x) for x in result.epoch_losses], theta_nll,
                      first[0] if first else float("nan"), last, [float(x) for x in result.step_losses])  # fmt: skip


def adapt_policy(
    base_policy, frames, weights: dict[str, np.ndarray], cfg: RunConfig, epochs: int, seed: int, progress: bool = False
):
    """``(adapted copy, per-epoch losses)`` of ``adapt`` (the lifelong phase's loop and settings)."""
    out = adapt(base_policy, frames, weights, cfg, epochs, seed, progress)
    return out.policy, out.losses


def frames_nll(policy, frames) -> float | None:
    """The policy's unweighted eval-mode NLL over ``frames`` (None when there are none)."""
    if frames is None:
        return None
    return dataset_nll(policy, WindowDataset.for_policy(frames, policy.cfg, None))


def scenario_seed(cfg: RunConfig, scenario: Scenario) -> int:
    """The adaptation seed of one scenario: fixed by the run seed and the task."""
    salt = int.from_bytes(hashlib.sha256(f"{scenario.suite}/{scenario.task_name}".encode()).digest()[:4], "little")
    return int(np.random.SeedSequence([cfg.seed, salt]).generate_state(1)[0])


def adaptation_key(weights: dict[str, np.ndarray], epochs: int, seed: int, start: str = "fresh") -> str:
    """What decides an adaptation on one scenario's retrieved demos: the per-frame weights, the
    epochs, the seed and how the optimiser starts (everything else is shared by the variants of
    ``review_variants``).

    Two variants with the same key train the same copy of theta bit for bit (CPU training is
    deterministic for a seed), so the second one reuses the first one's adapted tests.
    """
    h = hashlib.sha256(f"{epochs}/{seed}/{start}".encode())
    for demo_id in sorted(weights):
        h.update(demo_id.encode())
        h.update(np.ascontiguousarray(weights[demo_id], dtype=np.float32).tobytes())
    return h.hexdigest()
