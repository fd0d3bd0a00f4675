"""Reports: tables (markdown + CSV) and plots from review results written to disk."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from pipeline.config import ReviewConfig
from pipeline.errors import ValidationError
from pipeline.report import format_cell, mean_std, result_rows, write_report
from pipeline.review import ReviewResult
from pipeline.weighting import demo_weighting, embedding_distance_matrix
from tests.test_weighting import _demo, _failed_rollout


def _result(method, weighting, seed, task, adapted, base, epochs=20, low=1 / 8, acc=0.75):
    cfg = ReviewConfig(weighting=weighting, adapt_epochs=epochs, low_frac=low)
    demo = _demo(100)
    failed = [_failed_rollout(demo, 30 + task, 140)]
    w = demo_weighting(demo, failed, cfg)
    n = 4
    return ReviewResult(
        method=method, base_method=method.split("-")[0], seed=seed, suite="libero_object", task=task,
        task_name=f"task_{task}", description="d", weighting=weighting, adapt_epochs=epochs,
        low_frac=low, high_frac=cfg.high_frac, pad=cfg.pad, review_init_states=[30, 31],
        review_successes=[False, True], retrieved_ids=["a", "b"], retrieved_distances=[0.1, 0.2],
        retrieval_accuracy=acc, n_failed_used=w.n_failed_used, n_no_band=w.n_no_band,
        test_init_states=list(range(30, 30 + n)),
        adapted_successes=[i < adapted * n for i in range(n)], base_successes=[i < base * n for i in range(n)],
        adapted_asr=adapted, base_asr=base, start_digest="x",
        weights={"demo_a": w.weights.astype(np.float32), "demo_b": np.ones(80, np.float32)},
        segments={"demo_a": w.segments}, edm_example=embedding_distance_matrix(demo, failed[0]).astype(np.float32),
        edm_example_demo="demo_a",
    )  # fmt: skip


def test_mean_std_and_cells():
    assert mean_std([50.0, 70.0])[:2] == pytest.approx((60.0, np.std([50, 70], ddof=1)))
    assert format_cell(*mean_std([50.0])) == "50.0 (n=1)"
    assert format_cell(*mean_std([])) == "-"


def test_report_tables_and_plots(tmp_path):
    run = tmp_path / "run"
    results = []
    for seed, (a0, a1, b0, b1) in {1: (0.75, 0.5, 0.5, 0.25), 21: (1.0, 0.5, 0.5, 0.5)}.items():
        for task, adapted, base in ((0, a0, b0), (1, a1, b1)):
            results.append(_result("ER-RWLA", "rwla", seed, task, adapted, base))
            results.append(_result("ER-RULA", "rula", seed, task, adapted - 0.25, base))
            for e in (15, 25):
                results.append(_result("ER-RWLA", "rwla", seed, task, 0.25, base, epochs=e))
            results.append(_result("ER-RWLA", "rwla", seed, task, 0.0, base, low=1 / 16))
    for r in results:
        tag = f"{r.weighting}_e{r.adapt_epochs}_lo{r.low_frac:.3f}"
        r.write(run / "review" / tag / f"seed{r.seed}")
    rows = result_rows([r.summary() for r in results])
    assert sum(r["kind"] == "base" for r in rows) == 4  # base tests counted once per task and seed

    report = write_report(run)
    out = report.parent
    t1 = pd.read_csv(out / "table1_asr.csv").set_index("method")
    # ER-RWLA seed 1: (75 + 50) / 2 = 62.5, seed 21: (100 + 50) / 2 = 75.
    assert t1.loc["ER-RWLA", "asr_mean"] == pytest.approx(68.75)
    assert t1.loc["ER-RWLA", "asr_std"] == pytest.approx(np.std([62.5, 75.0], ddof=1))
    assert t1.loc["ER", "asr_mean"] == pytest.approx((37.5 + 50.0) / 2)
    assert t1.loc["ER-RULA", "asr_mean"] == pytest.approx(68.75 - 25)
    t2 = pd.read_csv(out / "table2_epochs.csv")
    rwla = t2[t2.method == "ER-RWLA"].set_index("adapt_epochs")["asr_mean"]
    assert rwla.loc[15] == pytest.approx(25.0) and rwla.loc[20] == pytest.approx(68.75)
    per_task = pd.read_csv(out / "per_task.csv")
    assert set(per_task.task_name) == {"task_0", "task_1"}
    acc = pd.read_csv(out / "retrieval_accuracy.csv")
    assert (acc.retrieval_accuracy_mean == 75.0).all()
    sens = pd.read_csv(out / "sensitivity.csv")
    assert set(np.round(sens.low_frac, 4)) == {0.0625, 0.125}
    text = report.read_text()
    assert "Table 1" in text and "68.8 ± 8.8 (n=2)" in text
    for png in ("asr_bars.png", "edm_example.png", "weights.png"):
        assert (out / png).stat().st_size > 10_000
    for md in ("table1_asr.md", "table2_epochs.md", "per_task.md", "retrieval_accuracy.md", "sensitivity.md"):
        assert (out / md).read_text().startswith("## ")


def test_report_without_results_is_an_error(tmp_path):
    with pytest.raises(Exception, match="no review results"):
        write_report(tmp_path)


def test_band_statistics_counts_same_task_pairs():
    from pipeline.report import band_statistics

    demo = _demo(100)
    follows = _failed_rollout(demo, 99, 100)  # the same path: EDC ~0 everywhere -> no band
    diverges = _failed_rollout(demo, 40, 100)
    shifted = demo + np.eye(demo.shape[1])[5] * 300.0  # a different scene: a floor far above max/3
    embs = {"a": demo, "b": diverges, "c": shifted, "d": follows}
    labels = {"a": "t0", "b": "t0", "c": "t0", "d": "t1"}
    stats = band_statistics(embs, labels, ReviewConfig())
    assert stats["pairs"] == 6
    assert stats["band_range"] >= stats["band_max"] >= 1
    assert stats["band_max"] < stats["pairs"]


def test_wilson_interval_matches_hand_computation():
    from pipeline.report import wilson_interval

    # 12/20 at 95%: centre (0.6 + 1.96^2/40) / (1 + 1.96^2/20), the textbook value 0.387-0.781.
    lo, hi = wilson_interval(12, 20)
    assert abs(lo - 0.3866) < 1e-3 and abs(hi - 0.7812) < 1e-3
    lo, hi = wilson_interval(0, 20)
    assert lo == 0.0 and 0.15 < hi < 0.17  # not degenerate at 0/n
    lo, hi = wilson_interval(20, 20)
    assert hi == 1.0 and 0.83 < lo < 0.85
    assert wilson_interval(0, 0) == (0.0, 1.0)
    with pytest.raises(ValidationError):
        wilson_interval(3, 2)
