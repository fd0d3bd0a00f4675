"""Retrieval: the numpy reference, and the LanceDB path equal to it exactly (ties included)."""

from __future__ import annotations

import dataclasses
from concurrent.futures import ThreadPoolExecutor

import lancedb
import numpy as np
import pyarrow as pa
import pytest

from pipeline.core.config import StoreConfig
from pipeline.core.errors import StoreError, ValidationError
from pipeline.lifelong.ingest import arrival_stream
from store import search, vector_search
from store.memory import MemoryStore
from store.search import (
    RetrievalMatrix,
    brute_force_top_k,
    gt_task_label,
    l2_distance_bounds,
    l2_distances,
    median_pairwise_distance,
    rank_by_distance,
    recall_at_k,
    retrieval_accuracy,
    retrieval_distance,
    scale_aware_weights,
    screened_top_k,
    union_bound_is_exact,
)
from tests.factories import DL, DV, make_encoded_demo

# ---------------------------------------------------------------------------------------------
# The numpy reference
# ---------------------------------------------------------------------------------------------


def test_retrieval_distance_is_the_papers_formula():
    rng = np.random.default_rng(0)
    keys, langs = rng.normal(size=(7, 5)).astype(np.float32), rng.normal(size=(7, 3)).astype(np.float32)
    sq, lq = rng.normal(size=5).astype(np.float32), rng.normal(size=3).astype(np.float32)
    d, dv, dl = retrieval_distance(keys, langs, sq, lq, 0.7, 0.2)
    manual = [0.7 * np.linalg.norm(keys[i].astype(float) - sq) + 0.2 * np.linalg.norm(langs[i].astype(float) - lq)
              for i in range(7)]
    np.testing.assert_allclose(d, manual, rtol=1e-12)
    np.testing.assert_allclose(dv, np.linalg.norm(keys.astype(float) - sq, axis=1), rtol=1e-12)
    with pytest.raises(ValidationError):
        retrieval_distance(keys, langs[:3], sq, lq, 1, 1)
    with pytest.raises(ValidationError):
        retrieval_distance(keys, langs, sq, lq, -1, 1)
    with pytest.raises(ValidationError):
        l2_distances(keys, lq)


def test_row_distances_do_not_depend_on_other_rows():
    rng = np.random.default_rng(1)
    x, q = rng.normal(size=(50, 1280)).astype(np.float32), rng.normal(size=1280).astype(np.float32)
    whole = l2_distances(x, q)
    assert all(l2_distances(x[i:i + 1], q)[0] == whole[i] for i in range(50))
    assert np.array_equal(l2_distances(x[::3], q), whole[::3])


def test_brute_force_ties_broken_by_demo_id():
    keys = np.zeros((4, 2), np.float32)
    langs = np.zeros((4, 2), np.float32)
    top = brute_force_top_k(["d", "b", "c", "a"], keys, langs, np.ones(2), np.ones(2), 3, 1.0, 1.0)
    assert [r.demo_id for r in top] == ["a", "b", "c"]
    assert len({r.distance for r in top}) == 1


def test_union_bound():
    assert union_bound_is_exact(1.0, [(1.0, 2.0), (0.5, 1.0)])
    assert not union_bound_is_exact(2.5, [(1.0, 2.0), (0.5, 1.0)])  # 2.5 == bound: a tie could enter
    assert not union_bound_is_exact(2.4999999, [(1.0, 2.0), (0.5, 1.0)])  # within the float32 margin
    assert union_bound_is_exact(9.0, [(1.0, np.inf)])


def test_metrics():
    assert recall_at_k(["a", "b", "c"], ["a", "c", "d", "e"]) == 0.5
    label = gt_task_label("libero_object", "pick_up_the_soup")
    assert label == "libero_object/pick_up_the_soup"
    assert retrieval_accuracy([label, label, "libero_object/x", label], label) == 0.75
    assert retrieval_accuracy([label, "libero_object/x"], "pick_up_the_soup") == 0.5
    with pytest.raises(ValidationError):
        retrieval_accuracy([], label)


