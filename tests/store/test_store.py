"""The LanceDB memory: schema, atomic idempotent writes, validation, reads, a stage's memory draw.

Every test runs against a real LanceDB database in a temporary directory, with random vectors
(``tests.factories.make_encoded_demo``).
"""

from __future__ import annotations

import dataclasses
import subprocess
import sys

import numpy as np
import pyarrow as pa
import pytest

from pipeline.core.config import StoreConfig
from pipeline.core.errors import EncoderMismatchError, StoreError, ValidationError
from store.arrow import assert_complete
from store.memory import MemoryStore
from store.schema import DEMOS_TABLE, FRAMES_TABLE, LEGACY_MEMORY_COLUMN, LOW_DIM_WIDTHS, demos_model, frames_model
from tests.factories import DL, DV, DW, REPO, make_encoded_demo


@pytest.fixture
def store(tmp_path) -> MemoryStore:
    return MemoryStore.open(tmp_path / "memory")


def _count_frame_rows(store: MemoryStore) -> int:
    return store.tables.frames().count_rows() if store.tables.exist() else 0


# ---------------------------------------------------------------------------------------------
# Writing and reading
# ---------------------------------------------------------------------------------------------


def test_round_trip_frames_sorted_and_exact(store):
    demos = [make_encoded_demo(i, T=3 + i) for i in range(6)]
    for demo in reversed(demos):
        assert store.add_demo(demo) is True
    wanted = [demos[4].demo_id, demos[1].demo_id, demos[2].demo_id]
    frames = store.load_frames(wanted)
    by_id = {d.demo_id: d for d in demos}
    order = sorted(wanted)
    assert list(dict.fromkeys(frames.demo_id)) == order
    assert len(frames) == sum(by_id[d].length for d in wanted)
    for demo_id, sl in frames.demo_slices().items():
        demo = by_id[demo_id]
        np.testing.assert_array_equal(frames.frame_index[sl], np.arange(demo.length))
        np.testing.assert_array_equal(frames.demo_length[sl], demo.length)
        np.testing.assert_array_equal(frames.agentview[sl], demo.agentview_emb)
        np.testing.assert_array_equal(frames.eye_in_hand[sl], demo.eye_in_hand_emb)
        for name in LOW_DIM_WIDTHS:
            np.testing.assert_array_equal(getattr(frames, name)[sl], getattr(demo, name).astype(np.float32))
        np.testing.assert_array_equal(frames.language[demo_id], demo.language_emb)
    assert frames.agentview.dtype == np.float32
    assert set(frames.language) == set(wanted)


def test_load_frames_is_one_scan(store, monkeypatch):
    for i in range(5):
        store.add_demo(make_encoded_demo(i))
    table = store.tables.frames()
    calls = []
    original = table.search

    def counting_search(*args, **kwargs):
        calls.append(args)
        return original(*args, **kwargs)

    monkeypatch.setattr(table, "search", counting_search)
    frames = store.load_frames(store.demo_ids())
    assert len(frames) == 25 and len(calls) == 1


def test_load_frames_empty_and_unknown(store):
    store.add_demo(make_encoded_demo(0))
    empty = store.load_frames([])
    assert len(empty) == 0 and empty.agentview.shape == (0, DV)
    with pytest.raises(StoreError, match="demo-nope"):
        store.load_frames(["demo-nope"])


def test_idempotent_by_content_hash(store):
    demo = make_encoded_demo(0)
    assert store.add_demo(demo) is True
    # Same content (hash) with other fields: still the same demo, never duplicated.
    assert store.add_demo(dataclasses.replace(demo, stage=3, description="another text")) is False
    assert store.demo_ids() == [demo.demo_id]
    assert _count_frame_rows(store) == demo.length
    assert store.stats()["demos"] == 1


