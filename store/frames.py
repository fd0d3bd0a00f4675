"""Reads of committed rows: the frames of given demos as arrays, a whole table as Arrow.

Only frames that a ``demos`` row (the commit marker) names by its ``write_id`` are ever read, so
the frames of a write that crashed before its commit stay invisible.  ``load_frames`` reads all
frames of a set of demos in one scan and checks them against their ``demos`` rows (every frame
there, indices 0..T-1); the result is sorted by (demo_id, frame_index).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from pipeline.core.errors import StoreError
from store.arrow import in_list, to_numpy
from store.codec import column_layout
from store.schema import DEMOS_TABLE, FRAMES_TABLE, LOW_DIM_WIDTHS
from store.tables import StoreTables
from store.types import FrameArrays


def _empty_frames(dims: dict[str, int], n_aug: int) -> FrameArrays:
    empty = {c: np.zeros((0, w), np.float32) for c, w in LOW_DIM_WIDTHS.items()}
    return FrameArrays(
        demo_id=np.zeros(0, dtype=object), frame_index=np.zeros(0, np.int64),
        demo_length=np.zeros(0, np.int64),
        agentview=np.zeros((0, dims["agentview"]), np.float32),
        eye_in_hand=np.zeros((0, dims["eye_in_hand"]), np.float32), **empty,
        agentview_aug=np.zeros((0, n_aug, dims["agentview"]), np.float32) if n_aug else None,
        eye_in_hand_aug=np.zeros((0, n_aug, dims["eye_in_hand"]), np.float32) if n_aug else None,
    )


def load_frames(tables: StoreTables, demo_ids: Sequence[str]) -> FrameArrays:
    """All frames of ``demo_ids`` in one scan, sorted by (demo_id, frame_index)."""
    dims = tables.dims()
    if dims is None:
        raise StoreError(f"memory store at {tables.uri!r} is empty (nothing ingested yet)")
    n_aug = tables.n_aug
    columns = ["demo_id", "frame_index", "demo_length", "agentview_emb", "eye_in_hand_emb", *LOW_DIM_WIDTHS]
    if n_aug:
        columns += ["agentview_aug", "eye_in_hand_aug"]
    if len(demo_ids) == 0:
        return _empty_frames(dims, n_aug)
    demos = tables.rows(demo_ids, ["write_id", "length", "language_emb"])
    # Only frames a commit marker names are visible (see the module docstring).
    table = (tables.frames().search().where(in_list("write_id", demos["write_id"].to_pylist()))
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
            raise StoreError(f"demo {demo_id} has {got.get(demo_id, 0)} frames in {tables.uri!r}, "
                             f"its demos row says {length}")
    want_index = np.concatenate([np.arange(expected[d]) for d in sorted(expected)])
    if not np.array_equal(frame_index, want_index):
        raise StoreError(f"frame indices of some of {sorted(expected)[:3]}... are not 0..T-1 "
                         f"in {tables.uri!r}")

    def vec(name: str, width: int) -> np.ndarray:
        return to_numpy(table[name], width)[order]

    def embeddings(name: str) -> np.ndarray:
        """An embedding column of any format, decoded to float32 rows (every vector of a row)."""
        field = tables.schema(FRAMES_TABLE).field(name)
        layout = column_layout(field)
        if not layout.format.quantised:
            return vec(name, field.type.list_size)
        width = layout.format.column_width(layout.dim)
        raw = to_numpy(table[name], field.type.list_size, np.uint8)[order]
        decoded = layout.format.decode(raw.reshape(-1, width), layout.dim, layout.value_range)
        return decoded.reshape(len(raw), -1)

    language = {
        demo_id: emb for demo_id, emb in zip(
            demos["demo_id"].to_pylist(), to_numpy(demos["language_emb"], dims["language"]))
    }
    return FrameArrays(
        demo_id=ids,
        frame_index=frame_index.astype(np.int64),
        demo_length=table["demo_length"].to_numpy()[order].astype(np.int64),
        agentview=embeddings("agentview_emb"),
        eye_in_hand=embeddings("eye_in_hand_emb"),
        language=language,
        agentview_aug=(embeddings("agentview_aug").reshape(-1, n_aug, dims["agentview"])
                       if n_aug else None),
        eye_in_hand_aug=(embeddings("eye_in_hand_aug").reshape(-1, n_aug, dims["eye_in_hand"])
                         if n_aug else None),
        **{name: vec(name, width) for name, width in LOW_DIM_WIDTHS.items()},
    )


def committed_rows(tables: StoreTables, name: str, columns: Sequence[str] | None = None) -> pa.Table:
    """A table's committed rows as Arrow (frames: only frames a demos row names)."""
    if name not in (FRAMES_TABLE, DEMOS_TABLE):
        raise StoreError(f"no table {name!r}; tables: {FRAMES_TABLE}, {DEMOS_TABLE}")
    wanted = list(columns) if columns is not None else tables.table(name).schema.names
    select = wanted if name != FRAMES_TABLE or "write_id" in wanted else [*wanted, "write_id"]
    table = tables.table(name).search().select(select).limit(None).to_arrow()
    if name == FRAMES_TABLE:
        committed = tables.demos().search().select(["write_id"]).limit(None).to_arrow()["write_id"]
        table = table.filter(pc.is_in(table["write_id"], value_set=committed.combine_chunks()))
    return table.select(wanted)
