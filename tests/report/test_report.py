"""Reports: tables (markdown + CSV) and plots from review results written to disk."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pandas as pd
import pytest

from pipeline.core.config import ReviewConfig
from pipeline.core.errors import ValidationError
from pipeline.report.bands import band_statistics
from pipeline.report.lifelong import expert_task_success, final_task_success, lifelong_metrics, write_lifelong_report
from pipeline.report.rows import result_rows
from pipeline.report.stats import mean_std, paired_difference, scenario_paired_interval, t_quantile_975, wilson_interval
from pipeline.report.tables import diagnostics_table, format_cell
from pipeline.report.write import write_report
from pipeline.review.results import ReviewResult, default_settings
from pipeline.review.weighting import demo_weighting, embedding_distance_matrix
from tests.factories import diverging_rollout, straight_demo


def _result(method, weighting, seed, task, adapted, base, epochs=20, low=1 / 8, acc=0.75, band="max"):
    cfg = ReviewConfig(weighting=weighting, adapt_epochs=epochs, low_frac=low)
    demo = straight_demo(100)
    failed = [diverging_rollout(demo, 30 + task, 140)]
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
        adapted_asr=adapted, base_asr=base, start_digest="x", band_reference=band,
        weights={"demo_a": w.weights.astype(np.float32), "demo_b": np.ones(80, np.float32)},
        segments={"demo_a": w.segments}, edm_example=embedding_distance_matrix(demo, failed[0]).astype(np.float32),
        edm_example_demo="demo_a",
        default_settings=default_settings({**dataclasses.asdict(cfg), "band_reference": band}, ReviewConfig()),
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
            results.append(_result("ER-RWLA-range", "rwla", seed, task, base, base, band="range"))
    for r in results:
        tag = f"{r.method}_{r.weighting}_e{r.adapt_epochs}_lo{r.low_frac:.3f}"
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
    # The range band is its own method (the paper's band stays ER-RWLA) with default epochs/fractions.
    assert t1.loc["ER-RWLA-range", "asr_mean"] == pytest.approx((37.5 + 50.0) / 2)
    pooled = pd.read_csv(out / "pooled.csv").set_index("method")
    # ER-RWLA: 3 + 2 + 4 + 2 of 16; its base ER: 2 + 1 + 2 + 2 of 16, every base success kept.
    assert pooled.loc["ER-RWLA", ["successes", "episodes"]].tolist() == [11, 16]
    assert pooled.loc["ER", ["successes", "episodes"]].tolist() == [7, 16]
    assert pooled.loc["ER-RWLA", "paired_diff"] == pytest.approx(25.0)
    assert pooled.loc["ER-RWLA", "paired_high"] - 25.0 == pytest.approx(100 * 1.96 * np.sqrt(4 - 16 / 16) / 16)
    # Over the 4 scenarios: differences 0.25, 0.25, 0.5, 0 -> mean 25, t(3) = 3.182, sd 0.2041.
    half = 100 * 3.182 * np.std([0.25, 0.25, 0.5, 0.0], ddof=1) / 2
    assert pooled.loc["ER-RWLA", "scenarios"] == 4 and pooled.loc["ER-RWLA", "scenario_diff"] == pytest.approx(25.0)
    assert pooled.loc["ER-RWLA", "scenario_low"] == pytest.approx(25.0 - half)
    assert pooled.loc["ER-RWLA-range", "paired_diff"] == pytest.approx(0.0)
    assert np.isnan(pooled.loc["ER", "paired_diff"])
    contrasts = pd.read_csv(out / "contrasts.csv").set_index(["method", "minus"])
    # RWLA - RULA on the same 4 scenarios: RULA solved one episode fewer in each (adapted - 0.25).
    rwla_rula = contrasts.loc[("ER-RWLA", "ER-RULA")]
    assert (rwla_rula["pairs"], rwla_rula["scenarios"]) == (16, 4)
    assert rwla_rula["paired_diff"] == pytest.approx(25.0) and rwla_rula["discordant_second"] == 0
    assert len(contrasts) == 3  # every two of the three default-setting arms of the one base policy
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
    assert "band of 'range'" in text and "band of 'max'" in text
    for md in ("table1_asr.md", "pooled.md", "contrasts.md", "diagnostics.md", "table2_epochs.md", "per_task.md",
               "retrieval_accuracy.md", "sensitivity.md"):
        assert (out / md).read_text().startswith("## ")


def test_diagnostics_table_averages_what_the_review_measured():
    results = []
    for seed, task, nll in ((1, 0, -20.0), (1, 1, -24.0), (21, 0, -22.0)):
        r = _result("ER-RWLA", "rwla", seed, task, 0.5, 0.5, acc=0.5 + 0.25 * task)
        r.n_failed_used, r.n_no_band = 4, task  # 4 pairs, 0 or 1 without a band
        r.theta_nll, r.adapt_nll_first_epoch, r.adapt_nll_last_epoch = nll, nll + 1, nll - 2
        r.heldout_nll_theta, r.heldout_nll_adapted = nll + 5, (None if seed == 21 else nll + 3)
        results.append(r)
    header, cells, records = diagnostics_table(result_rows([r.summary() for r in results]))
    (rec,) = records  # base rows are not review methods
    assert (rec["method"], rec["scenarios"], rec["pairs"], rec["pairs_with_band"]) == ("ER-RWLA", 3, 12, 11)
    assert rec["retrieval_accuracy"] == pytest.approx(100 * (0.5 + 0.75 + 0.5) / 3)
    assert rec["theta_nll"] == pytest.approx(-22.0) and rec["adapt_nll_last_epoch"] == pytest.approx(-24.0)
    assert rec["heldout_nll_theta"] == pytest.approx(-17.0)
    assert rec["heldout_nll_adapted"] == pytest.approx((-17.0 - 21.0) / 2)  # the scenario without one left out
    assert cells[0][4] == "11/12" and cells[0][5] == "-22.0 / -21.0 / -24.0" and len(header) == len(cells[0])


def test_scenario_interval_is_a_t_interval_over_scenarios():
    assert t_quantile_975(1) == 12.706 and t_quantile_975(14) == 2.145 and t_quantile_975(30) == 2.042
    assert 2.000 < t_quantile_975(45) < 2.042 and t_quantile_975(60) == pytest.approx(2.000)
    assert t_quantile_975(10**6) == pytest.approx(1.96, abs=1e-3)
    d = scenario_paired_interval([0.1, 0.3, 0.2])
    assert d["diff"] == pytest.approx(0.2) and d["high"] - 0.2 == pytest.approx(4.303 * 0.1 / np.sqrt(3))
    assert np.isnan(scenario_paired_interval([0.5])["low"]) and scenario_paired_interval([])["n"] == 0
    with pytest.raises(ValidationError):
        t_quantile_975(0)


def test_paired_difference_matches_hand_computation():
    adapted = [True, True, False, True, False, True]
    base = [False, True, True, False, False, True]
    d = paired_difference(adapted, base)
    # Discordant: 2 gained (0, 3), 1 lost (2); diff = 1/6; var = (3 - 1/6) / 36.
    assert (d["b"], d["c"], d["n"]) == (2, 1, 6)
    assert d["diff"] == pytest.approx(1 / 6)
    assert d["high"] - d["diff"] == pytest.approx(1.96 * np.sqrt(3 - 1 / 6) / 6)
    same = paired_difference(base, base)
    assert same["diff"] == 0 and same["low"] == same["high"] == 0  # no discordant pair: no spread
    with pytest.raises(ValidationError):
        paired_difference([True], [True, False])


def test_report_without_results_is_an_error(tmp_path):
    with pytest.raises(Exception, match="no review results"):
        write_report(tmp_path)


def _write_default_and_longer_results(run) -> None:
    """ER-RWLA at the review's default 20 epochs (ASR 75) and at 25 epochs (ASR 25), two tasks."""
    for task in (0, 1):
        for epochs, asr in ((20, 0.75), (25, 0.25)):
            r = _result("ER-RWLA", "rwla", 1, task, asr, 0.5, epochs=epochs)
            r.write(run / "review" / f"e{epochs}" / "seed1")