def test_demo_id_carries_no_task_information():
    a = make_encoded_demo(0, gt_task="libero_object/alphabet_soup")
    b = dataclasses.replace(a, gt_task="libero_goal/other", suite="libero_goal")
    assert a.demo_id == b.demo_id and "soup" not in a.demo_id


# ---------------------------------------------------------------------------------------------
# Validation before writing
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "change, message",
    [
        (lambda d: {"agentview_emb": d.agentview_emb[:, :-1]}, "agentview_emb"),
        (lambda d: {"eye_in_hand_emb": d.eye_in_hand_emb[:-1]}, "eye_in_hand_emb"),
        (lambda d: {"language_emb": np.zeros(DL + 1, np.float32)}, "language_emb"),
        (lambda d: {"actions": d.actions[:, :6]}, "actions"),
        (lambda d: {"joint_states": d.joint_states[:-1]}, "joint_states"),
        (lambda d: {"agentview_emb": np.where(np.eye(5, DV, dtype=bool), np.nan, d.agentview_emb)}, "NaN"),
        (lambda d: {"gripper_states": np.full((5, 2), np.inf)}, "NaN or inf"),
        (lambda d: {"ee_pos": None}, "missing"),
        (lambda d: {"description": ""}, "description"),
        (lambda d: {"gt_task": None}, "gt_task"),
        (lambda d: {"content_hash": "abc"}, "content_hash"),
        (lambda d: {"stage": -1}, "stage"),
        (lambda d: {"agentview_emb": np.zeros((0, DV), np.float32)}, "at least one frame"),
        (lambda d: {"agentview_aug": np.zeros((5, 1, DV), np.float32)}, "n_aug = 0"),
    ],
)
def test_invalid_demo_is_refused_and_nothing_written(store, change, message):
    store.add_demo(make_encoded_demo(0))
    before = (store.demo_ids(), _count_frame_rows(store))
    bad = make_encoded_demo(1)
    bad = dataclasses.replace(bad, **change(bad))
    with pytest.raises(ValidationError, match=message):
        store.add_demo(bad)
    assert (store.demo_ids(), _count_frame_rows(store)) == before


def test_invalid_first_demo_creates_nothing(tmp_path):
    store = MemoryStore.open(tmp_path / "m")
    bad = make_encoded_demo(0, actions=np.full((5, 7), np.nan))
    with pytest.raises(ValidationError):
        store.add_demo(bad)
    assert not store.tables.exist() and store.stats()["demos"] == 0


@pytest.mark.parametrize(
    "override",
    [{"image_encoder_id": "r3m-resnet18/other"}, {"language_encoder_id": "other-minilm"}],
)
def test_encoder_id_mismatch(store, override):
    store.add_demo(make_encoded_demo(0))
    with pytest.raises(EncoderMismatchError, match="other"):
        store.add_demo(make_encoded_demo(1, **override))
    assert len(store.demo_ids()) == 1 and _count_frame_rows(store) == 5
    assert store.image_encoder_id == "img-test" and store.language_encoder_id == "lang-test"


def test_vector_width_mismatch(store):
    store.add_demo(make_encoded_demo(0))
    with pytest.raises(ValidationError, match="agentview_emb"):
        store.add_demo(make_encoded_demo(1, dv=DV * 2))
    assert len(store.demo_ids()) == 1


def test_rows_with_missing_columns_are_refused_not_null_filled(store):
    """LanceDB fills a missing nullable column with nulls; the store's own append path refuses."""
    store.add_demo(make_encoded_demo(0))
    schema = store.tables.demos().schema
    partial = pa.table({"demo_id": ["x"], "description": ["y"]})
    with pytest.raises(ValidationError, match="missing column"):
        assert_complete(partial, schema, "demos row")
    full = store.tables.demos().search().limit(1).to_arrow()
    with_null = full.set_column(full.schema.get_field_index("description"), "description",
                                pa.array([None], pa.string()))
    with pytest.raises(ValidationError, match="nulls"):
        assert_complete(with_null, schema, "demos row")


