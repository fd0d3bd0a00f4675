"""Result tables and plots of a run, written as markdown + CSV + PNG under ``<run_dir>/report``.

Input: the ``ReviewResult`` JSON/NPZ files the review writes under ``<run_dir>/review`` (and the
LoRA-FT reference's, same format).  Each result gives one row per (method, suite, task, seed) for
the adapted policy (``adapted_asr``) and, when the base policy was tested on the same init states,
one row for the base method (``base_asr``: "ER", "AGEM", ...), counted once per
(base method, suite, task, seed) however many variants shared those base tests.

Tables (ASR = average success rate in %, mean +- sample std over seeds, n = number of seeds):

- ``table1_asr``: suite x method at the default review settings (the paper's Table 1 layout);
  a suite's ASR for one seed is the mean over its reviewed tasks.
- ``table2_epochs``: RULA / RWLA x adaptation epochs (the paper's Table 2 layout), per suite.
- ``per_task``: task x method (the paper's libero_different_scenes table layout).
- ``retrieval_accuracy``: per task, fraction of retrieved demos of the deployment task.
- ``sensitivity``: ASR per (low_frac, high_frac, pad) of the selective-weighting sweep.

Plots (matplotlib, Agg): ``edm_example.png`` (EDM heatmap of one demo / failed-rollout pair with its
EDC and separation segment), ``weights.png`` (per-frame weights of the retrieved demos of one
scenario), ``asr_bars.png`` (ASR per method and suite with std error bars).
"""

from __future__ import annotations

import argparse
import math
import os
from pathlib import Path
from typing import Any, Iterable, Sequence

import numpy as np

from pipeline.core.config import ReviewConfig
from pipeline.core.errors import ValidationError


# ------------------------------------------------------------------------------------------------
# Rows
# ------------------------------------------------------------------------------------------------


def is_default_variant(result: dict[str, Any], defaults: ReviewConfig, any_band: bool = False) -> bool:
    """Whether a result used the default adaptation epochs and selective-weighting constants.

    ``any_band``: accept any ``band_reference`` too (tables keyed by method may: a band other than
    the paper's is its own method, ``ER-RWLA-range``).
    """
    return (
        int(result.get("adapt_epochs", defaults.adapt_epochs)) == defaults.adapt_epochs
        and math.isclose(float(result.get("low_frac", defaults.low_frac)), defaults.low_frac)
        and math.isclose(float(result.get("high_frac", defaults.high_frac)), defaults.high_frac)
        and int(result.get("pad", defaults.pad)) == defaults.pad
        and (any_band or result.get("band_reference", "max") == defaults.band_reference)
    )


def result_rows(results: Iterable[dict[str, Any]]) -> list[dict[str, Any]]:
    """One row per method and (suite, task, seed): adapted rows from every result, base rows once."""
    rows: list[dict[str, Any]] = []
    seen_base: set[tuple] = set()
    for r in results:
        common = {k: r[k] for k in ("suite", "task", "task_name", "seed")}
        variant = {k: r.get(k) for k in ("weighting", "adapt_epochs", "low_frac", "high_frac", "pad")}
        variant["band_reference"] = r.get("band_reference", "max")
        tests = {"init_states": list(r.get("test_init_states") or [])}
        rows.append({**common, **variant, **tests, "method": r["method"], "asr": 100.0 * float(r["adapted_asr"]),
                     "kind": "adapted", "retrieval_accuracy": r.get("retrieval_accuracy"),
                     "base_method": r.get("base_method"), "outcomes": list(r.get("adapted_successes") or []),
                     **{k: r.get(k) for k in DIAGNOSTIC_FIELDS}})  # fmt: skip
        if r.get("base_asr") is not None:
            key = (r["base_method"], r["suite"], r["task_name"], r["seed"])
            if key not in seen_base:
                seen_base.add(key)
                rows.append({**common, **tests, "method": r["base_method"], "asr": 100.0 * float(r["base_asr"]),
                             "kind": "base", "retrieval_accuracy": None,
                             "outcomes": list(r.get("base_successes") or [])})  # fmt: skip
    return rows


#: Per-result numbers the diagnostics table averages (``ReviewResult`` fields; None when absent).
DIAGNOSTIC_FIELDS = ("n_failed_used", "n_no_band", "theta_nll", "adapt_nll_first_epoch", "adapt_nll_last_epoch",
                     "heldout_nll_theta", "heldout_nll_adapted")


