"""The embedding memory: precomputed demo embeddings in LanceDB, the memory M, retrieval.

Commit protocol (atomic per demo).  ``add_demo`` writes all frames of a demo first, tagged with a
fresh ``write_id``, then inserts the demo's ``demos`` row (same ``write_id``) with an
insert-if-absent merge on ``content_hash``.  The ``demos`` row is the commit marker: every reader
goes through ``demos`` and reads only frames whose (demo_id, write_id) a ``demos`` row names, so
frames of a write that crashed before its commit are never visible.  Such orphans are deleted by
``clean_orphans`` (called on open and on every ingest), after a grace period that protects a
concurrent writer whose commit is still on its way.  Writers of one local store hold an OS file
lock (``<uri>/.writer.lock``) from the content-hash check to the commit, because LanceDB's
insert-if-absent merge does not conflict with a concurrent one (two processes would both insert).

Validation happens before anything is written: shapes, widths against the table, NaN/inf,
missing fields, encoder ids against the table (``ValidationError`` / ``EncoderMismatchError``).
LanceDB would silently fill a missing nullable column with nulls; rows are built here from
validated arrays and checked for nulls once more before they are appended.

Nothing here reads ``gt_task`` except the metrics (``gt_tasks_for_metrics``,
``retrieval_accuracy``), which say so.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import fcntl
import os
import re
import time
import uuid
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import lancedb
from lancedb.index import IvfPq
import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from pipeline.core.errors import EncoderMismatchError, StoreError, ValidationError
from store.search import (
    Retrieved,
    rank_by_distance,
    recall_at_k,
    retrieval_accuracy as _retrieval_accuracy,
    retrieval_distance,
    union_bound_is_exact,
)
from store.schema import (
    DEMOS_TABLE,
    FRAMES_TABLE,
    GT_TASK_COLUMN,
    LOW_DIM_WIDTHS,
    demos_model,
    fixed_width,
    frames_model,
    schema_dtype,
    vector_type,
)

#: Orphan frames (written by an add_demo that never committed) younger than this are left alone:
#: their writer may still be about to commit.
ORPHAN_GRACE_S = 600.0

_HEX64 = re.compile(r"^[0-9a-f]{64}$")


def demo_id_from_hash(content_hash: str) -> str:
    """A demo's id: a prefix of its content hash (so it says nothing about the task)."""
    return f"demo-{content_hash[:16]}"


def _sql_str(value: str) -> str:
    return "'" + value.replace("'", "''") + "'"


def _in_list(column: str, values: Iterable[str]) -> str:
    return f"{column} IN ({', '.join(_sql_str(v) for v in values)})"


# ---------------------------------------------------------------------------------------------
# Data handed in and out
# ---------------------------------------------------------------------------------------------


@dataclass
class EncodedDemo:
    """One demonstration with its embeddings, ready to be written (built by pipeline.lifelong.ingest)."""

    content_hash: str
    description: str
    language_emb: np.ndarray  # (Dl,)
    agentview_emb: np.ndarray  # (T, Dv)
    eye_in_hand_emb: np.ndarray  # (T, Dw)
    joint_states: np.ndarray  # (T, 7)
    gripper_states: np.ndarray  # (T, 2)
    ee_pos: np.ndarray  # (T, 3)
    ee_ori: np.ndarray  # (T, 3)
    actions: np.ndarray  # (T, 7)
    stage: int
    source_file: str
    source_demo: str
    suite: str
    gt_task: str  # METRICS ONLY
    image_encoder_id: str
    language_encoder_id: str
    agentview_aug: np.ndarray | None = None  # (T, n_aug, Dv)
    eye_in_hand_aug: np.ndarray | None = None  # (T, n_aug, Dw)

    @property
    def demo_id(self) -> str:
        return demo_id_from_hash(self.content_hash)

    @property
    def length(self) -> int:
        return int(np.shape(self.agentview_emb)[0])


@dataclass
class FrameArrays:
    """Frames of a set of demos, sorted by (demo_id, frame_index)."""

    demo_id: np.ndarray  # (N,) str
    frame_index: np.ndarray  # (N,) int64
    demo_length: np.ndarray  # (N,) int64
    agentview: np.ndarray  # (N, Dv) float32
    eye_in_hand: np.ndarray  # (N, Dw) float32
    joint_states: np.ndarray  # (N, 7) float32
    gripper_states: np.ndarray  # (N, 2)
    ee_pos: np.ndarray  # (N, 3)
    ee_ori: np.ndarray  # (N, 3)
    actions: np.ndarray  # (N, 7)
    language: dict[str, np.ndarray] = field(default_factory=dict)  # demo_id -> (Dl,) float32
    agentview_aug: np.ndarray | None = None  # (N, n_aug, Dv) when the store has n_aug > 0
    eye_in_hand_aug: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.demo_id)

    def demo_slices(self) -> dict[str, slice]:
        """demo_id -> the slice of rows holding its frames (rows are contiguous per demo)."""
        out: dict[str, slice] = {}
        if len(self.demo_id) == 0:
            return out
        starts = np.flatnonzero(np.r_[True, self.demo_id[1:] != self.demo_id[:-1]])
        ends = np.r_[starts[1:], len(self.demo_id)]
        for s, e in zip(starts, ends):
            out[str(self.demo_id[s])] = slice(int(s), int(e))
        return out


# ---------------------------------------------------------------------------------------------
# Validation (before anything is written)
# ---------------------------------------------------------------------------------------------