def _bounds_hold(x: np.ndarray, q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    norms = np.sqrt((x.astype(np.float64) ** 2).sum(1))
    lo, hi = l2_distance_bounds(x, norms, q)
    exact = l2_distances(x, q)
    assert (lo <= exact).all() and (exact <= hi).all()
    # a RetrievalMatrix's own norms and squares (what screened_top_k passes) certify the same
    matrix = RetrievalMatrix.build([str(i) for i in range(len(x))], x, np.zeros((len(x), 1), np.float32))
    lo_m, hi_m = l2_distance_bounds(matrix.scene_keys, matrix.scene_norms, q, matrix.scene_norms_sq)
    assert (lo_m <= exact).all() and (exact <= hi_m).all()
    return lo, hi, exact


def test_distance_bounds_contain_the_exact_distance():
    rng = np.random.default_rng(0)
    # Well-conditioned (spread-out rows): the interval is tight.
    x = rng.normal(size=(500, 1280)).astype(np.float32)
    lo, hi, exact = _bounds_hold(x, rng.normal(size=1280).astype(np.float32))
    assert ((hi - lo) / exact).max() < 1e-3
    # Ill-conditioned: near rows of large norm, where |x|^2 + |q|^2 - 2 x.q cancels almost
    # entirely; the interval is wide but still holds the exact distance.
    base = (rng.normal(size=256) * 30).astype(np.float32)
    near = (base + rng.normal(size=(300, 256)) * 1e-3).astype(np.float32)
    _bounds_hold(near, (base + rng.normal(size=256) * 1e-3).astype(np.float32))
    # Extreme magnitudes and a query on a row.
    big = (rng.normal(size=(50, 64)) * 1e15).astype(np.float32)
    _bounds_hold(big, big[3])
    _bounds_hold(np.zeros((4, 8), np.float32), np.zeros(8, np.float32))


@pytest.mark.parametrize("case", ["random", "near", "ties"])
def test_screened_top_k_equals_brute_force(case):
    rng = np.random.default_rng(1)
    n = 400
    if case == "random":
        keys, langs = rng.normal(size=(n, 64)), rng.normal(size=(n, 16))
    elif case == "near":  # screening is loose here: many candidates, still the exact answer
        keys = 30 * rng.normal(size=64) + 1e-3 * rng.normal(size=(n, 64))
        langs = 10 * rng.normal(size=16) + 1e-3 * rng.normal(size=(n, 16))
    else:  # a few distinct vectors: many exactly equal distances, broken by id
        keys, langs = rng.normal(size=(3, 64))[np.arange(n) % 3], rng.normal(size=(2, 16))[np.arange(n) % 2]
    ids = [f"demo-{i:04d}" for i in rng.permutation(n)]
    matrix = RetrievalMatrix.build(ids, keys, langs)
    for sq, lq in ((keys[5], langs[5]), (rng.normal(size=64), rng.normal(size=16))):
        for a_v, a_l in ALPHAS:
            for k in (1, 8, 500):
                assert screened_top_k(matrix, sq, lq, k, a_v, a_l) == brute_force_top_k(
                    ids, keys.astype(np.float32), langs.astype(np.float32), sq, lq, k, a_v, a_l), (case, a_v, a_l, k)


def _counting_quick(monkeypatch) -> list[bool]:
    """Record, for each ``screened_top_k`` call, whether its quick certificate answered."""
    answered: list[bool] = []
    original = search.quick_top_k

    def counted(*args):
        out = original(*args)
        answered.append(out is not None)
        return out

    monkeypatch.setattr(search, "quick_top_k", counted)
    return answered


def test_quick_certificate_answers_separated_queries(monkeypatch):
    rng = np.random.default_rng(2)
    keys, langs = rng.normal(size=(400, 64)), rng.normal(size=(400, 16))
    ids = [f"demo-{i:04d}" for i in range(400)]
    matrix = RetrievalMatrix.build(ids, keys, langs)
    answered = _counting_quick(monkeypatch)
    for q in range(20):
        sq, lq = keys[q] + 0.3 * rng.normal(size=64), rng.normal(size=16)
        for k in (1, 8):
            assert screened_top_k(matrix, sq, lq, k, 1.0, 0.5) == brute_force_top_k(
                ids, keys.astype(np.float32), langs.astype(np.float32), sq, lq, k, 1.0, 0.5)
    assert answered == [True] * 40


def test_quick_certificate_declines_what_it_cannot_certify(monkeypatch):
    rng = np.random.default_rng(4)
    n = 60
    # two distinct rows, 30 copies each: the k-th distance ties with rows beyond the quick ones
    keys, langs = rng.normal(size=(2, 8))[np.arange(n) % 2], np.tile(rng.normal(size=4), (n, 1))
    ids = [f"demo-{i:04d}" for i in rng.permutation(n)]
    matrix = RetrievalMatrix.build(ids, keys, langs)
    answered = _counting_quick(monkeypatch)
    ref = lambda k, a_v, a_l: brute_force_top_k(ids, keys.astype(np.float32), langs.astype(np.float32),
                                                keys[0], langs[0], k, a_v, a_l)
    assert screened_top_k(matrix, keys[0], langs[0], 8, 1.0, 0.5) == ref(8, 1.0, 0.5)
    assert screened_top_k(matrix, keys[0], langs[0], 8, 0.0, 0.0) == ref(8, 0.0, 0.0)  # every distance 0
    assert screened_top_k(matrix, keys[0], langs[0], n - 2, 1.0, 0.5) == ref(n - 2, 1.0, 0.5)  # k + extra > M
    assert answered == [False, False, False]


def test_quick_certificate_needs_its_rounding_slack(monkeypatch):
    """Near rows of large norm, where the float32 estimates mis-order the rows: without the
    slack the quick answer is wrong on some queries (so these queries test it); with it, the
    quick path declines or answers exactly, and screened_top_k is always exact."""
    rng = np.random.default_rng(3)
    n = 400
    base = 30 * rng.normal(size=64)
    keys = base + 0.05 * rng.normal(size=(n, 64))
    langs = rng.normal(size=(n, 16))
    ids = [f"demo-{i:04d}" for i in range(n)]
    matrix = RetrievalMatrix.build(ids, keys, langs)
    queries = [(np.float32(base + 0.05 * rng.normal(size=64)), np.float32(langs[q])) for q in range(30)]
    truth = [brute_force_top_k(ids, keys.astype(np.float32), langs.astype(np.float32), sq, lq, 8, 1.0, 0.0)
             for sq, lq in queries]
    for (sq, lq), ref in zip(queries, truth):
        quick = search.quick_top_k(matrix, sq, lq, 8, 1.0, 0.0)
        assert quick is None or quick == ref
        assert screened_top_k(matrix, sq, lq, 8, 1.0, 0.0) == ref
    error = search._squared_distance_error
    monkeypatch.setattr(search, "_squared_distance_error", lambda *a: 0.0 * error(*a))
    wrong = sum(1 for (sq, lq), ref in zip(queries, truth)
                if search.quick_top_k(matrix, sq, lq, 8, 1.0, 0.0) not in (None, ref))
    assert wrong > 0


def test_retrieval_matrix_refuses_bad_input():
    with pytest.raises(ValidationError, match="empty"):
        RetrievalMatrix.build([], np.zeros((0, 4)), np.zeros((0, 2)))
    with pytest.raises(ValidationError, match="unique"):
        RetrievalMatrix.build(["a", "a"], np.zeros((2, 4)), np.zeros((2, 2)))
    with pytest.raises(ValidationError, match="NaN"):
        RetrievalMatrix.build(["a"], np.full((1, 4), np.nan), np.zeros((1, 2)))
    with pytest.raises(ValidationError, match="ids"):
        RetrievalMatrix.build(["a", "b"], np.zeros((2, 4)), np.zeros((3, 2)))
    matrix = RetrievalMatrix.build(["a"], np.zeros((1, 4)), np.zeros((1, 2)))
    with pytest.raises(ValidationError, match="widths"):
        screened_top_k(matrix, np.zeros(5), np.zeros(2), 1, 1.0, 0.5)
    with pytest.raises(ValidationError, match="weights"):
        screened_top_k(matrix, np.zeros(4), np.zeros(2), 1, -1.0, 0.5)
    with pytest.raises(ValidationError, match="k must"):
        screened_top_k(matrix, np.zeros(4), np.zeros(2), 0, 1.0, 0.5)


def test_store_config_refuses_bad_values():
    for field, value in (("retrieval_ram_mb", -1), ("index_threshold", -1), ("n_aug", -2),
                         ("n_memory_per_stage", 0)):
        with pytest.raises(ValidationError, match=field):
            StoreConfig(**{field: value})


# ---------------------------------------------------------------------------------------------
# LanceDB retrieval == brute force
# ---------------------------------------------------------------------------------------------


#: Exact retrieval's two paths: M's vectors held in RAM (the default budget) and LanceDB searches.
PATHS = {"ram": StoreConfig.retrieval_ram_mb, "lancedb": 0}


def _memory(tmp_path, n: int, *, seed: int = 0, ties: bool = False, name: str = "m",
            ram_mb: int = StoreConfig.retrieval_ram_mb) -> tuple[MemoryStore, list[str]]:
    """A store of ``n`` demos and a memory M of about 3/4 of them (a run's seeded draw)."""
    store = MemoryStore.open(tmp_path / name, retrieval_ram_mb=ram_mb)
    rng = np.random.default_rng(seed)
    # With ties, demos share a handful of distinct keys/descriptions (as repeated demos of one
    # scene and paraphrases that coincide would): many exactly equal distances.
    key_pool = rng.normal(size=(3, DV)).astype(np.float32)
    lang_pool = rng.normal(size=(2, DL)).astype(np.float32)
    demos = []
    for i in range(n):
        demo = make_encoded_demo(i, T=2, rng=np.random.default_rng(seed * 100_003 + i))
        if ties:
            av = demo.agentview_emb.copy()
            av[0] = key_pool[i % 3]
            demo = dataclasses.replace(demo, agentview_emb=av, language_emb=lang_pool[(i // 3) % 2])
        demos.append(demo)
    assert all(store.add_demos(demos))
    return store, store.choose_memory(store.demo_ids(), n_per_stage=max(1, (3 * n) // 4), seed=seed)


def _vectors(store: MemoryStore, ids) -> tuple[list[str], np.ndarray, np.ndarray]:
    """(ids, scene keys, language embeddings) of ``ids``, read through the demos frame (not the search)."""
    frame = store.demos_frame(["demo_id", "scene_key", "language_emb"])
    frame = frame[frame["demo_id"].isin(set(ids))]
    return (list(frame["demo_id"]), np.stack(frame["scene_key"]).astype(np.float32),
            np.stack(frame["language_emb"]).astype(np.float32))


def _reference(sq, lq, k, a_v, a_l, memory):
    """Brute force over M; ``memory`` = (ids, keys, langs) read once by the caller."""
    ids, keys, langs = memory
    return brute_force_top_k(ids, keys, langs, sq, lq, k, a_v, a_l)


ALPHAS = [(1.0, 0.5), (0.5, 1.0), (1.0, 0.1), (1.0, 0.0), (0.0, 1.0), (0.0, 0.0)]


@pytest.mark.parametrize("path", PATHS)
@pytest.mark.parametrize("n", [1, 6, 40, 300])
def test_retrieve_equals_brute_force(tmp_path, n, path):
    store, m = _memory(tmp_path, n, seed=n, ram_mb=PATHS[path])
    memory = _vectors(store, m)
    rng = np.random.default_rng(n + 7)
    for trial in range(3):
        sq, lq = rng.normal(size=DV), rng.normal(size=DL)
        if trial == 2:  # a query that sits on a memory key
            sq, lq = memory[1][0], memory[2][0]
        for a_v, a_l in ALPHAS:
            for k in (1, 8, 50):
                got = store.retrieve(sq, lq, k=k, alpha_v=a_v, alpha_l=a_l, among=m)
                assert got == _reference(sq, lq, k, a_v, a_l, memory), (n, trial, a_v, a_l, k)
                assert len(got) == min(k, len(m))


@pytest.mark.parametrize("path", PATHS)
@pytest.mark.parametrize("n", [12, 90])
def test_retrieve_equals_brute_force_with_ties(tmp_path, n, path):
    store, m = _memory(tmp_path, n, seed=3, ties=True, ram_mb=PATHS[path])
    rng = np.random.default_rng(5)
    memory = _vectors(store, m)
    ids, keys, langs = memory
    queries = [(keys[0], langs[0]), (rng.normal(size=DV), rng.normal(size=DL))]
    for sq, lq in queries:
        for a_v, a_l in ALPHAS:
            for k in (1, 4, 8):
                got = store.retrieve(sq, lq, k=k, alpha_v=a_v, alpha_l=a_l, among=m)
                assert got == _reference(sq, lq, k, a_v, a_l, memory)
    # The ties are real: several retrieved demos share one distance.
    top = store.retrieve(keys[0], langs[0], k=8, alpha_v=1.0, alpha_l=0.5, among=m)
    assert len({r.distance for r in top}) < len(top)


def test_small_candidate_counts_are_extended_until_exact(tmp_path, monkeypatch):
    store, m = _memory(tmp_path, 200, seed=11, ram_mb=0)
    memory = _vectors(store, m)
    calls = []
    original = vector_search.column_candidates

    def spy(tables, column, query, c, where, **kw):
        calls.append(c)
        return original(tables, column, query, c, where, **kw)

    monkeypatch.setattr(vector_search, "column_candidates", spy)
    rng = np.random.default_rng(2)
    for _ in range(5):
        sq, lq = rng.normal(size=DV), rng.normal(size=DL)
        got = store.retrieve(sq, lq, k=8, alpha_v=1.0, alpha_l=1.0, n_candidates=8, among=m)
        assert got == _reference(sq, lq, 8, 1.0, 1.0, memory)
    assert max(calls) > 8  # the bound did not hold at c = k for random data: c grew


def test_vector_search_distances_are_difference_based(tmp_path):
    """The union bound's float32 margin assumes LanceDB computes sum((x - q)^2), not the
    |x|^2 + |q|^2 - 2 x.q expansion (which loses all precision for near vectors of large norm)."""
    rng = np.random.default_rng(0)
    base = (rng.normal(size=256) * 30).astype(np.float32)
    x = (base + rng.normal(size=(300, 256)) * 1e-3).astype(np.float32)
    q = (base + rng.normal(size=256) * 1e-3).astype(np.float32)
    table = lancedb.connect(str(tmp_path / "t")).create_table(
        "t", data=pa.table({"i": np.arange(300), "v": pa.FixedSizeListArray.from_arrays(pa.array(x.ravel()), 256)}))
    res = table.search(q, vector_column_name="v").limit(300).select(["i", "_distance"]).to_arrow()
    exact = ((x[res["i"].to_numpy()].astype(np.float64) - q) ** 2).sum(1)
    assert np.abs(res["_distance"].to_numpy() / exact - 1).max() < 1e-5


@pytest.mark.parametrize("path", PATHS)
def test_retrieve_errors(tmp_path, path):
    store = MemoryStore.open(tmp_path / "m", retrieval_ram_mb=PATHS[path])
    with pytest.raises(StoreError, match="empty"):
        store.retrieve(np.zeros(DV), np.zeros(DL), among=["demo-x"])
    store.add_demo(make_encoded_demo(0))
    with pytest.raises(StoreError, match="empty.*among="):
        store.retrieve(np.zeros(DV), np.zeros(DL), among=[])
    with pytest.raises(StoreError, match="not in the store.*demo-nope"):
        store.retrieve(np.zeros(DV), np.zeros(DL), among=["demo-nope", *store.demo_ids()])
    with pytest.raises(TypeError, match="among"):
        store.retrieve(np.zeros(DV), np.zeros(DL))  # the store records no M: the caller names it
    m = store.choose_memory(store.demo_ids(), 1)
    with pytest.raises(ValidationError, match="widths"):
        store.retrieve(np.zeros(DV + 1), np.zeros(DL), among=m)
    with pytest.raises(ValidationError, match="NaN"):
        store.retrieve(np.full(DV, np.nan), np.zeros(DL), among=m)
    assert [r.demo_id for r in store.retrieve(np.zeros(DV), np.zeros(DL), k=8, among=m)] == store.demo_ids()


@pytest.mark.parametrize("path", PATHS)
def test_only_the_given_ids_are_retrieved(tmp_path, path):
    store, m = _memory(tmp_path, 40, seed=1, ram_mb=PATHS[path])
    assert len(m) == 30
    outside = sorted(set(store.demo_ids()) - set(m))
    ids, keys, langs = _vectors(store, outside)
    # Query exactly on a demo outside M: it must not come back.
    got = store.retrieve(keys[0], langs[0], k=40, among=m)
    assert {r.demo_id for r in got} == set(m) and ids[0] not in m
    # The same query among all demos finds it first; among a few, only those (order of ids irrelevant).
    assert store.retrieve(keys[0], langs[0], k=1, among=store.demo_ids())[0].demo_id == ids[0]
    few = list(reversed(m[:3])) + m[:1]
    assert sorted(r.demo_id for r in store.retrieve(keys[0], langs[0], k=8, among=few)) == sorted(m[:3])


def test_two_runs_share_one_store_with_their_own_memories(tmp_path):
    """Seeds share a store: each run's retrieval equals brute force over its own M, and neither
    run's draw or search writes anything another run could see."""
    store, _ = _memory(tmp_path, 60, seed=2)
    versions = store.tables.demos().version
    runs = [store.choose_memory(store.demo_ids(), 10, seed=seed) for seed in (1, 2)]
    assert runs[0] != runs[1]
    rng = np.random.default_rng(9)
    sq, lq = rng.normal(size=DV), rng.normal(size=DL)
    for m in runs:
        assert store.retrieve(sq, lq, k=5, among=m) == _reference(sq, lq, 5, 1.0, 0.5, _vectors(store, m))
    assert store.tables.demos().version == versions


def test_ann_index_recall(tmp_path, monkeypatch):
    store = MemoryStore.open(tmp_path / "ann", index_threshold=300)
    rng = np.random.default_rng(0)
    centres = rng.normal(size=(10, DV)).astype(np.float32) * 3
    demos = []
    for i in range(400):
        demo = make_encoded_demo(i, T=1, rng=np.random.default_rng(i))
        av = (centres[i % 10] + demo.agentview_emb * 0.3).astype(np.float32)
        demos.append(dataclasses.replace(demo, agentview_emb=av))
    store.add_demos(demos)
    m = store.choose_memory(store.demo_ids(), 400, seed=0)
    memory = _vectors(store, m)
    assert not store.has_index()
    assert store.ensure_index(num_partitions=8, num_sub_vectors=4) and store.has_index()
    assert MemoryStore.open(tmp_path / "small", index_threshold=300).ensure_index() is False
    queries = rng.normal(size=(4, DV)).astype(np.float32) * 3
    recall = store.index_recall(queries, rng.normal(size=(4, DL)), k=8, alpha_v=1.0, alpha_l=0.5, among=m)
    assert 0.5 <= recall <= 1.0
    # The default switches to the index once it exists, even for an M that index_recall's exact
    # queries left in RAM; distances stay exact re-ranked values.
    screened = []
    original = vector_search.screened_top_k
    monkeypatch.setattr(vector_search, "screened_top_k", lambda *a, **kw: screened.append(1) or original(*a, **kw))
    got = store.retrieve(queries[0], np.zeros(DL), k=8, among=m)
    assert not screened
    ref = {r.demo_id: r.distance for r in _reference(queries[0], np.zeros(DL), 400, 1.0, 0.5, memory)}
    assert all(ref[r.demo_id] == r.distance for r in got)
    assert store.retrieve(queries[0], np.zeros(DL), k=8, exact=True, among=m) == _reference(
        queries[0], np.zeros(DL), 8, 1.0, 0.5, memory)
    assert screened  # an explicit exact query on the held M is answered from RAM


# ---------------------------------------------------------------------------------------------
# Nothing but metrics reads gt_task
# ---------------------------------------------------------------------------------------------


def test_retrieval_and_training_inputs_ignore_gt_task(tmp_path):
    """Two stores with identical demos but scrambled ground-truth labels give identical memory
    draws, arrival streams, training frames and retrievals; only the metric differs."""
    rng = np.random.default_rng(0)
    labels = [f"libero_object/task_{i % 4}" for i in range(24)]
    scrambled = list(rng.permutation(labels))
    assert scrambled != labels
    stores = []
    for name, lab in (("true", labels), ("scrambled", scrambled)):
        store = MemoryStore.open(tmp_path / name)
        store.add_demos([make_encoded_demo(i, stage=i // 12, gt_task=lab[i]) for i in range(24)])
        stores.append(store)
    a, b = stores
    for stage in (0, 1):
        assert arrival_stream(a, stage, seed=5) == arrival_stream(b, stage, seed=5)
        assert a.choose_memory(a.demo_ids(stage=stage), 4, seed=stage) == b.choose_memory(
            b.demo_ids(stage=stage), 4, seed=stage)
    m = [d for stage in (0, 1) for d in a.choose_memory(a.demo_ids(stage=stage), 4, seed=stage)]
    fa, fb = a.load_frames(arrival_stream(a, 0, 5)), b.load_frames(arrival_stream(b, 0, 5))
    for field in dataclasses.fields(fa):
        va, vb = getattr(fa, field.name), getattr(fb, field.name)
        if isinstance(va, dict):
            assert va.keys() == vb.keys() and all(np.array_equal(va[k], vb[k]) for k in va)
        elif va is not None:
            np.testing.assert_array_equal(va, vb)
    q = np.random.default_rng(1)
    for _ in range(3):
        sq, lq = q.normal(size=DV), q.normal(size=DL)
        ra, rb = a.retrieve(sq, lq, k=6, among=m), b.retrieve(sq, lq, k=6, among=m)
        assert ra == rb
    ids = [r.demo_id for r in ra]
    accs = {a.retrieval_accuracy(ids, "libero_object/task_0"), b.retrieval_accuracy(ids, "libero_object/task_0")}
    assert a.gt_tasks_for_metrics(ids) != b.gt_tasks_for_metrics(ids) or len(accs) == 1


def test_arrival_stream_shuffles_within_stage(tmp_path):
    store = MemoryStore.open(tmp_path / "m")
    store.add_demos([make_encoded_demo(i, T=1, stage=i % 2) for i in range(30)])
    stream = arrival_stream(store, 0, seed=1)
    assert sorted(stream) == store.demo_ids(stage=0)
    assert stream != store.demo_ids(stage=0)
    assert stream == arrival_stream(store, 0, seed=1)
    assert stream != arrival_stream(store, 0, seed=2)


def test_partial_rank_equals_full_sort():
    rng = np.random.default_rng(4)
    d = rng.integers(0, 5, 200).astype(float)  # heavy ties
    ids = [f"d{j:03d}" for j in rng.permutation(200)]
    full = rank_by_distance(d, ids)
    for k in (1, 7, 40, 199, 200, 500):
        np.testing.assert_array_equal(rank_by_distance(d, ids, k), full[:k])


def test_scale_aware_weights_put_both_terms_in_units_of_their_spread():
    v = np.array([[0.0, 0.0], [3.0, 4.0], [6.0, 8.0]])
    assert median_pairwise_distance(v) == pytest.approx(5.0)  # pairs 5, 10, 5
    rng = np.random.default_rng(0)
    # Scenes 100x more spread than language: paper D_R ranks by scene alone; scaled lets language count.
    scenes = rng.standard_normal((40, 8)) * 100.0
    langs = np.repeat(np.eye(4), 10, axis=0) * 0.3 + rng.standard_normal((40, 4)) * 0.01
    ids = [f"d{i}" for i in range(40)]
    wv, wl = scale_aware_weights(scenes, langs, 1.0, 0.5)
    assert wv == pytest.approx(1.0 / median_pairwise_distance(scenes))
    assert wl == pytest.approx(0.5 / median_pairwise_distance(langs))
    query_lang = langs[0]
    paper = brute_force_top_k(ids, scenes, langs, scenes[25] + 1.0, query_lang, 5, 1.0, 0.5)
    scaled = brute_force_top_k(ids, scenes, langs, scenes[25] + 1.0, query_lang, 5, wv, wl)
    assert paper[0].demo_id == "d25"  # the scene decides
    assert sum(int(r.demo_id[1:]) < 10 for r in scaled) > sum(int(r.demo_id[1:]) < 10 for r in paper)
    with pytest.raises(Exception, match="at least 2"):
        median_pairwise_distance(v[:1])


def test_exact_queries_on_one_memory_read_it_once(tmp_path, monkeypatch):
    """Held in RAM: the second query on the same M reads nothing from LanceDB, also after a new
    commit; another M reads again (and the answer stays the brute force's)."""
    store, m = _memory(tmp_path, 30, seed=4)
    reads = []
    original = vector_search.among_vectors
    monkeypatch.setattr(vector_search, "among_vectors", lambda tables, where: reads.append(where) or original(tables, where))
    rng = np.random.default_rng(3)
    sq, lq = rng.normal(size=DV), rng.normal(size=DL)
    first = store.retrieve(sq, lq, k=5, among=m)
    assert store.retrieve(sq, lq, k=5, among=list(reversed(m))) == first  # same set, any order
    assert len(reads) == 1
    assert first == _reference(sq, lq, 5, 1.0, 0.5, _vectors(store, m))
    # Another run's M.
    other = store.choose_memory(store.demo_ids(), 10, seed=99)
    assert store.retrieve(sq, lq, k=5, among=other) == _reference(sq, lq, 5, 1.0, 0.5, _vectors(store, other))
    assert len(reads) == 2
    # A new demo committed: demos rows are only ever inserted, so the held M is still M's rows
    # and is answered without a read; an M that includes the new demo is read, and finds it.
    before = set(store.demo_ids())
    new = make_encoded_demo(500, T=2, rng=np.random.default_rng(500))
    assert store.add_demos([new]) == [True]
    assert store.retrieve(sq, lq, k=5, among=other) == _reference(sq, lq, 5, 1.0, 0.5, _vectors(store, other))
    assert len(reads) == 2
    grown = store.demo_ids()
    (new_id,) = set(grown) - before
    got = store.retrieve(new.agentview_emb[0], new.language_emb, k=1, among=grown)
    assert len(reads) == 3 and got[0].demo_id == new_id
    assert got == _reference(new.agentview_emb[0], new.language_emb, 1, 1.0, 0.5, _vectors(store, grown))


def test_exact_query_on_the_held_list_does_not_touch_the_tables(tmp_path, monkeypatch):
    """The same list of ids as the query that read M answers from RAM without a table read (not
    even the widths); a wrong width is still refused, and the default ``exact=None`` still asks
    for the version."""
    store, m = _memory(tmp_path, 30, seed=5)
    rng = np.random.default_rng(6)
    sq, lq = rng.normal(size=DV), rng.normal(size=DL)
    m = list(m)
    first = store.retrieve(sq, lq, k=5, among=m, exact=True)
    assert first == _reference(sq, lq, 5, 1.0, 0.5, _vectors(store, m))

    def no_read(*_a, **_kw):
        raise AssertionError("read the tables")

    monkeypatch.setattr(store.tables, "dims", no_read)
    monkeypatch.setattr(store.tables, "demos", no_read)
    assert store.retrieve(sq, lq, k=5, among=m, exact=True) == first
    with pytest.raises(ValidationError, match="widths"):
        store.retrieve(sq[:-1], lq, k=5, among=m, exact=True)
    with pytest.raises(AssertionError, match="read the tables"):
        store.retrieve(sq, lq, k=5, among=m)


def test_memories_over_the_ram_budget_search_lancedb(tmp_path, monkeypatch):
    store, m = _memory(tmp_path, 30, seed=6, ram_mb=0)
    searched = []
    original = vector_search.column_candidates
    monkeypatch.setattr(vector_search, "column_candidates",
                        lambda *a, **kw: searched.append(a[1]) or original(*a, **kw))
    built = []
    monkeypatch.setattr(vector_search, "screened_top_k", lambda *a, **kw: built.append(1))
    rng = np.random.default_rng(8)
    sq, lq = rng.normal(size=DV), rng.normal(size=DL)
    assert store.retrieve(sq, lq, k=3, among=m, n_candidates=4) == _reference(sq, lq, 3, 1.0, 0.5, _vectors(store, m))
    assert searched and not built
    with pytest.raises(ValidationError, match="retrieval_ram_mb"):
        MemoryStore.open(tmp_path / "x", retrieval_ram_mb=-1)


def test_threads_sharing_a_store_each_get_their_own_memorys_answer(tmp_path):
    """A thread-pool task runner shares one store: queries on two Ms from two threads at once
    each equal the brute force over their own M (the cache's state is swapped under one lock)."""
    store, _ = _memory(tmp_path, 40, seed=12)
    ms = [store.choose_memory(store.demo_ids(), 10, seed=s) for s in (1, 2)]
    references = {i: _vectors(store, m) for i, m in enumerate(ms)}
    rng = np.random.default_rng(4)
    queries = [(rng.normal(size=DV), rng.normal(size=DL)) for _ in range(12)]

    def query(job):
        i, (sq, lq) = job
        return store.retrieve(sq, lq, k=3, among=ms[i]) == _reference(sq, lq, 3, 1.0, 0.5, references[i])

    jobs = [(j % 2, q) for j, q in enumerate(queries * 2)]
    with ThreadPoolExecutor(max_workers=2) as pool:
        assert all(pool.map(query, jobs))
