"""Training throughput: precomputed embeddings (this project) vs encoding images every step.

    .venv/bin/python benchmarks/train_throughput.py --threads 2

Both sides train the same BC-transformer (the paper's defaults: 10-step windows, 1280-d
EfficientNet-Lite0 features of both cameras, batch 32) with the same optimiser on the same batches,
in one process on one machine.  The difference is where the image features come from:

- ``embeddings``: the window's precomputed vectors are gathered from memory (``WindowDataset``),
  as training from the LanceDB memory does;
- ``images``: every step encodes the window's raw 128x128 frames of both cameras (B x T x 2 images)
  with the frozen EfficientNet-Lite0, then trains on the result: the paper's and LIBERO's way of
  feeding images to the policy at every step (here with a frozen encoder, so no encoder backward).

Samples are training windows.  Images are random uint8 (throughput does not depend on content).
Prints samples/s of each and the ratio.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402
import torch  # noqa: E402

from models.encoders import get_image_encoder  # noqa: E402
from models.policy import BCTransformerPolicy  # noqa: E402
from pipeline.core.config import PolicyConfig, TrainConfig  # noqa: E402
from pipeline.lifelong.data import WindowDataset, synthetic_frame_arrays  # noqa: E402
from pipeline.lifelong.train import PlainStep, make_optimizer  # noqa: E402


def time_steps(step, n_steps: int, n_warmup: int = 1) -> tuple[float, float]:
    """(wall seconds, process CPU seconds) per call of ``step`` after ``n_warmup`` untimed calls.

    CPU seconds sum over threads; they are the fairer figure on a machine shared with other jobs."""
    for _ in range(n_warmup):
        step()
    wall, cpu = time.perf_counter(), time.process_time()
    for _ in range(n_steps):
        step()
    return (time.perf_counter() - wall) / n_steps, (time.process_time() - cpu) / n_steps


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--threads", type=int, default=2, help="torch threads for both sides (default: 2)")
    parser.add_argument("--batch-size", type=int, default=TrainConfig.batch_size)
    parser.add_argument("--embedding-steps", type=int, default=30)
    parser.add_argument("--image-steps", type=int, default=3)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--profile", type=int, default=0, metavar="STEPS",
                        help="also print torch.profiler's self-CPU table over this many embedding steps")
    args = parser.parse_args(argv)

    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    rng = np.random.default_rng(args.seed)
    cfg = PolicyConfig()
    train_cfg = TrainConfig(batch_size=args.batch_size)
    encoder = get_image_encoder("efficientnet-lite0", num_threads=args.threads, batch_size=64)
    lengths = [40] * 6
    frames = synthetic_frame_arrays(lengths, rng, agentview_dim=encoder.dim, eye_in_hand_dim=encoder.dim)
    dataset = WindowDataset(frames, cfg.history)
    images = rng.integers(0, 256, size=(len(dataset), 2, 128, 128, 3), dtype=np.uint8)  # agentview, wrist

    policy = BCTransformerPolicy(cfg, encoder.dim, encoder.dim)
    optimizer = make_optimizer(policy, train_cfg)
    rule = PlainStep()
    batches = [rng.integers(0, len(dataset), size=args.batch_size) for _ in range(64)]
    counter = {"i": 0}

    def train_on(batch) -> None:
        optimizer.zero_grad(set_to_none=True)
        rule.backward(policy, batch, None)
        torch.nn.utils.clip_grad_norm_(policy.parameters(), train_cfg.grad_clip)
        optimizer.step()

    def next_indices() -> np.ndarray:
        counter["i"] += 1
        return batches[counter["i"] % len(batches)]

    def embedding_step() -> None:
        train_on(dataset.batch(next_indices()))

    def image_step() -> None:
        indices = next_indices()
        batch = dataset.batch(indices)
        rows = dataset.window_rows[torch.as_tensor(indices)].numpy()  # (B, T)
        window_images = images[rows]  # (B, T, 2, H, W, 3)
        b, t = rows.shape
        features = encoder.encode(window_images.reshape(b * t * 2, 128, 128, 3)).reshape(b, t, 2, encoder.dim)
        batch["agentview"] = torch.from_numpy(features[:, :, 0])
        batch["eye_in_hand"] = torch.from_numpy(features[:, :, 1])
        train_on(batch)

    policy.train()
    (w_emb, c_emb) = time_steps(embedding_step, args.embedding_steps)
    if args.profile:
        with torch.profiler.profile(activities=[torch.profiler.ProfilerActivity.CPU]) as prof:
            for _ in range(args.profile):
                embedding_step()
        print(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=20))
    (w_img, c_img) = time_steps(image_step, args.image_steps)
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"threads={args.threads} batch={args.batch_size} history={cfg.history} image_dim={encoder.dim} "
          f"encoder={encoder.encoder_id} cpus={os.cpu_count()} load_avg_1min={load:.1f}")
    for name, wall, cpu, n in (("precomputed embeddings", w_emb, c_emb, args.embedding_steps),
                               ("encode images per step", w_img, c_img, args.image_steps)):
        print(f"{name} : {args.batch_size / wall:8.2f} samples/s wall ({wall * 1000:9.1f} ms/step), "
              f"{args.batch_size / cpu:8.2f} samples per CPU-second ({cpu * 1000:9.1f} CPU-ms/step), {n} steps")
    print(f"ratio (embeddings / images): {w_img / w_emb:.1f}x wall, {c_img / c_emb:.1f}x CPU time")
    return 0


if __name__ == "__main__":
    sys.exit(main())
