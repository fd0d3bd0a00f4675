"""The report's tables, each from report rows (``pipeline.report.rows``) to ``Table`` =
(markdown header, cells, CSV records), and their markdown/CSV files (``write_table``).

ASR = average success rate in %, mean +- sample std over seeds (n = seeds).  "Default" means
the label stored with each result (``pipeline.report.rows.is_default_variant``):

- ``table1_asr``: suite x method at the default review settings (the paper's Table 1 layout);
  a suite's ASR for one seed is the mean over its reviewed tasks.
- ``table2_epochs``: RULA / RWLA x adaptation epochs (the paper's Table 2 layout), per suite.
- ``per_task_table``: task x method (the paper's libero_different_scenes table layout).
- ``pooled_table``: test successes pooled over tasks and seeds (Wilson interval) and the paired
  difference to the base policy, over episodes and over scenarios.
- ``arm_contrasts_table``: paired differences between the review arms of one base policy.
- ``diagnostics_table``: what the review measured (retrieval accuracy, bands, NLLs).
- ``retrieval_table``: per task, fraction of retrieved demos of the deployment task.
- ``sensitivity_table``: ASR per (low_frac, high_frac, pad) of the selective-weighting sweep.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from pipeline.report.rows import DIAGNOSTIC_FIELDS, default_rows, is_default_variant, method_order, seed_means
from pipeline.report.stats import mean_std, paired_difference, scenario_paired_interval, wilson_interval


def _difference_cell(d: dict[str, float]) -> str:
    """A rate difference with its interval, in points: ``+25.0 [+13.3, +36.7]``."""
    return f"{100 * d['diff']:+.1f} [{100 * d['low']:+.1f}, {100 * d['high']:+.1f}]"


def _scenario_cell(d: dict[str, float]) -> str:
    if d["n"] < 2:
        return "-"
    return f"{_difference_cell(d)} (S={d['n']})"


def format_cell(mean: float, std: float, n: int, digits: int = 1) -> str:
    if n == 0:
        return "-"
    if n == 1 or math.isnan(std):
        return f"{mean:.{digits}f} (n=1)"
    return f"{mean:.{digits}f} ± {std:.{digits}f} (n={n})"


Table = tuple[list[str], list[list[str]], list[dict[str, Any]]]  # markdown header, cells, CSV records


def table1_asr(rows: Sequence[dict[str, Any]]) -> Table:
    picked = default_rows(rows)
    stats = seed_means(picked, ("suite", "method"))
    suites = sorted({k[0] for k in stats})
    methods = method_order(k[1] for k in stats)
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


def table2_epochs(rows: Sequence[dict[str, Any]]) -> Table:
    picked = [
        r for r in rows
        if r["kind"] == "adapted" and r.get("weighting") in ("rula", "rwla")
        and is_default_variant(r, any_epochs=True)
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


def per_task_table(rows: Sequence[dict[str, Any]]) -> Table:
    picked = default_rows(rows)
    stats = seed_means(picked, ("suite", "task", "task_name", "method"))
    methods = method_order(k[3] for k in stats)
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


def pooled_table(rows: Sequence[dict[str, Any]]) -> Table:
    """Per suite and method: test successes pooled over tasks and seeds with a Wilson interval, and
    for review variants the paired difference to their base policy on the same init states."""
    picked = default_rows(rows)
    base_of = {(r["method"], r["suite"], r["task_name"], r["seed"]): r for r in picked if r["kind"] == "base"}
    groups: dict[tuple[str, str], list[dict[str, Any]]] = {}
    for r in picked:
        groups.setdefault((r["suite"], r["method"]), []).append(r)
    cells, records = [], []
    order = method_order(m for _, m in groups)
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


def arm_contrasts_table(rows: Sequence[dict[str, Any]]) -> Table:
    """Paired differences between the review arms of one base policy: for every two methods with
    results on the same scenarios (suite, task, seed) and init states, the first minus the second
    (reverse method order) over those episodes, e.g. RWLA - RULA (the selective weights' own
    effect) or one adaptation start against another."""
    picked = [r for r in default_rows(rows) if r["kind"] == "adapted"]
    by_arm: dict[tuple[str, str, str], dict[tuple, dict[str, Any]]] = {}
    for r in picked:
        by_arm.setdefault((r["suite"], str(r.get("base_method")), r["method"]), {})[(r["task_name"], r["seed"])] = r
    cells, records = [], []
    order = method_order(m for _, _, m in by_arm)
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


def diagnostics_table(rows: Sequence[dict[str, Any]]) -> Table:
    """Per suite and review method, the measured parts of the review (which part fails when the
    tests show no gain): mean retrieval accuracy, the share of demo/failed-rollout pairs that found a
    band, the eval NLL on the retrieved demos (theta, after the first and the last adaptation
    epoch) and on the deployment task's demos outside M (theta, adapted), each a mean over
    scenarios (a scenario without a value is left out of that mean)."""
    picked = [r for r in default_rows(rows) if r["kind"] == "adapted"]
    groups: dict[tuple[str, str], list[dict[str, Any]]] = {}
    for r in picked:
        groups.setdefault((r["suite"], r["method"]), []).append(r)

    def mean_of(group: list[dict[str, Any]], key: str, scale: float = 1.0) -> float | None:
        vals = [scale * float(r[key]) for r in group if r.get(key) is not None and not math.isnan(float(r[key]))]
        return float(np.mean(vals)) if vals else None

    def show(v: float | None, digits: int = 1) -> str:
        return "-" if v is None else f"{v:.{digits}f}"

    cells, records = [], []
    order = method_order(m for _, m in groups)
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


def retrieval_table(rows: Sequence[dict[str, Any]]) -> Table:
    picked = [r for r in rows if r["kind"] == "adapted" and is_default_variant(r)
              and "weighting" in r["default_settings"]]  # fmt: skip
    stats = seed_means(picked, ("suite", "task", "task_name", "method"), value="retrieval_accuracy")
    cells, records = [], []
    for (suite, task, name, method), vals in sorted(stats.items()):
        mu, sd, n = mean_std([100.0 * v for v in vals])
        cells.append([suite, str(task), name, method, format_cell(mu, sd, n)])
        records.append({"suite": suite, "task": task, "task_name": name, "method": method,
                        "retrieval_accuracy_mean": mu, "retrieval_accuracy_std": sd, "n_seeds": n})  # fmt: skip
    return ["suite", "task", "task_name", "method", "retrieval accuracy (%)"], cells, records


def sensitivity_table(rows: Sequence[dict[str, Any]]) -> Table:
    picked = [r for r in rows if r["kind"] == "adapted" and r.get("weighting") == "rwla"
              and "adapt_epochs" in r["default_settings"]]  # fmt: skip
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


def write_table(out: Path, name: str, title: str, table: Table) -> str:
    """``<out>/<name>.md`` (the titled markdown table) and ``<name>.csv`` (its records); returns the markdown."""
    import pandas as pd  # local: a heavy import only the CSV files need (the rows and stats never do)

    header, cells, records = table
    md = f"## {title}\n\n" + (markdown_table(header, cells) if cells else "_no results_\n")
    (out / f"{name}.md").write_text(md)
    pd.DataFrame.from_records(records).to_csv(out / f"{name}.csv", index=False)
    return md
