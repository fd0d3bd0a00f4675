"""The store's own retrieval: LanceDB vector searches of the ``demos`` table among given demo ids.

``retrieve`` returns the k demos among ``among`` (a run's memory M: the store records no M) with
the smallest D_R (``store.search``), with their distances.  Candidates come from one LanceDB top-c
vector search per weighted column (``scene_key``, ``language_emb``), prefiltered to ``among``;
they are united and re-ranked exactly with ``store.search.retrieval_distance``.  With ``exact``
the searches are flat and c grows until ``union_bound_is_exact`` proves that no demo outside the
union can be in the top-k, so the result equals ``store.search.brute_force_top_k`` over ``among``
(same distances, same order, ties broken by demo id).  With an IVF_PQ index (``ensure_index``)
the searches may be approximate (``nprobes``, ``refine_factor``; ``MemoryStore.index_recall``
measures them).

Exact queries on a memory M whose retrieval vectors fit ``ram_budget_bytes`` read M once
(``RetrievalCache``) and then answer from RAM with ``store.search.screened_top_k`` (one float32
matrix-vector product per column, the same result as the brute force): a review or a benchmark
that queries one M many times pays LanceDB's scan and the validation of M's ids only on the first
query.  A held M stays valid at every later table version: the store only ever inserts
``demos`` rows (never updates or deletes one), so the rows of M's ids, once read, are M's rows
at every later version.  So an ``exact=True`` query on a held M answers without asking LanceDB
for the table version (a round trip through LanceDB's event loop, ~0.4 ms); the default
``exact=None`` still asks, because an index built since switches it to the ANN search.  Another
M reloads.  Larger memories, and ANN queries, search LanceDB as above.
Nothing here writes a row.
"""

from __future__ import annotations

import threading
from collections.abc import Sequence

import numpy as np
import pyarrow as pa
from lancedb.index import IvfPq

from pipeline.core.errors import StoreError, ValidationError
from store.arrow import in_list, to_numpy
from store.schema import fixed_width
from store.search import (Retrieved, RetrievalMatrix, rank_by_distance, retrieval_distance, screened_top_k,
                          union_bound_is_exact)
from store.tables import StoreTables

#: The two retrieval columns of the ``demos`` table.
RETRIEVAL_COLUMNS = ("scene_key", "language_emb")


def has_index(tables: StoreTables) -> bool:
    """Whether both retrieval columns have an ANN index."""
    columns = set()
    for index in tables.demos().list_indices():
        columns.update(index.columns)
    return set(RETRIEVAL_COLUMNS) <= columns


