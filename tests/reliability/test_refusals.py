"""Drill (part 2 of bad input): unknown names, checkpoints of another architecture and an empty
memory at review time are refused with a clear error before any work, and nothing is written."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest

from drills import SUITE, DIM, report, synthetic_store, tiny_config
from pipeline.lifelong.checkpoint import load_policy, save_checkpoint
from pipeline.core.errors import (CheckpointError, LifelongError, StoreError, UnknownNameError, UnknownSuiteError,
                             UnknownTaskError)
from store.memory import MemoryStore

def files_under(path: Path) -> list[str]:
    return sorted(str(p.relative_to(path)) for p in path.rglob("*") if p.is_file()) if path.exists() else []


def store_state(store: MemoryStore) -> tuple:
    return (len(store), store.tables.frames().count_rows(), store.tables.demos().version,
            store.tables.frames().version)


def refusal_drill(tmp_path: Path, monkeypatch) -> dict:
    from models.policy import BCTransformerPolicy
    from pipeline.lifelong.algos import ALGORITHMS
    from pipeline.demos.generate import generate_demos
    from pipeline.lifelong.loop import run_lifelong
    from pipeline.protocols import get_protocol
    from pipeline.review.results import make_scenario
    from pipeline.review.run import review_scenario, review_variants
    from pipeline.sim.suites import get_task
    from models.encoders import get_image_encoder

    start = time.perf_counter()
    tried = refused = 0
    kinds: dict[str, int] = {}
    store = synthetic_store(tmp_path / "memory")

    def expect(kind: str, error: type[Exception], match: str, fn, *, watch: list[Path] = (), state=None):
        nonlocal tried, refused
        tried += 1
        kinds[kind] = kinds.get(kind, 0) + 1
        files_before = [files_under(p) for p in watch]
        state_before = state() if state else None
        with pytest.raises(error) as info:
            fn()
        assert isinstance(info.value, LifelongError), f"{kind}: {type(info.value).__name__}: {info.value}"
        assert match in str(info.value), f"{kind}: {str(info.value)!r} does not name {match!r}"
        assert [files_under(p) for p in watch] == files_before, f"{kind}: files were written"
        assert (state() if state else None) == state_before, f"{kind}: the store changed"
        refused += 1

    st = lambda: store_state(store)  # noqa: E731
    # Unknown suite / task / algorithm / protocol / encoder names.
    out = tmp_path / "demos"
    out.mkdir()
    cfg = tiny_config(tmp_path / "run")
    cfg.demos.out_dir = str(out)
    expect("unknown suite", UnknownSuiteError, "libero_nope", lambda: get_task("libero_nope", 0))
    expect("unknown suite", UnknownSuiteError, "libero_nope", lambda: generate_demos("libero_nope", [0], cfg,
                                                                                    progress=False), watch=[out])
    expect("unknown task", UnknownTaskError, "no_such_task", lambda: get_task(SUITE, "no_such_task"))
    expect("unknown task", UnknownTaskError, "99", lambda: get_task(SUITE, 99))
    expect("unknown task", UnknownTaskError, "no_such_task",
           lambda: generate_demos(SUITE, ["no_such_task"], cfg, progress=False), watch=[out])
    expect("unknown task", UnknownTaskError, "no_such_task", lambda: make_scenario(SUITE, "no_such_task", cfg))
    expect("unknown algorithm", UnknownNameError, "nope", lambda: ALGORITHMS.get("nope"))
    bad_algo = tiny_config(tmp_path / "run-nope", algorithm="nope")
    expect("unknown algorithm", UnknownNameError, "nope", lambda: run_lifelong(bad_algo, store, progress=False),
           watch=[tmp_path / "run-nope"], state=st)
    expect("unknown protocol", UnknownNameError, "nope", lambda: get_protocol("nope", SUITE, root=tmp_path))
    expect("unknown encoder", UnknownNameError, "nope-net", lambda: get_image_encoder("nope-net"))

    # Checkpoints of another architecture.
    run = run_lifelong(tiny_config(tmp_path / "run"), store, progress=False)
    watch = [tmp_path / "run"]
    other = tiny_config(tmp_path / "run")
    other.policy.n_layers = 2
    other_arch = BCTransformerPolicy(other.policy, DIM, DIM).architecture()
    expect("checkpoint of another architecture", CheckpointError, "n_layers",
           lambda: load_policy(run.final_checkpoint, expected_architecture=other_arch), watch=watch)
    wide = BCTransformerPolicy(run_cfg_policy := tiny_config(tmp_path).policy, 32, 32).architecture()  # noqa: F841
    expect("checkpoint of another architecture", CheckpointError, "agentview_dim",
           lambda: load_policy(run.final_checkpoint, expected_architecture=wide), watch=watch)
    expect("checkpoint of another architecture", CheckpointError, "different config",
           lambda: run_lifelong(other, store, progress=False), watch=watch, state=st)
    alien = tmp_path / "alien"
    alien.mkdir()
    save_checkpoint(alien / "stage_00.pt", BCTransformerPolicy(other.policy, DIM, DIM), config={}, algorithm="er")
    import torch

    torch.save({"weights": torch.zeros(3)}, alien / "not_ours.pt")
    (alien / "truncated.pt").write_bytes(run.final_checkpoint.read_bytes()[:1000])
    for name, match in (("not_ours.pt", "not a"), ("truncated.pt", "unreadable")):
        expect("foreign or corrupt checkpoint", CheckpointError, match,
               lambda name=name: load_policy(alien / name), watch=[alien])

    # No memory M, an empty one, or one the store does not hold at review time: refused before
    # any rollout is spent.
    rollouts: list = []

    def no_rollouts(*args, **kwargs):
        rollouts.append(args)
        raise AssertionError("review started rollouts although the memory M is empty")

    monkeypatch.setattr("pipeline.review.run.run_episodes", no_rollouts)
    review_cfg = tiny_config(tmp_path / "run")
    scenario = make_scenario(SUITE, 0, review_cfg)
    bare = tmp_path / "bare"  # a checkpoint without its run's resume.pt: no run, so no M
    bare.mkdir()
    (bare / "stage_01.pt").write_bytes(run.final_checkpoint.read_bytes())
    expect("no memory at review", StoreError, "pass memory_ids=",
           lambda: review_scenario(str(bare / "stage_01.pt"), store, scenario, review_cfg, progress=False),
           watch=watch, state=st)
    expect("empty memory at review", StoreError, "empty",
           lambda: review_variants(str(bare / "stage_01.pt"), store, scenario, review_cfg, memory_ids=[],
                                   progress=False), watch=watch, state=st)
    empty = MemoryStore.open(tmp_path / "empty-store")
    expect("empty memory at review", StoreError, "empty",
           lambda: review_variants(str(bare / "stage_01.pt"), empty, scenario, review_cfg, memory_ids=run.memory_ids,
                                   progress=False), watch=watch)
    assert not rollouts
    figures = report("refusals", tried=tried, refused=refused, kinds=len(kinds), seconds=time.perf_counter() - start)
    for kind, n in kinds.items():
        print(f"  {kind}: tried={n} refused={n}")
    return figures


def test_unknown_names_foreign_checkpoints_and_empty_memory_are_refused(tmp_path, monkeypatch):
    refusal_drill(tmp_path, monkeypatch)
