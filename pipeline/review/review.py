"""The reviewing and testing phases of RWLA: retrieval-based weighted local adaptation.

For one deployment scenario (suite, task, deployment init states, description) and the base
policy theta with its memory M (issue 5, section 1):

1. ``n_review_rollouts`` episodes with theta; each keeps its success and per-step agentview
   embeddings (``pipeline.lifelong.rollout``).
2. Retrieve ``k`` demos from M with D_R: the scene key is the scenario's initial agentview
   embedding (the first frame of the first review rollout, i.e. what the robot sees at deployment,
   encoded exactly like a demo's scene key), the language key is the description's MiniLM
   embedding; ``(alpha_v, alpha_l) = cfg.review.alphas(suite)``; M is the reviewed run's own
   memory (``retrieve_from_memory``).
3. Weights of every retrieved demo from up to ``max_failed_rollouts`` failed rollouts
   (``pipeline.review.weighting``; ``weighting="rula"`` = uniform).
4. Local adaptation: a deep copy of theta is fine-tuned for ``adapt_epochs`` on the retrieved
   demos with the per-frame weighted loss, through ``pipeline.lifelong.train.train_epochs`` (the training
   loop and optimiser settings of the lifelong phase; there is no second loop).  theta is never
   modified: every scenario starts from the same weights (``ReviewResult.start_digest``).
5. ``n_test_episodes`` with the adapted copy and, with ``test_base``, with theta on the same init
   states, so that before/after is paired per episode.

Scenario init states: review rollouts use the first ``n_review_rollouts`` of
``EnvConfig.deploy_init_states`` and tests the first ``n_test_episodes`` (cycled when longer);
both only ever use deployment init states (asserted in ``pipeline.lifelong.rollout``).

Variants are config switches: ``review.weighting`` ("rwla" / "rula"), the base checkpoint's
algorithm (ER or AGEM: ``ER-RWLA``, ``AGEM-RWLA``), the sensitivity sweep of
``low_frac``/``high_frac``/``pad`` and the adaptation-epochs sweep.  ``review_variants`` runs several
of them on one scenario and shares what does not depend on the variant (review rollouts, retrieval,
base-policy tests).
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import hashlib
import json
import logging
import os
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator, Sequence

import numpy as np
import torch

from pipeline.lifelong.checkpoint import load_policy, param_digest
from pipeline.core.config import ADAPT_STARTS, ReviewConfig, RunConfig
from pipeline.lifelong.data import WindowDataset
from pipeline.core.errors import StoreError, ValidationError
from store.search import gt_task_label, retrieval_accuracy
from pipeline.lifelong.rollout import (
    EpisodeCache,
    EpisodeResult,
    PolicySource,
    RolloutPool,
    cycled,
    describe_language,
    load_policy_source,
    run_episodes,
    save_policy_module,
    success_rate,
    worker_meta,
)
from pipeline.sim.suites import list_tasks, resolve_tasks
from pipeline.lifelong.train import dataset_nll, prewarm_moments, train_epochs
from pipeline.review.memory import (
    check_memory_not_empty,
    heldout_demo_ids,
    retrieval_alphas,
    retrieve_from_memory,
    run_memory_ids,
    run_optimizer_state,
)
from pipeline.review.weighting import WeightingResult, demo_weighting, edc_features, edc_summary, embedding_distance_matrix

#: One INFO line per phase of a scenario (rollouts, retrieval, weighting, adaptation, tests), so a
#: review that runs for an hour without progress bars (in a flow worker) still shows where it is.
#: ``flows.common.forward_logs`` sends these lines to the Prefect run's log.
logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class Scenario:
    suite: str
    task: int
    task_name: str
    description: str
    review_init_states: tuple[int, ...]
    test_init_states: tuple[int, ...]


def make_scenario(suite: str, task: int | str, cfg: RunConfig, description: str | None = None) -> Scenario:
    """The deployment scenario of a task: deployment init states and (default) its instruction."""
    from pipeline.sim.suites import get_task

    info = get_task(suite, task)
    return Scenario(
        suite=suite,
        task=info.index,
        task_name=info.name,
        description=description if description is not None else info.language,
        review_init_states=tuple(cycled(cfg.env.deploy_init_states, cfg.review.n_review_rollouts)),
        test_init_states=tuple(cycled(cfg.env.deploy_init_states, cfg.review.n_test_episodes)),
    )


@dataclass
class ReviewData:
    """What the base policy's review produced; shared by every variant of one scenario."""

    scenario: Scenario
    review_episodes: list[EpisodeResult]
    scene_emb: np.ndarray
    lang_emb: np.ndarray
    retrieved: list[Any]  #: store.retrieve results (demo_id, distance, ...)
    demo_embs: dict[str, np.ndarray]  #: retrieved demo id -> (Td, Dv) agentview embeddings
    frames: Any  #: FrameArrays of the retrieved demos
    retrieval_accuracy: float
    gt_tasks: dict[str, str]  #: metric only: demo id -> ground-truth task
    base_tests: list[EpisodeResult] | None = None
    retrieval_path: str = "store"  #: "store" (LanceDB search of the store's M) or "run-memory"
    retrieval_alphas: tuple[float, float] | None = None  #: the (alpha_v, alpha_l) D_R used
    image_encoder_id: str | None = None  #: the store's, checked against every rollout
    wall_s: float = 0.0
    #: retrieved demo id -> camera name -> (Td, D) embeddings (what the EDC features are built from)
    demo_cams: dict[str, dict[str, np.ndarray]] = field(default_factory=dict)
    #: per-camera (mean, std) the standardised EDC features use (``feature_stats``)
    stats: dict[str, tuple[np.ndarray, np.ndarray]] | None = None
    #: METRICS ONLY: the deployment task's demos outside M (``heldout_demo_ids``), their frames,
    #: and theta's NLL on them (``review_variants`` fills it in)
    heldout_ids: list[str] = field(default_factory=list)
    heldout_frames: Any = None
    heldout_theta_nll: float | None = None

    @property
    def failed_embs(self) -> list[np.ndarray]:
        return [e.agentview_emb for e in self.review_episodes if not e.success]

    @property
    def failed_cams(self) -> list[dict[str, np.ndarray]]:
        return [e.camera_embeddings() for e in self.review_episodes if not e.success]


