"""Retrieval distance of the RWLA paper and its exact brute-force top-k (pure numpy).

D_R(query, demo) = alpha_v * ||scene_q - scene_key||_2 + alpha_l * ||lang_q - lang_emb||_2

where ``scene_key`` is the agentview embedding of a demo's first frame and ``lang_emb`` the
embedding of its own demo description.  ``brute_force_top_k`` is the reference that the LanceDB
path in ``store.vector_search.retrieve`` (``MemoryStore.retrieve``) must equal exactly: same
distances (this module's ``retrieval_distance`` computes them on both paths) and the same order,
ties broken by demo id.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from threadpoolctl import ThreadpoolController

from pipeline.core.errors import ValidationError


@dataclass(frozen=True)
class Retrieved:
    """One retrieved demonstration of the memory M."""

    demo_id: str
    distance: float  #: D_R
    scene_distance: float  #: L2 between the query scene and the demo's scene key
    language_distance: float  #: L2 between the query and the demo description embeddings


_BLOCK_ROWS = 2048


def l2_distances(vectors: np.ndarray, query: np.ndarray) -> np.ndarray:
    """Euclidean distance of each row of ``vectors`` (N, D) to ``query`` (D,), in float64.

    Row results do not depend on which other rows are in ``vectors`` (the sum runs along each
    row), so a distance computed over a candidate subset equals the one over the whole memory.
    """
    vectors = np.asarray(vectors)
    query = np.asarray(query)
    if vectors.ndim != 2 or query.ndim != 1 or vectors.shape[1] != query.shape[0]:
        raise ValidationError(
            f"l2_distances needs vectors (N, D) and a query (D,); got {vectors.shape} and {query.shape}"
        )
    q64 = query.astype(np.float64)
    if len(vectors) <= _BLOCK_ROWS:
        return _row_distances(vectors, q64)
    out = np.empty(len(vectors), np.float64)
    # Blocks of rows keep the float64 copy in cache; each row's arithmetic is unchanged.
    for start in range(0, len(vectors), _BLOCK_ROWS):
        out[start:start + _BLOCK_ROWS] = _row_distances(vectors[start:start + _BLOCK_ROWS], q64)
    return out


def _row_distances(vectors: np.ndarray, q64: np.ndarray) -> np.ndarray:
    """The float64 arithmetic of ``l2_distances`` for one block of rows (no checks)."""
    diff = vectors.astype(np.float64) - q64
    return np.sqrt(np.einsum("ij,ij->i", diff, diff))


def check_retrieval_weights(alpha_v: float, alpha_l: float) -> None:
    if alpha_v < 0 or alpha_l < 0 or not np.isfinite([alpha_v, alpha_l]).all():
        raise ValidationError(f"retrieval weights must be finite and >= 0; got ({alpha_v}, {alpha_l})")


def retrieval_distance(
    scene_keys: np.ndarray,
    lang_embs: np.ndarray,
    scene_q: np.ndarray,
    lang_q: np.ndarray,
    alpha_v: float,
    alpha_l: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """D_R for every demo: returns (d_r, scene_distance, language_distance), each (N,) float64.

    Queries are rounded to float32 first, the precision of the stored vectors, so a float64 query
    and its float32 copy rank the memory identically (the vector search runs in float32).
    """
    if len(scene_keys) != len(lang_embs):
        raise ValidationError(
            f"retrieval_distance: {len(scene_keys)} scene keys but {len(lang_embs)} language embeddings"
        )
    check_retrieval_weights(alpha_v, alpha_l)
    d_v = l2_distances(scene_keys, np.asarray(scene_q, dtype=np.float32))
    d_l = l2_distances(lang_embs, np.asarray(lang_q, dtype=np.float32))
    return float(alpha_v) * d_v + float(alpha_l) * d_l, d_v, d_l


def median_pairwise_distance(vectors: np.ndarray) -> float:
    """The median L2 distance over all pairs of distinct rows of ``vectors`` (N >= 2)."""
    v = np.asarray(vectors, dtype=np.float64)
    if v.ndim != 2 or len(v) < 2:
        raise ValidationError(f"need at least 2 vectors for a pairwise distance; got shape {v.shape}")
    sq = (v**2).sum(1)
    d2 = np.maximum(sq[:, None] + sq[None, :] - 2.0 * v @ v.T, 0.0)
    i, j = np.triu_indices(len(v), k=1)
    return float(np.median(np.sqrt(d2[i, j])))


def scale_aware_weights(scene_keys: np.ndarray, lang_embs: np.ndarray, alpha_v: float, alpha_l: float) -> tuple[float, float]:
    """``(alpha_v / m_v, alpha_l / m_l)`` with m the median pairwise distance of each term over M.

    D_R with these weights is the scale-aware distance ``alpha_v * d_v / m_v + alpha_l * d_l / m_l``:
    each term counts in units of its own typical spread in M, so a 1280-d visual distance of ~10 no
    longer drowns a language gap of ~0.5.  Being D_R with other weights, the store's search and
    ``brute_force_top_k`` serve it unchanged.
    """
    m_v, m_l = median_pairwise_distance(scene_keys), median_pairwise_distance(lang_embs)
    if m_v <= 0 or m_l <= 0:
        raise ValidationError(f"median pairwise distances must be > 0 to scale by them; got {m_v}, {m_l}")
    return float(alpha_v) / m_v, float(alpha_l) / m_l


def rank_by_distance(distances: np.ndarray, demo_ids: Sequence[str], k: int | None = None) -> np.ndarray:
    """Indices sorting by (distance, demo_id), the deterministic order both paths use; with ``k``
    only the first k (same result as the full sort cut at k, without sorting everything)."""
    distances = np.asarray(distances)
    ids = np.asarray(demo_ids)
    if len(ids) != len(distances):
        raise ValidationError(f"rank_by_distance: {len(distances)} distances but {len(ids)} demo ids")
    candidates = np.arange(len(distances))
    if k is not None and k < len(distances):
        # Everything at or below the k-th smallest distance, ties at the boundary included.
        kth = np.partition(distances, k - 1)[k - 1]
        candidates = np.flatnonzero(distances <= kth)
    # lexsort sorts by the last key first; ids as str give a total order for ties.
    order = candidates[np.lexsort((ids[candidates].astype(str), distances[candidates]))]
    return order if k is None else order[:k]


#: Unit roundoff of float32, the arithmetic of the screening dot products.
_F32_UNIT_ROUNDOFF = 2.0**-24

_BLAS_CONTROLLER: ThreadpoolController | None = None


def _one_blas_thread():
    """A block with one BLAS thread.  A matrix-vector product is memory-bound, so a second thread
    gains little, and with both cores busy OpenBLAS's thread hand-off cost 50x the product
    (1000 x 1280 float32: 7.5 ms of CPU with its threads, 0.10 ms with one; docs/memory.md)."""
    global _BLAS_CONTROLLER
    if _BLAS_CONTROLLER is None:  # inspects the loaded libraries once
        _BLAS_CONTROLLER = ThreadpoolController()
    return _BLAS_CONTROLLER.limit(limits=1, user_api="blas")


@dataclass(frozen=True, eq=False)
class RetrievalMatrix:
    """The retrieval vectors of a memory M held in RAM, for repeated exact queries
    (``screened_top_k``).  Build it with ``RetrievalMatrix.build``; rows keep the given order."""

    demo_ids: np.ndarray  #: (N,) str
    scene_keys: np.ndarray  #: (N, Dv) float32, C-contiguous
    lang_embs: np.ndarray  #: (N, Dl) float32, C-contiguous
    scene_norms: np.ndarray  #: (N,) float64 Euclidean norms of the rows
    lang_norms: np.ndarray  #: (N,) float64
    scene_norms_sq: np.ndarray  #: (N,) float64, ``scene_norms ** 2``
    lang_norms_sq: np.ndarray  #: (N,) float64
    scene_norm_max: float  #: the largest of ``scene_norms``
    lang_norm_max: float

    @classmethod
    def build(cls, demo_ids: Sequence[str], scene_keys: np.ndarray, lang_embs: np.ndarray) -> "RetrievalMatrix":
        ids = np.asarray(list(demo_ids), dtype=str)
        keys = np.ascontiguousarray(scene_keys, dtype=np.float32)
        langs = np.ascontiguousarray(lang_embs, dtype=np.float32)
        if keys.ndim != 2 or langs.ndim != 2 or not (len(ids) == len(keys) == len(langs)):
            raise ValidationError(f"RetrievalMatrix needs N ids, (N, Dv) keys and (N, Dl) language vectors; "
                                  f"got {ids.shape}, {keys.shape}, {langs.shape}")
        if len(ids) == 0:
            raise ValidationError("RetrievalMatrix of an empty memory")
        if len(set(ids.tolist())) != len(ids):
            raise ValidationError("RetrievalMatrix: demo ids are not unique")
        if not (np.isfinite(keys).all() and np.isfinite(langs).all()):
            raise ValidationError("RetrievalMatrix: vectors contain NaN or inf")
        scene_norms = l2_distances(keys, np.zeros(keys.shape[1], np.float32))
        lang_norms = l2_distances(langs, np.zeros(langs.shape[1], np.float32))
        return cls(ids, keys, langs, scene_norms, lang_norms, scene_norms * scene_norms, lang_norms * lang_norms,
                   float(scene_norms.max()), float(lang_norms.max()))

    def __len__(self) -> int:
        return len(self.demo_ids)

    @property
    def nbytes(self) -> int:
        return int(self.scene_keys.nbytes + self.lang_embs.nbytes + 2 * (self.scene_norms.nbytes + self.lang_norms.nbytes))


def _squared_distance_error(width: int, norms, norms_sq, q_sq: float):
    """A certified bound on |d^2 - (|x|^2 + |q|^2 - 2 x.q)| when x.q is one float32 dot product of
    length ``width`` and the rest is float64: a float32 dot product summed in any order is within
    gamma_n |x| |q| of the exact one (gamma_n = n u / (1 - n u), u = 2^-24); twice that (a
    safety factor of 2) plus a float64 term.  Works on arrays of norms and on scalars."""
    gamma = width * _F32_UNIT_ROUNDOFF / (1.0 - width * _F32_UNIT_ROUNDOFF)
    return 4.0 * gamma * norms * math.sqrt(q_sq) + 1e-12 * (norms_sq + q_sq)


def l2_distance_bounds(vectors: np.ndarray, norms: np.ndarray, query: np.ndarray,
                       norms_sq: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Certified (lower, upper) bounds on the L2 distance of each row of ``vectors`` (float32) to
    ``query``, from one float32 matrix-vector product: d^2 = |x|^2 + |q|^2 - 2 x.q, widened by
    ``_squared_distance_error``, so the exact distance always lies inside.  ``norms_sq`` (the
    squares of ``norms``, as a ``RetrievalMatrix`` holds them) saves squaring them per query.
    """
    q = np.asarray(query, dtype=np.float32)
    dots = (vectors @ q).astype(np.float64)
    q64 = q.astype(np.float64)
    q_sq = float(q64 @ q64)
    norms_sq = norms * norms if norms_sq is None else norms_sq
    d_sq = norms_sq + q_sq - 2.0 * dots
    err = _squared_distance_error(vectors.shape[1], norms, norms_sq, q_sq)
    return np.sqrt(np.maximum(d_sq - err, 0.0)), np.sqrt(np.maximum(d_sq + err, 0.0))


