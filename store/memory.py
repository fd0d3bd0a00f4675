"""The embedding memory: ``MemoryStore``, the one entry point to a store of precomputed demo embeddings.

A store holds demos; it records no memory M.  The lifelong run that draws M owns it (its
``resume.pt``): ``choose_memory`` returns a stage's seeded draw without writing anything, and
``retrieve(..., among=ids)`` searches among the ids the caller passes.  Several runs (seeds) can
share one store with different Ms.  Stores written before had an ``in_memory`` column
(``store.schema.LEGACY_MEMORY_COLUMN``); they still open, read, retrieve and take new demos.

Commit protocol (atomic per demo).  ``add_demos`` writes all frames of a demo first, tagged with a
fresh ``write_id``, then inserts the demo's ``demos`` row (same ``write_id``) with an
insert-if-absent merge on ``content_hash``.  The ``demos`` row is the commit marker: every reader
goes through ``demos`` and reads only frames whose (demo_id, write_id) a ``demos`` row names, so
frames of a write that crashed before its commit are never visible.  Such orphans are deleted by
``clean_orphans`` (called on open and on every ingest), after a grace period that protects a
concurrent writer whose commit is still on its way.  Writers of one local store hold an OS file
lock (``<uri>/.writer.lock``) from the content-hash check to the commit, because LanceDB's
insert-if-absent merge does not conflict with a concurrent one (two processes would both insert).

Validation happens before anything is written: shapes, widths against the table, NaN/inf,
missing fields, encoder ids against the table (``ValidationError`` / ``EncoderMismatchError``,
``store.types``); rows are checked for nulls once more before they are appended (``store.arrow``).

The tables and their layout are ``store.tables``, reads of committed frames ``store.frames``, the
vector search ``store.vector_search``, the statistics ``store.stats``, read-only SQL ``store.sql``.  Nothing here reads ``gt_task`` except the
metrics (``gt_tasks_for_metrics``, ``retrieval_accuracy``), which say so.
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import time
import uuid
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from pipeline.core.config import StoreConfig
from pipeline.core.errors import EncoderMismatchError, StoreError, ValidationError
from store import frames as frame_reads
from store import stats as _stats
from store import vector_search
from store.arrow import assert_complete, fixed_size_list, in_list, sql_str
from store.codec import get_vector_format
from store.schema import DEMOS_TABLE, FRAMES_TABLE, GT_TASK_COLUMN, LEGACY_MEMORY_COLUMN, LOW_DIM_WIDTHS
from store.search import Retrieved, recall_at_k, retrieval_accuracy as _retrieval_accuracy
from store.sql import run_sql
from store.tables import StoreTables
from store.types import EncodedDemo, FrameArrays, validate_encoded_demo

#: Orphan frames (written by an add_demo that never committed) younger than this are left alone:
#: their writer may still be about to commit.
ORPHAN_GRACE_S = 600.0


class MemoryStore:
    """A LanceDB database with the ``frames`` and ``demos`` tables (see module docstring)."""

    def __init__(self, tables: StoreTables, *, index_threshold: int, orphan_grace_s: float,
                 retrieval_ram_mb: int = StoreConfig.retrieval_ram_mb) -> None:
        if retrieval_ram_mb < 0:
            raise ValidationError(f"retrieval_ram_mb must be >= 0; got {retrieval_ram_mb}")
        self.tables = tables
        self.uri = tables.uri
        self.index_threshold = int(index_threshold)
        self.orphan_grace_s = float(orphan_grace_s)
        self.retrieval_ram_bytes = int(retrieval_ram_mb) * 2**20
        self._retrieval_cache = vector_search.RetrievalCache()

    # -- opening -------------------------------------------------------------------------------

    @classmethod
    def open(
        cls,
        uri: str | os.PathLike,
        *,
        dtype: str | None = None,
        create: bool = True,
        n_aug: int | None = None,
        index_threshold: int = StoreConfig.index_threshold,
        retrieval_ram_mb: int = StoreConfig.retrieval_ram_mb,
        read_consistency_interval: float | None = 0.0,
        orphan_grace_s: float = ORPHAN_GRACE_S,
        storage_options: dict[str, str] | None = None,
        clean: bool = True,
    ) -> "MemoryStore":
        """Open (or with ``create`` make) the store at ``uri`` (a directory or an object-store URI).

        ``dtype``/``n_aug`` default to the existing tables' (float32 / 0 for a new store); an
        explicit value that contradicts existing tables is an error.  ``index_threshold``: the
        demos past which retrieval builds and uses an ANN index (``StoreConfig.index_threshold``;
        callers with a config pass theirs, e.g. through ``from_config``); ``retrieval_ram_mb``:
        how much of M's retrieval vectors exact retrieval keeps in RAM (``StoreConfig``).
        ``read_consistency_interval`` (seconds; None = only on ``refresh()``) is how soon reads see
        other processes' commits.  ``clean`` deletes orphan frames of crashed writes older than
        ``orphan_grace_s`` (pass False for a reader without write access).
        """
        uri = str(uri)
        if dtype is not None:
            get_vector_format(dtype)
        if n_aug is not None and n_aug < 0:
            raise ValidationError(f"n_aug must be >= 0; got {n_aug}")
        is_local = "://" not in uri
        if is_local and not create and not Path(uri).exists():
            raise StoreError(f"no memory store at {uri!r} (open with create=True to make one)")
        tables = StoreTables.connect(uri, dtype=dtype, n_aug=n_aug, read_consistency_interval=read_consistency_interval,
                                     storage_options=storage_options)
        store = cls(tables, index_threshold=index_threshold, orphan_grace_s=orphan_grace_s,
                    retrieval_ram_mb=retrieval_ram_mb)
        if not create and not tables.exist():
            raise StoreError(f"memory store at {uri!r} has no {FRAMES_TABLE!r}/{DEMOS_TABLE!r} tables")
        if tables.exist():
            tables.check_requested_layout()
            if clean:
                store.clean_orphans()
        return store

    @classmethod
    def from_config(cls, cfg: StoreConfig, **kwargs) -> "MemoryStore":
        """Open the store a ``pipeline.core.config.StoreConfig`` describes."""
        return cls.open(cfg.uri, dtype=cfg.dtype, n_aug=cfg.n_aug,
                        index_threshold=cfg.index_threshold, retrieval_ram_mb=cfg.retrieval_ram_mb, **kwargs)

    @classmethod
    def reader(cls, cfg: StoreConfig, uri: str | os.PathLike | None = None, **kwargs) -> "MemoryStore":
        """Open the existing store at ``uri`` (default ``cfg.uri``), whatever its dtype and
        ``n_aug``, with the config's retrieval settings (``index_threshold``, ``retrieval_ram_mb``):
        what a review or an analysis that retrieves from it opens."""
        return cls.open(uri or cfg.uri, create=False, index_threshold=cfg.index_threshold,
                        retrieval_ram_mb=cfg.retrieval_ram_mb, **kwargs)

    def refresh(self) -> None:
        """See commits made by other processes since this store was opened."""
        self.tables.refresh()

    # -- layout (``store.tables``) ---------------------------------------------------------------

    @property
    def dtype(self) -> str:
        return self.tables.dtype

    @property
    def n_aug(self) -> int:
        return self.tables.n_aug

    def dims(self) -> dict[str, int] | None:
        """Vector widths of the tables (None before the first ingest)."""
        return self.tables.dims()

    @property
    def image_encoder_id(self) -> str | None:
        ids = self.tables.encoder_ids()
        return ids[0] if ids else None

    @property
    def language_encoder_id(self) -> str | None:
        ids = self.tables.encoder_ids()
        return ids[1] if ids else None

    def check_encoders(self, image_encoder_id: str, language_encoder_id: str) -> None:
        """Raise ``EncoderMismatchError`` if the tables hold vectors of other encoders."""
        self.tables.check_encoders(image_encoder_id, language_encoder_id)

    # -- writing ---------------------------------------------------------------------------------

    def has_content_hash(self, content_hash: str) -> bool:
        if not self.tables.exist():
            return False
        return self.tables.demos().count_rows(f"content_hash = {sql_str(content_hash)}") > 0

    def content_hashes(self) -> set[str]:
        if not self.tables.exist():
            return set()
        rows = self.tables.demos().search().select(["content_hash"]).limit(None).to_arrow()
        return set(rows["content_hash"].to_pylist())

    def validate(self, demo: EncodedDemo) -> None:
        """All checks ``add_demo`` makes before writing (widths, values, encoder ids)."""
        self._validate_batch([demo])

    def _validate_batch(self, demos: Sequence[EncodedDemo]) -> None:
        """``validate`` for many demos: the table layout and encoder ids are read once."""
        dims = self.dims() or {}
        n_aug, dtype, value_range = self.n_aug, self.dtype, self.tables.value_range()
        for demo in demos:
            validate_encoded_demo(demo, agentview_dim=dims.get("agentview"),
                                  eye_in_hand_dim=dims.get("eye_in_hand"),
                                  language_dim=dims.get("language"), n_aug=n_aug, dtype=dtype,
                                  value_range=value_range)
        first = demos[0]
        for demo in demos[1:]:
            if (demo.image_encoder_id, demo.language_encoder_id) != (first.image_encoder_id,
                                                                     first.language_encoder_id):
                raise EncoderMismatchError(
                    f"demos of one batch come from different encoders: {first.image_encoder_id!r}/"
                    f"{first.language_encoder_id!r} and {demo.image_encoder_id!r}/{demo.language_encoder_id!r}")
            if demo.agentview_emb.shape[1:] != first.agentview_emb.shape[1:] or (
                    demo.eye_in_hand_emb.shape[1:] != first.eye_in_hand_emb.shape[1:]) or (
                    demo.language_emb.shape != first.language_emb.shape):
                raise ValidationError(f"demos of one batch have different vector widths "
                                      f"({first.source_demo} vs {demo.source_demo})")
        self.check_encoders(first.image_encoder_id, first.language_encoder_id)

    def add_demo(self, demo: EncodedDemo) -> bool:
        """Write one demo atomically.  False (nothing written) if its content hash is present."""
        return self.add_demos([demo])[0]

    def add_demos(self, demos: Sequence[EncodedDemo]) -> list[bool]:
        """Write demos (each atomically; one commit for the batch).  Per demo: True if written,
        False if its content hash was already stored (or appears earlier in ``demos``).

        Every demo is validated before anything is written: one invalid demo writes none.
        """
        demos = list(demos)
        if not demos:
            return []
        self._validate_batch(demos)
        first = {}
        for i, demo in enumerate(demos):
            first.setdefault(demo.content_hash, i)
        with self._writer_lock():
            return self._add_new_demos(demos, first)

    @contextlib.contextmanager
    def _writer_lock(self):
        """Serialise the writers of one local store across processes with an OS file lock (the
        kernel releases it when its holder dies, kill -9 included).  LanceDB's insert-if-absent
        merge does not conflict with a concurrent one, so two processes writing the same demo
        would otherwise both insert its row.  Object-store URIs have no such lock."""
        if "://" in self.uri:
            yield
            return
        Path(self.uri).mkdir(parents=True, exist_ok=True)
        with open(Path(self.uri) / ".writer.lock", "a") as handle:
            fcntl.flock(handle, fcntl.LOCK_EX)
            try:
                self.refresh()  # see what the previous holder committed
                yield
            finally:
                fcntl.flock(handle, fcntl.LOCK_UN)

    def _add_new_demos(self, demos: list[EncodedDemo], first: dict[str, int]) -> list[bool]:
        present = self.content_hashes() if self.tables.exist() else set()
        todo = [d for i, d in enumerate(demos)
                if first[d.content_hash] == i and d.content_hash not in present]
        if not todo:
            return [False] * len(demos)
        head = todo[0]
        self.tables.ensure(head.agentview_emb.shape[1], head.eye_in_hand_emb.shape[1], head.language_emb.shape[0],
                           f"demo {head.source_file}:{head.source_demo}", value_range=head.image_value_range)
        self._validate_batch(todo)  # widths of freshly created tables (maybe by a concurrent creator)
        write_ids = {d.content_hash: uuid.uuid4().hex for d in todo}
        # Frames of earlier crashed attempts at these demos stay invisible (other write ids) until
        # clean_orphans removes them.  Deleting them here by demo_id would race a concurrent writer
        # of the same demo and could delete the frames its commit names.
        self._write_frames(todo, write_ids)
        self._commit_demo_rows(todo, write_ids)
        committed = set(self.tables.rows([d.demo_id for d in todo], ["write_id"])["write_id"].to_pylist())
        lost = [w for w in write_ids.values() if w not in committed]
        if lost:  # a concurrent writer committed the same content first: drop our copies
            self.tables.frames().delete(in_list("write_id", lost))
        return [first[d.content_hash] == i and write_ids.get(d.content_hash) in committed
                for i, d in enumerate(demos)]

    def _frame_table(self, demo: EncodedDemo, write_id: str) -> pa.Table:
        schema = self.tables.schema(FRAMES_TABLE)
        fmt, value_range = get_vector_format(self.dtype), self.tables.value_range()
        vt = fmt.value_type
        T = demo.length
        dv, dw = demo.agentview_emb.shape[1], demo.eye_in_hand_emb.shape[1]
        wv, ww = fmt.column_width(dv), fmt.column_width(dw)

        def stored(values: np.ndarray, dim: int) -> np.ndarray:  # (..., dim) -> (rows, width) items
            return fmt.encode(np.asarray(values).reshape(-1, dim), value_range)
        columns: dict[str, Any] = {
            "demo_id": pa.array([demo.demo_id] * T, pa.string()),
            "write_id": pa.array([write_id] * T, pa.string()),
            "written_at": pa.array(np.full(T, time.time()), pa.float64()),
            "frame_index": pa.array(np.arange(T, dtype=np.int64)),
            "demo_length": pa.array(np.full(T, T, dtype=np.int64)),
            "agentview_emb": fixed_size_list(stored(demo.agentview_emb, dv), wv, vt),
            "eye_in_hand_emb": fixed_size_list(stored(demo.eye_in_hand_emb, dw), ww, vt),
            "image_encoder_id": pa.array([demo.image_encoder_id] * T, pa.string()),
        }
        for name, width in LOW_DIM_WIDTHS.items():
            columns[name] = fixed_size_list(getattr(demo, name), width, pa.float32())
        if self.n_aug > 0:
            columns["agentview_aug"] = fixed_size_list(stored(demo.agentview_aug, dv), self.n_aug * wv, vt)
            columns["eye_in_hand_aug"] = fixed_size_list(stored(demo.eye_in_hand_aug, dw), self.n_aug * ww, vt)
        return assert_complete(pa.table(columns), schema, f"frames of {demo.demo_id}")

    def _write_frames(self, demos: Sequence[EncodedDemo], write_ids: dict[str, str]) -> None:
        self.tables.frames().add(pa.concat_tables(
            [self._frame_table(d, write_ids[d.content_hash]) for d in demos]))

    def _commit_demo_rows(self, demos: Sequence[EncodedDemo], write_ids: dict[str, str]) -> None:
        """The commit: one insert-if-absent of the demos rows (keyed on content hash)."""
        rows = pa.concat_tables([self._demo_row(d, write_ids[d.content_hash]) for d in demos])
        self.tables.demos().merge_insert("content_hash").when_not_matched_insert_all().execute(rows)

    def _demo_row(self, demo: EncodedDemo, write_id: str) -> pa.Table:
        schema = self.tables.schema(DEMOS_TABLE)
        row = {
            "demo_id": [demo.demo_id],
            "write_id": [write_id],
            "content_hash": [demo.content_hash],
            "description": [demo.description],
            "language_emb": fixed_size_list(demo.language_emb[None], demo.language_emb.shape[0], pa.float32()),
            "scene_key": fixed_size_list(demo.agentview_emb[:1], demo.agentview_emb.shape[1], pa.float32()),
            "length": [demo.length],
            "stage": [int(demo.stage)],
            "source_file": [demo.source_file],
            "source_demo": [demo.source_demo],
            "suite": [demo.suite],
            GT_TASK_COLUMN: [demo.gt_task],
            "image_encoder_id": [demo.image_encoder_id],
            "language_encoder_id": [demo.language_encoder_id],
            "n_aug": [self.n_aug],
            "ingested_at": [time.time()],
        }
        if LEGACY_MEMORY_COLUMN in schema.names:  # a store written before the run owned M
            row[LEGACY_MEMORY_COLUMN] = [False]
        return assert_complete(pa.table(row), schema, f"demos row of {demo.demo_id}")

    def clean_orphans(self, grace_s: float | None = None) -> int:
        """Delete frames no committed demo names, older than ``grace_s``; returns rows deleted."""
        if not self.tables.exist():
            return 0
        grace = self.orphan_grace_s if grace_s is None else grace_s
        frames_table = self.tables.frames()
        demos = self.tables.demos().search().select(["write_id", "length"]).limit(None).to_arrow()
        committed_frames = int(pc.sum(demos["length"]).as_py() or 0)
        if frames_table.count_rows() == committed_frames:
            return 0  # the common case, without scanning the frames
        frames = frames_table.search().select(["write_id", "written_at"]).limit(None).to_arrow()
        committed = pa.array(demos["write_id"].to_pylist(), pa.string())
        orphan = pc.invert(pc.is_in(frames["write_id"], value_set=committed))
        old = pc.less(frames["written_at"], time.time() - grace)
        doomed = sorted(set(pc.filter(frames["write_id"], pc.and_(orphan, old)).to_pylist()))
        if not doomed:
            return 0
        before = frames_table.count_rows()
        frames_table.delete(in_list("write_id", doomed))
        return before - frames_table.count_rows()

    def optimize(self) -> None:
        """Compact the many small fragments per-demo appends leave (faster scans).

        A compaction that loses a commit race to another process's compaction is skipped: the
        data is committed either way and the winner has compacted the table.
        """
        if self.tables.exist():
            for name in (FRAMES_TABLE, DEMOS_TABLE):
                try:
                    self.tables.table(name).optimize()
                except RuntimeError as exc:
                    if "commit conflict" not in str(exc).lower():
                        raise

    # -- reading ---------------------------------------------------------------------------------

    def __len__(self) -> int:
        """Committed demos."""
        return self.tables.count()

    def __bool__(self) -> bool:  # an empty store is still a store (``store or default`` must not open another)
        return True

    def demo_ids(self, *, stage: int | None = None) -> list[str]:
        """Committed demo ids (sorted), optionally of one arrival stage."""
        return self.tables.ids(None if stage is None else f"stage = {int(stage)}")

    def stages(self) -> list[int]:
        if not self.tables.exist():
            return []
        rows = self.tables.demos().search().select(["stage"]).limit(None).to_arrow()
        return sorted(set(rows["stage"].to_pylist()))

    def demos_frame(self, columns: Sequence[str] | None = None):
        """The demos table as a DataFrame.  ``gt_task`` (metrics only) is left out unless named."""
        if not self.tables.exist():
            raise StoreError(f"memory store at {self.uri!r} is empty (nothing ingested yet)")
        names = self.tables.demos().schema.names
        if columns is None:
            columns = [n for n in names if n != GT_TASK_COLUMN]
        unknown = [c for c in columns if c not in names]
        if unknown:
            raise ValidationError(f"demos table has no column(s) {unknown}; columns: {names}")
        table = self.tables.demos().search().select(list(columns)).limit(None).to_arrow()
        frame = table.select(list(columns)).to_pandas()
        return frame.sort_values("demo_id").reset_index(drop=True) if "demo_id" in columns else frame

    def load_frames(self, demo_ids: Sequence[str]) -> FrameArrays:
        """All frames of ``demo_ids`` in one scan, sorted by (demo_id, frame_index) (``store.frames``)."""
        return frame_reads.load_frames(self.tables, demo_ids)

    def arrow_table(self, name: str, columns: Sequence[str] | None = None) -> pa.Table:
        """A table's committed rows as Arrow (frames: only frames a demos row names)."""
        return frame_reads.committed_rows(self.tables, name, columns)

    # -- a stage's memory demos (the run owns M) -------------------------------------------------

    def choose_memory(self, stage_demo_ids: Sequence[str], n_per_stage: int = 8, seed: int = 0) -> list[str]:
        """The ``n_per_stage`` demos drawn at random (seeded) from ``stage_demo_ids`` that join the
        run's M, sorted.  The draw depends on the set of ids, not their order; every id must be a
        committed demo.  Nothing is written: the caller (the run) records its M."""
        if n_per_stage < 0:
            raise ValidationError(f"n_per_stage must be >= 0; got {n_per_stage}")
        pool = sorted(set(stage_demo_ids))
        if not pool or n_per_stage == 0:
            return []
        self.tables.rows(pool, [])  # every id must be a committed demo
        rng = np.random.default_rng(seed)
        n = min(n_per_stage, len(pool))
        return sorted(pool[i] for i in rng.choice(len(pool), size=n, replace=False))

    # -- retrieval (``store.vector_search``) -----------------------------------------------------

    def has_index(self) -> bool:
        return vector_search.has_index(self.tables)

    def ensure_index(self, *, force: bool = False, num_partitions: int | None = None,
                     num_sub_vectors: int | None = None) -> bool:
        """Build IVF_PQ indices on both retrieval columns when the demos table passes
        ``index_threshold`` rows (or ``force``).  Returns whether an index exists afterwards."""
        return vector_search.ensure_index(self.tables, self.index_threshold, force=force,
                                          num_partitions=num_partitions, num_sub_vectors=num_sub_vectors)

    def retrieve(
        self,
        scene_emb: np.ndarray,
        lang_emb: np.ndarray,
        k: int = 8,
        alpha_v: float = 1.0,
        alpha_l: float = 0.5,
        *,
        among: Sequence[str],
        exact: bool | None = None,
        n_candidates: int | None = None,
        nprobes: int = 20,
        refine_factor: int = 10,
    ) -> list[Retrieved]:
        """The k demos of ``among`` (the run's M) with the smallest D_R, with their distances.

        With ``exact`` (the default unless an ANN index exists) the result equals
        ``store.search.brute_force_top_k`` over ``among``; with an index the candidates are
        approximate (``nprobes``, ``refine_factor``); measure with ``index_recall``.  Exact queries
        on an M within ``retrieval_ram_mb`` are answered from RAM after the first (see
        ``store.vector_search``).
        """
        return vector_search.retrieve(self.tables, scene_emb, lang_emb, among, k, alpha_v, alpha_l,
                                      index_threshold=self.index_threshold, exact=exact,
                                      n_candidates=n_candidates, nprobes=nprobes, refine_factor=refine_factor,
                                      ram_budget_bytes=self.retrieval_ram_bytes, cache=self._retrieval_cache)

    def index_recall(self, scene_queries: np.ndarray, lang_queries: np.ndarray, k: int = 8,
                     alpha_v: float = 1.0, alpha_l: float = 0.5, *, among: Sequence[str], **ann_kwargs) -> float:
        """Mean recall@k of the ANN retrieval against the exact one over the given queries."""
        recalls = []
        for s, q in zip(scene_queries, lang_queries):
            approx = self.retrieve(s, q, k, alpha_v, alpha_l, among=among, exact=False, **ann_kwargs)
            exact = self.retrieve(s, q, k, alpha_v, alpha_l, among=among, exact=True)
            recalls.append(recall_at_k([r.demo_id for r in approx], [r.demo_id for r in exact]))
        return float(np.mean(recalls))

    # -- metrics (the only readers of gt_task) ---------------------------------------------------

    def gt_tasks_for_metrics(self, demo_ids: Sequence[str]) -> list[str]:
        """METRICS ONLY: the ground-truth task label of each demo, in the given order."""
        rows = self.tables.rows(demo_ids, [GT_TASK_COLUMN])
        label = dict(zip(rows["demo_id"].to_pylist(), rows[GT_TASK_COLUMN].to_pylist()))
        return [label[d] for d in demo_ids]

    def retrieval_accuracy(self, retrieved_ids: Sequence[str], deployment_task: str) -> float:
        """METRIC ONLY: fraction of retrieved demos whose gt_task is the deployment task."""
        return _retrieval_accuracy(self.gt_tasks_for_metrics(list(retrieved_ids)), deployment_task)

    # -- inspection (``store.stats``, ``store.sql``) ---------------------------------------------

    def bytes_on_disk(self) -> dict[str, int]:
        """Bytes per table on disk (all kept versions; see ``store.stats.bytes_on_disk``)."""
        return _stats.bytes_on_disk(self.tables)

    def data_bytes(self) -> dict[str, int]:
        """Bytes of the live data files of each table's current version (no old versions)."""
        return _stats.data_bytes(self.tables)

    def stats(self) -> dict:
        """Rows, demos per stage, bytes on disk, encoder ids, layout (``store.stats.store_stats``)."""
        return _stats.store_stats(self.tables)

    def sql(self, query: str):
        """Read-only DuckDB SQL over the ``demos`` and ``frames`` tables (see ``store.sql``)."""
        return run_sql(self.tables, query)