@dataclass
class ReviewResult:
    method: str  #: e.g. "ER-RWLA", "ER-RULA", "AGEM-RWLA"
    base_method: str  #: e.g. "ER"
    seed: int
    suite: str
    task: int
    task_name: str
    description: str
    weighting: str
    adapt_epochs: int
    low_frac: float
    high_frac: float
    pad: int
    review_init_states: list[int]
    review_successes: list[bool]
    retrieved_ids: list[str]
    retrieved_distances: list[float]
    retrieval_accuracy: float
    n_failed_used: int
    n_no_band: int  #: demo/failed-rollout pairs without a separation band (uniform for that pair)
    test_init_states: list[int]
    adapted_successes: list[bool]
    base_successes: list[bool] | None
    adapted_asr: float
    base_asr: float | None
    start_digest: str  #: digest of the weights adaptation started from (= theta's, every scenario)
    band_reference: str = "max"
    edc_features: str = "agentview"
    weight_norm: str = "mean"
    adapt_start: str = "fresh"
    retrieval_distance: str = "paper"
    retrieval_alphas: list[float] | None = None
    retrieval_path: str = "store"
    #: The method of an earlier variant of this scenario whose adaptation this one reused: its
    #: weights, epochs and seed were identical, so its adapted policy and tests would be too.
    tests_shared_with: str | None = None
    adapt_losses: list[float] = field(default_factory=list)
    #: Eval-mode NLL on the retrieved demos (``pipeline.lifelong.train.dataset_nll``): theta's, then the
    #: adapted copy's after the first and after the last epoch.
    theta_nll: float | None = None
    adapt_nll_first_epoch: float | None = None
    adapt_nll_last_epoch: float | None = None
    #: METRICS ONLY: NLL on the deployment task's demos outside M (``heldout_demo_ids``: never
    #: retrieved, so the adaptation never saw them), theta's and the adapted copy's.
    heldout_demo_ids: list[str] | None = None
    heldout_nll_theta: float | None = None
    heldout_nll_adapted: float | None = None
    #: demo id -> one [floor / max, max, argmax] per failed rollout used (``weighting.edc_summary``)
    edc_stats: dict[str, list[list[float]]] = field(default_factory=dict)
    wall_s: dict[str, float] = field(default_factory=dict)
    #: For plots (not in the JSON summary): demo id -> weights, and one demo/rollout EDM example.
    weights: dict[str, np.ndarray] = field(default_factory=dict, repr=False)
    segments: dict[str, list] = field(default_factory=dict, repr=False)
    edm_example: np.ndarray | None = field(default=None, repr=False)
    edm_example_demo: str | None = None

    def summary(self) -> dict[str, Any]:
        out = dataclasses.asdict(self)
        for key in ("weights", "edm_example"):
            out.pop(key)
        out["segments"] = {k: [list(s) if s else None for s in v] for k, v in self.segments.items()}
        return out

    def write(self, directory: str | os.PathLike) -> Path:
        """``<dir>/<task_name>.json`` (numbers) + ``<task_name>.npz`` (weights, EDM example)."""
        directory = Path(directory)
        directory.mkdir(parents=True, exist_ok=True)
        path = directory / f"{self.task_name}.json"
        _atomic_write_text(path, json.dumps(self.summary(), indent=2, default=_json_default))
        arrays = {f"weights/{k}": v for k, v in self.weights.items()}
        if self.edm_example is not None:
            arrays["edm_example"] = self.edm_example
        tmp = directory / f".{self.task_name}.tmp.npz"
        np.savez_compressed(tmp, **arrays)
        os.replace(tmp, directory / f"{self.task_name}.npz")
        return path


