"""Retrieval at scale, every figure side by side with its baseline in one run (issue 20, item 4).

Memories of 1e3-1e5 demos whose vectors are derived from real embeddings: each scene key is a
real EfficientNet-Lite0 agentview frame embedding of a stored demo, moved part of the way towards
another frame of the same demo and jittered per dimension by ``--jitter`` times the real per-
dimension spread; each description vector is a real MiniLM paraphrase embedding, jittered and
renormalised.  Queries are the real demos' own first frames and descriptions (what a review
queries with).  Per size:

- the compute floor: a plain numpy float32 matrix-vector top-k over arrays in RAM (no exactness
  guarantee), and the reference ``brute_force_top_k`` (float64 differences);
- ``MemoryStore.retrieve`` exact with M held in RAM: the first query (LanceDB scan + validation of
  M's ids) and the following ones (p50 / p95 / CPU ms), which must equal the reference;
- the same with ``retrieval_ram_mb=0`` (LanceDB vector searches with the union bound), fewer queries;
- from ``--ann-min`` demos up: the IVF_PQ index (build time) and recall@k of each ``--ann`` setting.

    .venv/bin/python benchmarks/retrieval_scale.py --json results/retrieval_scale.json
    .venv/bin/python benchmarks/retrieval_scale.py --sizes 1000 10000 --queries 20   # quick

The memories are written under ``--root`` and kept there, so a rerun (say on an idle box) reuses
them; wall times depend on the load (printed with every run), CPU times much less.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

import lancedb
import numpy as np
import pyarrow as pa
from threadpoolctl import ThreadpoolController

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pipeline.core.config import StoreConfig  # noqa: E402
from store.memory import MemoryStore  # noqa: E402
from store.schema import DEMOS_TABLE, FRAMES_TABLE, demos_model, frames_model  # noqa: E402
from store.search import RetrievalMatrix, brute_force_top_k, quick_top_k, recall_at_k  # noqa: E402

MEAN_DEMO_LENGTH = 150
BLAS = ThreadpoolController()


def real_vectors(uri: str) -> dict[str, np.ndarray]:
    """Real agentview frame embeddings (with each frame's demo), first frames and descriptions."""
    store = MemoryStore.open(uri, create=False, clean=False)
    demos = store.demos_frame(["demo_id", "scene_key", "language_emb"])
    ids = list(demos["demo_id"])
    frames = store.load_frames(ids)
    # Rows are contiguous per demo: a frame's demo is the index of its run of equal demo ids.
    owner = np.cumsum(np.r_[0, frames.demo_id[1:] != frames.demo_id[:-1]])
    return {"frames": np.asarray(frames.agentview, np.float32), "frame_demo": owner,
            "first_frames": np.stack(demos["scene_key"]).astype(np.float32),
            "descriptions": np.stack(demos["language_emb"]).astype(np.float32)}


def derived_memory(real: dict[str, np.ndarray], n: int, jitter: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """``n`` scene keys and description vectors derived from the real ones (module docstring)."""
    rng = np.random.default_rng(seed)
    frames, owner = real["frames"], real["frame_demo"]
    spread = frames.std(0)
    starts = np.r_[0, np.flatnonzero(np.diff(owner)) + 1]
    ends = np.r_[starts[1:], len(owner)]
    a = rng.integers(0, len(frames), n)
    demo = owner[a]
    b = starts[demo] + (rng.random(n) * (ends[demo] - starts[demo])).astype(int)
    t = rng.random(n)[:, None].astype(np.float32)
    keys = np.empty((n, frames.shape[1]), np.float32)
    for s in range(0, n, 20_000):
        e = min(n, s + 20_000)
        mixed = frames[a[s:e]] + t[s:e] * (frames[b[s:e]] - frames[a[s:e]])
        keys[s:e] = np.maximum(mixed + jitter * spread * rng.normal(size=mixed.shape).astype(np.float32), 0.0)
    descriptions = real["descriptions"]
    lang = descriptions[rng.integers(0, len(descriptions), n)]
    lang = lang + jitter * descriptions.std(0) * rng.normal(size=lang.shape).astype(np.float32)
    return keys, (lang / np.linalg.norm(lang, axis=1, keepdims=True)).astype(np.float32)


def write_memory(uri: Path, keys: np.ndarray, langs: np.ndarray) -> None:
    """A store whose demos table holds ``len(keys)`` demos (frames table empty)."""
    n, dv, dl = len(keys), keys.shape[1], langs.shape[1]
    db = lancedb.connect(str(uri))
    db.create_table(FRAMES_TABLE, schema=frames_model(dv, dv).to_arrow_schema())
    schema = demos_model(dv, dl).to_arrow_schema()
    table = db.create_table(DEMOS_TABLE, schema=schema)
    for s in range(0, n, 20_000):
        e = min(n, s + 20_000)
        m = e - s
        ids = [f"demo-{i:016x}" for i in range(s, e)]
        table.add(pa.table({
            "demo_id": ids, "write_id": ids, "content_hash": [f"{i:064x}" for i in range(s, e)],
            "description": ["d"] * m,
            "language_emb": pa.FixedSizeListArray.from_arrays(pa.array(langs[s:e].ravel()), dl),
            "scene_key": pa.FixedSizeListArray.from_arrays(pa.array(keys[s:e].ravel()), dv),
            "length": [MEAN_DEMO_LENGTH] * m, "stage": [0] * m, "source_file": ["bench"] * m, "source_demo": ids,
            "suite": ["libero_object"] * m, "gt_task": ["libero_object/bench"] * m,
            "image_encoder_id": ["bench-image"] * m, "language_encoder_id": ["bench-lang"] * m,
            "n_aug": [0] * m, "ingested_at": [0.0] * m,
        }).cast(schema))


def numpy_floor_top_k(keys: np.ndarray, key_sq: np.ndarray, langs: np.ndarray, lang_sq: np.ndarray,
                      sq: np.ndarray, lq: np.ndarray, k: int, alpha_v: float, alpha_l: float) -> np.ndarray:
    """The plain numpy top-k by D_R over arrays in RAM with precomputed squared norms: one float32
    matrix-vector product per column (|x|^2 + |q|^2 - 2 x.q), no exactness guarantee."""
    with BLAS.limit(limits=1, user_api="blas"):  # as store.search does
        d_v = np.sqrt(np.maximum(key_sq + sq @ sq - 2.0 * (keys @ sq), 0.0))
        d_l = np.sqrt(np.maximum(lang_sq + lq @ lq - 2.0 * (langs @ lq), 0.0))
    d = alpha_v * d_v + alpha_l * d_l
    top = np.argpartition(d, k - 1)[:k]
    return top[np.argsort(d[top])]


def timed(fn, *args, **kwargs) -> tuple[object, float, float]:
    t, c = time.perf_counter(), time.process_time()
    out = fn(*args, **kwargs)
    return out, time.perf_counter() - t, time.process_time() - c


def summary(wall: list[float], cpu: list[float]) -> dict:
    ms = np.asarray(wall) * 1e3
    return {"p50_ms": float(np.percentile(ms, 50)), "p95_ms": float(np.percentile(ms, 95)),
            "cpu_ms_mean": float(np.mean(cpu) * 1e3), "queries": len(wall)}


def bench_size(root: Path, real: dict, n: int, args: argparse.Namespace) -> dict:
    uri = root / f"derived-{n}-jitter{args.jitter}"
    keys, langs = derived_memory(real, n, args.jitter, seed=n)
    if not (uri / f"{DEMOS_TABLE}.lance").exists():
        shutil.rmtree(uri, ignore_errors=True)
        t = time.perf_counter()
        write_memory(uri, keys, langs)
        print(f"  wrote {n} demos in {time.perf_counter() - t:.0f} s", flush=True)
    ids = [f"demo-{i:016x}" for i in range(n)]
    k, (a_v, a_l) = args.k, (1.0, 0.5)
    picks = np.arange(args.queries) % len(real["first_frames"])
    queries = [(real["first_frames"][i], real["descriptions"][i]) for i in picks]
    out: dict = {"demos": n, "frame_equivalent": n * MEAN_DEMO_LENGTH, "k": k, "alphas": [a_v, a_l],
                 "jitter": args.jitter, "vector_mib": (keys.nbytes + langs.nbytes) / 2**20}

    floor, reference, truth = ([], []), ([], []), []
    key_sq, lang_sq = np.einsum("ij,ij->i", keys, keys), np.einsum("ij,ij->i", langs, langs)
    for sq, lq in queries:
        ref, w, c = timed(brute_force_top_k, ids, keys, langs, sq, lq, k, a_v, a_l)
        reference[0].append(w), reference[1].append(c)
        truth.append(ref)
    out["numpy_reference_brute_force"] = summary(*reference)

    # The default RAM budget, or what this memory needs if more (recorded).
    ram_mb = max(StoreConfig.retrieval_ram_mb, int(out["vector_mib"]) + 1)
    out["retrieval_ram_mb"] = ram_mb
    store = MemoryStore.open(uri, create=False, clean=False, index_threshold=10**9, retrieval_ram_mb=ram_mb)
    first, w, c = timed(store.retrieve, *queries[0], k, a_v, a_l, among=ids, exact=True)
    if first != truth[0]:
        raise AssertionError(f"exact retrieval (RAM) differs from brute force at n={n}")
    out["exact_first_query"] = {"wall_ms": w * 1e3, "cpu_ms": c * 1e3}
    # The floor and the exact path take turns on each query, in alternating order, so neither
    # finds M's vectors in the caches more often than the other.
    warm = ([], [])
    for q, (sq, lq) in enumerate(queries):
        for which in ((0, 1) if q % 2 == 0 else (1, 0)):
            if which == 0:
                _, w, c = timed(numpy_floor_top_k, keys, key_sq, langs, lang_sq, sq, lq, k, a_v, a_l)
                floor[0].append(w), floor[1].append(c)
                continue
            got, w, c = timed(store.retrieve, sq, lq, k, a_v, a_l, among=ids, exact=True)
            if got != truth[q]:
                raise AssertionError(f"exact retrieval (RAM) differs from brute force at n={n}, query {q}")
            warm[0].append(w), warm[1].append(c)
    out["numpy_float32_floor"] = summary(*floor)
    out["exact_ram"] = summary(*warm) | {"equals_brute_force": True}
    # How many queries the quick certificate answered alone (the rest screened every row).
    matrix = RetrievalMatrix.build(ids, keys, langs)
    out["exact_ram"]["quick_certified"] = sum(
        quick_top_k(matrix, np.asarray(sq, np.float32), np.asarray(lq, np.float32), k, a_v, a_l) is not None
        for sq, lq in queries)

    lance = MemoryStore.open(uri, create=False, clean=False, index_threshold=10**9, retrieval_ram_mb=0)
    lance.retrieve(*queries[0], k, a_v, a_l, among=ids, exact=True)  # opens the files
    searched = ([], [])
    for q, (sq, lq) in enumerate(queries[:args.lancedb_queries]):
        got, w, c = timed(lance.retrieve, sq, lq, k, a_v, a_l, among=ids, exact=True)
        if got != truth[q]:
            raise AssertionError(f"exact retrieval (LanceDB) differs from brute force at n={n}, query {q}")
        searched[0].append(w), searched[1].append(c)
    out["exact_lancedb"] = summary(*searched) | {"equals_brute_force": True}

    if n >= args.ann_min:
        if not store.has_index():
            _, w, c = timed(store.ensure_index, force=True)
            out["index_build"] = {"wall_s": w, "cpu_s": c}
        for setting in args.ann:
            nprobes, refine = (int(x) for x in setting.split(","))
            ann, recalls = ([], []), []
            store.retrieve(*queries[0], k, a_v, a_l, among=ids, exact=False, nprobes=nprobes, refine_factor=refine)
            for q, (sq, lq) in enumerate(queries):
                got, w, c = timed(store.retrieve, sq, lq, k, a_v, a_l, among=ids, exact=False,
                                  nprobes=nprobes, refine_factor=refine)
                ann[0].append(w), ann[1].append(c)
                recalls.append(recall_at_k([r.demo_id for r in got], [r.demo_id for r in truth[q]]))
            out[f"ivf_pq_nprobes{nprobes}_refine{refine}"] = summary(*ann) | {
                "recall_at_k": float(np.mean(recalls)), "min_recall_at_k": float(np.min(recalls))}
    return out


def print_size(r: dict) -> None:
    floor = r["numpy_float32_floor"]
    print(f"n={r['demos']} demos (~{r['frame_equivalent']:.0e} frames, {r['vector_mib']:.0f} MiB of vectors):")
    for key in ("numpy_float32_floor", "numpy_reference_brute_force", "exact_ram", "exact_lancedb"):
        v = r[key]
        print(f"  {key:28s} p50 {v['p50_ms']:8.2f} / p95 {v['p95_ms']:8.2f} ms, CPU {v['cpu_ms_mean']:8.2f} ms"
              f"  ({v['p50_ms'] / floor['p50_ms']:.2f}x the floor's p50, CPU {v['cpu_ms_mean'] / floor['cpu_ms_mean']:.2f}x)")
    if "quick_certified" in r["exact_ram"]:
        print(f"  exact_ram: the quick certificate answered {r['exact_ram']['quick_certified']} of "
              f"{r['exact_ram']['queries']} queries alone")
    f = r["exact_first_query"]
    print(f"  exact_ram first query (scan + ids)  {f['wall_ms']:.0f} ms, CPU {f['cpu_ms']:.0f} ms")
    if "index_build" in r:
        print(f"  IVF_PQ build {r['index_build']['wall_s']:.0f} s (CPU {r['index_build']['cpu_s']:.0f} s)")
    for key, v in r.items():
        if key.startswith("ivf_pq"):
            print(f"  {key:28s} p50 {v['p50_ms']:8.2f} / p95 {v['p95_ms']:8.2f} ms, CPU {v['cpu_ms_mean']:8.2f} ms,"
                  f" recall@{r['k']} {v['recall_at_k']:.3f} (min {v['min_recall_at_k']:.3f})")


def markdown_table(results: dict) -> str:
    """The docs/memory.md table of a results JSON: p50 / p95 wall and mean CPU ms per query."""
    def cell(v: dict | None) -> str:
        if v is None:
            return "n/a"
        digits = 2 if v["p50_ms"] < 1 else 1  # sub-millisecond cells would all read 0.2 / 0.3
        return f"{v['p50_ms']:.{digits}f} / {v['p95_ms']:.{digits}f} ({v['cpu_ms_mean']:.{digits}f})"

    ann_keys = sorted({key for r in results["sizes"] for key in r if key.startswith("ivf_pq")},
                      key=lambda key: [int(x) for x in key.removeprefix("ivf_pq_nprobes").split("_refine")])
    head = ["demos (~ frames)", "numpy float32 floor", "reference brute force", "exact, M in RAM",
            "exact, RAM / floor (CPU)", "quick certificate alone", "first query (CPU)", "exact, LanceDB searches"]
    head += [f"IVF_PQ {key.removeprefix('ivf_pq_').replace('_', ' ')}: recall@k (min)" for key in ann_keys]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in results["sizes"]:
        row = [f"{r['demos']:,} (~{r['frame_equivalent']:.0e})", cell(r["numpy_float32_floor"]),
               cell(r["numpy_reference_brute_force"]), cell(r["exact_ram"]),
               f"{r['exact_ram']['cpu_ms_mean'] / r['numpy_float32_floor']['cpu_ms_mean']:.2f}x",
               (f"{r['exact_ram']['quick_certified']} / {r['exact_ram']['queries']}"
                if "quick_certified" in r["exact_ram"] else "n/a"),
               f"{r['exact_first_query']['wall_ms']:.0f} ms ({r['exact_first_query']['cpu_ms']:.0f})",
               cell(r["exact_lancedb"])]
        row += ["n/a" if key not in r else f"{cell(r[key])}: {r[key]['recall_at_k']:.3f} ({r[key]['min_recall_at_k']:.3f})"
                for key in ann_keys]
        lines.append("| " + " | ".join(row) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--source", default="data/cpu_powered/memory",
                        help="a store of real demos whose embeddings the memories are derived from")
    parser.add_argument("--sizes", type=int, nargs="+", default=[1_000, 10_000, 100_000])
    parser.add_argument("--queries", type=int, default=50)
    parser.add_argument("--lancedb-queries", type=int, default=10)
    parser.add_argument("--k", type=int, default=8)
    parser.add_argument("--jitter", type=float, default=0.1, help="noise, in units of the real per-dim spread")
    parser.add_argument("--ann-min", type=int, default=100_000, help="build the IVF_PQ index from this size up")
    parser.add_argument("--ann", nargs="+", default=["20,10", "50,20", "100,50"], help="nprobes,refine_factor")
    parser.add_argument("--root", default=None, help="where the memories are kept (default: a temp dir, removed)")
    parser.add_argument("--json", default=None)
    parser.add_argument("--table-from", default=None, metavar="JSON",
                        help="print the markdown table of a results JSON and exit (nothing is measured)")
    args = parser.parse_args(argv)
    if args.table_from:
        print(markdown_table(json.loads(Path(args.table_from).read_text())))
        return 0
    root = Path(args.root or tempfile.mkdtemp(prefix="retrieval-scale-"))
    root.mkdir(parents=True, exist_ok=True)
    real = real_vectors(args.source)
    results: dict = {"machine": f"{os.cpu_count()} cores", "loadavg_start": os.getloadavg(), "source": args.source,
                     "real_frames": len(real["frames"]), "real_demos": len(real["first_frames"]), "sizes": []}
    print(f"derived from {len(real['frames'])} real frames of {len(real['first_frames'])} demos ({args.source}); "
          f"load {results['loadavg_start'][0]:.1f}", flush=True)
    try:
        for n in args.sizes:
            r = bench_size(root, real, n, args)
            results["sizes"].append(r)
            print_size(r)
            if args.json:  # after every size: a long run keeps what it measured
                Path(args.json).write_text(json.dumps(results | {"loadavg_end": os.getloadavg()}, indent=2))
    finally:
        if not args.root:
            shutil.rmtree(root, ignore_errors=True)
    print(f"load at the end {os.getloadavg()[0]:.1f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
