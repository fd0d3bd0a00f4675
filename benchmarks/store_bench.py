"""Benchmarks of the embedding memory, measured side by side in one run.

1. Bytes per stored frame (float32 and float16 stores) vs a raw LIBERO frame (two 128x128x3
   uint8 images + the low-dim arrays as float64, LIBERO's HDF5 dtypes).
2. Ingest frames/s: end to end with the real EfficientNet-Lite0 + MiniLM encoders from a demo HDF5
   file, and store-write-only (embeddings precomputed).
3. Retrieval latency p50/p95 at memories of growing size (synthetic clustered vectors of the real
   widths: 1280-d scene keys, 384-d unit language vectors), LanceDB exact path (== brute force) vs
   numpy brute force over in-RAM arrays, and the IVF_PQ index with its recall@k vs brute force.

    .venv/bin/python benchmarks/store_bench.py                 # defaults used for docs/memory.md
    .venv/bin/python benchmarks/store_bench.py --sizes 1000 10000 --queries 20 --quick

Retrieval searches the ``demos`` table (one scene key + one description embedding per demo), so
"memory size" below is the number of rows searched.  A memory of F frames holds about F / L demos
(L = mean demo length, ~150 steps in LIBERO); the table also reports that frame equivalent.
"""

from __future__ import annotations

import argparse
import hashlib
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

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pipeline.demos.hdf5 import write_demo_file  # noqa: E402
from pipeline.demos.types import Demo  # noqa: E402
from store.search import brute_force_top_k, recall_at_k  # noqa: E402
from store.memory import MemoryStore  # noqa: E402
from store.schema import DEMOS_TABLE, FRAMES_TABLE, LOW_DIM_WIDTHS, demos_model, frames_model  # noqa: E402
from store.types import EncodedDemo  # noqa: E402

IMAGE_DIM, LANGUAGE_DIM = 1280, 384
RAW_IMAGE_BYTES = 2 * 128 * 128 * 3
RAW_LOW_DIM_BYTES = 8 * sum(LOW_DIM_WIDTHS.values())  # float64 joint, gripper, ee_pos, ee_ori, actions
MEAN_DEMO_LENGTH = 150


def _du(path: Path) -> int:
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file())


def synthetic_demo(i: int, T: int, rng: np.random.Generator) -> EncodedDemo:
    return EncodedDemo(
        content_hash=hashlib.sha256(f"bench {i}".encode()).hexdigest(),
        description=f"synthetic demo {i}",
        language_emb=rng.normal(size=LANGUAGE_DIM).astype(np.float32),
        # EfficientNet features are non-negative pooled activations of magnitude ~0-3.
        agentview_emb=np.abs(rng.normal(size=(T, IMAGE_DIM))).astype(np.float32),
        eye_in_hand_emb=np.abs(rng.normal(size=(T, IMAGE_DIM))).astype(np.float32),
        **{name: rng.normal(size=(T, w)) for name, w in LOW_DIM_WIDTHS.items()},
        stage=0, source_file="bench", source_demo=f"demo_{i}", suite="libero_object",
        gt_task="libero_object/bench", image_encoder_id="bench-image", language_encoder_id="bench-lang",
    )


# ---------------------------------------------------------------------------------------------
# 1 + 2b: bytes per frame and write-only throughput
# ---------------------------------------------------------------------------------------------


def bench_bytes_and_writes(root: Path, n_demos: int, T: int) -> dict:
    rng = np.random.default_rng(0)
    demos = [synthetic_demo(i, T, rng) for i in range(n_demos)]
    out: dict = {"raw_frame_bytes": RAW_IMAGE_BYTES + RAW_LOW_DIM_BYTES, "demos": n_demos, "frames": n_demos * T}
    for dtype in ("float32", "float16"):
        uri = root / f"bytes-{dtype}"
        store = MemoryStore.open(uri, dtype=dtype)
        t0 = time.perf_counter()
        for start in range(0, n_demos, 8):  # ingest writes 8 demos per commit
            store.add_demos(demos[start:start + 8])
        seconds = time.perf_counter() - t0
        store.optimize()
        live = store.data_bytes()
        frames = n_demos * T
        out[dtype] = {
            "write_frames_per_s": frames / seconds,
            "frame_bytes": live[FRAMES_TABLE] / frames,
            "frame_plus_demo_bytes": (live[FRAMES_TABLE] + live[DEMOS_TABLE]) / frames,
            "vector_bytes_per_frame": 2 * IMAGE_DIM * (4 if dtype == "float32" else 2),
        }
        out[dtype]["raw_over_stored"] = out["raw_frame_bytes"] / out[dtype]["frame_plus_demo_bytes"]
    return out