#: How many rows beyond k ``screened_top_k`` ranks exactly before it tries its quick certificate.
QUICK_EXTRA_ROWS = 4


def quick_top_k(matrix: RetrievalMatrix, scene_q: np.ndarray, lang_q: np.ndarray, k: int,
                 alpha_v: float, alpha_l: float) -> list[Retrieved] | None:
    """The exact top-k from the k + ``QUICK_EXTRA_ROWS`` rows of smallest estimated D_R, or None
    when that cannot be certified (then ``screened_top_k`` screens every row).  The caller has
    checked the inputs as ``screened_top_k`` does: float32 queries of the matrix's widths, valid
    weights, 1 <= k <= len(matrix).

    Each weighted column's float32 product gives every row an estimate d' of its distance, with
    |d^2 - d'^2| <= E (``_squared_distance_error`` at the largest norm).  Then d >= d' - g, with
    g = d_min - sqrt(d_min^2 - E) for d_min, the column's smallest d', when d_min^2 > E (the
    bound is largest at the smallest d'), and g = sqrt(E) otherwise.  So every row outside the
    m rows of smallest estimate has D_R >= (the m-th smallest estimate) - sum_j alpha_j g_j.
    When the exact k-th distance among the m rows is strictly below that, no other row can
    enter or tie into the top-k.  Per row this is the work of an uncertified float32 top-k.
    """
    n = len(matrix)
    m = k + QUICK_EXTRA_ROWS
    if m >= n:
        return None
    estimate = np.zeros(n)
    slack = 0.0
    scene_q64, lang_q64 = scene_q.astype(np.float64), lang_q.astype(np.float64)
    with _one_blas_thread():
        for alpha, vectors, norms_sq, norm_max, query, q64 in (
                (alpha_v, matrix.scene_keys, matrix.scene_norms_sq, matrix.scene_norm_max, scene_q, scene_q64),
                (alpha_l, matrix.lang_embs, matrix.lang_norms_sq, matrix.lang_norm_max, lang_q, lang_q64)):
            if alpha <= 0:
                continue
            q_sq = float(q64 @ q64)
            d = np.sqrt(np.maximum(norms_sq + q_sq - 2.0 * (vectors @ query), 0.0))
            estimate += float(alpha) * d
            err = _squared_distance_error(vectors.shape[1], norm_max, norm_max * norm_max, q_sq)
            d_min = float(d.min())
            slack += float(alpha) * (d_min - math.sqrt(d_min * d_min - err) if d_min * d_min > err else math.sqrt(err))
    rows = np.argpartition(estimate, m - 1)[:m]
    # float64 rounding of the estimate itself: a relative 1e-12 margin covers it
    outside_lower = float(estimate[rows].max()) * (1.0 - 1e-12) - slack
    # retrieval_distance's own arithmetic, row by row, without its checks (done by the caller)
    d_v = _row_distances(matrix.scene_keys[rows], scene_q64)
    d_l = _row_distances(matrix.lang_embs[rows], lang_q64)
    d_r = float(alpha_v) * d_v + float(alpha_l) * d_l
    ids = matrix.demo_ids[rows]
    order = np.lexsort((ids, d_r))[:k]  # (distance, id), as rank_by_distance
    if not d_r[order[-1]] < outside_lower:
        return None
    return [Retrieved(i, r, v, lg) for i, r, v, lg in
            zip(ids[order].tolist(), d_r[order].tolist(), d_v[order].tolist(), d_l[order].tolist())]


