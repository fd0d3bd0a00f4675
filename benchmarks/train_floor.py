"""Where a training step's time goes, and what one paper-protocol ER stage can cost on this box.

    .venv/bin/python benchmarks/train_floor.py --threads 2 [--store data/cpu_powered/memory] [--profile 5]

One process, the paper's policy (``PolicyConfig()`` with 1280-d image embeddings) and ER's step
(a current batch of ``--batch-size`` windows + a replay batch of ``--replay-batch-size``, one NLL
over both).  Printed side by side:

- **FLOPs** of one step's forward + backward (``torch.utils.flop_counter``), per window and per step;
- **sgemm peak**: a 2048^3 float32 matmul at the same thread count, the box's compute roofline,
  and the same matmul in bfloat16 where the CPU has bfloat16 instructions (AVX512-BF16, AMX);
- **floor**: forward + backward on one preloaded batch (no data gather, no optimiser);
- **training loop**: ``train_epochs`` with the registered ER rule over a synthetic stage and a
  synthetic memory (gather, replay draw, AdamW, clipping, logging: everything a real stage does);
- **levers**, each against the floor in the same run: the floor on 1 thread (two 1-thread
  trainings side by side, as a sweep of seeds or arms can run them), the floor without dropout
  on the attention probabilities (LIBERO's attention has none; this policy's has: a change of the
  model, measured, not adopted; without it SDPA also takes its fused CPU kernel, which refuses
  dropout, so the figure is both changes), the floor under ``torch.autocast("cpu", bfloat16)``
  (where the CPU has bfloat16 instructions; another arithmetic, measured, not adopted), and
  AdamW's fused step against its for-loop step;
- **projection** for one paper-protocol stage (``--epochs`` over ``--demos`` demos of the mean
  demo length of ``--store``, or ``--demo-length``): minutes at the loop's, the floor's and the
  sgemm peak's rate, and the FLOP rate a ``--target-minutes`` stage needs.
"""

from __future__ import annotations

import argparse
import json
import math
import multiprocessing as mp
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402
import torch  # noqa: E402
from torch.utils.flop_counter import FlopCounterMode  # noqa: E402

from models.policy import BCTransformerPolicy  # noqa: E402
from pipeline.core.config import PolicyConfig, TrainConfig  # noqa: E402
from pipeline.lifelong.algos import ALGORITHMS  # noqa: E402
from pipeline.lifelong.data import WindowDataset, concat_batches, synthetic_frame_arrays  # noqa: E402
from pipeline.lifelong.train import train_epochs  # noqa: E402
from store.memory import MemoryStore  # noqa: E402

IMAGE_DIM = 1280  # EfficientNet-Lite0's width, the embedded default


def per_call_seconds(fn, n: int, warmup: int = 1) -> float:
    for _ in range(warmup):
        fn()
    start = time.perf_counter()
    for _ in range(n):
        fn()
    return (time.perf_counter() - start) / n


def sgemm_gflops(size: int = 2048, reps: int = 5, dtype: torch.dtype = torch.float32) -> float:
    a, b = torch.randn(size, size, dtype=dtype), torch.randn(size, size, dtype=dtype)
    return 2 * size**3 / per_call_seconds(lambda: a @ b, reps) / 1e9


def paper_policy_batch(seed: int, batch_size: int, replay_batch_size: int):
    """The paper's policy in train mode and one ER batch (current + replay) of synthetic windows."""
    rng = np.random.default_rng(seed)
    cfg = PolicyConfig()
    current = WindowDataset(synthetic_frame_arrays([145] * 8, rng, agentview_dim=IMAGE_DIM, eye_in_hand_dim=IMAGE_DIM),
                            cfg.history)
    batch = current.batch(rng.integers(0, len(current), batch_size + replay_batch_size))
    torch.manual_seed(seed)
    policy = BCTransformerPolicy(cfg, IMAGE_DIM, IMAGE_DIM).train()
    return policy, batch


def _one_thread_floor(job: tuple[int, int, int, int], barrier) -> float:
    """Seconds per forward+backward of one 1-thread process; all processes start together."""
    seed, batch_size, replay_batch_size, steps = job
    torch.set_num_threads(1)
    policy, batch = paper_policy_batch(seed, batch_size, replay_batch_size)

    def step() -> None:
        policy.zero_grad(set_to_none=True)
        policy.loss(batch).backward()

    step()
    barrier.wait(timeout=600)  # a worker that failed to start must not hang the others
    return per_call_seconds(step, steps, warmup=0)


def concurrent_one_thread_floors(n: int, batch_size: int, replay_batch_size: int, steps: int) -> list[float]:
    """Seconds per step of each of ``n`` 1-thread trainings run at the same time (separate processes)."""
    ctx = mp.get_context("spawn")
    with ctx.Manager() as manager:
        barrier = manager.Barrier(n)
        with ctx.Pool(n) as pool:
            return pool.starmap(_one_thread_floor, [((i, batch_size, replay_batch_size, steps), barrier)
                                                    for i in range(n)])


