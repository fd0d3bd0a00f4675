"""Drill: kill -9 a lifelong run (a forked child training a tiny policy on a synthetic-embedding
LanceDB store) at random points of stage 2, resume it, again: the final weights, loss curve and
memory M are bit-identical to an uninterrupted run with the same config and seed."""

from __future__ import annotations

import time

import numpy as np
import pytest
import torch

from drills import report, synthetic_store, tiny_config
from pipeline.lifelong.checkpoint import load_checkpoint
from pipeline.lifelong.loop import run_lifelong
from store.memory import MemoryStore

N_EPOCHS = 40


def weights_differences(a: dict, b: dict) -> list[str]:
    if a.keys() != b.keys():
        return ["parameter names differ"]
    return [k for k in a if not torch.equal(a[k], b[k])]


def training_crash_drill(tmp_path, worker, *, kills: int, seed: int, algorithm: str = "er") -> dict:
    reference_store = synthetic_store(tmp_path / "db-reference", n_stages=2, per_stage=4, seed=seed)
    t0 = time.perf_counter()
    full = run_lifelong(tiny_config(tmp_path / "full", algorithm, n_epochs=N_EPOCHS), reference_store, progress=False)
    full_seconds = time.perf_counter() - t0
    store_uri = tmp_path / "db-killed"
    synthetic_store(store_uri, n_stages=2, per_stage=4, seed=seed)
    cfg = tiny_config(tmp_path / "killed", algorithm, n_epochs=N_EPOCHS)
    ckpts = tmp_path / "killed" / "checkpoints"
    rng = np.random.default_rng(seed)
    n_kills = late = 0
    start = time.perf_counter()
    while n_kills < kills:
        pid = worker.spawn_train(store_uri, cfg)
        deadline = time.time() + 300
        while not (ckpts / "stage_00.pt").exists() and time.time() < deadline:  # stage 1 done
            time.sleep(0.005)
        # A random point of stage 2 (one stage of the uninterrupted run lasts ~half its time).
        time.sleep(rng.uniform(0, 0.5 * full_seconds))
        worker.kill(pid)
        exit_ = worker.reap(pid, store_uri)
        if (ckpts / "stage_01.pt").exists():  # the kill came after stage 2 finished: start over
            late += 1
            assert exit_.signal == 9 or exit_.exit == 0, exit_.error or exit_
            import shutil

            shutil.rmtree(tmp_path / "killed")
            continue
        assert exit_.signal == 9, exit_.error or exit_
        n_kills += 1
        state = load_checkpoint(ckpts / "resume.pt")  # the resume state on disk is always whole
        assert state["lifelong"]["next_stage"] == 1
    resumed = run_lifelong(cfg, MemoryStore.open(store_uri, create=False), progress=False)
    seconds = time.perf_counter() - start
    diffs = weights_differences(load_checkpoint(full.final_checkpoint)["policy_state"],
                                load_checkpoint(resumed.final_checkpoint)["policy_state"])
    figures = report("training-crash", algorithm=algorithm, kills=n_kills, kills_after_stage=late,
                     resumed_from_stage=resumed.resumed_from_stage, weights_differing=len(diffs),
                     loss_curve_equal=int(resumed.loss_curve == full.loss_curve),
                     memory_equal=int(resumed.memory_ids == full.memory_ids),
                     survived=n_kills if not diffs and resumed.loss_curve == full.loss_curve else 0,
                     uninterrupted_s=full_seconds, seconds=seconds)
    assert resumed.resumed_from_stage == 1
    assert not diffs, diffs[:5]
    assert resumed.loss_curve == full.loss_curve and resumed.memory_ids == full.memory_ids
    return figures


def test_training_survives_a_kill_in_stage_2(tmp_path, ingest_worker):
    training_crash_drill(tmp_path, ingest_worker, kills=2, seed=11)


@pytest.mark.slow
@pytest.mark.parametrize("algorithm", ["er", "ewc", "packnet", "agem"])
def test_training_survives_kills_full(tmp_path, ingest_worker, algorithm):
    training_crash_drill(tmp_path, ingest_worker, kills=5, seed=12, algorithm=algorithm)