def screened_top_k(
    matrix: RetrievalMatrix,
    scene_q: np.ndarray,
    lang_q: np.ndarray,
    k: int,
    alpha_v: float,
    alpha_l: float,
) -> list[Retrieved]:
    """``brute_force_top_k`` over ``matrix``, equal to it (ids, distances, order), at the cost of
    one float32 matrix-vector product per weighted column.

    Certified bounds (``l2_distance_bounds``) give each demo an interval [lo, hi] around its D_R.
    Every demo of the exact top-k (ties at the boundary included) has lo <= the k-th smallest hi,
    so those demos are the only candidates; they are ranked with ``retrieval_distance``, the
    reference's own arithmetic.  A quicker certificate over the few rows of smallest estimate
    (``quick_top_k``) is tried first; it gives the same answer whenever it applies.
    """
    if k < 1:
        raise ValidationError(f"k must be >= 1; got {k}")
    scene_q = np.asarray(scene_q, dtype=np.float32).reshape(-1)
    lang_q = np.asarray(lang_q, dtype=np.float32).reshape(-1)
    if scene_q.shape[0] != matrix.scene_keys.shape[1] or lang_q.shape[0] != matrix.lang_embs.shape[1]:
        raise ValidationError(f"screened_top_k: query widths ({scene_q.shape[0]}, {lang_q.shape[0]}) != "
                              f"memory widths ({matrix.scene_keys.shape[1]}, {matrix.lang_embs.shape[1]})")
    check_retrieval_weights(alpha_v, alpha_l)
    k = min(k, len(matrix))
    quick = quick_top_k(matrix, scene_q, lang_q, k, alpha_v, alpha_l)
    if quick is not None:
        return quick
    lo = np.zeros(len(matrix))
    hi = np.zeros(len(matrix))
    with _one_blas_thread():
        for alpha, vectors, norms, norms_sq, query in (
                (alpha_v, matrix.scene_keys, matrix.scene_norms, matrix.scene_norms_sq, scene_q),
                (alpha_l, matrix.lang_embs, matrix.lang_norms, matrix.lang_norms_sq, lang_q)):
            if alpha > 0:
                d_lo, d_hi = l2_distance_bounds(vectors, norms, query, norms_sq)
                lo += float(alpha) * d_lo
                hi += float(alpha) * d_hi
    kth_upper = np.partition(hi, k - 1)[k - 1]
    candidates = np.flatnonzero(lo <= kth_upper)
    return brute_force_top_k(matrix.demo_ids[candidates], matrix.scene_keys[candidates],
                             matrix.lang_embs[candidates], scene_q, lang_q, k, alpha_v, alpha_l)