def _check_array(name: str, value: Any, shape: tuple[int | None, ...], who: str) -> np.ndarray:
    if value is None:
        raise ValidationError(f"{who}: field {name!r} is missing")
    arr = np.asarray(value)
    if arr.dtype.kind not in "fiu":
        raise ValidationError(f"{who}: field {name!r} must be numeric; got dtype {arr.dtype}")
    if arr.ndim != len(shape) or any(s is not None and s != a for s, a in zip(shape, arr.shape)):
        want = "(" + ", ".join("?" if s is None else str(s) for s in shape) + ")"
        raise ValidationError(f"{who}: field {name!r} has shape {arr.shape}, expected {want}")
    if not np.isfinite(arr).all():
        raise ValidationError(f"{who}: field {name!r} contains NaN or inf")
    return arr


def _check_text(name: str, value: Any, who: str) -> str:
    if not isinstance(value, str) or not value.strip():
        raise ValidationError(f"{who}: field {name!r} must be a non-empty string; got {value!r}")
    return value


def validate_encoded_demo(
    demo: EncodedDemo,
    *,
    agentview_dim: int | None = None,
    eye_in_hand_dim: int | None = None,
    language_dim: int | None = None,
    n_aug: int = 0,
    dtype: str = "float32",
) -> None:
    """Raise ``ValidationError`` if ``demo`` cannot be stored as is (nothing is written)."""
    who = f"demo {getattr(demo, 'source_file', '?')}:{getattr(demo, 'source_demo', '?')}"
    if not isinstance(demo.content_hash, str) or not _HEX64.match(demo.content_hash):
        raise ValidationError(f"{who}: content_hash must be 64 lowercase hex chars; got {demo.content_hash!r}")
    for name in ("description", "source_file", "source_demo", "suite", GT_TASK_COLUMN,
                 "image_encoder_id", "language_encoder_id"):
        _check_text(name, getattr(demo, name), who)
    if not isinstance(demo.stage, (int, np.integer)) or demo.stage < 0:
        raise ValidationError(f"{who}: stage must be an int >= 0; got {demo.stage!r}")
    av = _check_array("agentview_emb", demo.agentview_emb, (None, agentview_dim), who)
    T = av.shape[0]
    if T < 1:
        raise ValidationError(f"{who}: a demo needs at least one frame")
    _check_array("eye_in_hand_emb", demo.eye_in_hand_emb, (T, eye_in_hand_dim), who)
    _check_array("language_emb", demo.language_emb, (language_dim,), who)
    for name, width in LOW_DIM_WIDTHS.items():
        _check_array(name, getattr(demo, name), (T, width), who)
    if n_aug > 0:
        _check_array("agentview_aug", demo.agentview_aug, (T, n_aug, av.shape[1]), who)
        _check_array("eye_in_hand_aug", demo.eye_in_hand_aug,
                     (T, n_aug, np.shape(demo.eye_in_hand_emb)[1]), who)
    elif demo.agentview_aug is not None or demo.eye_in_hand_aug is not None:
        raise ValidationError(f"{who}: augmented embeddings given but the store has n_aug = 0")
    if dtype == "float16":
        limit = float(np.finfo(np.float16).max)
        for name in ("agentview_emb", "eye_in_hand_emb", "agentview_aug", "eye_in_hand_aug"):
            value = getattr(demo, name)
            if value is not None and np.abs(value).max() > limit:
                raise ValidationError(f"{who}: field {name!r} overflows float16 (|x| > {limit})")


# ---------------------------------------------------------------------------------------------
# Arrow conversion
# ---------------------------------------------------------------------------------------------


def _fsl(values: np.ndarray, width: int, value_type: pa.DataType) -> pa.FixedSizeListArray:
    flat = np.ascontiguousarray(values).reshape(-1).astype(value_type.to_pandas_dtype(), copy=False)
    return pa.FixedSizeListArray.from_arrays(pa.array(flat, type=value_type), width)


def _to_numpy(column: pa.ChunkedArray | pa.Array, width: int) -> np.ndarray:
    """A fixed-size-list column -> (N, width) float32."""
    if isinstance(column, pa.ChunkedArray):
        column = column.combine_chunks() if column.num_chunks else pa.array([], type=column.type)
    if column.null_count:
        raise StoreError(f"vector column has {column.null_count} null rows")
    flat = column.flatten().to_numpy(zero_copy_only=False)
    return flat.reshape(-1, width).astype(np.float32, copy=False)


def _assert_complete(table: pa.Table, schema: pa.Schema, what: str) -> pa.Table:
    """Refuse a batch that misses a column or holds a null (LanceDB would silently accept nulls)."""
    missing = [f.name for f in schema if f.name not in table.column_names]
    if missing:
        raise ValidationError(f"{what}: missing column(s) {missing}")
    for name in table.column_names:
        if table.column(name).null_count:
            raise ValidationError(f"{what}: column {name!r} has {table.column(name).null_count} nulls")
    return table.select(schema.names).cast(schema)


# ---------------------------------------------------------------------------------------------
# The store
# ---------------------------------------------------------------------------------------------