# ---------------------------------------------------------------------------------------------
# Atomicity: a crash between frames and commit leaves nothing visible
# ---------------------------------------------------------------------------------------------


def test_crash_before_commit_is_invisible_and_cleaned(tmp_path, monkeypatch):
    uri = tmp_path / "m"
    store = MemoryStore.open(uri)
    committed = make_encoded_demo(0)
    store.add_demo(committed)
    crashing = make_encoded_demo(1, T=7)

    def crash(self, demos, write_ids):
        raise KeyboardInterrupt("simulated crash between frames and commit")

    monkeypatch.setattr(MemoryStore, "_commit_demo_rows", crash)
    with pytest.raises(KeyboardInterrupt):
        store.add_demo(crashing)
    monkeypatch.undo()
    assert _count_frame_rows(store) == 5 + 7  # the half-written demo's frames are on disk ...
    reader = MemoryStore.open(uri)  # ... but no reader sees them (grace: the writer may be alive)
    assert reader.demo_ids() == [committed.demo_id]
    assert reader.stats()["frames"] == 5 and reader.stats()["frame_rows"] == 12
    assert len(reader.load_frames(reader.demo_ids())) == 5
    with pytest.raises(StoreError):
        reader.load_frames([crashing.demo_id])
    assert reader.sql("SELECT count(*) AS n FROM frames")["n"][0] == 5
    assert len(reader.arrow_table("frames", ["demo_id"])) == 5
    # Opening after the grace period removes the orphans; the demo can then be written whole.
    assert _count_frame_rows(MemoryStore.open(uri, orphan_grace_s=0, clean=False)) == 12
    cleaner = MemoryStore.open(uri, orphan_grace_s=0)
    assert _count_frame_rows(cleaner) == 5
    assert cleaner.add_demo(crashing) is True
    assert len(cleaner.load_frames([crashing.demo_id])) == 7


def test_retry_after_crash_reads_only_the_committed_copy(tmp_path, monkeypatch):
    store = MemoryStore.open(tmp_path / "m")
    demo = make_encoded_demo(0, T=4)
    monkeypatch.setattr(MemoryStore, "_commit_demo_rows", lambda *a: (_ for _ in ()).throw(RuntimeError("crash")))
    with pytest.raises(RuntimeError):
        store.add_demo(demo)
    monkeypatch.undo()
    assert store.add_demo(demo) is True
    assert _count_frame_rows(store) == 8  # the crashed attempt's frames are still on disk ...
    assert len(store.load_frames([demo.demo_id])) == 4  # ... but only the committed copy is read
    assert store.stats()["frames"] == 4
    assert store.clean_orphans(grace_s=0) == 4 and _count_frame_rows(store) == 4
    assert len(store.load_frames([demo.demo_id])) == 4


# ---------------------------------------------------------------------------------------------
# Layout options
# ---------------------------------------------------------------------------------------------


def test_float16_store(tmp_path):
    s16 = MemoryStore.open(tmp_path / "f16", dtype="float16")
    s32 = MemoryStore.open(tmp_path / "f32")
    demos = [make_encoded_demo(i, T=40, dv=256, dw=256) for i in range(3)]
    for d in demos:
        s16.add_demo(d)
        s32.add_demo(d)
    f16 = s16.load_frames([demos[0].demo_id])
    assert f16.agentview.dtype == np.float32
    np.testing.assert_allclose(f16.agentview, demos[0].agentview_emb, rtol=1e-3, atol=1e-3)
    np.testing.assert_array_equal(f16.agentview, demos[0].agentview_emb.astype(np.float16).astype(np.float32))
    assert s16.stats()["bytes_per_frame"] < 0.7 * s32.stats()["bytes_per_frame"]
    assert MemoryStore.open(tmp_path / "f16").dtype == "float16"
    with pytest.raises(StoreError, match="float16"):
        MemoryStore.open(tmp_path / "f16", dtype="float32")
    with pytest.raises(ValidationError, match="overflows float16"):
        s16.add_demo(make_encoded_demo(9, T=40, dv=256, dw=256, ee_pos=np.zeros((40, 3)),
                                       agentview_emb=np.full((40, 256), 1e6, np.float32)))