# ---------------------------------------------------------------------------------------------
# 2a: end-to-end ingest with the real encoders
# ---------------------------------------------------------------------------------------------


def bench_real_ingest(root: Path, n_demos: int, T: int) -> dict | None:
    try:
        # optional and heavy: the real encoders (torch, downloaded weights); their absence is reported
        from models.encoders import get_image_encoder, get_language_encoder
        # optional and heavy: ingest imports the encoders
        from pipeline.lifelong.ingest import ingest_demo_files
    except ImportError as err:  # reported, not hidden
        return {"error": f"real encoders unavailable: {err}"}
    rng = np.random.default_rng(1)
    demos = []
    for i in range(n_demos):
        demos.append(Demo(
            agentview_rgb=rng.integers(0, 256, (T, 128, 128, 3), dtype=np.uint8),
            eye_in_hand_rgb=rng.integers(0, 256, (T, 128, 128, 3), dtype=np.uint8),
            joint_states=rng.normal(size=(T, 7)), gripper_states=rng.normal(size=(T, 2)),
            ee_pos=rng.normal(size=(T, 3)), ee_ori=rng.normal(size=(T, 3)),
            actions=rng.uniform(-1, 1, (T, 7)), states=rng.normal(size=(T, 20)),
            language="pick up the alphabet soup and place it in the basket", suite="libero_object",
            task_name="pick_up_the_alphabet_soup_and_place_it_in_the_basket", init_state_index=i))
    path = write_demo_file(root / "bench_demo.hdf5", demos, compression=None)
    threads = int(os.environ.get("BENCH_THREADS", "2"))
    image_encoder = get_image_encoder("efficientnet-lite0", num_threads=threads, batch_size=64)
    language_encoder = get_language_encoder(num_threads=threads)
    image_encoder.encode(demos[0].agentview_rgb[:2])  # warm-up
    store = MemoryStore.open(root / "real-ingest")
    cpu0 = time.process_time()
    report = ingest_demo_files([path], store, image_encoder, language_encoder, stage=0, progress=False)
    cpu_s = time.process_time() - cpu0
    return {
        "demos": report.demos_added, "frames": report.frames_added, "torch_threads": threads,
        "frames_per_s": report.frames_per_s,
        # CPU seconds of this process: robust to other jobs sharing the cores.
        "cpu_s": cpu_s, "frames_per_cpu_s": report.frames_added / cpu_s if cpu_s else 0.0,
        "encode_s": report.encode_seconds, "write_s": report.write_seconds, "total_s": report.seconds,
        "image_encoder_id": image_encoder.encoder_id,
    }


# ---------------------------------------------------------------------------------------------
# 3: retrieval latency
# ---------------------------------------------------------------------------------------------


def clustered_vectors(n: int, rng: np.random.Generator, n_clusters: int = 100) -> tuple[np.ndarray, np.ndarray]:
    """Scene keys and language vectors grouped like demos of tasks/scenes (not uniform noise)."""
    centres_v = np.abs(rng.normal(size=(n_clusters, IMAGE_DIM))).astype(np.float32)
    centres_l = rng.normal(size=(n_clusters, LANGUAGE_DIM)).astype(np.float32)
    label = rng.integers(0, n_clusters, n)
    keys = np.empty((n, IMAGE_DIM), np.float32)
    langs = np.empty((n, LANGUAGE_DIM), np.float32)
    for s in range(0, n, 50_000):
        e = min(n, s + 50_000)
        keys[s:e] = centres_v[label[s:e]] + 0.3 * rng.normal(size=(e - s, IMAGE_DIM)).astype(np.float32)
        lang = centres_l[label[s:e]] + 0.5 * rng.normal(size=(e - s, LANGUAGE_DIM)).astype(np.float32)
        langs[s:e] = lang / np.linalg.norm(lang, axis=1, keepdims=True)
    return keys, langs


