"""How well each store format (``store.codec``) keeps real frame embeddings, side by side with
two formats fitted on the first stage (the obvious alternatives, measured to show why the store's
quantised formats use the encoder's fixed output range instead).

Frames of the first arrival stage are the fit set of the fitted baselines; every ``--every``-th
demo of the later stages is the evaluation set (what a lifelong store meets after its first
stage).  Per camera it prints the reconstruction error relative to the per-dimension spread of the
evaluation frames: pooled (sqrt of total squared error over total variance) and the median and 95th
percentile over dimensions of rms error / std.  Bytes per frame are the two cameras' vectors
(``store_bench.py`` measures whole stored frames).

    .venv/bin/python benchmarks/embedding_formats.py --store data/cpu_powered/memory \\
        --json results/embedding_formats.json
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections.abc import Callable
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from models.encoders import EFFICIENTNET_OUTPUT_RANGE  # noqa: E402
from store.codec import VECTOR_FORMATS  # noqa: E402
from store.memory import MemoryStore  # noqa: E402

#: A raw LIBERO frame: two 128x128x3 uint8 images + 22 float64 low-dim values (store_bench.py).
RAW_FRAME_BYTES = 2 * 128 * 128 * 3 + 8 * 22


def relative_errors(decoded: np.ndarray, reference: np.ndarray) -> dict[str, float]:
    """Reconstruction error relative to the reference's per-dimension spread (constant dims left out)."""
    ref = reference.astype(np.float64)
    err = decoded.astype(np.float64) - ref
    std = ref.std(0)
    live = std > 1e-6
    per_dim = np.sqrt((err[:, live] ** 2).mean(0)) / std[live]
    pooled = np.sqrt((err[:, live] ** 2).sum() / ((ref[:, live] - ref[:, live].mean(0)) ** 2).sum())
    return {"pooled": float(pooled), "per_dim_median": float(np.median(per_dim)),
            "per_dim_p95": float(np.percentile(per_dim, 95))}


def fitted_minmax(fit: np.ndarray, bits: int) -> Callable[[np.ndarray], np.ndarray]:
    """Linear ``bits``-bit levels between each dimension's min and max on the fit set (clipped)."""
    lo, hi = fit.min(0), fit.max(0)
    span, levels = np.maximum(hi - lo, 1e-12), (1 << bits) - 1
    return lambda x: lo + np.clip(np.rint((x - lo) / span * levels), 0, levels) * span / levels


def fitted_pca_u8(fit: np.ndarray, k: int) -> Callable[[np.ndarray], np.ndarray]:
    """PCA to ``k`` components fitted on the fit set, each component coded in 8 bits over its fit range."""
    fit = fit.astype(np.float64)
    mean = fit.mean(0)
    basis = np.linalg.svd(fit - mean, full_matrices=False)[2][:k]
    z = (fit - mean) @ basis.T
    lo, hi = z.min(0), z.max(0)
    span = np.maximum(hi - lo, 1e-12)

    def code(x: np.ndarray) -> np.ndarray:
        zx = (x - mean) @ basis.T
        return (lo + np.clip(np.rint((zx - lo) / span * 255), 0, 255) * span / 255) @ basis + mean

    return code


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--store", default="data/cpu_powered/memory")
    parser.add_argument("--every", type=int, default=4, help="evaluate every n-th later-stage demo")
    parser.add_argument("--pca-components", type=int, default=768)
    parser.add_argument("--json", default=None)
    args = parser.parse_args(argv)

    store = MemoryStore.open(args.store, create=False, clean=False)
    stages = store.stages()
    if len(stages) < 2:
        parser.error(f"{args.store} has {len(stages)} arrival stage(s); the fit/evaluate split needs two")
    fit = store.load_frames(store.demo_ids(stage=stages[0]))
    later = [d for s in stages[1:] for d in store.demo_ids(stage=s)][::args.every]
    held = store.load_frames(later)
    value_range = store.tables.value_range() or EFFICIENTNET_OUTPUT_RANGE
    dim = held.agentview.shape[1]
    results: dict = {"store": args.store, "image_encoder_id": store.image_encoder_id, "dtype": store.dtype,
                     "fit_frames": len(fit), "eval_frames": len(held), "eval_demos": len(later),
                     "value_range": list(value_range), "raw_frame_bytes": RAW_FRAME_BYTES, "formats": {}}
    if store.dtype != "float32":
        print(f"note: {args.store} holds {store.dtype}, so the reference is already coded", file=sys.stderr)

    def measure(name: str, vector_bytes: int, coder_for: Callable[[np.ndarray], Callable]) -> None:
        row = {"vector_bytes_per_frame": vector_bytes, "raw_over_vectors": RAW_FRAME_BYTES / vector_bytes}
        for camera in ("agentview", "eye_in_hand"):
            coder = coder_for(getattr(fit, camera))
            row[camera] = relative_errors(coder(getattr(held, camera)), getattr(held, camera))
        results["formats"][name] = row
        cams = "  ".join(f"{c} {row[c]['pooled']:.3f} / {row[c]['per_dim_median']:.3f} / {row[c]['per_dim_p95']:.3f}"
                         for c in ("agentview", "eye_in_hand"))
        print(f"{name:28s} {vector_bytes:6d} B  raw/vectors {row['raw_over_vectors']:6.1f}x   {cams}")

    print(f"{results['fit_frames']} stage-{stages[0]} frames fit the fitted baselines; {len(held)} frames of "
          f"{len(later)} later-stage demos evaluate; load {os.getloadavg()[0]:.1f}")
    print(f"{'format':28s} {'bytes':>8s}  {'':18s}   error / std per camera: pooled / per-dim median / p95")
    for name, fmt in VECTOR_FORMATS.items():
        measure(name, 2 * fmt.bytes_per_vector(dim),
                lambda _fit, fmt=fmt: (lambda x: fmt.decode(fmt.encode(x, value_range), x.shape[1], value_range)))
    measure("u5 per-dim min-max (fitted)", 2 * VECTOR_FORMATS["u5-sqrt"].bytes_per_vector(dim),
            lambda f: fitted_minmax(f, 5))
    k = args.pca_components
    measure(f"PCA-{k} + u8 (fitted)", 2 * k, lambda f: fitted_pca_u8(f, k))
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(results, indent=2) + "\n")
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