def ensure_index(tables: StoreTables, index_threshold: int, *, force: bool = False,
                 num_partitions: int | None = None, num_sub_vectors: int | None = None) -> bool:
    """Build IVF_PQ indices on both retrieval columns when the demos table passes
    ``index_threshold`` rows (or ``force``).  Returns whether an index exists afterwards."""
    if not tables.exist():
        return False
    rows = tables.demos().count_rows()
    if has_index(tables):
        return True
    if not force and rows <= index_threshold:
        return False
    if rows < 256:
        raise StoreError(f"an IVF_PQ index needs at least 256 rows; demos has {rows}")
    parts = num_partitions or max(1, min(1024, int(np.sqrt(rows))))
    for column in RETRIEVAL_COLUMNS:
        dim = fixed_width(tables.demos().schema, column)
        wanted = num_sub_vectors or max(1, dim // 16)
        subs = max(s for s in range(1, min(wanted, dim) + 1) if dim % s == 0)
        tables.demos().create_index(column, config=IvfPq(distance_type="l2", num_partitions=parts,
                                                         num_sub_vectors=subs), replace=True)
    return True


def among_filter(tables: StoreTables, among: Sequence[str]) -> tuple[int, str | None]:
    """(number of demos, LanceDB filter selecting them) of the id set ``among``; the filter is
    None when ``among`` is every committed demo.  ``StoreError`` if ``among`` is empty or names a
    demo the store does not hold."""
    wanted = sorted(set(among))
    if not wanted:
        raise StoreError(f"the memory M to retrieve from is empty (store {tables.uri!r}); pass the run's "
                         "memory ids as among=")
    stored = tables.ids()
    missing = sorted(set(wanted) - set(stored))
    if missing:
        raise StoreError(f"the memory M names demos not in the store {tables.uri!r}: {missing[:5]}"
                         f"{' ...' if len(missing) > 5 else ''}")
    return len(wanted), (None if len(wanted) == len(stored) else in_list("demo_id", wanted))


def among_vectors(tables: StoreTables, where: str | None) -> tuple[list[str], np.ndarray, np.ndarray]:
    """(ids, scene keys, language embeddings) of the demos matching ``where`` (None = all)."""
    query = tables.demos().search()
    if where is not None:
        query = query.where(where)
    rows = query.select(["demo_id", *RETRIEVAL_COLUMNS]).limit(None).to_arrow()
    dims = tables.dims()
    return (rows["demo_id"].to_pylist(), to_numpy(rows["scene_key"], dims["agentview"]),
            to_numpy(rows["language_emb"], dims["language"]))


def exact_by_default(tables: StoreTables, index_threshold: int) -> bool:
    """Whether ``exact=None`` searches exactly: past ``index_threshold`` demos the ANN index is
    built (once: a commit) and then used."""
    if tables.count() > index_threshold:
        ensure_index(tables, index_threshold)
    return not has_index(tables)


class RetrievalCache:
    """What exact retrieval keeps between queries: whether a version of the ``demos`` table
    searches exactly by default (no ANN index), and the last M's ``RetrievalMatrix`` (valid at
    every later version, see the module docstring).  One lock makes it safe to share between
    threads (a first read of M holds it)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._version: int | None = None
        self._exact_default: bool | None = None
        self._among: frozenset[str] | None = None
        self._among_list: list[str] | None = None
        self._matrix: RetrievalMatrix | None = None

    def _at(self, version: int) -> None:
        if version != self._version:
            self._version, self._exact_default = version, None

    def exact_default(self, tables: StoreTables, version: int, index_threshold: int) -> bool:
        """``exact_by_default`` once per table version."""
        with self._lock:
            self._at(version)
            if self._exact_default is None:
                exact = exact_by_default(tables, index_threshold)
                self._at(tables.demos().version)
                self._exact_default = exact
            return self._exact_default

    def held(self, among: Sequence[str]) -> RetrievalMatrix | None:
        """The held ``RetrievalMatrix`` when ``among`` is the same list of ids, in the same order,
        as the query that read it (a run passes its M on every query), compared element by
        element without hashing them all and without touching the tables; else None."""
        with self._lock:
            if self._matrix is not None and isinstance(among, list) and among == self._among_list:
                return self._matrix
            return None

    def matrix(self, tables: StoreTables, among: Sequence[str], ram_budget_bytes: int) -> RetrievalMatrix | None:
        """M's retrieval vectors in RAM (held from the last query on this M, else read now), or
        None when they would take more than ``ram_budget_bytes``.  The same list of ids is
        recognised as in ``held``; any other sequence of the same ids compares as a set."""
        held = self.held(among)
        if held is not None:
            return held
        with self._lock:
            wanted = frozenset(among)
            if self._matrix is not None and self._among == wanted:
                return self._matrix
            dims = tables.dims()
            if len(wanted) * 4 * (dims["agentview"] + dims["language"]) > ram_budget_bytes:
                return None
            _, where = among_filter(tables, wanted)
            matrix = RetrievalMatrix.build(*among_vectors(tables, where))
            self._among, self._among_list, self._matrix = wanted, list(among), matrix
            return matrix


def column_candidates(tables: StoreTables, column: str, query: np.ndarray, c: int, where: str | None, *,
                      exact: bool, nprobes: int, refine_factor: int) -> pa.Table:
    """The top-c rows by L2 on ``column`` among the rows matching ``where`` (prefiltered)."""
    search = tables.demos().search(query, vector_column_name=column)
    if where is not None:
        search = search.where(where, prefilter=True)
    search = search.select(["demo_id", *RETRIEVAL_COLUMNS, "_distance"]).limit(c)
    if exact:
        search = search.bypass_vector_index()
    else:
        search = search.nprobes(nprobes).refine_factor(refine_factor)
    return search.to_arrow()


def check_query_widths(scene_q: np.ndarray, lang_q: np.ndarray, scene_width: int, lang_width: int) -> None:
    if scene_q.shape[0] != scene_width or lang_q.shape[0] != lang_width:
        raise ValidationError(f"retrieve: query widths ({scene_q.shape[0]}, {lang_q.shape[0]}) != store widths "
                              f"({scene_width}, {lang_width})")


def retrieve(
    tables: StoreTables,
    scene_emb: np.ndarray,
    lang_emb: np.ndarray,
    among: Sequence[str],
    k: int,
    alpha_v: float,
    alpha_l: float,
    *,
    index_threshold: int,
    exact: bool | None,
    n_candidates: int | None,
    nprobes: int,
    refine_factor: int,
    ram_budget_bytes: int = 0,
    cache: RetrievalCache | None = None,
) -> list[Retrieved]:
    """The k demos of ``among`` with the smallest D_R (see the module docstring).  ``exact=None``:
    past ``index_threshold`` demos the ANN index is built once (then used); below, exact.  With a
    ``cache``, exact queries on an M within ``ram_budget_bytes`` are answered from RAM."""
    if k < 1:
        raise ValidationError(f"k must be >= 1; got {k}")
    scene_q = np.asarray(scene_emb, dtype=np.float32).reshape(-1)
    lang_q = np.asarray(lang_emb, dtype=np.float32).reshape(-1)
    if not (np.isfinite(scene_q).all() and np.isfinite(lang_q).all()):
        raise ValidationError("retrieve: query contains NaN or inf")
    if exact and cache is not None:
        # A held M answers without reading the tables (its widths are the store's: it was read from it).
        held = cache.held(among)
        if held is not None:
            check_query_widths(scene_q, lang_q, held.scene_keys.shape[1], held.lang_embs.shape[1])
            return screened_top_k(held, scene_q, lang_q, k, alpha_v, alpha_l)
    dims = tables.dims()
    if dims is None:
        raise StoreError(f"memory store at {tables.uri!r} is empty (nothing ingested yet)")
    check_query_widths(scene_q, lang_q, dims["agentview"], dims["language"])
    if not isinstance(among, (list, tuple)):
        among = list(among)  # read more than once below
    if exact is None:  # only the default needs the table version (an index built since switches it)
        if cache is not None:
            exact = cache.exact_default(tables, tables.demos().version, index_threshold)
        else:
            exact = exact_by_default(tables, index_threshold)
    if exact and cache is not None:
        matrix = cache.matrix(tables, among, ram_budget_bytes)
        if matrix is not None:
            return screened_top_k(matrix, scene_q, lang_q, k, alpha_v, alpha_l)
    m, where = among_filter(tables, among)
    k = min(k, m)
    columns = [(col, q, a) for col, q, a in (("scene_key", scene_q, alpha_v), ("language_emb", lang_q, alpha_l))
               if a > 0]
    if not columns:  # both weights zero: every demo is at distance 0, order by id
        columns = [("scene_key", scene_q, 0.0)]
    c = n_candidates or max(4 * k, 64)
    while True:
        if exact and c >= m:
            ids, keys, langs = among_vectors(tables, where)
            break
        found = [column_candidates(tables, col, q, c, where, exact=exact, nprobes=nprobes,
                                   refine_factor=refine_factor) for col, q, _ in columns]
        union = pa.concat_tables([f.drop_columns(["_distance"]) for f in found])
        _, first = np.unique(np.asarray(union["demo_id"].to_pylist(), dtype=str), return_index=True)
        union = union.take(pa.array(np.sort(first)))
        ids = union["demo_id"].to_pylist()
        keys = to_numpy(union["scene_key"], dims["agentview"])
        langs = to_numpy(union["language_emb"], dims["language"])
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

