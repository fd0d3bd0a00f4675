"""What a review is about and what it produces: scenarios, review data, results and their files.

- ``Scenario`` / ``make_scenario``: one deployment scenario (suite, task, instruction, the
  deployment init states its review rollouts and tests use).
- ``ReviewData``: what the base policy's review of one scenario produced (rollouts, retrieval),
  shared by every variant of that scenario.
- ``ReviewResult``: one variant's result.  ``write`` puts ``<task_name>.json`` (every number, the
  summary) and ``<task_name>.npz`` (weights, the EDM example) in a directory, each atomically.
- Result labels: ``ReviewResult.default_settings`` names the review settings (``LABEL_SETTINGS``)
  at which the variant equals the defaults of the review that produced it (``default_settings``,
  filled at write time).  The report selects "the default variant" by this stored label, never by
  comparing a result with today's config defaults, so a changed default never relabels a result.
- ``load_review_results`` / ``load_review_result``: the summaries back, each with its label.
  Files written before results carried a label get the one the report always gave them
  (``default_settings`` against the report's defaults): the only place a label is inferred.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from pipeline.core.config import ReviewConfig, RunConfig
from pipeline.lifelong.episode import EpisodeResult
from pipeline.lifelong.rollout import cycled
from pipeline.sim.suites import get_task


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
    retrieval_path: str = "store"  #: "store" (LanceDB search among the run's M); older results may say "run-memory"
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


#: The review settings a result's label covers: the ones a report's "default variant" tables
#: select on (``ReviewResult.default_settings``).
LABEL_SETTINGS = ("weighting", "adapt_epochs", "low_frac", "high_frac", "pad", "band_reference")


def default_settings(settings: Mapping[str, Any], defaults: ReviewConfig) -> list[str]:
    """The names in ``LABEL_SETTINGS`` at which ``settings`` (a result summary, or a variant's
    review settings by name) equals ``defaults``, in ``LABEL_SETTINGS`` order.

    Fractions compare with ``math.isclose``.  A missing epochs / fraction / pad setting counts as
    the default, a missing ``band_reference`` as the paper's "max", a missing weighting as none.
    """
    def close(name: str) -> bool:
        return math.isclose(float(settings.get(name, getattr(defaults, name))), getattr(defaults, name))

    at_default = {
        "weighting": settings.get("weighting") == defaults.weighting,
        "adapt_epochs": int(settings.get("adapt_epochs", defaults.adapt_epochs)) == defaults.adapt_epochs,
        "low_frac": close("low_frac"),
        "high_frac": close("high_frac"),
        "pad": int(settings.get("pad", defaults.pad)) == defaults.pad,
        "band_reference": settings.get("band_reference", "max") == defaults.band_reference,
    }
    return [name for name in LABEL_SETTINGS if at_default[name]]


def review_settings(review: ReviewConfig) -> dict[str, Any]:
    """A review config's ``LABEL_SETTINGS`` by name (what ``default_settings`` compares)."""
    return {name: getattr(review, name) for name in LABEL_SETTINGS}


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
    #: The label: the ``LABEL_SETTINGS`` at which this variant equals the defaults of the review
    #: that produced it (``default_settings``).  Required: no result is written without one.
    default_settings: list[str] = field(kw_only=True)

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


def load_review_result(path: str | os.PathLike, legacy_defaults: ReviewConfig) -> dict[str, Any] | None:
    """The ``ReviewResult`` summary in ``path`` with its label, or None if the file is not one.

    LEGACY FALLBACK (this loader only): a file written before results carried their label (no
    ``default_settings`` key) is labelled with ``default_settings(summary, legacy_defaults)``,
    the comparison the report made for every result until then; pass the report's defaults so
    such a file keeps the label it always had.  A file with the key keeps its stored label.
    """
    try:
        data = json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError):
        return None
    if not (isinstance(data, dict) and "adapted_asr" in data and "method" in data):
        return None
    if "default_settings" not in data:
        data["default_settings"] = default_settings(data, legacy_defaults)
    return data


def load_review_results(directory: str | os.PathLike, legacy_defaults: ReviewConfig) -> list[dict[str, Any]]:
    """Every ReviewResult summary JSON under ``directory`` (recursively, in path order), each with
    its label (``load_review_result``: ``legacy_defaults`` labels files written without one)."""
    loaded = (load_review_result(p, legacy_defaults) for p in sorted(Path(directory).rglob("*.json")))
    return [data for data in loaded if data is not None]
