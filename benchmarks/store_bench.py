"""Benchmarks of the embedding memory, measured side by side in one run.

1. Bytes per stored frame in every store format (``store.codec``: float32, float16, u8-sqrt,
   u5-sqrt) vs a raw LIBERO frame (two 128x128x3 uint8 images + the low-dim arrays as float64,
   LIBERO's HDF5 dtypes).  How well each format keeps real embeddings is
   ``benchmarks/embedding_formats.py``.
2. Ingest frames/s: end to end with the real EfficientNet-Lite0 + MiniLM encoders from a demo HDF5
   file, and store-write-only (embeddings precomputed).

    .venv/bin/python benchmarks/store_bench.py                 # defaults used for docs/memory.md

Retrieval at scale is ``benchmarks/retrieval_scale.py``.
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

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pipeline.demos.hdf5 import write_demo_file  # noqa: E402
from pipeline.demos.types import Demo  # noqa: E402
from store.codec import VECTOR_FORMATS  # noqa: E402
from store.memory import MemoryStore  # noqa: E402
from store.schema import DEMOS_TABLE, FRAMES_TABLE, LOW_DIM_WIDTHS  # noqa: E402
from store.types import EncodedDemo  # noqa: E402

IMAGE_DIM, LANGUAGE_DIM = 1280, 384
RAW_IMAGE_BYTES = 2 * 128 * 128 * 3
RAW_LOW_DIM_BYTES = 8 * sum(LOW_DIM_WIDTHS.values())  # float64 joint, gripper, ee_pos, ee_ori, actions
MEAN_DEMO_LENGTH = 150
#: The bound of the synthetic embeddings, declared as their encoder's output range so that the
#: coded formats can hold them (EfficientNet-Lite0's is the same [0, 6]; the real encoders stay an
#: optional import here).
SYNTHETIC_RANGE: tuple[float, float] = (0.0, 6.0)


def _du(path: Path) -> int:
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file())


def synthetic_demo(i: int, T: int, rng: np.random.Generator) -> EncodedDemo:
    return EncodedDemo(
        content_hash=hashlib.sha256(f"bench {i}".encode()).hexdigest(),
        description=f"synthetic demo {i}",
        language_emb=rng.normal(size=LANGUAGE_DIM).astype(np.float32),
        # EfficientNet features are non-negative pooled activations of magnitude ~0-3, inside [0, 6].
        agentview_emb=np.clip(np.abs(rng.normal(size=(T, IMAGE_DIM))), *SYNTHETIC_RANGE).astype(np.float32),
        eye_in_hand_emb=np.clip(np.abs(rng.normal(size=(T, IMAGE_DIM))), *SYNTHETIC_RANGE).astype(np.float32),
        **{name: rng.normal(size=(T, w)) for name, w in LOW_DIM_WIDTHS.items()},
        stage=0, source_file="bench", source_demo=f"demo_{i}", suite="libero_object",
        gt_task="libero_object/bench", image_encoder_id="bench-image", language_encoder_id="bench-lang",
        image_value_range=SYNTHETIC_RANGE,
    )


# ---------------------------------------------------------------------------------------------
# 1 + 2b: bytes per frame and write-only throughput
# ---------------------------------------------------------------------------------------------


def bench_bytes_and_writes(root: Path, n_demos: int, T: int) -> dict:
    rng = np.random.default_rng(0)
    demos = [synthetic_demo(i, T, rng) for i in range(n_demos)]
    out: dict = {"raw_frame_bytes": RAW_IMAGE_BYTES + RAW_LOW_DIM_BYTES, "demos": n_demos, "frames": n_demos * T}
    for dtype, fmt in VECTOR_FORMATS.items():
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
            "vector_bytes_per_frame": 2 * fmt.bytes_per_vector(IMAGE_DIM),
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


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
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
        for dtype in VECTOR_FORMATS:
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
        results["loadavg_end"] = os.getloadavg()
    finally:
        if not args.root:
            shutil.rmtree(root, ignore_errors=True)
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=2, default=str))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
