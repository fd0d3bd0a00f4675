"""Drills: two ingest processes over overlapping inputs at once; readers (load_frames, retrieval,
SQL) running while an ingest appends must never see a half-written demo."""

from __future__ import annotations

import time

import numpy as np
import pytest

from drills import demo_counts, report, snapshot, snapshot_differences, write_demo_files
from pipeline.demos.hdf5 import read_demo_file
from pipeline.core.errors import StoreError
from pipeline.lifelong.ingest import demo_content_hash
from store.memory import MemoryStore
from store.types import demo_id_from_hash


def concurrent_ingest_drill(tmp_path, worker, *, rounds: int, demos_per_file: int, seed: int) -> dict:
    files = write_demo_files(tmp_path / "demos", 3, demos_per_file, seed=seed)
    wanted = {demo_id_from_hash(demo_content_hash(d)) for f in files for d in read_demo_file(f)}
    exit_, _ = worker.run(tmp_path / "reference", files)
    assert exit_.exit == 0
    reference = snapshot(MemoryStore.open(tmp_path / "reference", create=False))
    # Both writers start on the shared file (the likeliest race), then go separate ways.
    inputs = ([files[1], files[0]], [files[1], files[2]])
    totals = {"lost": 0, "duplicates": 0, "mismatches": 0, "overlap_demos": 0, "added_by_both": 0}
    start = time.perf_counter()
    for r in range(rounds):
        uri = tmp_path / f"round{r}"
        pids = [worker.spawn(uri, list(paths), write_batch=2 + r % 3) for paths in inputs]
        exits = [worker.reap(pid, uri) for pid in pids]
        assert all(e.exit == 0 for e in exits), [e.error or e for e in exits]
        store = MemoryStore.open(uri, create=False)
        rows, distinct, _ = demo_counts(store)
        totals["lost"] += len(wanted - set(store.demo_ids()))
        totals["duplicates"] += rows - distinct
        try:
            totals["mismatches"] += len(snapshot_differences(reference, snapshot(store)))
        except StoreError as exc:  # e.g. a duplicated demo row: its frames counted twice
            totals["mismatches"] += 1
            print(f"  round {r}: {exc}")
        added = [set(__import__("json").loads(p.read_text())["added_ids"])
                 for p in sorted(tmp_path.glob(f"round{r}.pid*.json"))]
        totals["overlap_demos"] += demos_per_file
        totals["added_by_both"] += len(added[0] & added[1]) if len(added) == 2 else 0
    figures = report("concurrent-ingest", rounds=rounds, writers=2, demos=len(wanted), rows_lost=totals["lost"],
                     duplicates=totals["duplicates"], embedding_mismatches=totals["mismatches"],
                     overlapping_demos=totals["overlap_demos"], claimed_by_both=totals["added_by_both"],
                     seconds=time.perf_counter() - start)
    assert totals["lost"] == totals["duplicates"] == totals["mismatches"] == 0, figures
    assert totals["added_by_both"] == 0, figures  # each demo is reported added by exactly one writer
    return figures


def test_concurrent_ingests(tmp_path, ingest_worker):
    concurrent_ingest_drill(tmp_path, ingest_worker, rounds=2, demos_per_file=2, seed=3)


@pytest.mark.slow
def test_concurrent_ingests_full(tmp_path, ingest_worker):
    concurrent_ingest_drill(tmp_path, ingest_worker, rounds=6, demos_per_file=6, seed=4)


CONSISTENCY_SQL = (
    "SELECT d.demo_id, d.length, count(f.frame_index) AS n, max(f.frame_index) AS last "
    "FROM demos d LEFT JOIN frames f ON f.demo_id = d.demo_id GROUP BY d.demo_id, d.length"
)
ORPHAN_SQL = "SELECT count(*) AS n FROM frames WHERE demo_id NOT IN (SELECT demo_id FROM demos)"


def readers_drill(tmp_path, worker, *, demos_per_file: int, n_files: int, seed: int) -> dict:
    files = write_demo_files(tmp_path / "demos", n_files + 1, demos_per_file, seed=seed)
    uri = tmp_path / "memory"
    exit_, _ = worker.run(uri, files[:1])  # a first stage, so that M is not empty
    assert exit_.exit == 0
    store = MemoryStore.open(uri, create=False)
    memory = store.choose_memory(store.demo_ids(), n_per_stage=4, seed=0)  # a run's M
    query = store.load_frames(store.demo_ids()[:1])
    scene, lang = query.agentview[0], next(iter(query.language.values()))

    counts = {"reads": 0, "load_frames": 0, "retrievals": 0, "sql": 0, "inconsistent": 0, "max_demos_seen": 0}
    problems: list[str] = []
    start = time.perf_counter()
    pid = worker.spawn(uri, files[1:], stage=1, write_batch=2)
    done = False
    while not done:
        done = not _alive(pid)  # one more full read after the writer exits
        try:
            ids = store.demo_ids()
            lengths = dict(zip(*store.demos_frame(["demo_id", "length"]).values.T)) if ids else {}
            frames = store.load_frames(ids)
            counts["load_frames"] += 1
            for demo_id, rows in frames.demo_slices().items():
                if demo_id in lengths and rows.stop - rows.start != lengths[demo_id]:
                    problems.append(f"{demo_id}: {rows.stop - rows.start} frames, length {lengths[demo_id]}")
            if set(frames.demo_slices()) != set(ids):
                problems.append("load_frames returned other demos than asked")
            hits = store.retrieve(scene, lang, k=3, among=memory)
            counts["retrievals"] += 1
            if not {h.demo_id for h in hits} <= set(memory):
                problems.append("retrieval returned a demo outside M")
            table = store.sql(CONSISTENCY_SQL)
            bad = table[(table["n"] != table["length"]) | (table["last"] != table["length"] - 1)]
            if len(bad):
                problems.append(f"SQL sees {len(bad)} demo(s) with missing frames: {bad.values[:2].tolist()}")
            orphan_rows = int(store.sql(ORPHAN_SQL)["n"][0])
            if orphan_rows:
                problems.append(f"SQL sees {orphan_rows} frame(s) of no committed demo")
            counts["sql"] += 1
            counts["max_demos_seen"] = max(counts["max_demos_seen"], len(ids))
        except StoreError as exc:  # load_frames refuses a demo whose frames are not all there
            problems.append(f"StoreError: {exc}")
        counts["reads"] += 1
    exit_ = worker.reap(pid, uri)
    assert exit_.exit == 0, exit_.error or exit_
    counts["inconsistent"] = len(problems)
    figures = report("readers-during-writes", **counts, demos_final=len(store.demo_ids()),
                     seconds=time.perf_counter() - start)
    assert not problems, problems[:5]
    assert counts["max_demos_seen"] == demos_per_file * (n_files + 1)
    return figures


def _alive(pid: int) -> bool:
    import os

    try:
        waited, _ = os.waitpid(pid, os.WNOHANG)  # not our child: raises; fall back to kill(0)
    except ChildProcessError:
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return False
        try:  # a zombie (exited, not yet reaped by the worker) counts as finished
            with open(f"/proc/{pid}/stat") as fh:
                return fh.read().split(")")[-1].split()[0] != "Z"
        except FileNotFoundError:
            return False
    return waited == 0


def test_readers_during_writes(tmp_path, ingest_worker):
    readers_drill(tmp_path, ingest_worker, demos_per_file=2, n_files=2, seed=5)


@pytest.mark.slow
def test_readers_during_writes_full(tmp_path, ingest_worker):
    readers_drill(tmp_path, ingest_worker, demos_per_file=8, n_files=4, seed=6)