def _json_default(obj: Any) -> Any:
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")


def _atomic_write_text(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def load_review_results(directory: str | os.PathLike) -> list[dict[str, Any]]:
    """Every ReviewResult summary JSON under ``directory`` (recursively)."""
    return [json.loads(p.read_text()) for p in sorted(Path(directory).rglob("*.json")) if _is_review_json(p)]


def _is_review_json(path: Path) -> bool:
    try:
        data = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return False
    return isinstance(data, dict) and "adapted_asr" in data and "method" in data


# ------------------------------------------------------------------------------------------------
# Pieces
# ------------------------------------------------------------------------------------------------


def gt_tasks_of(store, demo_ids: Sequence[str]) -> dict[str, str]:
    """Metric only: each demo's ground-truth task label ("<suite>/<task_name>")."""
    return dict(zip(demo_ids, store.gt_tasks_for_metrics(list(demo_ids))))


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


def scenario_seed(cfg: RunConfig, scenario: Scenario) -> int:
    """The adaptation seed of one scenario: fixed by the run seed and the task."""
    salt = int.from_bytes(hashlib.sha256(f"{scenario.suite}/{scenario.task_name}".encode()).digest()[:4], "little")
    return int(np.random.SeedSequence([cfg.seed, salt]).generate_state(1)[0])


def method_names(meta: dict[str, Any], cfg: RunConfig) -> tuple[str, str]:
    """("ER", "ER-RWLA") from the base checkpoint's algorithm and the weighting.

    Selective weighting with a band other than the paper's (``band_reference="range"``) is its own
    method, ``ER-RWLA-range``, so that tables show it beside the paper's ``ER-RWLA``.
    """
    base = str(meta.get("algorithm") or cfg.train.algorithm).upper()
    method = f"{base}-{cfg.review.weighting.upper()}"
    if cfg.review.weighting == "rwla" and cfg.review.band_reference != "max":
        method += f"-{cfg.review.band_reference}"
    if cfg.review.weighting == "rwla" and cfg.review.edc_features != PAPER_EDC_FEATURES:
        method += f"-{cfg.review.edc_features}"
    if cfg.review.adapt_start != PAPER_ADAPT_START:
        method += f"-{cfg.review.adapt_start}"
    return base, method


#: The EDC features of the paper's reading (raw pooled agentview embeddings): method names mark
#: the others (``ER-RWLA-eye_in_hand``), so a table never needs today's defaults to label a row.
PAPER_EDC_FEATURES = "agentview"
#: The paper's adaptation start (a fresh AdamW); others are marked too (``ER-RULA-prewarmed``).
PAPER_ADAPT_START = "fresh"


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


# ------------------------------------------------------------------------------------------------
# The review
# ------------------------------------------------------------------------------------------------


def episode_config(cfg: RunConfig) -> RunConfig:
    """The config review rollouts and tests run under: ``review.rollout_inference`` (when set)
    replaces the policy's inference mode."""
    if cfg.review.rollout_inference is None or cfg.review.rollout_inference == cfg.policy.inference:
        return cfg
    out = copy.deepcopy(cfg)
    out.policy.inference = cfg.review.rollout_inference
    return out


def frames_nll(policy, frames) -> float | None:
    """The policy's unweighted eval-mode NLL over ``frames`` (None when there are none)."""
    if frames is None:
        return None
    return dataset_nll(policy, WindowDataset.for_policy(frames, policy.cfg, None))


def collect_review(
    base: PolicySource, store, scenario: Scenario, cfg: RunConfig, pool: RolloutPool, progress: bool = True,
    memory_ids: Sequence[str] | None = None,
) -> ReviewData:
    """Steps 1-2 (and the base-policy tests of step 5): everything that does not depend on the variant."""
    start = time.perf_counter()
    check_memory_not_empty(store, memory_ids, scenario.task_name)
    lang_emb = describe_language(scenario.description)
    enc_id = getattr(store, "image_encoder_id", None)
    episodes = run_episodes(
        base, scenario.suite, scenario.task, list(scenario.review_init_states), scenario.description, episode_config(cfg),
        progress=progress, image_encoder_id=enc_id, pool=pool, language_emb=lang_emb,
    )  # fmt: skip
    if not episodes:
        raise ValidationError(f"{scenario.task_name}: n_review_rollouts must be >= 1 to get a scene key")
    logger.info("%s: %d review rollouts, %d failed (%.0f s)", scenario.task_name, len(episodes),
                sum(not e.success for e in episodes), time.perf_counter() - start)
    scene_emb = episodes[0].agentview_emb[0]
    alpha_v, alpha_l = retrieval_alphas(store, memory_ids, scenario.suite, cfg.review)
    retrieved, retrieval_path = retrieve_from_memory(store, memory_ids, scene_emb, lang_emb, cfg.review.k, alpha_v, alpha_l)
    if not retrieved:
        raise StoreError(f"retrieval for {scenario.task_name} returned no demos: the memory M is empty")
    ids = [r.demo_id for r in retrieved]
    frames = store.load_frames(ids)
    cams = per_demo_cameras(frames, ids)
    gt = gt_tasks_of(store, ids)
    task_label = gt_task_label(scenario.suite, scenario.task_name)
    accuracy = retrieval_accuracy([gt[d] for d in ids], task_label)
    logger.info("%s: retrieved %d demos from M (%s), retrieval accuracy %.2f", scenario.task_name, len(ids),
                retrieval_path, accuracy)
    heldout = heldout_demo_ids(store, memory_ids, task_label)
    base_tests = None
    if cfg.review.test_base:
        t0 = time.perf_counter()
        base_tests = run_episodes(
            base, scenario.suite, scenario.task, list(scenario.test_init_states), scenario.description, episode_config(cfg),
            progress=progress, image_encoder_id=enc_id, pool=pool, language_emb=lang_emb,
        )  # fmt: skip
        logger.info("%s: base policy tests %d/%d (%.0f s)", scenario.task_name, sum(e.success for e in base_tests),
                    len(base_tests), time.perf_counter() - t0)
    return ReviewData(
        scenario=scenario,
        review_episodes=episodes,
        scene_emb=scene_emb,
        lang_emb=lang_emb,
        retrieved=retrieved,
        demo_embs={d: c["agentview"] for d, c in cams.items()},
        demo_cams=cams,
        frames=frames,
        retrieval_accuracy=accuracy,
        gt_tasks=gt,
        base_tests=base_tests,
        retrieval_path=retrieval_path,
        retrieval_alphas=(float(alpha_v), float(alpha_l)),
        image_encoder_id=enc_id,
        wall_s=time.perf_counter() - start,
        heldout_ids=heldout,
        heldout_frames=store.load_frames(heldout) if heldout else None,
    )


def _fmt(value: float | None) -> str:
    return "-" if value is None else f"{value:.2f}"


def adapt_and_test(
    base_policy,
    meta: dict[str, Any],
    data: ReviewData,
    cfg: RunConfig,
    pool: RolloutPool,
    scratch_dir: str,
    progress: bool = True,
    done: dict[str, "ReviewResult"] | None = None,
    carried_optimizer_state: dict[str, Any] | None = None,
) -> ReviewResult:
    """Steps 3-5 for one variant (``cfg.review``) on collected review data.

    ``done`` maps ``adaptation_key`` -> the result of an earlier variant of the same scenario; a
    variant whose key is there reuses that adaptation and its tests (``tests_shared_with`` says
    whose) instead of running them again.  RWLA with no band on any pair has RULA's uniform
    weights, and this saves its test episodes, the expensive part of a review.  New results are
    added to ``done``.
    """
    scenario = data.scenario
    t0 = time.perf_counter()
    weighting = compute_weights(data, cfg.review)
    weights = {d: w.weights.astype(np.float32) for d, w in weighting.items()}
    start_digest = param_digest(base_policy)
    seed = scenario_seed(cfg, scenario)
    t1 = time.perf_counter()
    base_method, method = method_names(meta, cfg)
    logger.info("%s %s: weights from %d failed rollout(s) over %d demos, %s",
                scenario.task_name, method, len(data.failed_embs), len(weighting), band_note(weighting))
    key = adaptation_key(weights, cfg.review.adapt_epochs, seed, cfg.review.adapt_start)
    earlier = done.get(key) if done is not None else None
    if earlier is not None:
        losses, adapted_successes, shared_with = list(earlier.adapt_losses), list(earlier.adapted_successes), earlier.method
        adapted_asr = earlier.adapted_asr
        nlls = (earlier.theta_nll, earlier.adapt_nll_first_epoch, earlier.adapt_nll_last_epoch)
        heldout_nll = earlier.heldout_nll_adapted
        t2 = t3 = time.perf_counter()
        logger.info("%s %s: same weights, epochs and seed as %s: its adaptation and tests %d/%d are reused",
                    scenario.task_name, method, shared_with, sum(adapted_successes), len(adapted_successes))
    else:
        shared_with = None
        adaptation = adapt(base_policy, data.frames, weights, cfg, cfg.review.adapt_epochs, seed, progress,
                           carried_optimizer_state=carried_optimizer_state)  # fmt: skip
        adapted, losses = adaptation.policy, adaptation.losses
        nlls = (adaptation.theta_nll, adaptation.nll_first_epoch, adaptation.nll_last_epoch)
        if param_digest(base_policy) != start_digest:  # a guard: theta must survive every adaptation
            raise RuntimeError(f"{scenario.task_name}: local adaptation modified the base policy theta")
        heldout_nll = frames_nll(adapted, data.heldout_frames)
        t2 = time.perf_counter()
        logger.info("%s %s: adapted %d epochs (%s start), loss %.3f -> %.3f; eval NLL theta %.2f, epoch 1 %.2f, "
                    "last %.2f; on %d demos outside M theta %s, adapted %s (%.0f s)", scenario.task_name, method,
                    cfg.review.adapt_epochs, cfg.review.adapt_start, losses[0] if losses else float("nan"),
                    losses[-1] if losses else float("nan"), *nlls, len(data.heldout_ids),
                    _fmt(data.heldout_theta_nll), _fmt(heldout_nll), t2 - t1)
        source = save_policy_module(adapted, worker_meta(meta), scratch_dir)
        tests = run_episodes(
            source, scenario.suite, scenario.task, list(scenario.test_init_states), scenario.description, episode_config(cfg),
            progress=progress, pool=pool, language_emb=data.lang_emb,
            image_encoder_id=data.image_encoder_id,
        )  # fmt: skip
        adapted_successes = [e.success for e in tests]
        adapted_asr = success_rate(tests)
        t3 = time.perf_counter()
        logger.info("%s %s: adapted policy tests %d/%d (%.0f s)", scenario.task_name, method,
                    sum(adapted_successes), len(adapted_successes), t3 - t2)
    first_demo = next(iter(data.demo_embs))
    failed = data.failed_embs
    edm = embedding_distance_matrix(data.demo_embs[first_demo], failed[0]).astype(np.float32) if failed else None
    base_successes = [e.success for e in data.base_tests] if data.base_tests is not None else None
    result = ReviewResult(
        method=method,
        base_method=base_method,
        seed=cfg.seed,
        suite=scenario.suite,
        task=scenario.task,
        task_name=scenario.task_name,
        description=scenario.description,
        weighting=cfg.review.weighting,
        adapt_epochs=cfg.review.adapt_epochs,
        low_frac=cfg.review.low_frac,
        high_frac=cfg.review.high_frac,
        pad=cfg.review.pad,
        review_init_states=list(scenario.review_init_states),
        review_successes=[e.success for e in data.review_episodes],
        retrieved_ids=[r.demo_id for r in data.retrieved],
        retrieved_distances=[float(r.distance) for r in data.retrieved],
        retrieval_accuracy=data.retrieval_accuracy,
        n_failed_used=sum(w.n_failed_used for w in weighting.values()),
        n_no_band=sum(w.n_no_band for w in weighting.values()),
        test_init_states=list(scenario.test_init_states),
        adapted_successes=adapted_successes,
        base_successes=base_successes,
        adapted_asr=adapted_asr,
        base_asr=success_rate(data.base_tests) if data.base_tests is not None else None,
        start_digest=start_digest,
        band_reference=cfg.review.band_reference,
        edc_features=cfg.review.edc_features,
        weight_norm=cfg.review.weight_norm,
        adapt_start=cfg.review.adapt_start,
        retrieval_distance=cfg.review.retrieval_distance,
        retrieval_alphas=list(data.retrieval_alphas) if data.retrieval_alphas else None,
        retrieval_path=data.retrieval_path,
        tests_shared_with=shared_with,
        adapt_losses=losses,
        theta_nll=nlls[0],
        adapt_nll_first_epoch=nlls[1],
        adapt_nll_last_epoch=nlls[2],
        heldout_demo_ids=list(data.heldout_ids),
        heldout_nll_theta=data.heldout_theta_nll,
        heldout_nll_adapted=heldout_nll,
        edc_stats={d: [list(edc_summary(e)) for e in w.edcs] for d, w in weighting.items()},
        wall_s={
            "review_and_base_tests": data.wall_s,
            "weighting": t1 - t0,
            "adaptation": t2 - t1,
            "adapted_tests": t3 - t2,
        },
        weights={d: np.asarray(w, np.float32) for d, w in weights.items()},
        segments={d: list(w.segments) for d, w in weighting.items()},
        edm_example=edm,
        edm_example_demo=first_demo if edm is not None else None,
    )
    if done is not None and earlier is None:
        done[key] = result
    return result


def review_variants(
    base_checkpoint: str | PolicySource,
    store,
    scenario: Scenario,
    cfg: RunConfig,
    variants: Sequence[RunConfig] | None = None,
    *,
    pool: RolloutPool | None = None,
    progress: bool = True,
    memory_ids: Sequence[str] | None = None,
    carried_optimizer_state: dict[str, Any] | None = None,
) -> list[ReviewResult]:
    """Review one scenario under several variant configs that share rollouts, retrieval and base tests.

    ``variants`` defaults to ``[cfg]``; they must agree with ``cfg`` on everything that shapes the
    shared part (suite, env, review rollouts, k, alphas, test episodes).
    """
    variants = list(variants) if variants else [cfg]
    for v in variants:
        for name in ("n_review_rollouts", "k", "retrieval_weights", "retrieval_distance", "n_test_episodes", "test_base",
                     "rollout_inference"):
            if getattr(v.review, name) != getattr(cfg.review, name):
                raise ValidationError(f"variant changes review.{name}, which the variants share; run it separately")
    source = base_checkpoint if isinstance(base_checkpoint, PolicySource) else PolicySource.from_path(base_checkpoint)
    base_policy, meta = load_policy_source(source)
    own_pool = pool is None
    pool = pool or RolloutPool(cfg.review.n_workers)
    try:
        with tempfile.TemporaryDirectory(prefix="rwla-review-") as scratch:
            data = collect_review(source, store, scenario, cfg, pool, progress, memory_ids=memory_ids)
            data.stats = feature_stats(base_policy, data.frames)
            data.heldout_theta_nll = frames_nll(base_policy, data.heldout_frames)
            done: dict[str, ReviewResult] = {}
            return [adapt_and_test(base_policy, meta, data, v, pool, scratch, progress, done, carried_optimizer_state)
                    for v in variants]  # fmt: skip
    finally:
        if own_pool:
            pool.close()


def review_scenario(
    base_checkpoint: str | PolicySource,
    store,
    scenario: Scenario,
    cfg: RunConfig,
    *,
    pool: RolloutPool | None = None,
    progress: bool = True,
) -> ReviewResult:
    """Review, adapt and test one deployment scenario (issue 5, section 1) under ``cfg.review``."""
    return review_variants(base_checkpoint, store, scenario, cfg, [cfg], pool=pool, progress=progress)[0]


# ------------------------------------------------------------------------------------------------
# Variant sets
# ------------------------------------------------------------------------------------------------


def _with_review(cfg: RunConfig, **fields: Any) -> RunConfig:
    out = copy.deepcopy(cfg)
    out.review = dataclasses.replace(out.review, **fields)
    return out


#: The sweeps ``variant_configs`` knows.
SWEEPS = ("none", "rula", "band", "powered", "start", "epochs", "sensitivity")


def variant_configs(cfg: RunConfig, sweep: str) -> list[RunConfig]:
    """The variant configs of a sweep.

    ``none``: ``cfg`` itself.  ``rula``: RWLA and RULA.  ``band``: RWLA, RULA and RWLA with the
    ``range`` band (``ER-RWLA-range``; for encoders whose curves never fall into the paper's band,
    docs/review.md).  ``powered``: the issue-17 arms: RWLA as configured, RULA, RWLA with
    the paper's reading (raw agentview EDC, ``max`` band), and that with the paper's adaptation
    start too (the paper's method as published), deduplicated.  ``start``: RWLA under
    every ``ADAPT_STARTS`` mode.  ``epochs``: RWLA and RULA x
    ``sweep_adapt_epochs`` (Table 2).  ``sensitivity``: ``low_frac``, ``high_frac`` and ``pad`` each
    varied over its sweep list with the others at their defaults (the appendix figure).
    """
    r = cfg.review
    if sweep == "none":
        return [cfg]
    if sweep == "rula":
        return [_with_review(cfg, weighting=w) for w in ("rwla", "rula")]
    if sweep == "band":
        return [_with_review(cfg, weighting="rwla", band_reference="max"), _with_review(cfg, weighting="rula"),
                _with_review(cfg, weighting="rwla", band_reference="range")]  # fmt: skip
    if sweep == "powered":
        paper_band = dict(weighting="rwla", edc_features=PAPER_EDC_FEATURES, band_reference="max")
        arms = [_with_review(cfg, weighting="rwla"), _with_review(cfg, weighting="rula"), _with_review(cfg, **paper_band),
                _with_review(cfg, **paper_band, adapt_start=PAPER_ADAPT_START)]  # fmt: skip
        unique: list[RunConfig] = []
        for arm in arms:
            if all(arm.review != u.review for u in unique):
                unique.append(arm)
        return unique
    if sweep == "start":
        return [_with_review(cfg, weighting="rwla", adapt_start=start) for start in ADAPT_STARTS]
    if sweep == "epochs":
        return [_with_review(cfg, weighting=w, adapt_epochs=e) for w in ("rula", "rwla") for e in r.sweep_adapt_epochs]
    if sweep == "sensitivity":
        points = {(r.low_frac, r.high_frac, r.pad)}
        points |= {(lo, r.high_frac, r.pad) for lo in r.sweep_low_fracs}
        points |= {(r.low_frac, hi, r.pad) for hi in r.sweep_high_fracs}
        points |= {(r.low_frac, r.high_frac, p) for p in r.sweep_pads}
        return [
            _with_review(cfg, weighting="rwla", low_frac=lo, high_frac=hi, pad=p)
            for lo, hi, p in sorted(points)
            if lo <= hi
        ]
    raise ValidationError(f"unknown sweep {sweep!r}; known: {', '.join(SWEEPS)}")


def variant_dir(run_dir: str | os.PathLike, result: ReviewResult | ReviewConfig, sweep: str,
                method: str | None = None, seed: int | None = None) -> Path:  # fmt: skip
    """Where a result goes: ``<run_dir>/review/<sweep>/<method>/e<epochs>_lo.._hi.._pad../seed<seed>``.

    From a ``ReviewResult``, or from the ``ReviewConfig`` that will produce one (then ``method``
    and ``seed`` are needed): both give the same directory."""
    r = result
    tag = f"e{r.adapt_epochs}_lo{r.low_frac:.4f}_hi{r.high_frac:.4f}_pad{r.pad}"
    if r.band_reference != "max":
        tag += f"_{r.band_reference}"
    if r.weighting == "rwla" and r.edc_features != PAPER_EDC_FEATURES:
        tag += f"_{r.edc_features}"
    if r.adapt_start != PAPER_ADAPT_START:
        tag += f"_{r.adapt_start}"
    if r.weight_norm != "mean":
        tag += f"_{r.weight_norm}"
    if isinstance(r, ReviewResult):
        method, seed = r.method, r.seed
    elif method is None or seed is None:
        raise ValidationError("variant_dir from a ReviewConfig needs the method and the seed")
    return Path(run_dir) / "review" / sweep / str(method) / tag / f"seed{seed}"


#: ReviewConfig fields a finished result must agree on to count as the same variant (``finished_results``).
_RESULT_SETTINGS = ("weighting", "adapt_epochs", "low_frac", "high_frac", "pad", "band_reference", "edc_features",
                    "weight_norm", "adapt_start", "retrieval_distance")


def finished_results(run_dir: str | os.PathLike, variants: Sequence[RunConfig], meta: dict[str, Any], digest: str,
                     scenario: Scenario, sweep: str) -> list[tuple[Path, dict[str, Any]]] | None:  # fmt: skip
    """(path, summary) of the result JSON of every variant of ``scenario`` when all exist and were
    made from the weights ``digest`` with these settings and test init states; None if any is
    missing or differs."""
    found = []
    for v in variants:
        path = variant_dir(run_dir, v.review, sweep, method_names(meta, v)[1], v.seed) / f"{scenario.task_name}.json"
        if not path.is_file():
            return None
        data = json.loads(path.read_text())
        same = (data.get("start_digest") == digest and data.get("test_init_states") == list(scenario.test_init_states)
                and data.get("review_init_states") == list(scenario.review_init_states)
                and len(data.get("retrieved_ids") or []) == v.review.k
                and all(data.get(name) == getattr(v.review, name) for name in _RESULT_SETTINGS))  # fmt: skip
        if not same:
            return None
        found.append((path, data))
    return found


def scenario_results(base_checkpoint: str | os.PathLike, cfg: RunConfig, task: int,
                     sweep: str = "none") -> list[tuple[Path, dict[str, Any]]] | None:  # fmt: skip
    """``finished_results`` of one scenario (task index ``task``) of a review of ``base_checkpoint``
    under ``cfg.run_dir``: what ``review_run(skip_done=True)`` skips, for a caller that still
    reports it (the review flow's resumed runs)."""
    theta, meta = load_policy(base_checkpoint)
    return finished_results(cfg.run_dir, variant_configs(cfg, sweep), meta, param_digest(theta),
                            make_scenario(cfg.suite, task, cfg), sweep)


def review_episode_cache(cfg: RunConfig) -> EpisodeCache:
    """The episode cache every review of ``cfg.run_dir`` shares: ``<run_dir>/review/episodes``."""
    return EpisodeCache(Path(cfg.run_dir) / "review" / "episodes")


def collected_reviews(
    checkpoints: Sequence[str], store, cfg: RunConfig, tasks: Sequence[int], pool: RolloutPool
) -> Iterator[tuple[str, Any, Scenario, ReviewData]]:
    """``(checkpoint, theta, scenario, review data with feature stats)`` for every checkpoint x task:
    the shared first steps of ``lifelong review`` (``collect_review``), for diagnostics that study
    them (benchmarks/divergence_localisation.py, benchmarks/adaptation_start.py)."""
    for ckpt in checkpoints:
        theta, _ = load_policy(ckpt)
        memory_ids = run_memory_ids(ckpt)
        for task in tasks:
            scenario = make_scenario(cfg.suite, task, cfg)
            data = collect_review(PolicySource.from_path(ckpt), store, scenario, cfg, pool, progress=False,
                                  memory_ids=memory_ids)  # fmt: skip
            data.stats = feature_stats(theta, data.frames)
            yield ckpt, theta, scenario, data


def review_run(
    base_checkpoint: str,
    store,
    cfg: RunConfig,
    *,
    tasks: Sequence[int] | None = None,
    sweep: str = "none",
    progress: bool = True,
    episode_cache: bool = True,
    skip_done: bool = False,
) -> list[ReviewResult]:
    """Review every task of ``cfg.tasks`` (or ``tasks``) as a deployment scenario; write the results.

    ``skip_done``: leave out a scenario whose every variant already has its result, made from the
    same weights and settings (``finished_results``), so a resumed sweep does not adapt again;
    only the newly reviewed results are returned.

    Retrieval searches the reviewed run's own M when it recorded one (``retrieve_from_memory``).
    With ``episode_cache`` every finished episode is kept under ``<run_dir>/review/episodes``
    (``EpisodeCache``): a killed review resumes where it stopped, and base-policy tests on the
    review rollouts' init states reuse those rollouts (mode inference is deterministic).
    """
    task_ids = list(tasks if tasks is not None else (cfg.tasks if cfg.tasks is not None else range(len(list_tasks(cfg.suite)))))
    variants = variant_configs(cfg, sweep)
    memory_ids = run_memory_ids(base_checkpoint) if not isinstance(base_checkpoint, PolicySource) else None
    carried = None
    if any(v.review.adapt_start == "carried" for v in variants) and not isinstance(base_checkpoint, PolicySource):
        carried = run_optimizer_state(base_checkpoint)
    cache = review_episode_cache(cfg) if episode_cache else None
    results: list[ReviewResult] = []
    theta_meta: tuple[dict[str, Any], str] | None = None
    if skip_done and not isinstance(base_checkpoint, PolicySource):
        theta, meta = load_policy(base_checkpoint)
        theta_meta = (meta, param_digest(theta))
    with RolloutPool(cfg.review.n_workers, cache=cache) as pool:
        for task in task_ids:
            scenario = make_scenario(cfg.suite, task, cfg)
            if theta_meta is not None and finished_results(cfg.run_dir, variants, *theta_meta, scenario, sweep):
                logger.info("%s: every variant of sweep %r already reviewed from these weights; skipped",
                            scenario.task_name, sweep)
                continue
            for res in review_variants(base_checkpoint, store, scenario, cfg, variants, pool=pool, progress=progress,
                                       memory_ids=memory_ids, carried_optimizer_state=carried):  # fmt: skip
                res.write(variant_dir(cfg.run_dir, res, sweep))
                results.append(res)
    return results


# ------------------------------------------------------------------------------------------------
# CLI
# ------------------------------------------------------------------------------------------------


def add_cli(subparsers) -> argparse.ArgumentParser:
    """``lifelong review``: review (adapt and test) deployment scenarios with a base checkpoint."""
    from pipeline.protocols import add_config_arguments, add_store_argument

    parser = subparsers.add_parser("review", help="RWLA review: retrieval, selective weighting, local adaptation, tests")
    add_config_arguments(parser)
    parser.add_argument("--checkpoint", required=True, help="base policy checkpoint (theta) of the lifelong phase")
    add_store_argument(parser)
    parser.add_argument("--tasks", nargs="*", default=None,
                        help="task indices or LIBERO task names (default: the config's tasks)")
    parser.add_argument("--sweep", default="none", choices=list(SWEEPS))
    parser.add_argument("--no-progress", action="store_true")
    parser.add_argument("--no-episode-cache", action="store_true",
                        help="run every episode even if <run_dir>/review/episodes has it (default: reuse finished episodes)")
    parser.add_argument("--skip-done", action="store_true",
                        help="skip a scenario whose every variant already has its result from these weights and "
                             "settings (a resumed sweep does not adapt again)")
    parser.set_defaults(func=_cli_review)
    return parser


def _cli_review(args: argparse.Namespace) -> int:
    from pipeline.protocols import config_from_args
    from store.memory import MemoryStore

    cfg = config_from_args(args)
    torch.set_num_threads(cfg.train.num_threads)
    store = MemoryStore.open(args.store or cfg.store.uri, create=False)
    tasks = resolve_tasks(cfg.suite, args.tasks) if args.tasks is not None else None
    results = review_run(args.checkpoint, store, cfg, tasks=tasks, sweep=args.sweep, progress=not args.no_progress,
                         episode_cache=not args.no_episode_cache, skip_done=args.skip_done)  # fmt: skip
    for r in results:
        base = "n/a" if r.base_asr is None else f"{r.base_asr:.2f}"
        print(
            f"{r.task_name}: {r.method} (epochs {r.adapt_epochs}, lo {r.low_frac:.3f}, hi {r.high_frac:.3f}, pad {r.pad}) "
            f"ASR {r.adapted_asr:.2f} vs base {base}; retrieval accuracy {r.retrieval_accuracy:.2f}"
        )
    return 0