def write_memory(uri: Path, keys: np.ndarray, langs: np.ndarray) -> MemoryStore:
    """A store whose demos table holds ``len(keys)`` demos (frames table empty); retrieval searches
    among all of them."""
    n = len(keys)
    db = lancedb.connect(str(uri))
    db.create_table(FRAMES_TABLE, schema=frames_model(IMAGE_DIM, IMAGE_DIM).to_arrow_schema())
    schema = demos_model(IMAGE_DIM, LANGUAGE_DIM).to_arrow_schema()
    table = db.create_table(DEMOS_TABLE, schema=schema)
    for s in range(0, n, 20_000):
        e = min(n, s + 20_000)
        m = e - s
        ids = [f"demo-{i:016x}" for i in range(s, e)]
        columns = {
            "demo_id": ids, "write_id": ids, "content_hash": [f"{i:064x}" for i in range(s, e)],
            "description": ["d"] * m,
            "language_emb": pa.FixedSizeListArray.from_arrays(pa.array(langs[s:e].ravel()), LANGUAGE_DIM),
            "scene_key": pa.FixedSizeListArray.from_arrays(pa.array(keys[s:e].ravel()), IMAGE_DIM),
            "length": [0] * m, "stage": [0] * m, "source_file": ["bench"] * m, "source_demo": ids,
            "suite": ["libero_object"] * m, "gt_task": ["libero_object/bench"] * m,
            "image_encoder_id": ["bench-image"] * m, "language_encoder_id": ["bench-lang"] * m,
            "n_aug": [0] * m, "ingested_at": [0.0] * m,
        }
        table.add(pa.table(columns).cast(schema))
    return MemoryStore.open(uri, index_threshold=n + 1)


def _pct(samples: list[float], cpu: list[float] | None = None) -> dict:
    ms = np.asarray(samples) * 1e3
    out = {"p50_ms": float(np.percentile(ms, 50)), "p95_ms": float(np.percentile(ms, 95))}
    if cpu is not None:  # CPU seconds of all this process's threads: robust to other jobs' load
        out["cpu_ms_mean"] = float(np.mean(cpu) * 1e3)
    return out