def mean_demo_length(store_uri: str | None, default: float) -> tuple[float, str]:
    if store_uri is None:
        return default, "given"
    store = MemoryStore.open(store_uri, create=False, clean=False)
    lengths = store.arrow_table("demos", ["length"]).column("length").to_numpy()
    return float(lengths.mean()), f"mean of {len(lengths)} demos in {store_uri}"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--batch-size", type=int, default=TrainConfig.batch_size)
    parser.add_argument("--replay-batch-size", type=int, default=TrainConfig.replay_batch_size)
    parser.add_argument("--steps", type=int, default=20, help="timed steps of the floor and of the loop")
    parser.add_argument("--demos", type=int, default=30, help="demos of one paper-protocol stage")
    parser.add_argument("--epochs", type=int, default=TrainConfig.n_epochs)
    parser.add_argument("--demo-length", type=float, default=145.0, help="used without --store")
    parser.add_argument("--store", default=None, help="take the mean demo length from this store")
    parser.add_argument("--target-minutes", type=float, default=5.0)
    parser.add_argument("--profile", type=int, default=0, metavar="STEPS",
                        help="also print torch.profiler's self-CPU table over this many loop steps")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args(argv)
    if min(args.threads, args.batch_size, args.steps, args.demos, args.epochs) < 1 or args.replay_batch_size < 0:
        parser.error("threads, batch size, steps, demos and epochs must be >= 1; replay batch size >= 0")

    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    rng = np.random.default_rng(args.seed)
    cfg = PolicyConfig()
    train_cfg = TrainConfig(batch_size=args.batch_size, replay_batch_size=args.replay_batch_size)
    windows_per_step = args.batch_size + args.replay_batch_size
    # a synthetic stage of exactly `steps` batches, and a memory of 8 demos (ER's M per stage)
    current = WindowDataset(synthetic_frame_arrays([args.batch_size] * args.steps, rng, agentview_dim=IMAGE_DIM,
                                                   eye_in_hand_dim=IMAGE_DIM), cfg.history)
    memory = WindowDataset(synthetic_frame_arrays([145] * 8, rng, agentview_dim=IMAGE_DIM, eye_in_hand_dim=IMAGE_DIM,
                                                  demo_prefix="memory"), cfg.history)
    policy = BCTransformerPolicy(cfg, IMAGE_DIM, IMAGE_DIM)
    policy.train()

    def preloaded_batch():
        batch = current.batch(rng.integers(0, len(current), args.batch_size))
        if args.replay_batch_size:
            batch = concat_batches(batch, memory.batch(rng.integers(0, len(memory), args.replay_batch_size)))
        return batch

    batch = preloaded_batch()
    counter = FlopCounterMode(display=False)
    with counter:
        policy.loss(batch).backward()
    flops = counter.get_total_flops()
    peak = sgemm_gflops()
    # bfloat16 arithmetic: with AVX512-BF16 or AMX it ran at 4.5x the float32 matmul rate here;
    # the AVX2 box of docs/policy.md had neither, and a 2048^3 matmul ran at 0.3 GFLOP/s.
    bf16_usable = torch.cpu._is_avx512_bf16_supported() or torch.cpu._is_amx_tile_supported()
    bf16_peak = sgemm_gflops(dtype=torch.bfloat16) if bf16_usable else float("nan")

    def forward_backward() -> None:
        policy.zero_grad(set_to_none=True)
        policy.loss(batch).backward()

    floor_s = per_call_seconds(forward_backward, args.steps)

    def forward_backward_bf16() -> None:
        policy.zero_grad(set_to_none=True)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            loss = policy.loss(batch)
        loss.backward()

    # bfloat16 autocast: matmuls and attention in bfloat16, weights, optimiser and loss in float32
    # (a change of the arithmetic: measured, not adopted)
    floor_bf16_s = per_call_seconds(forward_backward_bf16, args.steps) if bf16_usable else float("nan")
    rule = ALGORITHMS.get("er")(policy, train_cfg)
    loop_rng = np.random.default_rng(args.seed + 1)
    train_epochs(policy, current, train_cfg, 1, loop_rng, rule=rule, memory=memory, progress=False)  # warm-up
    start = time.perf_counter()
    train_epochs(policy, current, train_cfg, 1, loop_rng, rule=rule, memory=memory, progress=False)
    loop_s = (time.perf_counter() - start) / args.steps
    if args.profile:
        small = WindowDataset(synthetic_frame_arrays([args.batch_size] * args.profile, rng, agentview_dim=IMAGE_DIM,
                                                     eye_in_hand_dim=IMAGE_DIM), cfg.history)
        with torch.profiler.profile(activities=[torch.profiler.ProfilerActivity.CPU]) as prof:
            train_epochs(policy, small, train_cfg, 1, loop_rng, rule=rule, memory=memory, progress=False)
        print(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=20))

    # levers, each timed on the same batch
    side_by_side_s = concurrent_one_thread_floors(args.threads, args.batch_size, args.replay_batch_size, args.steps)
    attention_p = [block.attn.dropout for block in policy.blocks]
    for block in policy.blocks:
        block.attn.dropout = 0.0
    floor_no_attention_dropout_s = per_call_seconds(forward_backward, args.steps)
    for block, p in zip(policy.blocks, attention_p):
        block.attn.dropout = p
    forward_backward()
    optimizer_s = {}
    for name, kwargs in (("for-loop", {"foreach": False}), ("fused", {"fused": True})):
        optimizer = torch.optim.AdamW(policy.parameters(), lr=train_cfg.lr, weight_decay=train_cfg.weight_decay, **kwargs)
        optimizer_s[name] = per_call_seconds(optimizer.step, args.steps)

    length, length_source = mean_demo_length(args.store, args.demo_length)
    stage_steps = args.epochs * math.ceil(args.demos * length / args.batch_size)
    stage_flops = stage_steps * flops
    minutes = {"training loop": stage_steps * loop_s / 60, "floor (forward+backward)": stage_steps * floor_s / 60,
               "sgemm peak": stage_flops / (peak * 1e9) / 60}
    if bf16_usable:
        minutes["bfloat16 autocast floor"] = stage_steps * floor_bf16_s / 60
        minutes["bfloat16 matmul peak"] = stage_flops / (bf16_peak * 1e9) / 60
    needed = stage_flops / (args.target_minutes * 60) / 1e9
    load = os.getloadavg()[0]
    print(f"threads={args.threads} windows/step={windows_per_step} ({args.batch_size} + {args.replay_batch_size} replay) "
          f"history={cfg.history} cpus={os.cpu_count()} load_avg_1min={load:.1f}")
    print(f"FLOPs, forward + backward: {flops / windows_per_step / 1e6:.1f} MFLOP per window, "
          f"{flops / 1e9:.2f} GFLOP per step")
    print(f"sgemm 2048^3 peak: {peak:.1f} GFLOP/s; bfloat16 2048^3: "
          + (f"{bf16_peak:.1f} GFLOP/s" if bf16_usable else "not timed (this CPU has neither AVX512-BF16 nor AMX)"))
    for name, seconds in (("floor (forward+backward, preloaded)", floor_s), ("training loop (ER, train_epochs)", loop_s)):
        print(f"{name:38s}: {seconds * 1000:7.1f} ms/step, {windows_per_step / seconds:7.1f} samples/s, "
              f"{flops / seconds / 1e9:6.1f} GFLOP/s ({flops / seconds / 1e9 / peak:.0%} of the sgemm peak)")
    print(f"training loop / floor: {loop_s / floor_s:.3f}x")
    print("levers (floor / lever; > 1 is faster):")
    print(f"  {args.threads} 1-thread trainings at once (processes): "
          f"{', '.join(f'{t * 1000:.1f}' for t in side_by_side_s)} ms/step, together "
          f"{sum(floor_s / t for t in side_by_side_s):.2f}x the samples/s of one {args.threads}-thread training")
    print(f"  no dropout on attention probabilities: {floor_no_attention_dropout_s * 1000:.1f} ms/step, "
          f"{floor_s / floor_no_attention_dropout_s:.2f}x")
    if bf16_usable:
        print(f"  bfloat16 autocast (forward and backward; float32 weights and optimiser): "
              f"{floor_bf16_s * 1000:.1f} ms/step, {floor_s / floor_bf16_s:.2f}x")
    print(f"  AdamW step: for-loop {optimizer_s['for-loop'] * 1000:.1f} ms, fused {optimizer_s['fused'] * 1000:.1f} ms "
          f"({(optimizer_s['for-loop'] - optimizer_s['fused']) / loop_s:.1%} of a training step)")
    print(f"paper-protocol stage: {args.epochs} epochs x {args.demos} demos of {length:.0f} frames ({length_source}) "
          f"= {stage_steps} steps, {stage_flops / 1e12:.0f} TFLOP")
    for name, value in minutes.items():
        print(f"  at the {name} rate: {value:.1f} min")
    print(f"  a {args.target_minutes:g}-minute stage needs {needed:.0f} GFLOP/s = {needed / peak:.2f}x the sgemm peak")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({
            "threads": args.threads, "batch_size": args.batch_size, "replay_batch_size": args.replay_batch_size,
            "steps": args.steps, "load_avg_1min": load, "flops_per_step": flops, "sgemm_gflops": peak,
            "floor_ms_per_step": floor_s * 1000, "loop_ms_per_step": loop_s * 1000,
            "side_by_side_1thread_ms_per_step": [t * 1000 for t in side_by_side_s],
            "floor_no_attention_dropout_ms_per_step": floor_no_attention_dropout_s * 1000,
            "bf16_gflops": bf16_peak if bf16_usable else None,
            "floor_bf16_autocast_ms_per_step": floor_bf16_s * 1000 if bf16_usable else None,
            "adamw_step_ms": {k: v * 1000 for k, v in optimizer_s.items()},
            "stage": {"epochs": args.epochs, "demos": args.demos, "demo_length": length,
                      "demo_length_source": length_source, "steps": stage_steps, "minutes": minutes,
                      "target_minutes": args.target_minutes, "needed_gflops": needed},
        }, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