def test_report_selects_by_the_label_stored_with_each_result(tmp_path):
    run = tmp_path / "run"
    _write_default_and_longer_results(run)
    table1 = {}
    for name, defaults in {"today": ReviewConfig(), "changed": ReviewConfig(adapt_epochs=25, low_frac=0.2)}.items():
        out = write_report(run, defaults).parent
        table1[name] = pd.read_csv(out / "table1_asr.csv").set_index("method")
    # A changed default relabels nothing: the default variant is still the one its review ran at.
    assert table1["today"].loc["ER-RWLA", "asr_mean"] == pytest.approx(75.0)
    pd.testing.assert_frame_equal(table1["changed"], table1["today"])


def test_report_gives_legacy_result_files_the_labels_they_always_had(tmp_path):
    labelled, legacy = tmp_path / "labelled", tmp_path / "legacy"
    _write_default_and_longer_results(labelled)
    for js in sorted((labelled / "review").rglob("*.json")):
        data = json.loads(js.read_text())
        del data["default_settings"]  # as written before results carried a label
        target = legacy / js.relative_to(labelled)
        target.parent.mkdir(parents=True, exist_ok=True)
        target.write_text(json.dumps(data))
        (target.with_suffix(".npz")).write_bytes(js.with_suffix(".npz").read_bytes())
    out = {name: write_report(root).parent for name, root in (("labelled", labelled), ("legacy", legacy))}
    for csv in ("table1_asr", "table2_epochs", "pooled", "per_task", "retrieval_accuracy", "sensitivity"):
        pd.testing.assert_frame_equal(pd.read_csv(out["legacy"] / f"{csv}.csv"), pd.read_csv(out["labelled"] / f"{csv}.csv"))
    # Without a stored label the report's defaults decide, exactly as they did before labels.
    longer = write_report(legacy, ReviewConfig(adapt_epochs=25)).parent
    assert pd.read_csv(longer / "table1_asr.csv").set_index("method").loc["ER-RWLA", "asr_mean"] == pytest.approx(25.0)


