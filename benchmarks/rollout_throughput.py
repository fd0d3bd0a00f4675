"""Rollout throughput: env-steps/s with policy + encoder in the loop vs bare sim + render, 1 vs 2 workers.

    MUJOCO_GL=egl .venv/bin/python benchmarks/rollout_throughput.py [--suite libero_object] [--steps 60]

Three measurements in one run, all with both 128x128 cameras rendered every step and the same
number of steps per episode (the policy is the paper's architecture with random weights, so
episodes never end early; reset time is included in every figure):

1. bare: ``LiberoEnv.reset`` + ``step`` with small random actions (sim + render only);
2. closed loop, 1 worker in-process: + EfficientNet-Lite0 on both cameras + BC transformer;
3. closed loop, 2 worker processes (spawn), warm pool (env and models already loaded).

Prints steps/s and the ratios loop/bare and 2-workers/1-worker.  On a shared machine the numbers
move with the load; the script prints the 1-minute load average next to them.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402
import torch  # noqa: E402

from models.encoders import get_image_encoder  # noqa: E402
from models.policy import BCTransformerPolicy  # noqa: E402
from pipeline.core.config import RunConfig  # noqa: E402
from pipeline.lifelong.checkpoint import save_checkpoint  # noqa: E402
from pipeline.lifelong.episode import PolicySource  # noqa: E402
from pipeline.lifelong.rollout import RolloutPool, run_episodes  # noqa: E402
from pipeline.sim.envs import LiberoEnv  # noqa: E402


def bare_steps_per_s(suite: str, task: int, inits: list[int], steps: int, cfg) -> float:
    rng = np.random.default_rng(0)
    with LiberoEnv(suite, task, camera_size=cfg.env.camera_size, msaa_samples=cfg.env.render_msaa_samples,
                   settle_steps=cfg.env.settle_steps) as env:  # fmt: skip
        env.reset(inits[0])  # warm-up (first reset builds GL buffers)
        start = time.perf_counter()
        for i in inits:
            env.reset(i)
            for _ in range(steps):
                env.step(np.concatenate([0.2 * rng.standard_normal(6), [-1.0]]))
        return len(inits) * steps / (time.perf_counter() - start)


def loop_steps_per_s(source, suite: str, task: int, inits: list[int], cfg, pool, encoder_id: str) -> float:
    lang = np.zeros(384, np.float32)
    kwargs = dict(progress=False, pool=pool, language_emb=lang, image_encoder_id=encoder_id)
    run_episodes(source, suite, task, inits[: max(1, pool.n_workers)], "x", cfg, **kwargs)  # warm the workers
    start = time.perf_counter()
    results = run_episodes(source, suite, task, inits, "x", cfg, **kwargs)
    return sum(r.length for r in results) / (time.perf_counter() - start)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--suite", default="libero_object")
    parser.add_argument("--task", type=int, default=0)
    parser.add_argument("--steps", type=int, default=60, help="steps per episode")
    parser.add_argument("--episodes", type=int, default=4, help="episodes per measurement")
    args = parser.parse_args(argv)

    torch.set_num_threads(1)
    cfg = RunConfig(suite=args.suite)
    cfg.env.step_caps = {s: args.steps for s in cfg.env.step_caps}
    inits = cfg.env.deploy_init_states[: args.episodes]
    encoder = get_image_encoder(cfg.encoder.image_encoder, num_threads=1)
    torch.manual_seed(0)
    policy = BCTransformerPolicy(cfg.policy, agentview_dim=encoder.dim, eye_in_hand_dim=encoder.dim).eval()
    with tempfile.TemporaryDirectory() as tmp:
        ckpt = save_checkpoint(Path(tmp) / "policy.pt", policy, image_encoder_id=encoder.encoder_id, algorithm="er")
        source = PolicySource.from_path(ckpt)
        print(f"{args.suite} task {args.task}: {args.episodes} episodes x {args.steps} steps, "
              f"{cfg.env.camera_size}px, msaa {cfg.env.render_msaa_samples}, cpu cores {os.cpu_count()}")  # fmt: skip
        bare = bare_steps_per_s(args.suite, args.task, inits, args.steps, cfg)
        load_bare = os.getloadavg()[0]
        with RolloutPool(1, num_threads=1) as pool:
            one = loop_steps_per_s(source, args.suite, args.task, inits, cfg, pool, encoder.encoder_id)
        load_one = os.getloadavg()[0]
        with RolloutPool(2, num_threads=1) as pool:
            two = loop_steps_per_s(source, args.suite, args.task, inits, cfg, pool, encoder.encoder_id)
        load_two = os.getloadavg()[0]
    print(f"{'setting':<42} {'steps/s':>8} {'ms/step':>8} {'load1':>6}")
    for name, value, load in (
        ("bare sim + render (1 process)", bare, load_bare),
        ("closed loop: encoder + policy, 1 worker", one, load_one),
        ("closed loop: encoder + policy, 2 workers", two, load_two),
    ):
        print(f"{name:<42} {value:8.2f} {1000 / value:8.1f} {load:6.1f}")
    print(f"ratio closed loop / bare (1 worker): {one / bare:.2f}")
    print(f"ratio 2 workers / 1 worker:          {two / one:.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