class MemoryStore:
    """A LanceDB database with the ``frames`` and ``demos`` tables (see module docstring)."""

    def __init__(
        self,
        db: lancedb.DBConnection,
        uri: str,
        *,
        dtype: str | None,
        n_aug: int | None,
        index_threshold: int,
        orphan_grace_s: float,
    ) -> None:
        self._db = db
        self.uri = uri
        self._requested_dtype = dtype
        self._requested_n_aug = n_aug
        self.index_threshold = int(index_threshold)
        self.orphan_grace_s = float(orphan_grace_s)
        self._tables: dict[str, Any] = {}
        self._schemas: dict[str, pa.Schema] = {}  # our tables' schemas never change once created
        self._exists = False
        self._encoder_ids: tuple[str, str] | None = None

    # -- opening -------------------------------------------------------------------------------

    @classmethod
    def open(
        cls,
        uri: str | os.PathLike,
        *,
        dtype: str | None = None,
        create: bool = True,
        n_aug: int | None = None,
        index_threshold: int = 100_000,
        read_consistency_interval: float | None = 0.0,
        orphan_grace_s: float = ORPHAN_GRACE_S,
        storage_options: dict[str, str] | None = None,
        clean: bool = True,
    ) -> "MemoryStore":
        """Open (or with ``create`` make) the store at ``uri`` (a directory or an object-store URI).

        ``dtype``/``n_aug`` default to the existing tables' (float32 / 0 for a new store); an
        explicit value that contradicts existing tables is an error.  ``read_consistency_interval``
        (seconds; None = only on ``refresh()``) is how soon reads see other processes' commits.
        ``clean`` deletes orphan frames of crashed writes older than ``orphan_grace_s`` (pass False
        for a reader without write access).
        """
        uri = str(uri)
        if dtype is not None:
            vector_type(dtype)
        if n_aug is not None and n_aug < 0:
            raise ValidationError(f"n_aug must be >= 0; got {n_aug}")
        is_local = "://" not in uri
        if is_local and not create and not Path(uri).exists():
            raise StoreError(f"no memory store at {uri!r} (open with create=True to make one)")
        interval = None if read_consistency_interval is None else _dt.timedelta(seconds=read_consistency_interval)
        db = lancedb.connect(uri, read_consistency_interval=interval, storage_options=storage_options)
        store = cls(db, uri, dtype=dtype, n_aug=n_aug, index_threshold=index_threshold,
                    orphan_grace_s=orphan_grace_s)
        if not create and not store._has_tables():
            raise StoreError(f"memory store at {uri!r} has no {FRAMES_TABLE!r}/{DEMOS_TABLE!r} tables")
        if store._has_tables():
            store._check_requested_layout()
            if clean:
                store.clean_orphans()
        return store

    @classmethod
    def from_config(cls, cfg, **kwargs) -> "MemoryStore":
        """Open the store a ``pipeline.core.config.StoreConfig`` describes."""
        return cls.open(cfg.uri, dtype=cfg.dtype, n_aug=cfg.n_aug,
                        index_threshold=cfg.index_threshold, **kwargs)

    def _table_names(self) -> set[str]:
        try:
            return set(self._db.list_tables().tables)
        except AttributeError:  # older lancedb
            return set(self._db.table_names())

    def _has_tables(self) -> bool:
        if not self._exists:  # once both exist they stay (only _ensure_tables drops them)
            self._exists = {FRAMES_TABLE, DEMOS_TABLE} <= self._table_names()
        return self._exists

    def _schema(self, name: str) -> pa.Schema:
        if name not in self._schemas:
            self._schemas[name] = self._table(name).schema
        return self._schemas[name]

    def _table(self, name: str):
        if name not in self._tables:
            if not self._has_tables():
                raise StoreError(f"memory store at {self.uri!r} is empty (nothing ingested yet)")
            self._tables[name] = self._db.open_table(name)
        return self._tables[name]

    def _frames(self):
        return self._table(FRAMES_TABLE)

    def _demos(self):
        return self._table(DEMOS_TABLE)

    def _forget_tables(self) -> None:
        self._tables.clear()
        self._schemas.clear()
        self._exists = False

    def refresh(self) -> None:
        """See commits made by other processes since this store was opened."""
        for table in self._tables.values():
            table.checkout_latest()

    # -- layout ----------------------------------------------------------------------------------

    @property
    def dtype(self) -> str:
        if self._has_tables():
            return schema_dtype(self._schema(FRAMES_TABLE))
        return self._requested_dtype or "float32"

    @property
    def n_aug(self) -> int:
        if self._has_tables():
            schema = self._schema(FRAMES_TABLE)
            if "agentview_aug" not in schema.names:
                return 0
            return fixed_width(schema, "agentview_aug") // fixed_width(schema, "agentview_emb")
        return self._requested_n_aug or 0

    def dims(self) -> dict[str, int] | None:
        """Vector widths of the tables (None before the first ingest)."""
        if not self._has_tables():
            return None
        fs, ds = self._schema(FRAMES_TABLE), self._schema(DEMOS_TABLE)
        return {
            "agentview": fixed_width(fs, "agentview_emb"),
            "eye_in_hand": fixed_width(fs, "eye_in_hand_emb"),
            "language": fixed_width(ds, "language_emb"),
        }

    def _check_requested_layout(self) -> None:
        if self._requested_dtype is not None and self._requested_dtype != self.dtype:
            raise StoreError(
                f"store {self.uri!r} holds {self.dtype} vectors; opened with dtype={self._requested_dtype!r}"
            )
        if self._requested_n_aug is not None and self._requested_n_aug != self.n_aug:
            raise StoreError(
                f"store {self.uri!r} holds n_aug={self.n_aug}; opened with n_aug={self._requested_n_aug}"
            )

    def _encoder_ids_from_table(self) -> tuple[str, str] | None:
        if self._encoder_ids is None and self._has_tables():
            rows = (self._demos().search().select(["image_encoder_id", "language_encoder_id"])
                    .limit(1).to_arrow())
            if rows.num_rows:
                self._encoder_ids = (rows["image_encoder_id"][0].as_py(),
                                     rows["language_encoder_id"][0].as_py())
        return self._encoder_ids

    @property
    def image_encoder_id(self) -> str | None:
        ids = self._encoder_ids_from_table()
        return ids[0] if ids else None

    @property
    def language_encoder_id(self) -> str | None:
        ids = self._encoder_ids_from_table()
        return ids[1] if ids else None

    def check_encoders(self, image_encoder_id: str, language_encoder_id: str) -> None:
        """Raise ``EncoderMismatchError`` if the tables hold vectors of other encoders."""
        ids = self._encoder_ids_from_table()
        if ids is None:
            return
        if ids[0] != image_encoder_id:
            raise EncoderMismatchError(
                f"store {self.uri!r} holds image embeddings of {ids[0]!r}; got {image_encoder_id!r}"
            )
        if ids[1] != language_encoder_id:
            raise EncoderMismatchError(
                f"store {self.uri!r} holds language embeddings of {ids[1]!r}; got {language_encoder_id!r}"
            )

    def _ensure_tables(self, demo: EncodedDemo) -> None:
        """Create the tables from the first demo's widths; check widths of later demos."""
        dv, dw, dl = demo.agentview_emb.shape[1], demo.eye_in_hand_emb.shape[1], demo.language_emb.shape[0]
        if self._has_tables():
            have = self.dims()
            want = {"agentview": dv, "eye_in_hand": dw, "language": dl}
            if have == want:
                return
            if self._demos().count_rows() > 0:
                raise EncoderMismatchError(
                    f"store {self.uri!r} holds vectors of widths {have}; demo {demo.source_file}:"
                    f"{demo.source_demo} has {want} (a different encoder?)"
                )
            # No committed demo: the tables only hold orphans of a crashed first write.
            for name in (FRAMES_TABLE, DEMOS_TABLE):
                self._db.drop_table(name)
            self._forget_tables()
        dtype = self._requested_dtype or "float32"
        n_aug = self._requested_n_aug or 0
        self._db.create_table(FRAMES_TABLE, schema=frames_model(dv, dw, n_aug, dtype).to_arrow_schema(),
                              exist_ok=True)
        self._db.create_table(DEMOS_TABLE, schema=demos_model(dv, dl).to_arrow_schema(), exist_ok=True)
        self._forget_tables()
        self._check_requested_layout()
        if self.dims() != {"agentview": dv, "eye_in_hand": dw, "language": dl}:
            raise EncoderMismatchError(f"store {self.uri!r} was created concurrently with other widths")

    # -- writing ---------------------------------------------------------------------------------

    def has_content_hash(self, content_hash: str) -> bool:
        if not self._has_tables():
            return False
        return self._demos().count_rows(f"content_hash = {_sql_str(content_hash)}") > 0

    def content_hashes(self) -> set[str]:
        if not self._has_tables():
            return set()
        rows = self._demos().search().select(["content_hash"]).limit(None).to_arrow()
        return set(rows["content_hash"].to_pylist())

    def validate(self, demo: EncodedDemo) -> None:
        """All checks ``add_demo`` makes before writing (widths, values, encoder ids)."""
        dims = self.dims() or {}
        validate_encoded_demo(
            demo,
            agentview_dim=dims.get("agentview"),
            eye_in_hand_dim=dims.get("eye_in_hand"),
            language_dim=dims.get("language"),
            n_aug=self.n_aug,
            dtype=self.dtype,
        )
        self.check_encoders(demo.image_encoder_id, demo.language_encoder_id)

    def _validate_batch(self, demos: Sequence[EncodedDemo]) -> None:
        """``validate`` for many demos: the table layout and encoder ids are read once."""
        dims = self.dims() or {}
        n_aug, dtype = self.n_aug, self.dtype
        for demo in demos:
            validate_encoded_demo(demo, agentview_dim=dims.get("agentview"),
                                  eye_in_hand_dim=dims.get("eye_in_hand"),
                                  language_dim=dims.get("language"), n_aug=n_aug, dtype=dtype)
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
        present = self.content_hashes() if self._has_tables() else set()
        todo = [d for i, d in enumerate(demos)
                if first[d.content_hash] == i and d.content_hash not in present]
        if not todo:
            return [False] * len(demos)
        self._ensure_tables(todo[0])
        self._validate_batch(todo)  # widths of freshly created tables (maybe by a concurrent creator)
        write_ids = {d.content_hash: uuid.uuid4().hex for d in todo}
        # Frames of earlier crashed attempts at these demos stay invisible (other write ids) until
        # clean_orphans removes them.  Deleting them here by demo_id would race a concurrent writer
        # of the same demo and could delete the frames its commit names.
        self._write_frames(todo, write_ids)
        self._commit_demo_rows(todo, write_ids)
        committed = set(self._demo_rows([d.demo_id for d in todo], ["write_id"])["write_id"].to_pylist())
        lost = [w for w in write_ids.values() if w not in committed]
        if lost:  # a concurrent writer committed the same content first: drop our copies
            self._frames().delete(_in_list("write_id", lost))
        return [first[d.content_hash] == i and write_ids.get(d.content_hash) in committed
                for i, d in enumerate(demos)]

    def _frame_table(self, demo: EncodedDemo, write_id: str) -> pa.Table:
        schema = self._schema(FRAMES_TABLE)
        vt = schema.field("agentview_emb").type.value_type
        T = demo.length
        dv, dw = demo.agentview_emb.shape[1], demo.eye_in_hand_emb.shape[1]
        columns: dict[str, Any] = {
            "demo_id": pa.array([demo.demo_id] * T, pa.string()),
            "write_id": pa.array([write_id] * T, pa.string()),
            "written_at": pa.array(np.full(T, time.time()), pa.float64()),
            "frame_index": pa.array(np.arange(T, dtype=np.int64)),
            "demo_length": pa.array(np.full(T, T, dtype=np.int64)),
            "agentview_emb": _fsl(demo.agentview_emb, dv, vt),
            "eye_in_hand_emb": _fsl(demo.eye_in_hand_emb, dw, vt),
            "image_encoder_id": pa.array([demo.image_encoder_id] * T, pa.string()),
        }
        for name, width in LOW_DIM_WIDTHS.items():
            columns[name] = _fsl(getattr(demo, name), width, pa.float32())
        if self.n_aug > 0:
            columns["agentview_aug"] = _fsl(demo.agentview_aug, self.n_aug * dv, vt)
            columns["eye_in_hand_aug"] = _fsl(demo.eye_in_hand_aug, self.n_aug * dw, vt)
        return _assert_complete(pa.table(columns), schema, f"frames of {demo.demo_id}")

    def _write_frames(self, demos: Sequence[EncodedDemo], write_ids: dict[str, str]) -> None:
        self._frames().add(pa.concat_tables(
            [self._frame_table(d, write_ids[d.content_hash]) for d in demos]))

    def _commit_demo_rows(self, demos: Sequence[EncodedDemo], write_ids: dict[str, str]) -> None:
        """The commit: one insert-if-absent of the demos rows (keyed on content hash)."""
        rows = pa.concat_tables([self._demo_row(d, write_ids[d.content_hash]) for d in demos])
        self._demos().merge_insert("content_hash").when_not_matched_insert_all().execute(rows)

    def _demo_row(self, demo: EncodedDemo, write_id: str) -> pa.Table:
        schema = self._schema(DEMOS_TABLE)
        row = {
            "demo_id": [demo.demo_id],
            "write_id": [write_id],
            "content_hash": [demo.content_hash],
            "description": [demo.description],
            "language_emb": _fsl(demo.language_emb[None], demo.language_emb.shape[0], pa.float32()),
            "scene_key": _fsl(demo.agentview_emb[:1], demo.agentview_emb.shape[1], pa.float32()),
            "length": [demo.length],
            "stage": [int(demo.stage)],
            "source_file": [demo.source_file],
            "source_demo": [demo.source_demo],
            "suite": [demo.suite],
            GT_TASK_COLUMN: [demo.gt_task],
            "in_memory": [False],
            "image_encoder_id": [demo.image_encoder_id],
            "language_encoder_id": [demo.language_encoder_id],
            "n_aug": [self.n_aug],
            "ingested_at": [time.time()],
        }
        return _assert_complete(pa.table(row), schema, f"demos row of {demo.demo_id}")

    def clean_orphans(self, grace_s: float | None = None) -> int:
        """Delete frames no committed demo names, older than ``grace_s``; returns rows deleted."""
        if not self._has_tables():
            return 0
        grace = self.orphan_grace_s if grace_s is None else grace_s
        demos = self._demos().search().select(["write_id", "length"]).limit(None).to_arrow()
        committed_frames = int(pc.sum(demos["length"]).as_py() or 0)
        if self._frames().count_rows() == committed_frames:
            return 0  # the common case, without scanning the frames
        frames = self._frames().search().select(["write_id", "written_at"]).limit(None).to_arrow()
        committed = pa.array(demos["write_id"].to_pylist(), pa.string())
        orphan = pc.invert(pc.is_in(frames["write_id"], value_set=committed))
        old = pc.less(frames["written_at"], time.time() - grace)
        doomed = sorted(set(pc.filter(frames["write_id"], pc.and_(orphan, old)).to_pylist()))
        if not doomed:
            return 0
        before = self._frames().count_rows()
        self._frames().delete(_in_list("write_id", doomed))
        return before - self._frames().count_rows()

    def optimize(self) -> None:
        """Compact the many small fragments per-demo appends leave (faster scans).

        A compaction that loses a commit race to another process's compaction is skipped: the
        data is committed either way and the winner has compacted the table.
        """
        if self._has_tables():
            for name in (FRAMES_TABLE, DEMOS_TABLE):
                try:
                    self._table(name).optimize()
                except RuntimeError as exc:
                    if "commit conflict" not in str(exc).lower():
                        raise

    # -- reading ---------------------------------------------------------------------------------

    def __len__(self) -> int:
        """Committed demos."""
        return self._demos().count_rows() if self._has_tables() else 0

    def __bool__(self) -> bool:  # an empty store is still a store (``store or default`` must not open another)
        return True

    def demo_ids(self, *, stage: int | None = None, in_memory: bool | None = None) -> list[str]:
        """Committed demo ids (sorted), optionally of one arrival stage and/or of the memory M."""
        if not self._has_tables():
            return []
        clauses = []
        if stage is not None:
            clauses.append(f"stage = {int(stage)}")
        if in_memory is not None:
            clauses.append("in_memory = true" if in_memory else "in_memory = false")
        query = self._demos().search().select(["demo_id"]).limit(None)
        if clauses:
            query = query.where(" AND ".join(clauses))
        return sorted(query.to_arrow()["demo_id"].to_pylist())

    def stages(self) -> list[int]:
        if not self._has_tables():
            return []
        rows = self._demos().search().select(["stage"]).limit(None).to_arrow()
        return sorted(set(rows["stage"].to_pylist()))

    def demos_frame(self, columns: Sequence[str] | None = None):
        """The demos table as a DataFrame.  ``gt_task`` (metrics only) is left out unless named."""
        if not self._has_tables():
            raise StoreError(f"memory store at {self.uri!r} is empty (nothing ingested yet)")
        names = self._demos().schema.names
        if columns is None:
            columns = [n for n in names if n != GT_TASK_COLUMN]
        unknown = [c for c in columns if c not in names]
        if unknown:
            raise ValidationError(f"demos table has no column(s) {unknown}; columns: {names}")
        table = self._demos().search().select(list(columns)).limit(None).to_arrow()
        frame = table.select(list(columns)).to_pandas()
        return frame.sort_values("demo_id").reset_index(drop=True) if "demo_id" in columns else frame

    def _demo_rows(self, demo_ids: Sequence[str], columns: Sequence[str]) -> pa.Table:
        ids = sorted(set(demo_ids))
        rows = (self._demos().search().where(_in_list("demo_id", ids))
                .select(["demo_id", *columns]).limit(None).to_arrow())
        missing = sorted(set(ids) - set(rows["demo_id"].to_pylist()))
        if missing:
            raise StoreError(f"store {self.uri!r} has no committed demo(s) {missing[:5]}"
                             f"{' ...' if len(missing) > 5 else ''}")
        return rows

    def load_frames(self, demo_ids: Sequence[str]) -> FrameArrays:
        """All frames of ``demo_ids`` in one scan, sorted by (demo_id, frame_index)."""
        dims = self.dims()
        if dims is None:
            raise StoreError(f"memory store at {self.uri!r} is empty (nothing ingested yet)")
        n_aug = self.n_aug
        columns = ["demo_id", "frame_index", "demo_length", "agentview_emb", "eye_in_hand_emb",
                   *LOW_DIM_WIDTHS]
        if n_aug:
            columns += ["agentview_aug", "eye_in_hand_aug"]
        if len(demo_ids) == 0:
            empty = {c: np.zeros((0, w), np.float32) for c, w in LOW_DIM_WIDTHS.items()}
            return FrameArrays(
                demo_id=np.zeros(0, dtype=object), frame_index=np.zeros(0, np.int64),
                demo_length=np.zeros(0, np.int64),
                agentview=np.zeros((0, dims["agentview"]), np.float32),
                eye_in_hand=np.zeros((0, dims["eye_in_hand"]), np.float32), **empty,
                agentview_aug=np.zeros((0, n_aug, dims["agentview"]), np.float32) if n_aug else None,
                eye_in_hand_aug=np.zeros((0, n_aug, dims["eye_in_hand"]), np.float32) if n_aug else None,
            )
        demos = self._demo_rows(demo_ids, ["write_id", "length", "language_emb"])
        # Only frames a commit marker names are visible (see the module docstring).
        table = (self._frames().search().where(_in_list("write_id", demos["write_id"].to_pylist()))
                 .select(columns).limit(None).to_arrow())
        ids = np.asarray(table["demo_id"].to_pylist(), dtype=object)
        frame_index = table["frame_index"].to_numpy()
        order = np.lexsort((frame_index, ids.astype(str)))
        ids, frame_index = ids[order], frame_index[order]
        expected = dict(zip(demos["demo_id"].to_pylist(), demos["length"].to_pylist()))
        got_ids, counts = np.unique(ids.astype(str), return_counts=True)
        got = dict(zip(got_ids.tolist(), counts.tolist()))
        for demo_id, length in expected.items():
            if got.get(demo_id, 0) != length:
                raise StoreError(f"demo {demo_id} has {got.get(demo_id, 0)} frames in {self.uri!r}, "
                                 f"its demos row says {length}")
        want_index = np.concatenate([np.arange(expected[d]) for d in sorted(expected)])
        if not np.array_equal(frame_index, want_index):
            raise StoreError(f"frame indices of some of {sorted(expected)[:3]}... are not 0..T-1 "
                             f"in {self.uri!r}")

        def vec(name: str, width: int) -> np.ndarray:
            return _to_numpy(table[name], width)[order]

        language = {
            demo_id: emb for demo_id, emb in zip(
                demos["demo_id"].to_pylist(), _to_numpy(demos["language_emb"], dims["language"]))
        }
        return FrameArrays(
            demo_id=ids,
            frame_index=frame_index.astype(np.int64),
            demo_length=table["demo_length"].to_numpy()[order].astype(np.int64),
            agentview=vec("agentview_emb", dims["agentview"]),
            eye_in_hand=vec("eye_in_hand_emb", dims["eye_in_hand"]),
            language=language,
            agentview_aug=(vec("agentview_aug", n_aug * dims["agentview"])
                           .reshape(-1, n_aug, dims["agentview"]) if n_aug else None),
            eye_in_hand_aug=(vec("eye_in_hand_aug", n_aug * dims["eye_in_hand"])
                             .reshape(-1, n_aug, dims["eye_in_hand"]) if n_aug else None),
            **{name: vec(name, width) for name, width in LOW_DIM_WIDTHS.items()},
        )

    # -- the memory M ----------------------------------------------------------------------------

    def add_to_memory(self, stage_demo_ids: Sequence[str], n_per_stage: int = 8, seed: int = 0) -> list[str]:
        """Put ``n_per_stage`` demos drawn at random (seeded) from ``stage_demo_ids`` into M.

        The draw depends on the set of ids, not their order.  Returns the chosen ids, sorted.
        """
        if n_per_stage < 0:
            raise ValidationError(f"n_per_stage must be >= 0; got {n_per_stage}")
        pool = sorted(set(stage_demo_ids))
        if not pool or n_per_stage == 0:
            return []
        self._demo_rows(pool, [])  # every id must be a committed demo
        rng = np.random.default_rng(seed)
        n = min(n_per_stage, len(pool))
        chosen = sorted(pool[i] for i in rng.choice(len(pool), size=n, replace=False))
        self._demos().update(where=_in_list("demo_id", chosen), values={"in_memory": True})
        return chosen

    def clear_memory(self) -> None:
        """Empty M (demos stay in the store)."""
        if self._has_tables():
            self._demos().update(where="in_memory = true", values={"in_memory": False})

    def memory_size(self) -> int:
        return self._demos().count_rows("in_memory = true") if self._has_tables() else 0

    # -- retrieval -------------------------------------------------------------------------------

    def has_index(self) -> bool:
        columns = set()
        for index in self._demos().list_indices():
            columns.update(index.columns)
        return {"scene_key", "language_emb"} <= columns

    def ensure_index(self, *, force: bool = False, num_partitions: int | None = None,
                     num_sub_vectors: int | None = None) -> bool:
        """Build IVF_PQ indices on both retrieval columns when the demos table passes
        ``index_threshold`` rows (or ``force``).  Returns whether an index exists afterwards."""
        if not self._has_tables():
            return False
        rows = self._demos().count_rows()
        if self.has_index():
            return True
        if not force and rows <= self.index_threshold:
            return False
        if rows < 256:
            raise StoreError(f"an IVF_PQ index needs at least 256 rows; demos has {rows}")
        parts = num_partitions or max(1, min(1024, int(np.sqrt(rows))))
        for column in ("scene_key", "language_emb"):
            dim = fixed_width(self._demos().schema, column)
            wanted = num_sub_vectors or max(1, dim // 16)
            subs = max(s for s in range(1, min(wanted, dim) + 1) if dim % s == 0)
            self._demos().create_index(column, config=IvfPq(distance_type="l2", num_partitions=parts,
                                                            num_sub_vectors=subs), replace=True)
        return True

    def _memory_vectors(self, where: str | None = None) -> tuple[list[str], np.ndarray, np.ndarray]:
        query = self._demos().search().where("in_memory = true" if where is None else where)
        rows = query.select(["demo_id", "scene_key", "language_emb"]).limit(None).to_arrow()
        dims = self.dims()
        return (rows["demo_id"].to_pylist(), _to_numpy(rows["scene_key"], dims["agentview"]),
                _to_numpy(rows["language_emb"], dims["language"]))

    def _column_candidates(self, column: str, query: np.ndarray, c: int, *, exact: bool,
                           nprobes: int, refine_factor: int) -> pa.Table:
        search = (self._demos().search(query, vector_column_name=column)
                  .where("in_memory = true", prefilter=True)
                  .select(["demo_id", "scene_key", "language_emb", "_distance"]).limit(c))
        if exact:
            search = search.bypass_vector_index()
        else:
            search = search.nprobes(nprobes).refine_factor(refine_factor)
        return search.to_arrow()

    def retrieve(
        self,
        scene_emb: np.ndarray,
        lang_emb: np.ndarray,
        k: int = 8,
        alpha_v: float = 1.0,
        alpha_l: float = 0.5,
        *,
        exact: bool | None = None,
        n_candidates: int | None = None,
        nprobes: int = 20,
        refine_factor: int = 10,
    ) -> list[Retrieved]:
        """The k demos of M with the smallest D_R (``store.search``), with their distances.

        Candidates: LanceDB top-c vector searches on ``scene_key`` and on ``language_emb``
        (prefiltered to M), united and re-ranked exactly.  With ``exact`` (the default unless an
        ANN index exists) the searches are flat and c grows until ``union_bound_is_exact`` proves
        that no demo outside the union can be in the top-k, so the result equals
        ``store.search.brute_force_top_k`` over M.  With an index the searches are
        approximate (IVF_PQ, ``nprobes``, ``refine_factor``); measure with ``index_recall``.
        """
        if k < 1:
            raise ValidationError(f"k must be >= 1; got {k}")
        dims = self.dims()
        if dims is None:
            raise StoreError(f"memory store at {self.uri!r} is empty (nothing ingested yet)")
        scene_q = np.asarray(scene_emb, dtype=np.float32).reshape(-1)
        lang_q = np.asarray(lang_emb, dtype=np.float32).reshape(-1)
        if scene_q.shape[0] != dims["agentview"] or lang_q.shape[0] != dims["language"]:
            raise ValidationError(
                f"retrieve: query widths ({scene_q.shape[0]}, {lang_q.shape[0]}) != store widths "
                f"({dims['agentview']}, {dims['language']})"
            )
        if not (np.isfinite(scene_q).all() and np.isfinite(lang_q).all()):
            raise ValidationError("retrieve: query contains NaN or inf")
        m = self.memory_size()
        if m == 0:
            raise StoreError(f"the memory M of {self.uri!r} is empty; call add_to_memory first")
        k = min(k, m)
        if exact is None:
            # Past index_threshold demos the ANN index is built once (then used); below, exact.
            if len(self) > self.index_threshold:
                self.ensure_index()
            exact = not self.has_index()
        columns = [(col, q, a) for col, q, a in (("scene_key", scene_q, alpha_v), ("language_emb", lang_q, alpha_l))
                   if a > 0]
        if not columns:  # both weights zero: every demo is at distance 0, order by id
            columns = [("scene_key", scene_q, 0.0)]
        c = n_candidates or max(4 * k, 64)
        while True:
            if exact and c >= m:
                ids, keys, langs = self._memory_vectors()
                break
            found = [self._column_candidates(col, q, c, exact=exact, nprobes=nprobes,
                                             refine_factor=refine_factor) for col, q, _ in columns]
            union = pa.concat_tables([f.drop_columns(["_distance"]) for f in found])
            _, first = np.unique(np.asarray(union["demo_id"].to_pylist(), dtype=str), return_index=True)
            union = union.take(pa.array(np.sort(first)))
            ids = union["demo_id"].to_pylist()
            keys = _to_numpy(union["scene_key"], dims["agentview"])
            langs = _to_numpy(union["language_emb"], dims["language"])
            if not exact:
                break
            d_r, _, _ = retrieval_distance(keys, langs, scene_q, lang_q, alpha_v, alpha_l)
            kth = float(np.sort(d_r)[k - 1]) if len(d_r) >= k else np.inf
            thresholds = [
                (a, float(np.sqrt(np.max(f["_distance"].to_numpy()))) if f.num_rows >= c else np.inf)
                for (_, _, a), f in zip(columns, found)
            ]
            if union_bound_is_exact(kth, thresholds):
                break
            c *= 4
        d_r, d_v, d_l = retrieval_distance(keys, langs, scene_q, lang_q, alpha_v, alpha_l)
        order = rank_by_distance(d_r, ids, k)
        return [Retrieved(str(ids[i]), float(d_r[i]), float(d_v[i]), float(d_l[i])) for i in order]

    def index_recall(self, scene_queries: np.ndarray, lang_queries: np.ndarray, k: int = 8,
                     alpha_v: float = 1.0, alpha_l: float = 0.5, **ann_kwargs) -> float:
        """Mean recall@k of the ANN retrieval against the exact one over the given queries."""
        recalls = []
        for s, q in zip(scene_queries, lang_queries):
            approx = self.retrieve(s, q, k, alpha_v, alpha_l, exact=False, **ann_kwargs)
            exact = self.retrieve(s, q, k, alpha_v, alpha_l, exact=True)
            recalls.append(recall_at_k([r.demo_id for r in approx], [r.demo_id for r in exact]))
        return float(np.mean(recalls))

    # -- metrics (the only readers of gt_task) ---------------------------------------------------

    def gt_tasks_for_metrics(self, demo_ids: Sequence[str]) -> list[str]:
        """METRICS ONLY: the ground-truth task label of each demo, in the given order."""
        rows = self._demo_rows(demo_ids, [GT_TASK_COLUMN])
        label = dict(zip(rows["demo_id"].to_pylist(), rows[GT_TASK_COLUMN].to_pylist()))
        return [label[d] for d in demo_ids]

    def retrieval_accuracy(self, retrieved_ids: Sequence[str], deployment_task: str) -> float:
        """METRIC ONLY: fraction of retrieved demos whose gt_task is the deployment task."""
        return _retrieval_accuracy(self.gt_tasks_for_metrics(list(retrieved_ids)), deployment_task)

    # -- inspection ------------------------------------------------------------------------------

    def bytes_on_disk(self) -> dict[str, int]:
        """Bytes per table: the files under the table's directory for a local store (all kept
        versions), else the live data size LanceDB reports."""
        out: dict[str, int] = {}
        if not self._has_tables():
            return out
        for name in (FRAMES_TABLE, DEMOS_TABLE):
            folder = Path(self.uri) / f"{name}.lance"
            if "://" not in self.uri and folder.is_dir():
                out[name] = sum(p.stat().st_size for p in folder.rglob("*") if p.is_file())
            else:
                out[name] = int(self._table(name).stats()["total_bytes"])
        return out

    def data_bytes(self) -> dict[str, int]:
        """Bytes of the live data files of each table's current version (no old versions)."""
        if not self._has_tables():
            return {}
        return {name: int(self._table(name).stats()["total_bytes"]) for name in (FRAMES_TABLE, DEMOS_TABLE)}

    def stats(self) -> dict:
        """Rows, demos, memory size per stage, bytes on disk, encoder ids, layout."""
        if not self._has_tables():
            return {"uri": self.uri, "demos": 0, "frames": 0, "memory": 0, "memory_per_stage": {},
                    "demos_per_stage": {}, "bytes_on_disk": {}, "image_encoder_id": None,
                    "language_encoder_id": None}
        demos = self._demos().search().select(["stage", "in_memory", "length"]).limit(None).to_arrow()
        stages = demos["stage"].to_numpy()
        in_mem = np.asarray(demos["in_memory"].to_pylist(), dtype=bool)
        committed_frames = int(demos["length"].to_numpy().sum()) if demos.num_rows else 0
        frame_rows = self._frames().count_rows()
        disk = self.bytes_on_disk()
        live = self.data_bytes()
        return {
            "uri": self.uri,
            "demos": int(demos.num_rows),
            "frames": committed_frames,
            "frame_rows": frame_rows,  # > frames while uncommitted/orphan frames exist
            "memory": int(in_mem.sum()),
            "demos_per_stage": {int(s): int((stages == s).sum()) for s in np.unique(stages)},
            "memory_per_stage": {int(s): int(in_mem[stages == s].sum()) for s in np.unique(stages)},
            "bytes_on_disk": disk,
            "data_bytes": live,
            "bytes_per_frame": (live[FRAMES_TABLE] / committed_frames) if committed_frames else None,
            "dtype": self.dtype,
            "n_aug": self.n_aug,
            "dims": self.dims(),
            "image_encoder_id": self.image_encoder_id,
            "language_encoder_id": self.language_encoder_id,
            "has_index": self.has_index(),
        }

    def sql(self, query: str):
        """Read-only DuckDB SQL over the ``demos`` and ``frames`` tables (see ``store.sql``)."""
        from store.sql import run_sql

        return run_sql(self, query)

    def arrow_table(self, name: str, columns: Sequence[str] | None = None) -> pa.Table:
        """A table's committed rows as Arrow (frames: only frames a demos row names)."""
        if name not in (FRAMES_TABLE, DEMOS_TABLE):
            raise StoreError(f"no table {name!r}; tables: {FRAMES_TABLE}, {DEMOS_TABLE}")
        wanted = list(columns) if columns is not None else self._table(name).schema.names
        select = wanted if name != FRAMES_TABLE or "write_id" in wanted else [*wanted, "write_id"]
        table = self._table(name).search().select(select).limit(None).to_arrow()
        if name == FRAMES_TABLE:
            committed = self._demos().search().select(["write_id"]).limit(None).to_arrow()["write_id"]
            table = table.filter(pc.is_in(table["write_id"], value_set=committed.combine_chunks()))
        return table.select(wanted)