def test_report_refuses_result_summaries_without_a_label():
    summary = _result("ER-RWLA", "rwla", 1, 0, 0.5, 0.5).summary()
    del summary["default_settings"]
    with pytest.raises(ValidationError, match="load_review_results"):
        result_rows([summary])


def test_band_statistics_counts_same_task_pairs():
    demo = straight_demo(100)
    follows = diverging_rollout(demo, 99, 100)  # the same path: EDC ~0 everywhere -> no band
    diverges = diverging_rollout(demo, 40, 100)
    shifted = demo + np.eye(demo.shape[1])[5] * 300.0  # a different scene: a floor far above max/3
    embs = {"a": demo, "b": diverges, "c": shifted, "d": follows}
    labels = {"a": "t0", "b": "t0", "c": "t0", "d": "t1"}
    stats = band_statistics(embs, labels, ReviewConfig())
    assert stats["pairs"] == 6
    assert stats["band_range"] >= stats["band_max"] >= 1
    assert stats["band_max"] < stats["pairs"]


def test_wilson_interval_matches_hand_computation():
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


# ---- the lifelong phase's report --------------------------------------------------------------


def test_lifelong_metrics_match_a_hand_computation():
    nan = np.nan
    c = np.array([[0.8, nan, nan],
                  [0.4, 0.9, nan],
                  [0.2, 0.6, 1.0]])  # fmt: skip
    m = lifelong_metrics(c)
    assert m["fwt"] == pytest.approx((0.8 + 0.9 + 1.0) / 3)
    # NBT_0 = mean(0.8-0.4, 0.8-0.2) = 0.5; NBT_1 = 0.9-0.6 = 0.3
    assert m["nbt"] == pytest.approx((0.5 + 0.3) / 2)
    # AUC_0 = (0.8+0.4+0.2)/3, AUC_1 = (0.9+0.6)/2, AUC_2 = 1.0
    assert m["auc"] == pytest.approx(((0.8 + 0.4 + 0.2) / 3 + 0.75 + 1.0) / 3)
    joint = lifelong_metrics(np.array([[0.5, 0.7, 0.9]]))
    assert joint["fwt"] == joint["auc"] == pytest.approx(0.7) and np.isnan(joint["nbt"])
    with pytest.raises(ValidationError, match="diagonal"):
        lifelong_metrics(np.array([[nan, nan], [0.5, 0.5]]))
    with pytest.raises(ValidationError, match="K x K"):
        lifelong_metrics(np.zeros((2, 3)))