def test_augmented_variants_round_trip(tmp_path):
    store = MemoryStore.open(tmp_path / "aug", n_aug=2)
    demo = make_encoded_demo(0, n_aug=2)
    store.add_demo(demo)
    frames = store.load_frames([demo.demo_id])
    assert frames.agentview_aug.shape == (5, 2, DV) and frames.eye_in_hand_aug.shape == (5, 2, DW)
    np.testing.assert_array_equal(frames.agentview_aug, demo.agentview_aug)
    np.testing.assert_array_equal(frames.eye_in_hand_aug, demo.eye_in_hand_aug)
    with pytest.raises(ValidationError, match="agentview_aug"):
        store.add_demo(make_encoded_demo(1))  # no variants for a store that keeps 2
    assert MemoryStore.open(tmp_path / "aug").n_aug == 2


def test_open_missing_store_without_create(tmp_path):
    with pytest.raises(StoreError, match="no memory store"):
        MemoryStore.open(tmp_path / "absent", create=False)


def test_reader_opens_any_layout_with_the_config_retrieval_settings(tmp_path):
    MemoryStore.open(tmp_path / "f16", dtype="float16").add_demo(make_encoded_demo(0))
    cfg = StoreConfig(uri=str(tmp_path / "f16"), dtype="float32", index_threshold=7, retrieval_ram_mb=3)
    reader = MemoryStore.reader(cfg)  # the config's dtype is not asked of the existing store
    assert reader.tables.dtype == "float16" and reader.index_threshold == 7
    assert reader.retrieval_ram_bytes == 3 * 2**20
    assert MemoryStore.reader(cfg, tmp_path / "f16").demo_ids() == reader.demo_ids()
    with pytest.raises(StoreError, match="no memory store"):
        MemoryStore.reader(cfg, tmp_path / "absent")


def test_other_handles_see_new_commits(tmp_path):
    uri = tmp_path / "m"
    writer = MemoryStore.open(uri)
    writer.add_demo(make_encoded_demo(0))
    live = MemoryStore.open(uri)  # read_consistency_interval=0: always the latest version
    pinned = MemoryStore.open(uri, read_consistency_interval=None)
    assert len(live.demo_ids()) == len(pinned.demo_ids()) == 1
    writer.add_demo(make_encoded_demo(1))
    assert len(live.demo_ids()) == 2
    assert len(pinned.demo_ids()) == 1
    pinned.refresh()
    assert len(pinned.demo_ids()) == 2


# ---------------------------------------------------------------------------------------------
# A stage's memory draw (the run owns M), stores of the legacy layout, the demos frame, stats
# ---------------------------------------------------------------------------------------------


def _seeded_draw(pool: list[str], n: int, seed: int) -> list[str]:
    """The draw the memory M has always used: ``n`` of the sorted pool, ``default_rng(seed)``."""
    pool = sorted(set(pool))
    picks = np.random.default_rng(seed).choice(len(pool), size=min(n, len(pool)), replace=False)
    return sorted(pool[i] for i in picks)


