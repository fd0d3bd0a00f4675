"""Encoder throughput on this machine: ms per image (or sentence) at a given batch size and threads.

R3M is timed with a randomly initialised trunk in R3M's checkpoint layout (the speed does not
depend on the weights); pass ``--r3m-checkpoint`` to time a real one.  The machine's load average
is printed with the numbers, since other processes share the cores.

    .venv/bin/python benchmarks/encoder_timing.py --batch-size 64 --threads 2 --images 256
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def time_encode(encode, batch, repeats: int) -> float:
    """Best-of-``repeats`` seconds for one ``encode(batch)`` call after a warm-up call."""
    encode(batch[: min(len(batch), 8)])
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        encode(batch)
        best = min(best, time.perf_counter() - t0)
    return best


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--batch-size", type=int, default=64)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--images", type=int, default=256)
    parser.add_argument("--size", type=int, default=128)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--encoders", nargs="*", default=["efficientnet-lite0", "r3m-resnet18", "r3m-resnet34", "r3m-resnet50"])
    parser.add_argument("--r3m-checkpoint", default=None)
    args = parser.parse_args(argv)

    import torch

    from models.encoders import get_image_encoder, get_language_encoder
    from models.resnet import build_resnet
    from pipeline.language.paraphrase import TemplateParaphraser
    from pipeline.sim.suites import list_tasks

    images = np.random.default_rng(0).integers(0, 256, (args.images, args.size, args.size, 3), dtype=np.uint8)
    print(f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores; batch {args.batch_size}, "
          f"{args.threads} threads, {args.images} images of {args.size}x{args.size}")
    print("| encoder | dim | ms/image |")
    print("|---|---|---|")
    with tempfile.TemporaryDirectory() as tmp:
        for name in args.encoders:
            checkpoint = None
            if name.startswith("r3m-"):
                checkpoint = args.r3m_checkpoint
                if checkpoint is None:
                    arch = name.removeprefix("r3m-")
                    checkpoint = os.path.join(tmp, f"{arch}.pt")
                    weights = {f"module.convnet.{k}": v for k, v in build_resnet(arch).state_dict().items()}
                    torch.save({"r3m": weights}, checkpoint)
            encoder = get_image_encoder(name, checkpoint=checkpoint, num_threads=args.threads, batch_size=args.batch_size)
            seconds = time_encode(encoder.encode, images, args.repeats)
            print(f"| {name} | {encoder.dim} | {1000 * seconds / len(images):.2f} |")
    lang = get_language_encoder(num_threads=args.threads, batch_size=args.batch_size)
    texts = [p for t in list_tasks("libero_goal") for p in TemplateParaphraser(0).paraphrase(t.language, 25)]
    seconds = time_encode(lang.encode, texts, args.repeats)
    print(f"| all-MiniLM-L6-v2 (sentences) | {lang.dim} | {1000 * seconds / len(texts):.2f} |")
    print(f"load average after: {os.getloadavg()[0]:.1f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