def brute_force_top_k(
    demo_ids: Sequence[str],
    scene_keys: np.ndarray,
    lang_embs: np.ndarray,
    scene_q: np.ndarray,
    lang_q: np.ndarray,
    k: int,
    alpha_v: float,
    alpha_l: float,
) -> list[Retrieved]:
    """The exact k nearest demos by D_R, ties broken by demo id (the reference implementation)."""
    if k < 1:
        raise ValidationError(f"k must be >= 1; got {k}")
    d_r, d_v, d_l = retrieval_distance(scene_keys, lang_embs, scene_q, lang_q, alpha_v, alpha_l)
    order = rank_by_distance(d_r, demo_ids, k)
    return [
        Retrieved(str(demo_ids[i]), float(d_r[i]), float(d_v[i]), float(d_l[i])) for i in order
    ]


def union_bound_is_exact(
    kth_candidate_distance: float,
    column_thresholds: Sequence[tuple[float, float]],
    rel_tol: float = 1e-4,
) -> bool:
    """Whether the top-k over a union of per-column top-c candidates is provably the global top-k.

    Every demo outside the candidate set is outside each column's top-c, so its distance in
    column j is at least that column's c-th smallest distance t_j, hence D_R >= sum_j alpha_j t_j.
    If the k-th best candidate is strictly below that bound, no outside demo can enter (or tie
    into) the top-k.  ``column_thresholds`` holds (alpha_j, t_j) for each searched column; t_j
    comes from the vector search engine's float32 arithmetic, so it is lowered by ``rel_tol``
    before comparing.  A column with no threshold (its search returned every row of M) is
    passed as t_j = inf: then the candidate set is all of M and the result is exact.
    """
    bound = 0.0
    for alpha, threshold in column_thresholds:
        if np.isinf(threshold):
            return True
        bound += alpha * threshold * (1.0 - rel_tol)
    return kth_candidate_distance < bound


def recall_at_k(approx_ids: Sequence[str], exact_ids: Sequence[str]) -> float:
    """|approx ∩ exact| / |exact| (1.0 when both are empty)."""
    exact = set(exact_ids)
    if not exact:
        return 1.0
    return len(exact & set(approx_ids)) / len(exact)


def gt_task_label(suite: str, task_name: str) -> str:
    """The ground-truth label stored in the ``gt_task`` column (metrics only)."""
    return f"{suite}/{task_name}"


def retrieval_accuracy(retrieved_gt_tasks: Sequence[str], deployment_task: str) -> float:
    """METRIC ONLY: fraction of retrieved demos whose ground-truth task is the deployment task.

    ``deployment_task`` is a ``gt_task`` label ("suite/task_name") or a bare task name, which
    then matches the task part of each label.
    """
    if not retrieved_gt_tasks:
        raise ValidationError("retrieval_accuracy of an empty retrieval is undefined")
    if "/" in deployment_task:
        hits = [label == deployment_task for label in retrieved_gt_tasks]
    else:
        hits = [label.split("/", 1)[-1] == deployment_task for label in retrieved_gt_tasks]
    return float(np.mean(hits))