def test_lifelong_report_has_the_matrix_metrics_and_reference_rows(tmp_path):
    run = tmp_path / "er"
    run.mkdir()
    (run / "success_matrix.json").write_text(json.dumps(
        {"stage_tasks": [0, 1], "rows": [[0.5, None], [0.25, 1.0]], "eval_log": []}))
    multitask = tmp_path / "mt.json"
    multitask.write_text(json.dumps({"stage_tasks": [0, 1], "rows": [[0.75, 0.5]], "eval_log": []}))
    records = tmp_path / "expert.jsonl"
    lines = [{"suite": "libero_object", "task": t, "task_name": "x", "init_state": i, "success": not (t == 1 and i == 31),
              "length": 100} for t in (0, 1) for i in (5, 30, 31)]  # fmt: skip
    noisy = [{**r, "success": False, "dart_noise_std": 0.1} for r in lines]  # the same episodes under DART noise
    records.write_text("\n".join(json.dumps(r) for r in lines + noisy) + "\n")
    expert = expert_task_success(records, "libero_object", init_states=[30, 31], dart_noise_std=0.0)
    assert expert == {0: 1.0, 1: 0.5}  # init 5 is not a deployment state, noisy episodes are another setting
    assert expert_task_success(records, "libero_object", init_states=[30, 31], dart_noise_std=0.1) == {0: 0.0, 1: 0.0}
    with pytest.raises(ValidationError, match="DART noise 0.05"):
        expert_task_success(records, "libero_object", dart_noise_std=0.05)
    with pytest.raises(ValidationError, match="expert_success.py --suite libero_object --inits 30,31 --dart-noise 0 "):
        expert_task_success(tmp_path / "missing.jsonl", "libero_object", init_states=[31, 30], dart_noise_std=0.0)
    refs = {"multitask": final_task_success(multitask), "scripted expert": expert}
    path = write_lifelong_report(run, refs, n_episodes=4)
    text = path.read_text()
    assert "| stage 0 | 50 (15-85) | - | 50.0 |" in text  # 2/4 with its Wilson interval
    assert "| stage 1 | 25 (5-70) | 100 (51-100) | 62.5 |" in text
    assert "| multitask | 75 | 50 | 62.5 |" in text and "| scripted expert | 100 | 50 | 75.0 |" in text
    # FWT (50+100)/2, NBT 50-25, AUC ((50+25)/2 + 100)/2
    assert "FWT 75.0, NBT 25.0" in text and "AUC 68.8" in text
    csv = pd.read_csv(path.parent / "lifelong.csv")
    assert list(csv["row"]) == ["stage 0", "stage 1", "multitask", "scripted expert"]


def test_lifelong_report_refuses_a_run_without_evaluation(tmp_path):
    with pytest.raises(ValidationError, match="no success matrix"):
        write_lifelong_report(tmp_path)
    (tmp_path / "success_matrix.json").write_text(json.dumps({"stage_tasks": [0], "rows": [], "eval_log": []}))
    with pytest.raises(ValidationError, match="--evaluate"):
        write_lifelong_report(tmp_path)