def test_choose_memory_is_seeded_order_free_and_writes_nothing(store):
    store.add_demos([make_encoded_demo(i, stage=i // 10) for i in range(20)])
    stage0 = store.demo_ids(stage=0)
    versions = (store.tables.demos().version, store.tables.frames().version)
    chosen = store.choose_memory(stage0, n_per_stage=4, seed=3)
    assert len(chosen) == 4 and set(chosen) <= set(stage0) and chosen == sorted(chosen)
    assert chosen == _seeded_draw(stage0, 4, 3)  # the same ids the store's flags used to mark
    assert (store.tables.demos().version, store.tables.frames().version) == versions  # nothing written
    # Same set in another order, same seed -> same draw; another seed -> (here) another draw.
    other = MemoryStore.open(store.uri + "-copy")
    other.add_demos([make_encoded_demo(i, stage=i // 10) for i in reversed(range(20))])
    assert other.choose_memory(list(reversed(stage0)), n_per_stage=4, seed=3) == chosen
    assert other.choose_memory(stage0, n_per_stage=4, seed=4) != chosen
    # More than there are: all of them.  None, or no ids: none.
    assert store.choose_memory(store.demo_ids(stage=1), n_per_stage=50, seed=0) == store.demo_ids(stage=1)
    assert store.choose_memory(stage0, n_per_stage=0) == [] and store.choose_memory([], 3) == []
    with pytest.raises(StoreError, match="demo-unknown"):
        store.choose_memory(["demo-unknown"], 1)
    with pytest.raises(ValidationError, match="n_per_stage"):
        store.choose_memory(stage0, -1)


def test_draws_differ_across_seeds_in_general(store):
    store.add_demos([make_encoded_demo(i) for i in range(30)])
    ids = store.demo_ids()
    assert len({tuple(store.choose_memory(ids, 8, seed=seed)) for seed in range(6)}) > 1


def test_new_stores_record_no_memory(store):
    store.add_demo(make_encoded_demo(0))
    assert LEGACY_MEMORY_COLUMN not in store.tables.demos().schema.names
    assert LEGACY_MEMORY_COLUMN not in store.demos_frame().columns
    assert not {"memory", "memory_per_stage"} & set(store.stats())


def legacy_store(uri) -> MemoryStore:
    """A store of the layout written before the run owned M: its ``demos`` table has the
    ``in_memory`` flags (non-null bool after ``gt_task``); four demos, three of them flagged."""
    demos = [make_encoded_demo(i, stage=i // 3) for i in range(6)]
    schema = demos_model(DV, DL).to_arrow_schema()
    legacy = schema.insert(schema.get_field_index("gt_task") + 1, pa.field(LEGACY_MEMORY_COLUMN, pa.bool_(), nullable=False))
    writer = MemoryStore.open(uri)
    writer.tables.db.create_table(FRAMES_TABLE, schema=frames_model(DV, DW).to_arrow_schema())
    writer.tables.db.create_table(DEMOS_TABLE, schema=legacy)
    writer.tables.forget()
    assert writer.add_demos(demos[:4]) == [True] * 4
    flagged = [d.demo_id for d in demos[:3]]
    writer.tables.demos().update(where=" OR ".join(f"demo_id = '{d}'" for d in flagged),
                                 values={LEGACY_MEMORY_COLUMN: True})
    return MemoryStore.open(uri)


def test_a_store_with_the_legacy_memory_column_opens_reads_retrieves_and_takes_new_demos(tmp_path):
    store = legacy_store(tmp_path / "legacy")
    assert LEGACY_MEMORY_COLUMN in store.tables.demos().schema.names and len(store) == 4
    assert len(store.load_frames(store.demo_ids())) == 20
    assert store.demos_frame(["demo_id", LEGACY_MEMORY_COLUMN])[LEGACY_MEMORY_COLUMN].sum() == 3
    # New demos are accepted (their legacy flag is False: the store's flags are no one's M).
    assert store.add_demos([make_encoded_demo(i, stage=i // 3) for i in range(3, 6)]) == [False, True, True]
    assert len(store) == 6 and store.demos_frame(["demo_id", LEGACY_MEMORY_COLUMN])[LEGACY_MEMORY_COLUMN].sum() == 3
    # Retrieval searches the ids it is given, not the flags.
    run_m = store.choose_memory(store.demo_ids(), 4, seed=1)
    rng = np.random.default_rng(0)
    got = store.retrieve(rng.normal(size=DV), rng.normal(size=DL), k=6, among=run_m)
    assert sorted(r.demo_id for r in got) == run_m
    assert store.stats()["demos"] == 6 and store.sql("SELECT count(*) AS n FROM demos")["n"][0] == 6


def test_demos_frame_hides_gt_task_unless_asked(store):
    store.add_demo(make_encoded_demo(0))
    frame = store.demos_frame()
    assert "gt_task" not in frame.columns and "description" in frame.columns
    assert store.demos_frame(["demo_id", "gt_task"])["gt_task"].tolist() == ["libero_object/task_0"]
    with pytest.raises(ValidationError, match="no column"):
        store.demos_frame(["nope"])


def test_stats(store):
    assert store.stats()["demos"] == 0
    for i in range(4):
        store.add_demo(make_encoded_demo(i, stage=i % 2))
    stats = store.stats()
    assert stats["demos"] == 4 and stats["frames"] == 20
    assert stats["demos_per_stage"] == {0: 2, 1: 2}
    assert stats["bytes_on_disk"]["frames"] > 0 and stats["bytes_per_frame"] > 0
    assert stats["image_encoder_id"] == "img-test" and stats["dims"] == {"agentview": DV, "eye_in_hand": DW, "language": DL}


def test_add_demos_batch(store):
    demos = [make_encoded_demo(i) for i in range(4)]
    assert store.add_demos(demos[:2]) == [True, True]
    # Already stored, duplicated inside the batch, new.
    assert store.add_demos([demos[0], demos[2], demos[2], demos[3]]) == [False, True, False, True]
    assert len(store.demo_ids()) == 4 and _count_frame_rows(store) == 20
    bad = make_encoded_demo(9, actions=np.full((5, 7), np.nan))
    with pytest.raises(ValidationError):
        store.add_demos([make_encoded_demo(8), bad])  # one invalid demo: none written
    assert len(store.demo_ids()) == 4


def test_object_store_uri(tmp_path):
    """A non-local URI (Lance's in-process object store) goes through the same code paths."""
    store = MemoryStore.open("memory://store-test")
    assert store.add_demos([make_encoded_demo(i) for i in range(3)]) == [True] * 3
    stats = store.stats()
    assert stats["demos"] == 3 and stats["bytes_on_disk"]["frames"] > 0
    assert len(store.load_frames(store.demo_ids())) == 15
    assert store.sql("SELECT count(*) AS n FROM frames")["n"][0] == 15


CONCURRENT_WRITER = """
import sys
sys.path.insert(0, {repo!r})
from tests.factories import make_encoded_demo
from store.memory import MemoryStore
store = MemoryStore.open({uri!r})
written = []
for i in range(8):  # demo i is written by both processes, demo offset + i by this one only
    written += store.add_demos([make_encoded_demo(i), make_encoded_demo({offset} + i)])
print(sum(written))
"""


@pytest.mark.slow
def test_two_processes_writing_the_same_demos(tmp_path):
    """Concurrent writers: every demo once, every committed demo with all its frames."""
    uri = str(tmp_path / "m")
    MemoryStore.open(uri).add_demo(make_encoded_demo(999))  # create the tables first
    procs = [subprocess.Popen([sys.executable, "-c", CONCURRENT_WRITER.format(
        repo=str(REPO), uri=uri, offset=offset)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for offset in (100, 200)]
    outs = [p.communicate(timeout=120) for p in procs]
    assert all(p.returncode == 0 for p in procs), [o[1][-2000:] for o in outs]
    assert sum(int(o[0].strip().splitlines()[-1]) for o in outs) == 8 + 16  # shared once, own all
    store = MemoryStore.open(uri)
    stats = store.stats()
    assert stats["demos"] == 1 + 8 + 16 and stats["frames"] == 5 * 25
    assert len(store.load_frames(store.demo_ids())) == 5 * 25  # no committed demo lost frames
    assert store.sql("SELECT count(DISTINCT content_hash) AS n FROM demos")["n"][0] == 25
