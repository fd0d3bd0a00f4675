"""``write_report``: every review table and plot of a run, under ``<run_dir>/report``.

Input: the ``ReviewResult`` JSON/NPZ files the review writes under ``<run_dir>/review`` (and the
LoRA-FT reference's, same format), read with their stored labels
(``pipeline.review.results.load_review_results``).  Each result gives one row per (method, suite,
task, seed) for the adapted policy and, when the base policy was tested on the same init states,
one row for the base method, counted once per (base method, suite, task, seed)
(``pipeline.report.rows``).

Output: ``report.md`` with every table of ``pipeline.report.tables`` (each also as ``<name>.md``
and ``<name>.csv``), the band counts, the shared adaptations, and the plots of
``pipeline.report.plots``: ``asr_bars.png`` (Table 1), ``edm_example.png`` and ``weights.png`` (the
first default-variant RWLA result with an EDM example).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from pipeline.core.config import ReviewConfig
from pipeline.core.errors import ValidationError
from pipeline.report.plots import plot_asr_bars, plot_edm, plot_weights
from pipeline.report.rows import is_default_variant, result_rows
from pipeline.report.tables import (
    arm_contrasts_table,
    diagnostics_table,
    per_task_table,
    pooled_table,
    retrieval_table,
    sensitivity_table,
    table1_asr,
    table2_epochs,
    write_table,
)
from pipeline.review.results import load_review_result, load_review_results


def _example_arrays(review_dir: Path, defaults: ReviewConfig) -> tuple[dict[str, Any], dict[str, np.ndarray]] | None:
    """The first default-variant RWLA result with an EDM example, and its arrays (``defaults``
    labels result files written without a label, as ``load_review_results`` does)."""
    for js in sorted(review_dir.rglob("*.json")):
        data = load_review_result(js, defaults)
        npz = js.with_suffix(".npz")
        if not (data is not None and data.get("weighting") == "rwla" and npz.exists()):
            continue
        if not is_default_variant(data):
            continue
        with np.load(npz) as arrays:
            loaded = {k: arrays[k] for k in arrays.files}
        if "edm_example" in loaded:
            return data, loaded
    return None


def write_report(run_dir: str | os.PathLike, defaults: ReviewConfig | None = None,
                 results: Sequence[dict[str, Any]] | None = None) -> Path:  # fmt: skip
    """Write every table and plot under ``<run_dir>/report``; returns ``report.md``'s path.

    ``results``: result summaries with their labels (default: every result under
    ``<run_dir>/review``).  ``defaults`` (default ``ReviewConfig()``) gives the header's settings,
    the plots' band constants, and the label of a result file written before results carried one
    (``load_review_results``); a stored label always wins.
    """
    defaults = defaults or ReviewConfig()
    run_dir = Path(run_dir)
    review_dir = run_dir / "review"
    results = list(results) if results is not None else load_review_results(review_dir, defaults)
    if not results:
        raise ValidationError(f"no review results under {str(review_dir)!r}; run `lifelong review` first")
    out = run_dir / "report"
    out.mkdir(parents=True, exist_ok=True)
    rows = result_rows(results)
    seeds = sorted({r["seed"] for r in rows})
    parts = [
        "# RWLA results\n",
        f"ASR in % (mean ± sample std over seeds {seeds}; n = seeds). Default review settings for tables 1 "
        f"and 3: {defaults.adapt_epochs} adaptation epochs, band [{defaults.low_frac:.4f}, {defaults.high_frac:.4f}] "
        f"x max, pad {defaults.pad}.\n",
    ]
    t1 = table1_asr(rows)
    parts.append(write_table(out, "table1_asr", "Table 1: ASR per suite and method", t1))
    parts.append(write_table(out, "table2_epochs", "Table 2: RULA vs RWLA by adaptation epochs", table2_epochs(rows)))
    parts.append(write_table(out, "pooled", "Pooled test episodes and paired differences to the base policy",
                             pooled_table(rows)))
    parts.append(write_table(out, "contrasts", "Paired differences between review arms (same scenarios and init states)",
                             arm_contrasts_table(rows)))
    parts.append(write_table(out, "diagnostics", "What the review did, measured (means over scenarios)",
                             diagnostics_table(rows)))
    parts.append(write_table(out, "per_task", "Per-task ASR", per_task_table(rows)))
    parts.append(write_table(out, "retrieval_accuracy", "Retrieval accuracy per task (metric only)", retrieval_table(rows)))
    parts.append(write_table(out, "sensitivity", "Selective-weighting sensitivity", sensitivity_table(rows)))
    for ref in sorted({r.get("band_reference", "max") for r in results if r.get("weighting") == "rwla"}):
        of_ref = [r for r in results if r.get("weighting") == "rwla" and r.get("band_reference", "max") == ref]
        no_band = sum(int(r.get("n_no_band", 0)) for r in of_ref)
        used = sum(int(r.get("n_failed_used", 0)) for r in of_ref)
        parts.append(f"\nDemo/failed-rollout pairs without a separation band (uniform for that pair), band of {ref!r}: "
                     f"{no_band} of {used}.\n")
    shared = [r for r in results if r.get("tests_shared_with")]
    if shared:
        parts.append(f"\n{len(shared)} result(s) reused the adaptation and tests of a variant with identical weights "
                     "(e.g. RWLA without any band = RULA): " + ", ".join(
                         sorted({f"{r['method']} = {r['tests_shared_with']}" for r in shared})) + ".\n")
    if t1[2]:
        plot_asr_bars(t1[2], out / "asr_bars.png")
        parts.append("\n![ASR](asr_bars.png)\n")
    example = _example_arrays(review_dir, defaults)
    if example is not None:
        data, arrays = example
        title = f"{data['task_name']} (seed {data['seed']}): demo {data.get('edm_example_demo', '')[:10]} vs failed rollout 1"
        plot_edm(arrays["edm_example"], defaults, out / "edm_example.png", title=title)
        weights = {k.split("/", 1)[1]: v for k, v in arrays.items() if k.startswith("weights/")}
        plot_weights(weights, out / "weights.png", title=f"selective weights, {data['task_name']} (seed {data['seed']})")
        parts.append("\n![EDM](edm_example.png)\n\n![weights](weights.png)\n")
    report = out / "report.md"
    report.write_text("\n".join(parts))
    return report