def wilson_interval(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """Wilson score interval of a success rate (``z`` = 1.96: 95%); (0, 1) when ``n`` is 0.

    Used for success counts of closed-loop episodes: unlike the normal approximation it stays
    inside [0, 1] and is not degenerate at 0/n or n/n, the common outcomes of 20-episode tests.
    """
    if n < 0 or not 0 <= successes <= n:
        raise ValidationError(f"need 0 <= successes <= n; got successes={successes}, n={n}")
    if n == 0:
        return 0.0, 1.0
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return max(0.0, centre - half), min(1.0, centre + half)


def paired_difference(adapted: Sequence[bool], base: Sequence[bool], z: float = 1.96) -> dict[str, float]:
    """Success-rate difference adapted - base over paired episodes (same init states), with the
    Wald interval of a paired difference: var = (b + c - (b - c)^2 / n) / n^2, where b counts pairs
    only the adapted policy solved and c pairs only the base policy solved (the discordant pairs;
    concordant pairs carry no information about the difference)."""
    if len(adapted) != len(base):
        raise ValidationError(f"paired outcomes need equal lengths; got {len(adapted)} and {len(base)}")
    n = len(adapted)
    if n == 0:
        return {"n": 0, "b": 0, "c": 0, "diff": float("nan"), "low": float("nan"), "high": float("nan")}
    b = sum(1 for a, o in zip(adapted, base) if a and not o)
    c = sum(1 for a, o in zip(adapted, base) if o and not a)
    diff = (b - c) / n
    half = z * math.sqrt(max(b + c - (b - c) ** 2 / n, 0.0)) / n
    return {"n": n, "b": b, "c": c, "diff": diff, "low": max(-1.0, diff - half), "high": min(1.0, diff + half)}


#: Two-sided 95 % quantiles of Student's t by degrees of freedom (df > 30: interpolated in 1/df
#: between 30, 60, 120 and the normal 1.960).
_T975 = (12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228, 2.201, 2.179, 2.160, 2.145,
         2.131, 2.120, 2.110, 2.101, 2.093, 2.086, 2.080, 2.074, 2.069, 2.064, 2.060, 2.056, 2.052, 2.048,
         2.045, 2.042)


def t_quantile_975(df: int) -> float:
    """Student's t 97.5 % quantile (a 95 % two-sided interval) for ``df`` >= 1 degrees of freedom."""
    if df < 1:
        raise ValidationError(f"degrees of freedom must be >= 1; got {df}")
    if df <= 30:
        return _T975[df - 1]
    knots = ((30, 2.042), (60, 2.000), (120, 1.980), (math.inf, 1.960))
    for (d0, t0), (d1, t1) in zip(knots, knots[1:]):
        if df <= d1:
            x0, x1, x = 1 / d0, 0.0 if math.isinf(d1) else 1 / d1, 1 / df
            return t0 + (t1 - t0) * (x0 - x) / (x0 - x1)
    return 1.960


def scenario_paired_interval(differences: Sequence[float]) -> dict[str, float]:
    """Mean of per-scenario success-rate differences with a t interval over scenarios.

    The episodes of one scenario share one adapted copy, and two adaptations that differ only in
    their batch order can differ by several episodes of 20 (docs/review.md): the scenario, not the
    episode, is the unit an arm difference replicates over.  Bounds are clipped to [-1, 1]; less
    than two scenarios: nan bounds.
    """
    arr = np.asarray(list(differences), dtype=np.float64)
    n = len(arr)
    if n == 0:
        return {"n": 0, "diff": float("nan"), "low": float("nan"), "high": float("nan")}
    mean = float(arr.mean())
    if n < 2:
        return {"n": 1, "diff": mean, "low": float("nan"), "high": float("nan")}
    half = t_quantile_975(n - 1) * float(arr.std(ddof=1)) / math.sqrt(n)
    return {"n": n, "diff": mean, "low": max(-1.0, mean - half), "high": min(1.0, mean + half)}


def _difference_cell(d: dict[str, float]) -> str:
    """A rate difference with its interval, in points: ``+25.0 [+13.3, +36.7]``."""
    return f"{100 * d['diff']:+.1f} [{100 * d['low']:+.1f}, {100 * d['high']:+.1f}]"


def _scenario_cell(d: dict[str, float]) -> str:
    if d["n"] < 2:
        return "-"
    return f"{_difference_cell(d)} (S={d['n']})"


def mean_std(values: Sequence[float]) -> tuple[float, float, int]:
    """Mean, sample standard deviation (nan for one value) and count."""
    arr = np.asarray([v for v in values if v is not None and not math.isnan(v)], dtype=np.float64)
    if len(arr) == 0:
        return float("nan"), float("nan"), 0
    return float(arr.mean()), float(arr.std(ddof=1)) if len(arr) > 1 else float("nan"), len(arr)


def format_cell(mean: float, std: float, n: int, digits: int = 1) -> str:
    if n == 0:
        return "-"
    if n == 1 or math.isnan(std):
        return f"{mean:.{digits}f} (n=1)"
    return f"{mean:.{digits}f} ± {std:.{digits}f} (n={n})"


def _method_order(methods: Iterable[str]) -> list[str]:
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


# ------------------------------------------------------------------------------------------------
# Tables (each: header list + rows of cells)
# ------------------------------------------------------------------------------------------------

Table = tuple[list[str], list[list[str]], list[dict[str, Any]]]  # markdown header, cells, CSV records


def default_rows(rows: Sequence[dict[str, Any]], defaults: ReviewConfig) -> list[dict[str, Any]]:
    """Base rows and the adapted rows of the default review settings, any band (its own method):
    what the method-keyed tables (Table 1, pooled, per task) compare."""
    return [r for r in rows if r["kind"] == "base" or is_default_variant(r, defaults, any_band=True)]


def table1_asr(rows: Sequence[dict[str, Any]], defaults: ReviewConfig) -> Table:
    picked = default_rows(rows, defaults)
    stats = seed_means(picked, ("suite", "method"))
    suites = sorted({k[0] for k in stats})
    methods = _method_order(k[1] for k in stats)
    cells, records = [], []
    for suite in suites:
        line = [suite]
        for m in methods:
            mu, sd, n = mean_std(stats.get((suite, m), []))
            line.append(format_cell(mu, sd, n))
            if n:
                records.append({"suite": suite, "method": m, "asr_mean": mu, "asr_std": sd, "n_seeds": n})
        cells.append(line)
    return ["suite", *methods], cells, records


def table2_epochs(rows: Sequence[dict[str, Any]], defaults: ReviewConfig) -> Table:
    picked = [
        r for r in rows
        if r["kind"] == "adapted" and r.get("weighting") in ("rula", "rwla")
        and is_default_variant({**r, "adapt_epochs": defaults.adapt_epochs}, defaults)
    ]  # fmt: skip
    stats = seed_means(picked, ("suite", "method", "adapt_epochs"))
    epochs = sorted({k[2] for k in stats})
    cells, records = [], []
    for suite, method in sorted({(k[0], k[1]) for k in stats}):
        line = [suite, method]
        for e in epochs:
            mu, sd, n = mean_std(stats.get((suite, method, e), []))
            line.append(format_cell(mu, sd, n))
            if n:
                records.append({"suite": suite, "method": method, "adapt_epochs": e, "asr_mean": mu,
                                "asr_std": sd, "n_seeds": n})  # fmt: skip
        cells.append(line)
    return ["suite", "method", *[f"{e} epochs" for e in epochs]], cells, records


def per_task_table(rows: Sequence[dict[str, Any]], defaults: ReviewConfig) -> Table:
    picked = default_rows(rows, defaults)
    stats = seed_means(picked, ("suite", "task", "task_name", "method"))
    methods = _method_order(k[3] for k in stats)
    cells, records = [], []
    for suite, task, name in sorted({k[:3] for k in stats}):
        line = [suite, str(task), name]
        for m in methods:
            mu, sd, n = mean_std(stats.get((suite, task, name, m), []))
            line.append(format_cell(mu, sd, n))
            if n:
                records.append({"suite": suite, "task": task, "task_name": name, "method": m, "asr_mean": mu,
                                "asr_std": sd, "n_seeds": n})  # fmt: skip
        cells.append(line)
    return ["suite", "task", "task_name", *methods], cells, records


def pooled_table(rows: Sequence[dict[str, Any]], defaults: ReviewConfig) -> Table:
    """Per suite and method: test successes pooled over tasks and seeds with a Wilson interval, and
    for review variants the paired difference to their base policy on the same init states."""
    picked = default_rows(rows, defaults)
    base_of = {(r["method"], r["suite"], r["task_name"], r["seed"]): r for r in picked if r["kind"] == "base"}
    groups: dict[tuple[str, str], list[dict[str, Any]]] = {}
    for r in picked:
        groups.setdefault((r["suite"], r["method"]), []).append(r)
    cells, records = [], []
    order = _method_order(m for _, m in groups)
    for suite, method in sorted(groups, key=lambda k: (k[0], order.index(k[1]))):
        group = groups[(suite, method)]
        outcomes = [bool(o) for r in group for o in r.get("outcomes") or []]
        wins, n = sum(outcomes), len(outcomes)
        low, high = wilson_interval(wins, n)
        record: dict[str, Any] = {"suite": suite, "method": method, "successes": wins, "episodes": n,
                                  "wilson_low": 100 * low, "wilson_high": 100 * high}  # fmt: skip
        paired = per_scenario = "-"
        adapted, base, scenario_diffs = [], [], []
        for r in group:
            base_row = base_of.get((r.get("base_method"), r["suite"], r["task_name"], r["seed"])) if r["kind"] == "adapted" else None
            if base_row is not None and base_row.get("init_states") == r.get("init_states") and r["outcomes"]:
                adapted += [bool(o) for o in r["outcomes"]]
                base += [bool(o) for o in base_row["outcomes"]]
                scenario_diffs.append(float(np.mean(r["outcomes"]) - np.mean(base_row["outcomes"])))
        if adapted:
            d = paired_difference(adapted, base)
            paired = f"{_difference_cell(d)} (+{d['b']}/-{d['c']} of {d['n']})"
            record.update({"paired_diff": 100 * d["diff"], "paired_low": 100 * d["low"], "paired_high": 100 * d["high"],
                           "discordant_gained": d["b"], "discordant_lost": d["c"], "pairs": d["n"]})  # fmt: skip
            sd = scenario_paired_interval(scenario_diffs)
            per_scenario = _scenario_cell(sd)
            record.update({"scenarios": sd["n"], "scenario_diff": 100 * sd["diff"], "scenario_low": 100 * sd["low"],
                           "scenario_high": 100 * sd["high"]})  # fmt: skip
        seeds = sorted({r["seed"] for r in group})
        cells.append([suite, method, f"{wins}/{n}" if n else "-", f"{100 * low:.0f}-{100 * high:.0f}" if n else "-",
                      paired, per_scenario, ", ".join(map(str, seeds))])  # fmt: skip
        records.append(record)
    header = ["suite", "method", "successes", "Wilson 95% (%)", "vs base, paired over episodes (points, 95%)",
              "vs base, over scenarios (points, t 95%)", "seeds"]
    return header, cells, records


def arm_contrasts_table(rows: Sequence[dict[str, Any]], defaults: ReviewConfig) -> Table:
    """Paired differences between the review arms of one base policy: for every two methods with
    results on the same scenarios (suite, task, seed) and init states, the first minus the second
    (reverse method order) over those episodes, e.g. RWLA - RULA (the selective weights' own
    effect) or one adaptation start against another."""
    picked = [r for r in default_rows(rows, defaults) if r["kind"] == "adapted"]
    by_arm: dict[tuple[str, str, str], dict[tuple, dict[str, Any]]] = {}
    for r in picked:
        by_arm.setdefault((r["suite"], str(r.get("base_method")), r["method"]), {})[(r["task_name"], r["seed"])] = r
    cells, records = [], []
    order = _method_order(m for _, _, m in by_arm)
    # Reverse method order, so that RWLA arms come before RULA ones and a contrast reads RWLA - RULA.
    arms = sorted(by_arm, key=lambda k: (k[0], k[1], -order.index(k[2])))
    for i, first in enumerate(arms):
        for second in arms[i + 1:]:
            if first[:2] != second[:2]:
                continue
            a_rows, b_rows = by_arm[first], by_arm[second]
            shared = [k for k in sorted(a_rows) if k in b_rows and a_rows[k].get("init_states") == b_rows[k].get("init_states")]
            if not shared:
                continue
            a = [bool(o) for k in shared for o in a_rows[k]["outcomes"]]
            b = [bool(o) for k in shared for o in b_rows[k]["outcomes"]]
            d = paired_difference(a, b)
            sd = scenario_paired_interval([float(np.mean(a_rows[k]["outcomes"]) - np.mean(b_rows[k]["outcomes"]))
                                           for k in shared if a_rows[k]["outcomes"]])
            records.append({"suite": first[0], "base_method": first[1], "method": first[2], "minus": second[2],
                            "scenarios": len(shared), "pairs": d["n"], "paired_diff": 100 * d["diff"],
                            "paired_low": 100 * d["low"], "paired_high": 100 * d["high"],
                            "discordant_first": d["b"], "discordant_second": d["c"],
                            "scenario_low": 100 * sd["low"], "scenario_high": 100 * sd["high"]})  # fmt: skip
            cells.append([first[0], f"{first[2]} - {second[2]}", f"{sum(a)}/{len(a)} vs {sum(b)}/{len(b)}",
                          _difference_cell(d),
                          _scenario_cell(sd), f"+{d['b']}/-{d['c']}", str(len(shared))])  # fmt: skip
    header = ["suite", "arms (first - second)", "successes", "paired over episodes (points, 95%)",
              "over scenarios (points, t 95%)", "discordant pairs", "scenarios"]
    return header, cells, records


def diagnostics_table(rows: Sequence[dict[str, Any]], defaults: ReviewConfig) -> Table:
    """Per suite and review method, the measured parts of the review (which part fails when the
    tests show no gain): mean retrieval accuracy, the share of demo/failed-rollout pairs that found a
    band, the eval NLL on the retrieved demos (theta, after the first and the last adaptation
    epoch) and on the deployment task's demos outside M (theta, adapted), each a mean over
    scenarios (a scenario without a value is left out of that mean)."""
    picked = [r for r in default_rows(rows, defaults) if r["kind"] == "adapted"]
    groups: dict[tuple[str, str], list[dict[str, Any]]] = {}
    for r in picked:
        groups.setdefault((r["suite"], r["method"]), []).append(r)

    def mean_of(group: list[dict[str, Any]], key: str, scale: float = 1.0) -> float | None:
        vals = [scale * float(r[key]) for r in group if r.get(key) is not None and not math.isnan(float(r[key]))]
        return float(np.mean(vals)) if vals else None

    def show(v: float | None, digits: int = 1) -> str:
        return "-" if v is None else f"{v:.{digits}f}"

    cells, records = [], []
    order = _method_order(m for _, m in groups)
    for suite, method in sorted(groups, key=lambda k: (k[0], order.index(k[1]))):
        group = groups[(suite, method)]
        pairs = sum(int(r.get("n_failed_used") or 0) for r in group)
        banded = pairs - sum(int(r.get("n_no_band") or 0) for r in group)
        record = {"suite": suite, "method": method, "scenarios": len(group), "pairs": pairs, "pairs_with_band": banded,
                  "retrieval_accuracy": mean_of(group, "retrieval_accuracy", 100.0),
                  **{k: mean_of(group, k) for k in DIAGNOSTIC_FIELDS[2:]}}  # fmt: skip
        cells.append([suite, method, str(len(group)), show(record["retrieval_accuracy"]),
                      f"{banded}/{pairs}" if pairs else "-",
                      " / ".join(show(record[k]) for k in ("theta_nll", "adapt_nll_first_epoch", "adapt_nll_last_epoch")),
                      " / ".join(show(record[k]) for k in ("heldout_nll_theta", "heldout_nll_adapted"))])  # fmt: skip
        records.append(record)
    header = ["suite", "method", "scenarios", "retrieval accuracy (%)", "pairs with a band",
              "NLL retrieved demos: theta / epoch 1 / last", "NLL task demos outside M: theta / adapted"]
    return header, cells, records


def retrieval_table(rows: Sequence[dict[str, Any]], defaults: ReviewConfig) -> Table:
    picked = [r for r in rows if r["kind"] == "adapted" and is_default_variant(r, defaults)
              and r.get("weighting") == defaults.weighting]  # fmt: skip
    stats = seed_means(picked, ("suite", "task", "task_name", "method"), value="retrieval_accuracy")
    cells, records = [], []
    for (suite, task, name, method), vals in sorted(stats.items()):
        mu, sd, n = mean_std([100.0 * v for v in vals])
        cells.append([suite, str(task), name, method, format_cell(mu, sd, n)])
        records.append({"suite": suite, "task": task, "task_name": name, "method": method,
                        "retrieval_accuracy_mean": mu, "retrieval_accuracy_std": sd, "n_seeds": n})  # fmt: skip
    return ["suite", "task", "task_name", "method", "retrieval accuracy (%)"], cells, records


def sensitivity_table(rows: Sequence[dict[str, Any]], defaults: ReviewConfig) -> Table:
    picked = [r for r in rows if r["kind"] == "adapted" and r.get("weighting") == "rwla"
              and r.get("adapt_epochs") == defaults.adapt_epochs]  # fmt: skip
    stats = seed_means(picked, ("suite", "method", "band_reference", "low_frac", "high_frac", "pad"))
    cells, records = [], []
    for (suite, method, ref, lo, hi, pad), vals in sorted(stats.items()):
        mu, sd, n = mean_std(vals)
        cells.append([suite, method, ref, f"{lo:.4f}", f"{hi:.4f}", str(pad), format_cell(mu, sd, n)])
        records.append({"suite": suite, "method": method, "band_reference": ref, "low_frac": lo, "high_frac": hi,
                        "pad": pad, "asr_mean": mu, "asr_std": sd, "n_seeds": n})  # fmt: skip
    return ["suite", "method", "band of", "low_frac", "high_frac", "pad", "ASR (%)"], cells, records


def markdown_table(header: Sequence[str], cells: Sequence[Sequence[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(str(c) for c in row) + " |" for row in cells]
    return "\n".join(lines) + "\n"


def _write_table(out: Path, name: str, title: str, table: Table) -> str:
    import pandas as pd

    header, cells, records = table
    md = f"## {title}\n\n" + (markdown_table(header, cells) if cells else "_no results_\n")
    (out / f"{name}.md").write_text(md)
    pd.DataFrame.from_records(records).to_csv(out / f"{name}.csv", index=False)
    return md


# ------------------------------------------------------------------------------------------------
# Plots
# ------------------------------------------------------------------------------------------------


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_edm(edm: np.ndarray, cfg: ReviewConfig, path: Path, title: str = "") -> Path:
    """EDM heatmap (demo frames x rollout frames) with the smoothed EDC and its separation segment."""
    from pipeline.review.weighting import embedding_distance_curve, separation_segment, smooth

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
    methods = _method_order(r["method"] for r in records)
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


def _example_arrays(review_dir: Path, defaults: ReviewConfig) -> tuple[dict[str, Any], dict[str, np.ndarray]] | None:
    """The first default-variant RWLA result with an EDM example, and its arrays."""
    import json

    for js in sorted(review_dir.rglob("*.json")):
        try:
            data = json.loads(js.read_text())
        except (OSError, ValueError):
            continue
        npz = js.with_suffix(".npz")
        if not (isinstance(data, dict) and data.get("weighting") == "rwla" and npz.exists()):
            continue
        if not is_default_variant(data, defaults):
            continue
        with np.load(npz) as arrays:
            loaded = {k: arrays[k] for k in arrays.files}
        if "edm_example" in loaded:
            return data, loaded
    return None


# ------------------------------------------------------------------------------------------------
# The report
# ------------------------------------------------------------------------------------------------


def write_report(run_dir: str | os.PathLike, defaults: ReviewConfig | None = None,
                 results: Sequence[dict[str, Any]] | None = None) -> Path:  # fmt: skip
    """Write every table and plot under ``<run_dir>/report``; returns ``report.md``'s path."""
    from pipeline.review.review import load_review_results

    defaults = defaults or ReviewConfig()
    run_dir = Path(run_dir)
    review_dir = run_dir / "review"
    results = list(results) if results is not None else load_review_results(review_dir)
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
    t1 = table1_asr(rows, defaults)
    parts.append(_write_table(out, "table1_asr", "Table 1: ASR per suite and method", t1))
    parts.append(_write_table(out, "table2_epochs", "Table 2: RULA vs RWLA by adaptation epochs", table2_epochs(rows, defaults)))
    parts.append(_write_table(out, "pooled", "Pooled test episodes and paired differences to the base policy",
                              pooled_table(rows, defaults)))
    parts.append(_write_table(out, "contrasts", "Paired differences between review arms (same scenarios and init states)",
                              arm_contrasts_table(rows, defaults)))
    parts.append(_write_table(out, "diagnostics", "What the review did, measured (means over scenarios)",
                              diagnostics_table(rows, defaults)))
    parts.append(_write_table(out, "per_task", "Per-task ASR", per_task_table(rows, defaults)))
    parts.append(_write_table(out, "retrieval_accuracy", "Retrieval accuracy per task (metric only)", retrieval_table(rows, defaults)))
    parts.append(_write_table(out, "sensitivity", "Selective-weighting sensitivity", sensitivity_table(rows, defaults)))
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


# ------------------------------------------------------------------------------------------------
# The lifelong phase: success matrix, LIBERO's transfer metrics, references
# ------------------------------------------------------------------------------------------------


def lifelong_metrics(matrix: np.ndarray) -> dict[str, float]:
    """LIBERO's FWT, NBT and AUC of a success matrix ``c[i, j]`` = success on stage j's task after
    training stage i (rows past a task's own stage only; NaN = not evaluated), rates in [0, 1].

    With K stages and ``c[k, k]`` the success of the checkpoint kept for stage k (this project keeps
    the best evaluated one, so LIBERO's average over epochs is not available here):

    - FWT = mean_k c[k, k]: how well each task is learnt when it arrives;
    - NBT = mean over k < K-1 of mean_{t > k} (c[k, k] - c[t, k]): forgetting, positive = forgot;
    - AUC = mean_k (c[k, k] + sum_{t > k} c[t, k]) / (K - k): success over a task's whole life.

    A single-stage matrix (multitask) has FWT = AUC = its mean and no NBT (NaN).
    """
    c = np.asarray(matrix, dtype=np.float64)
    if c.ndim == 2 and c.shape[0] == 1 and c.shape[1] > 0:  # one joint stage over every task
        mean = float(np.nanmean(c[0]))
        return {"fwt": mean, "nbt": float("nan"), "auc": mean}
    if c.ndim != 2 or c.shape[0] != c.shape[1] or c.shape[0] == 0:
        raise ValidationError(f"a success matrix must be K x K (or 1 x K); got shape {c.shape}")
    k_stages = c.shape[0]
    diag = np.diag(c)
    if np.isnan(diag).any():
        raise ValidationError("the success matrix lacks a task's own-stage success (NaN on the diagonal)")
    nbt = [float(np.mean(diag[k] - c[k + 1:, k])) for k in range(k_stages - 1)]
    auc = [float((diag[k] + c[k + 1:, k].sum()) / (k_stages - k)) for k in range(k_stages)]
    return {"fwt": float(diag.mean()), "nbt": float(np.mean(nbt)) if nbt else float("nan"), "auc": float(np.mean(auc))}


def load_success_matrix(path: str | os.PathLike) -> tuple[list[int], np.ndarray]:
    """(stage tasks, matrix) of a lifelong run's ``success_matrix.json`` (None -> NaN)."""
    import json

    from pipeline.lifelong.loop import success_matrix_array

    data = json.loads(Path(path).read_text())
    matrix = success_matrix_array(data.get("rows") or [])
    if matrix is None:
        raise ValidationError(f"{path} holds no success rows: train with --evaluate (and eval_every > 0)")
    return list(data["stage_tasks"]), matrix


def final_task_success(path: str | os.PathLike) -> dict[int, float]:
    """Each task's success in the last row of a run's success matrix (a reference: multitask's one row)."""
    tasks, matrix = load_success_matrix(path)
    return {t: float(v) for t, v in zip(tasks, matrix[-1]) if not np.isnan(v)}


def expert_task_success(records_path: str | os.PathLike, suite: str, init_states: Sequence[int] | None = None,
                        dart_noise_std: float = 0.0) -> dict[int, float]:  # fmt: skip
    """Per-task success of the scripted experts from ``benchmarks/expert_success.py --records``
    (JSON lines), optionally only over ``init_states`` (e.g. the deployment ones).

    Only episodes run with ``dart_noise_std`` count (default 0: the expert as it is, the reference a
    policy is compared with; records written before the field existed are clean).  One records file
    may hold both settings, and averaging them would describe neither."""
    import json

    records = Path(records_path)
    wanted = set(init_states) if init_states is not None else None
    if not records.is_file():
        # the command that makes exactly the records asked for (expert_success.py takes a comma list)
        inits = ",".join(str(i) for i in sorted(wanted)) if wanted else "0-49"
        raise ValidationError(f"expert records {records} not found; make them with "
                              f"benchmarks/expert_success.py --suite {suite} --inits {inits} "
                              f"--dart-noise {dart_noise_std:g} --records {records}")  # fmt: skip
    per: dict[int, list[bool]] = {}
    for line in records.read_text().splitlines():
        if not line.strip():
            continue
        r = json.loads(line)
        noise = float(r.get("dart_noise_std", 0.0))
        if r["suite"] == suite and (wanted is None or r["init_state"] in wanted) and noise == dart_noise_std:
            per.setdefault(int(r["task"]), []).append(bool(r["success"]))
    if not per:
        raise ValidationError(f"{records_path} has no {suite} episodes with DART noise {dart_noise_std} "
                              "on the requested init states")  # fmt: skip
    return {t: float(np.mean(v)) for t, v in sorted(per.items())}


def _pct(v: float, n_episodes: int | None) -> str:
    if v is None or math.isnan(v):
        return "-"
    if not n_episodes:
        return f"{100 * v:.0f}"
    lo, hi = wilson_interval(int(round(v * n_episodes)), n_episodes)
    return f"{100 * v:.0f} ({100 * lo:.0f}-{100 * hi:.0f})"


def lifelong_table(stage_tasks: Sequence[int], matrix: np.ndarray, references: dict[str, dict[int, float]],
                   n_episodes: int | None = None) -> Table:  # fmt: skip
    """Rows "after stage i" of the success matrix, then one row per reference (multitask, expert),
    columns the tasks in stage order plus the row's mean; cells in % with the 95% Wilson interval
    when ``n_episodes`` (per task and evaluation) is given."""
    tasks = list(stage_tasks)
    header = ["after"] + [f"task {t}" for t in tasks] + ["mean of evaluated"]
    cells, records = [], []
    for i, row in enumerate(np.asarray(matrix, dtype=float)):
        label = f"stage {i}" if len(matrix) > 1 else "joint training"
        cells.append([label] + [_pct(v, n_episodes) for v in row] + [f"{100 * np.nanmean(row):.1f}"])
        records.append({"row": label, **{f"task_{t}": (None if np.isnan(v) else float(v)) for t, v in zip(tasks, row)}})
    for name, success in references.items():
        values = [success.get(t, float("nan")) for t in tasks]
        mean = np.nanmean(values) if not all(math.isnan(v) for v in values) else float("nan")
        cells.append([name] + [_pct(v, None) for v in values] + [f"{100 * mean:.1f}"])
        records.append({"row": name, **{f"task_{t}": (None if math.isnan(v) else float(v)) for t, v in zip(tasks, values)}})
    return header, cells, records


def write_lifelong_report(run_dir: str | os.PathLike, references: dict[str, dict[int, float]] | None = None,
                          n_episodes: int | None = None) -> Path:  # fmt: skip
    """``<run_dir>/report/lifelong.md`` (+ CSV): the run's success matrix, LIBERO's FWT / NBT / AUC
    and the reference rows; returns the markdown path."""
    run_dir = Path(run_dir)
    path = run_dir / "success_matrix.json"
    if not path.is_file():
        raise ValidationError(f"no success matrix at {str(path)!r}; run `lifelong train --evaluate` first")
    tasks, matrix = load_success_matrix(path)
    out = run_dir / "report"
    out.mkdir(parents=True, exist_ok=True)
    md = _write_table(out, "lifelong", "Success matrix (%, rows: after training stage i)",
                      lifelong_table(tasks, matrix, references or {}, n_episodes))  # fmt: skip
    m = lifelong_metrics(matrix)
    fmt = {k: ("-" if math.isnan(v) else f"{100 * v:.1f}") for k, v in m.items()}
    text = (md + f"\nFWT {fmt['fwt']}, NBT {fmt['nbt']} (forgetting; lower is better), AUC {fmt['auc']} "
            "(LIBERO's metrics over the kept checkpoints, in %).\n")  # fmt: skip
    (out / "lifelong.md").write_text(text)
    return out / "lifelong.md"


def band_statistics(embs: dict[str, np.ndarray], labels: dict[str, str], cfg: ReviewConfig) -> dict[str, Any]:
    """How often the separation band exists between demos of the same task (a proxy for a rollout
    that followed the demo), with the paper's ``max`` reference and with ``range``.

    ``labels`` are metrics-only ground-truth tasks.  Returns counts and the median EDC min/max ratio.
    """
    import itertools

    from pipeline.review.weighting import embedding_distance_curve, embedding_distance_matrix, separation_segment, smooth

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
    from pipeline.review.review import per_demo_embeddings

    ids = store.demo_ids()[:max_demos]
    labels = dict(zip(ids, store.gt_tasks_for_metrics(ids)))
    return band_statistics(per_demo_embeddings(store.load_frames(ids), ids), labels, cfg)


def add_cli(subparsers) -> argparse.ArgumentParser:
    """``lifelong report``: tables (markdown + CSV) and plots (PNG) of a run's review results."""
    from pipeline.protocols import add_config_arguments

    parser = subparsers.add_parser("report", help="write the run's result tables and plots")
    add_config_arguments(parser)
    parser.add_argument("--run-dir", default=None, help="run directory (default: the config's run_dir)")
    parser.add_argument("--lifelong", action="store_true",
                        help="instead: the run's success matrix with FWT/NBT/AUC and the reference rows")
    parser.add_argument("--reference", action="append", default=[], metavar="NAME=SUCCESS_MATRIX_JSON",
                        help="with --lifelong: a reference row from another run's last success row (repeatable)")
    parser.add_argument("--expert-records", default=None, metavar="JSONL",
                        help="with --lifelong: a 'scripted expert' row from benchmarks/expert_success.py --records, "
                        "over the deployment init states")
    parser.add_argument("--band-stats", metavar="STORE", default=None,
                        help="instead: how often the separation band exists between same-task demos of a store")  # fmt: skip
    parser.set_defaults(func=_cli_report)
    return parser


def _cli_report(args: argparse.Namespace) -> int:
    from pipeline.protocols import config_from_args

    cfg = config_from_args(args)
    if args.band_stats:
        import json

        from store.memory import MemoryStore

        stats = store_band_statistics(MemoryStore.open(args.band_stats, create=False), cfg.review)
        print(json.dumps(stats, indent=2))
        return 0
    if args.lifelong:
        references: dict[str, dict[int, float]] = {}
        for item in args.reference:
            name, sep, ref_path = item.partition("=")
            if not sep:
                raise ValidationError(f"--reference wants NAME=PATH, got {item!r}")
            references[name] = final_task_success(ref_path)
        if args.expert_records:
            references["scripted expert"] = expert_task_success(args.expert_records, cfg.suite, cfg.env.deploy_init_states)
        path = write_lifelong_report(args.run_dir or cfg.run_dir, references, n_episodes=cfg.train.eval_episodes)
        print(path.read_text())
        return 0
    path = write_report(args.run_dir or cfg.run_dir, cfg.review)
    print(path.read_text())
    print(f"written: {path.parent}")
    return 0
