"""The review's variants: which configs a sweep runs, what each is called, where its result goes.

Variants are config switches: ``review.weighting`` ("rwla" / "rula"), the base checkpoint's
algorithm (ER or AGEM: ``ER-RWLA``, ``AGEM-RWLA``), the band, the EDC features, the adaptation
start, the sensitivity sweep of ``low_frac``/``high_frac``/``pad`` and the adaptation-epochs sweep
(``variant_configs``, one sweep of ``SWEEPS`` at a time, around the review's own config).

- ``method_names``: a variant's method name; everything other than the paper's reading is marked
  in it (``ER-RWLA-range``, ``ER-RULA-low_lr``), so a table never needs defaults to name a row.
- ``variant_dir``: the one directory a variant's result is written to, from the result or from the
  config that will produce it (both give the same).
- ``finished_results`` / ``scenario_results``: the results of a scenario's every variant that
  already exist, made from the same weights and settings (what a resumed review skips).
"""

from __future__ import annotations

import copy
import dataclasses
import json
import os
from pathlib import Path
from typing import Any, Sequence

from pipeline.core.config import ADAPT_STARTS, ReviewConfig, RunConfig
from pipeline.core.errors import ValidationError
from pipeline.lifelong.checkpoint import load_policy, param_digest
from pipeline.review.results import ReviewResult, Scenario, make_scenario
from pipeline.sim.render_profile import render_profile_id, split_embedding_source_id

#: The EDC features of the paper's reading (raw pooled agentview embeddings): method names mark
#: the others (``ER-RWLA-eye_in_hand``), so a table never needs today's defaults to label a row.
PAPER_EDC_FEATURES = "agentview"
#: The paper's adaptation start (a fresh AdamW); others are marked too (``ER-RULA-prewarmed``).
PAPER_ADAPT_START = "fresh"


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
                # the profile its episodes were drawn with (results of before profiles: "full")
                and split_embedding_source_id(data.get("image_encoder_id") or "")[1] == render_profile_id(v.env.render_profile)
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
