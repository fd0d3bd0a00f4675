"""Drill: the same config and seed give identical tables and metrics (CPU).  The same demo files
are ingested twice (two separate ingest processes, real encoders, one stage per file) and a tiny
lifelong run is trained on each store: store contents, weights, loss curves, memory M and the
arrival streams must be bit-identical."""

from __future__ import annotations

import time

import pytest
import torch

from drills import report, snapshot, snapshot_differences, tiny_config, write_demo_files
from pipeline.lifelong.checkpoint import load_checkpoint
from pipeline.lifelong.ingest import arrival_stream
from pipeline.lifelong.loop import run_lifelong
from store.memory import MemoryStore


def determinism_drill(tmp_path, worker, *, demos_per_file: int, seed: int, algorithm: str = "er") -> dict:
    start = time.perf_counter()
    files = write_demo_files(tmp_path / "demos", 2, demos_per_file, seed=seed)
    exits = [worker.run(tmp_path / name, [f], stage=s)[0] for name in ("a", "b") for s, f in enumerate(files)]
    assert all(e.exit == 0 for e in exits), [e.error for e in exits]
    store_a, store_b = (MemoryStore.open(tmp_path / name, create=False) for name in ("a", "b"))
    table_diffs = snapshot_differences(snapshot(store_a), snapshot(store_b))
    streams_equal = all(arrival_stream(store_a, s, seed) == arrival_stream(store_b, s, seed) for s in (0, 1))

    runs = [run_lifelong(tiny_config(tmp_path / f"run-{name}", algorithm, n_epochs=3), store, progress=False)
            for name, store in (("a", store_a), ("b", store_b))]
    weights = [load_checkpoint(r.final_checkpoint)["policy_state"] for r in runs]
    weight_diffs = [k for k in weights[0] if not torch.equal(weights[0][k], weights[1][k])]
    stage_ckpt_diffs = sum(
        not torch.equal(load_checkpoint(a)["policy_state"][k], load_checkpoint(b)["policy_state"][k])
        for a, b in zip(runs[0].checkpoints, runs[1].checkpoints) for k in weights[0])
    figures = report("determinism", algorithm=algorithm, demos=len(store_a), table_differences=len(table_diffs),
                     arrival_streams_equal=int(streams_equal), weights_differing=len(weight_diffs),
                     stage_checkpoint_differences=stage_ckpt_diffs,
                     loss_curves_equal=int(runs[0].loss_curve == runs[1].loss_curve),
                     memory_equal=int(runs[0].memory_ids == runs[1].memory_ids),
                     seconds=time.perf_counter() - start)
    assert not table_diffs and streams_equal, table_diffs
    assert not weight_diffs and stage_ckpt_diffs == 0, weight_diffs[:5]
    assert runs[0].loss_curve == runs[1].loss_curve and runs[0].memory_ids == runs[1].memory_ids
    assert figures["memory_equal"] == 1
    return figures


def test_same_config_and_seed_give_identical_tables_and_metrics(tmp_path, ingest_worker):
    determinism_drill(tmp_path, ingest_worker, demos_per_file=2, seed=21)


@pytest.mark.slow
@pytest.mark.parametrize("algorithm", ["er", "packnet"])
def test_determinism_full(tmp_path, ingest_worker, algorithm):
    determinism_drill(tmp_path, ingest_worker, demos_per_file=6, seed=22, algorithm=algorithm)
