"""Report rows: one per method and scenario from review result summaries, and their selection.

- ``result_rows``: an adapted row from every result and the base policy's row once per
  (base method, suite, task, seed), however many variants shared those base tests.
- Selection by the label stored with each result (``ReviewResult.default_settings``, the settings
  at which its variant equals its review's defaults): ``is_default_variant`` and ``default_rows``
  never compare a result with a config, so results keep the rows they were written for.  Result
  summaries come from ``pipeline.review.results.load_review_results`` (which labels files written
  before results carried a label); ``result_rows`` refuses a summary without a label.
- ``method_order`` (the column order of every method-keyed table and plot) and ``seed_means``.
"""

from __future__ import annotations

from typing import Any, Iterable, Sequence

import numpy as np

from pipeline.core.errors import ValidationError

#: Per-result numbers the diagnostics table averages (``ReviewResult`` fields; None when absent).
DIAGNOSTIC_FIELDS = ("n_failed_used", "n_no_band", "theta_nll", "adapt_nll_first_epoch", "adapt_nll_last_epoch",
                     "heldout_nll_theta", "heldout_nll_adapted")


def is_default_variant(result: dict[str, Any], any_band: bool = False, any_epochs: bool = False) -> bool:
    """Whether a result (or its row) is labelled with the default adaptation epochs and
    selective-weighting constants (``default_settings``, stored with the result).

    ``any_band``: accept any ``band_reference`` too (tables keyed by method may: a band other than
    the paper's is its own method, ``ER-RWLA-range``).  ``any_epochs``: accept any adaptation
    epochs (the table by epochs).
    """
    labels = set(result["default_settings"])
    wanted = {"low_frac", "high_frac", "pad"}
    wanted |= set() if any_band else {"band_reference"}
    wanted |= set() if any_epochs else {"adapt_epochs"}
    return wanted <= labels


def result_rows(results: Iterable[dict[str, Any]]) -> list[dict[str, Any]]:
    """One row per method and (suite, task, seed): adapted rows from every result, base rows once."""
    rows: list[dict[str, Any]] = []
    seen_base: set[tuple] = set()
    for r in results:
        if "default_settings" not in r:
            raise ValidationError(f"review result {r.get('method')}/{r.get('task_name')} has no label (default_settings): "
                                  "read result files with pipeline.review.results.load_review_results")  # fmt: skip
        common = {k: r[k] for k in ("suite", "task", "task_name", "seed")}
        variant = {k: r.get(k) for k in ("weighting", "adapt_epochs", "low_frac", "high_frac", "pad")}
        variant["band_reference"] = r.get("band_reference", "max")
        tests = {"init_states": list(r.get("test_init_states") or [])}
        rows.append({**common, **variant, **tests, "method": r["method"], "asr": 100.0 * float(r["adapted_asr"]),
                     "kind": "adapted", "retrieval_accuracy": r.get("retrieval_accuracy"),
                     "base_method": r.get("base_method"), "outcomes": list(r.get("adapted_successes") or []),
                     "default_settings": list(r["default_settings"]),
                     **{k: r.get(k) for k in DIAGNOSTIC_FIELDS}})  # fmt: skip
        if r.get("base_asr") is not None:
            key = (r["base_method"], r["suite"], r["task_name"], r["seed"])
            if key not in seen_base:
                seen_base.add(key)
                rows.append({**common, **tests, "method": r["base_method"], "asr": 100.0 * float(r["base_asr"]),
                             "kind": "base", "retrieval_accuracy": None,
                             "outcomes": list(r.get("base_successes") or [])})  # fmt: skip
    return rows


def default_rows(rows: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """Base rows and the adapted rows of the default review settings, any band (its own method):
    what the method-keyed tables (Table 1, pooled, per task) compare."""
    return [r for r in rows if r["kind"] == "base" or is_default_variant(r, any_band=True)]


def method_order(methods: Iterable[str]) -> list[str]:
    """Base methods first, then their review variants, then references; stable otherwise."""
    def key(m: str) -> tuple:
        return ("-" in m and not m.startswith("LoRA"), m.startswith("LoRA"), m)

    return sorted(set(methods), key=key)


def seed_means(rows: Sequence[dict[str, Any]], group: Sequence[str], value: str = "asr") -> dict[tuple, list[float]]:
    """Per group: a list with one value per seed = the mean of ``value`` over that seed's rows."""
    per: dict[tuple, dict[Any, list[float]]] = {}
    for r in rows:
        if r.get(value) is None:
            continue
        per.setdefault(tuple(r[g] for g in group), {}).setdefault(r["seed"], []).append(float(r[value]))
    return {k: [float(np.mean(v)) for _, v in sorted(seeds.items())] for k, seeds in per.items()}
