"""End to end on the real thing: scripted demos of two libero_object tasks -> real encoders -> LanceDB
-> a two-stage ER run -> evaluation with real closed-loop rollouts in the simulator.

Slow (a few minutes on 2 cores): demos are recorded and rendered, embeddings come from the frozen
EfficientNet-Lite0 and MiniLM, and the evaluator rolls the policy out in LIBERO.
"""

from __future__ import annotations

import numpy as np
import pytest

pytestmark = [pytest.mark.slow, pytest.mark.sim, pytest.mark.ci]


def test_two_stage_lifelong_run_on_real_embeddings_with_real_rollouts(tmp_path):
    from pipeline.demos.generate import generate_demos
    from pipeline.lifelong.ingest import ingest_from_config
    from pipeline.lifelong.loop import run_lifelong
    from pipeline.protocols import get_protocol
    from pipeline.lifelong.rollout import make_evaluator
    from store.memory import MemoryStore

    cfg = get_protocol("smoke", "libero_object", root=tmp_path)
    cfg.tasks = [0, 1]
    cfg.demos.n_demos_per_task = 2
    cfg.train.algorithm = "er"
    cfg.train.n_epochs = 2
    cfg.train.eval_every = 2
    cfg.run_dir = str(tmp_path / "run")

    report = generate_demos(cfg.suite, cfg.tasks, cfg, progress=False)
    assert all(t.complete for t in report.tasks), [(t.task_name, t.failure_reasons) for t in report.tasks]
    store = MemoryStore.from_config(cfg.store)
    for stage, task_report in enumerate(report.tasks):
        ingest_from_config([task_report.path], cfg, stage=stage, progress=False, store=store)
    assert store.stages() == [0, 1]

    cfg.env.step_caps["libero_object"] = 25  # the evaluation rollouts only have to run, not succeed

    evaluator = make_evaluator(cfg, n_workers=1, n_episodes=1, image_encoder_id=store.image_encoder_id)
    try:
        result = run_lifelong(cfg, store, evaluator=evaluator, progress=False)
    finally:
        evaluator.close()

    assert result.success_matrix.shape == (2, 2)
    assert np.isnan(result.success_matrix[0, 1])
    assert set(np.unique(result.success_matrix[~np.isnan(result.success_matrix)])) <= {0.0, 1.0}
    assert [e["success"] for e in result.eval_log][-1].keys() == {0, 1}
    assert len(result.memory_ids) == 2 * cfg.store.n_memory_per_stage
    assert set(result.memory_ids) <= set(store.demo_ids())
    assert all(np.isfinite(e["loss"]) for e in result.loss_curve)
    assert result.final_checkpoint.exists()
