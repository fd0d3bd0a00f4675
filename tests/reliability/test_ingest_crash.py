"""Drill: kill -9 a real ingest (EfficientNet-Lite0 + MiniLM into LanceDB) at random points, again
and again, then let it finish: the store must hold exactly the input's demos, each once, with
embeddings bit-identical to an uninterrupted ingest of the same files."""

from __future__ import annotations

import time

import numpy as np
import pytest

from drills import demo_counts, report, snapshot, snapshot_differences, write_demo_files
from pipeline.demos.hdf5 import read_demo_file
from pipeline.lifelong.ingest import demo_content_hash
from store.memory import MemoryStore
from store.types import demo_id_from_hash


def ingest_crash_drill(tmp_path, worker, *, kills: int, n_files: int, demos_per_file: int, seed: int,
                       write_batch: int = 2) -> dict:
    files = write_demo_files(tmp_path / "demos", n_files, demos_per_file, seed=seed)
    wanted = {demo_id_from_hash(demo_content_hash(d)) for f in files for d in read_demo_file(f)}
    assert len(wanted) == n_files * demos_per_file

    exit_, full_seconds = worker.run(tmp_path / "reference", files, write_batch=write_batch)
    assert exit_.exit == 0, exit_
    reference = snapshot(MemoryStore.open(tmp_path / "reference", create=False))

    rng = np.random.default_rng(seed)
    uri = tmp_path / "killed"
    n_kills = mid_write = finished_early = 0
    start = time.perf_counter()
    while n_kills < kills:
        pid = worker.spawn(uri, files, write_batch=write_batch)
        # Kill points spread over one uninterrupted ingest's duration, a fraction of it per try so
        # that the kills land at every phase (open, encode, frame append, commit, compaction).
        time.sleep(rng.uniform(0, 2.5 * full_seconds / kills))
        worker.kill(pid)
        exit_ = worker.reap(pid, uri)
        if exit_.signal == 9:
            n_kills += 1
            store = MemoryStore.open(uri) if uri.exists() else None
            committed = len(store.demo_ids()) if store is not None and store.tables.exist() else 0
            mid_write += committed < len(wanted)
        else:
            assert exit_.exit == 0, f"ingest child failed after {n_kills} kills: {exit_.error or exit_}"
            finished_early += 1
    exit_, _ = worker.run(uri, files, write_batch=write_batch)  # the re-run after the last kill
    assert exit_.exit == 0, exit_
    seconds = time.perf_counter() - start

    store = MemoryStore.open(uri, create=False)
    rows, distinct, frame_rows_before_clean = demo_counts(store)
    have = set(store.demo_ids())
    lost, extra = sorted(wanted - have), sorted(have - wanted)
    differences = snapshot_differences(reference, snapshot(store))
    orphans = store.clean_orphans(grace_s=0)  # frames of killed, never committed writes
    after_clean = snapshot_differences(reference, snapshot(store))
    figures = report("ingest-crash", kills=n_kills, kills_mid_write=mid_write, survived=n_kills if not (
        lost or extra or differences) else 0, demos=len(wanted), rows_lost=len(lost), extra_rows=len(extra),
        duplicates=rows - distinct, embedding_mismatches=len(differences), orphan_frame_rows=orphans,
        finished_before_kill=finished_early, reference_ingest_s=full_seconds, seconds=seconds)
    assert not lost and not extra and rows == distinct == len(wanted), figures
    assert not differences and not after_clean, differences or after_clean
    assert demo_counts(store)[2] == sum(store.demos_frame(["length"])["length"])  # no orphan left
    assert frame_rows_before_clean - orphans == demo_counts(store)[2]
    assert mid_write >= 1  # at least one kill interrupted real work
    return figures


def test_ingest_survives_kills(tmp_path, ingest_worker):
    ingest_crash_drill(tmp_path, ingest_worker, kills=5, n_files=1, demos_per_file=4, seed=1)


@pytest.mark.slow
def test_ingest_survives_kills_full(tmp_path, ingest_worker):
    ingest_crash_drill(tmp_path, ingest_worker, kills=20, n_files=3, demos_per_file=12, seed=2)