def bench_retrieval(root: Path, n: int, n_queries: int, k: int, alphas: tuple[float, float], ann: bool) -> dict:
    rng = np.random.default_rng(n)
    keys, langs = clustered_vectors(n, rng)
    t0 = time.perf_counter()
    store = write_memory(root / f"retrieval-{n}", keys, langs)
    write_s = time.perf_counter() - t0
    ids = [f"demo-{i:016x}" for i in range(n)]
    # Queries: near a stored key (a deployment scene resembles stored demos' scenes).
    picks = rng.integers(0, n, n_queries)
    scene_q = keys[picks] + 0.3 * rng.normal(size=(n_queries, IMAGE_DIM)).astype(np.float32)
    lang_q = langs[picks] + 0.2 * rng.normal(size=(n_queries, LANGUAGE_DIM)).astype(np.float32)
    a_v, a_l = alphas
    out: dict = {"rows": n, "frame_equivalent": n * MEAN_DEMO_LENGTH, "write_s": write_s, "k": k,
                 "alphas": alphas, "queries": n_queries}

    brute, lance_exact, truth, brute_cpu, lance_cpu = [], [], [], [], []
    store.retrieve(scene_q[0], lang_q[0], k, a_v, a_l, among=ids, exact=True)  # warm-up (opens files)
    for q in range(n_queries):
        t, c = time.perf_counter(), time.process_time()
        ref = brute_force_top_k(ids, keys, langs, scene_q[q], lang_q[q], k, a_v, a_l)
        brute.append(time.perf_counter() - t)
        brute_cpu.append(time.process_time() - c)
        t, c = time.perf_counter(), time.process_time()
        got = store.retrieve(scene_q[q], lang_q[q], k, a_v, a_l, among=ids, exact=True)
        lance_exact.append(time.perf_counter() - t)
        lance_cpu.append(time.process_time() - c)
        if got != ref:
            raise AssertionError(f"exact LanceDB retrieval differs from brute force at n={n}, query {q}")
        truth.append([r.demo_id for r in ref])
    out["numpy_brute_force"] = _pct(brute, brute_cpu)
    out["lancedb_exact"] = _pct(lance_exact, lance_cpu) | {"equals_brute_force": True}
    if ann:
        t = time.perf_counter()
        store.ensure_index(force=True)
        out["index_build_s"] = time.perf_counter() - t
        for nprobes, refine in ((20, 10), (50, 20)):
            lat, recalls, cpu = [], [], []
            store.retrieve(scene_q[0], lang_q[0], k, a_v, a_l, among=ids, exact=False, nprobes=nprobes,
                           refine_factor=refine)
            for q in range(n_queries):
                t, c = time.perf_counter(), time.process_time()
                got = store.retrieve(scene_q[q], lang_q[q], k, a_v, a_l, among=ids, exact=False,
                                     nprobes=nprobes, refine_factor=refine)
                lat.append(time.perf_counter() - t)
                cpu.append(time.process_time() - c)
                recalls.append(recall_at_k([r.demo_id for r in got], truth[q]))
            out[f"ivf_pq_nprobes{nprobes}_refine{refine}"] = _pct(lat, cpu) | {"recall_at_k": float(np.mean(recalls))}
    out["disk_bytes"] = _du(root / f"retrieval-{n}")
    del keys, langs
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sizes", type=int, nargs="+", default=[1_000, 10_000, 100_000])
    parser.add_argument("--ann-min", type=int, default=10_000, help="build IVF_PQ from this size up")
    parser.add_argument("--queries", type=int, default=50)
    parser.add_argument("--k", type=int, default=8)
    parser.add_argument("--bytes-demos", type=int, default=24)
    parser.add_argument("--demo-length", type=int, default=MEAN_DEMO_LENGTH)
    parser.add_argument("--real-demos", type=int, default=2)
    parser.add_argument("--skip-real", action="store_true")
    parser.add_argument("--root", default=None, help="scratch directory (default: a temp dir, removed)")
    parser.add_argument("--json", default=None, help="also write the results as JSON")
    args = parser.parse_args(argv)

    root = Path(args.root or tempfile.mkdtemp(prefix="store-bench-"))
    root.mkdir(parents=True, exist_ok=True)
    results: dict = {"machine": f"{os.cpu_count()} cores", "loadavg_start": os.getloadavg()}
    try:
        b = bench_bytes_and_writes(root, args.bytes_demos, args.demo_length)
        results["bytes"] = b
        print(f"raw LIBERO frame: {b['raw_frame_bytes']} B (2 x 128x128x3 uint8 + {RAW_LOW_DIM_BYTES} B low-dim)")
        for dtype in ("float32", "float16"):
            d = b[dtype]
            print(f"  {dtype}: {d['frame_plus_demo_bytes']:.0f} B per stored frame (frames table "
                  f"{d['frame_bytes']:.0f} B; vectors alone {d['vector_bytes_per_frame']} B) -> raw/stored "
                  f"= {d['raw_over_stored']:.1f}x; write-only {d['write_frames_per_s']:.0f} frames/s")
        if not args.skip_real:
            r = bench_real_ingest(root, args.real_demos, args.demo_length)
            results["real_ingest"] = r
            if r and "error" not in r:
                print(f"ingest with real encoders: {r['frames_per_s']:.1f} frames/s wall, "
                      f"{r['frames_per_cpu_s']:.1f} frames per CPU-second ({r['frames']} frames, "
                      f"encode {r['encode_s']:.1f} s, write {r['write_s']:.2f} s, torch threads {r['torch_threads']}); "
                      f"write-only is {b['float32']['write_frames_per_s'] / r['frames_per_s']:.0f}x faster")
            else:
                print(f"ingest with real encoders: {r}")
        results["retrieval"] = []
        for n in args.sizes:
            r = bench_retrieval(root, n, args.queries, args.k, (1.0, 0.5), ann=n >= args.ann_min)
            results["retrieval"].append(r)
            line = (f"retrieval n={n} rows (~{r['frame_equivalent']:.0e} frames): numpy brute force "
                    f"p50 {r['numpy_brute_force']['p50_ms']:.1f} / p95 {r['numpy_brute_force']['p95_ms']:.1f} ms "
                    f"(CPU {r['numpy_brute_force']['cpu_ms_mean']:.1f} ms); "
                    f"LanceDB exact p50 {r['lancedb_exact']['p50_ms']:.1f} / p95 {r['lancedb_exact']['p95_ms']:.1f} ms "
                    f"(CPU {r['lancedb_exact']['cpu_ms_mean']:.1f} ms) "
                    f"(== brute force on all {args.queries} queries; ratio "
                    f"{r['lancedb_exact']['p50_ms'] / r['numpy_brute_force']['p50_ms']:.2f}x)")
            for key, v in r.items():
                if key.startswith("ivf_pq"):
                    line += (f"; {key} p50 {v['p50_ms']:.1f} / p95 {v['p95_ms']:.1f} ms "
                             f"(CPU {v['cpu_ms_mean']:.1f} ms), recall@{args.k} "
                             f"{v['recall_at_k']:.3f} (index build {r['index_build_s']:.0f} s)")
            print(line, flush=True)
            shutil.rmtree(root / f"retrieval-{n}", ignore_errors=True)
        results["loadavg_end"] = os.getloadavg()
    finally:
        if not args.root:
            shutil.rmtree(root, ignore_errors=True)
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=2, default=str))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
