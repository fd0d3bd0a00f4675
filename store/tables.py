"""One memory store's LanceDB connection and its two tables: handles, layout, committed rows by id.

``StoreTables`` owns the connection, opens the ``frames`` and ``demos`` tables lazily, creates them
from the first demo's vector widths (``ensure``), and reads the layout back from their schemas:
widths (``dims``), frame dtype (``store.codec`` format) and its value range, ``n_aug``, and the
encoder ids of the stored vectors.  A layout
asked for when the store was opened that contradicts the tables is an error.  Rows read by id go
through the ``demos`` table, the commit marker (``rows``, ``ids``): a demo without its row is not
in the store.  The writers (``store.memory``), the vector search (``store.vector_search``), the
SQL view (``store.sql``) and the statistics (``store.stats``) all work on these handles.
"""

from __future__ import annotations

import datetime as _dt
import os
from collections.abc import Sequence
from typing import Any

import lancedb
import pyarrow as pa

from pipeline.core.errors import EncoderMismatchError, StoreError
from store.arrow import in_list
from store.codec import column_layout
from store.schema import DEMOS_TABLE, FRAMES_TABLE, demos_model, fixed_width, frames_schema, schema_dtype


class StoreTables:
    """The ``frames`` and ``demos`` tables of the store at ``uri`` (see the module docstring)."""

    def __init__(self, db: lancedb.DBConnection, uri: str, *, dtype: str | None, n_aug: int | None) -> None:
        self.db = db
        self.uri = uri
        self.requested_dtype = dtype
        self.requested_n_aug = n_aug
        self._tables: dict[str, Any] = {}
        self._schemas: dict[str, pa.Schema] = {}  # our tables' schemas never change once created
        self._exist = False
        self._encoder_ids: tuple[str, str] | None = None

    @classmethod
    def connect(cls, uri: str | os.PathLike, *, dtype: str | None, n_aug: int | None,
                read_consistency_interval: float | None,
                storage_options: dict[str, str] | None) -> "StoreTables":
        """Connect to the database at ``uri``; ``read_consistency_interval`` in seconds (None =
        only on ``refresh()``)."""
        interval = None if read_consistency_interval is None else _dt.timedelta(seconds=read_consistency_interval)
        db = lancedb.connect(str(uri), read_consistency_interval=interval, storage_options=storage_options)
        return cls(db, str(uri), dtype=dtype, n_aug=n_aug)

    # -- handles ---------------------------------------------------------------------------------

    def names(self) -> set[str]:
        """The names of the database's tables (ours and any other)."""
        try:
            return set(self.db.list_tables().tables)
        except AttributeError:  # older lancedb
            return set(self.db.table_names())

    def exist(self) -> bool:
        """Whether both tables exist (before the first ingest they do not)."""
        if not self._exist:  # once both exist they stay (only ``ensure`` drops them)
            self._exist = {FRAMES_TABLE, DEMOS_TABLE} <= self.names()
        return self._exist

    def table(self, name: str):
        if name not in self._tables:
            if not self.exist():
                raise StoreError(f"memory store at {self.uri!r} is empty (nothing ingested yet)")
            self._tables[name] = self.db.open_table(name)
        return self._tables[name]

    def frames(self):
        return self.table(FRAMES_TABLE)

    def demos(self):
        return self.table(DEMOS_TABLE)

    def schema(self, name: str) -> pa.Schema:
        if name not in self._schemas:
            self._schemas[name] = self.table(name).schema
        return self._schemas[name]

    def forget(self) -> None:
        """Drop the cached handles and schemas (after the tables were created or dropped)."""
        self._tables.clear()
        self._schemas.clear()
        self._exist = False

    def refresh(self) -> None:
        """See commits made by other processes since the tables were opened."""
        for table in self._tables.values():
            table.checkout_latest()

    # -- layout ----------------------------------------------------------------------------------

    @property
    def dtype(self) -> str:
        if self.exist():
            return schema_dtype(self.schema(FRAMES_TABLE))
        return self.requested_dtype or "float32"

    @property
    def n_aug(self) -> int:
        if self.exist():
            schema = self.schema(FRAMES_TABLE)
            if "agentview_aug" not in schema.names:
                return 0
            return fixed_width(schema, "agentview_aug") // fixed_width(schema, "agentview_emb")
        return self.requested_n_aug or 0

    def dims(self) -> dict[str, int] | None:
        """Vector widths of the tables (None before the first ingest)."""
        if not self.exist():
            return None
        fs, ds = self.schema(FRAMES_TABLE), self.schema(DEMOS_TABLE)
        return {
            "agentview": column_layout(fs.field("agentview_emb")).dim,
            "eye_in_hand": column_layout(fs.field("eye_in_hand_emb")).dim,
            "language": fixed_width(ds, "language_emb"),
        }

    def value_range(self) -> tuple[float, float] | None:
        """The image encoder's output range a quantised frames table was created for (None for a
        float format or before the first ingest)."""
        if not self.exist():
            return None
        return column_layout(self.schema(FRAMES_TABLE).field("agentview_emb")).value_range

    def check_requested_layout(self) -> None:
        if self.requested_dtype is not None and self.requested_dtype != self.dtype:
            raise StoreError(
                f"store {self.uri!r} holds {self.dtype} vectors; opened with dtype={self.requested_dtype!r}"
            )
        if self.requested_n_aug is not None and self.requested_n_aug != self.n_aug:
            raise StoreError(
                f"store {self.uri!r} holds n_aug={self.n_aug}; opened with n_aug={self.requested_n_aug}"
            )

    def encoder_ids(self) -> tuple[str, str] | None:
        """(image, language) encoder ids of the stored vectors (None before the first demo)."""
        if self._encoder_ids is None and self.exist():
            rows = (self.demos().search().select(["image_encoder_id", "language_encoder_id"])
                    .limit(1).to_arrow())
            if rows.num_rows:
                self._encoder_ids = (rows["image_encoder_id"][0].as_py(),
                                     rows["language_encoder_id"][0].as_py())
        return self._encoder_ids

    def check_encoders(self, image_encoder_id: str, language_encoder_id: str) -> None:
        """Raise ``EncoderMismatchError`` if the tables hold vectors of other encoders."""
        ids = self.encoder_ids()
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

    def ensure(self, agentview_dim: int, eye_in_hand_dim: int, language_dim: int, who: str,
               value_range: tuple[float, float] | None = None) -> None:
        """Create the tables for these widths; check the widths of existing ones (``who`` names
        the demo that asks, for the error).  ``value_range``: the image encoder's output range,
        which a quantised dtype records at creation (``store.codec``)."""
        want = {"agentview": agentview_dim, "eye_in_hand": eye_in_hand_dim, "language": language_dim}
        if self.exist():
            have = self.dims()
            if have == want:
                return
            if self.demos().count_rows() > 0:
                raise EncoderMismatchError(
                    f"store {self.uri!r} holds vectors of widths {have}; {who} has {want} (a different encoder?)"
                )
            # No committed demo: the tables only hold orphans of a crashed first write.
            for name in (FRAMES_TABLE, DEMOS_TABLE):
                self.db.drop_table(name)
            self.forget()
        dtype = self.requested_dtype or "float32"
        n_aug = self.requested_n_aug or 0
        self.db.create_table(FRAMES_TABLE, exist_ok=True, schema=frames_schema(
            agentview_dim, eye_in_hand_dim, n_aug, dtype, value_range))
        self.db.create_table(DEMOS_TABLE, schema=demos_model(agentview_dim, language_dim).to_arrow_schema(),
                             exist_ok=True)
        self.forget()
        self.check_requested_layout()
        if self.dims() != want:
            raise EncoderMismatchError(f"store {self.uri!r} was created concurrently with other widths")

    # -- committed rows --------------------------------------------------------------------------

    def count(self) -> int:
        """Committed demos."""
        return self.demos().count_rows() if self.exist() else 0

    def ids(self, where: str | None = None) -> list[str]:
        """Committed demo ids (sorted), optionally only those matching the filter ``where``."""
        if not self.exist():
            return []
        query = self.demos().search().select(["demo_id"]).limit(None)
        if where is not None:
            query = query.where(where)
        return sorted(query.to_arrow()["demo_id"].to_pylist())

    def rows(self, demo_ids: Sequence[str], columns: Sequence[str]) -> pa.Table:
        """The ``demos`` rows of ``demo_ids`` (``demo_id`` and ``columns``); ``StoreError`` if one
        of them is not a committed demo."""
        ids = sorted(set(demo_ids))
        rows = (self.demos().search().where(in_list("demo_id", ids))
                .select(["demo_id", *columns]).limit(None).to_arrow())
        missing = sorted(set(ids) - set(rows["demo_id"].to_pylist()))
        if missing:
            raise StoreError(f"store {self.uri!r} has no committed demo(s) {missing[:5]}"
                             f"{' ...' if len(missing) > 5 else ''}")
        return rows
