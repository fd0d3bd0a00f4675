"""Rollout throughput: env-steps/s with policy + encoder in the loop vs bare sim + render, 1 vs 2
workers, for each render profile (``EnvConfig.render_profile``) side by side.

    MUJOCO_GL=egl .venv/bin/python benchmarks/rollout_throughput.py [--suite libero_object] [--steps 60] \
        [--render-profiles full lowpoly] [--substep-skips on|off|both] [--render-threads default 0]

Four measurements in one run, all but the first with both 128x128 cameras rendered every step,
all with the same number of steps per episode (the policy is the paper's architecture with random
weights, so episodes never end early; reset time is included in every figure):

0. sim only: ``LiberoEnv`` without cameras, the same actions as 1 (what experts and demo
   generation step);
1. bare: ``LiberoEnv.reset`` + ``step`` with small random actions (sim + render only);
2. closed loop, 1 worker in-process: + EfficientNet-Lite0 on both cameras + BC transformer;
3. closed loop, 2 worker processes (spawn), warm pool (env and models already loaded).

Prints steps/s and the ratios loop/bare, 2-workers/1-worker and each arm (profile, with
``--substep-skips both`` ``EnvConfig.skip_redundant_substep_work`` off then on, and each
``--render-threads`` value of ``EnvConfig.render_threads``) against the first.  Each arm runs in
a fresh process: the CPU renderer reads its thread count once per process.  With ``--rounds N``
the arms take turns N times and the table shows each figure's median (this box's speed drifts
with its neighbours: the sim-only figure, which no render setting touches, shows by how much).
On a shared machine the numbers move with the load; the script prints the 1-minute load average
next to them.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402
import torch  # noqa: E402

from models.encoders import get_image_encoder  # noqa: E402
from models.policy import BCTransformerPolicy  # noqa: E402
from pipeline.core.config import RunConfig, check_render_threads  # noqa: E402
from pipeline.core.errors import ValidationError  # noqa: E402
from pipeline.core.modes import RenderProfile  # noqa: E402
from pipeline.lifelong.checkpoint import save_checkpoint  # noqa: E402
from pipeline.lifelong.episode import PolicySource, rollout_image_source_id  # noqa: E402
from pipeline.lifelong.rollout import RolloutPool, run_episodes  # noqa: E402
from pipeline.sim.envs import LiberoEnv  # noqa: E402
from pipeline.sim.render_threads import LP_NUM_THREADS  # noqa: E402


def bare_steps_per_s(suite: str, task: int, inits: list[int], steps: int, cfg, cameras: bool = True) -> float:
    rng = np.random.default_rng(0)
    with LiberoEnv.from_env_config(suite, task, cfg.env, cameras=cameras) as env:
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


def measure_profile(source, args, cfg, encoder_id: str) -> dict[str, tuple[float, float]]:
    """name -> (steps/s, 1-min load average) of the four measurements under ``cfg``'s profile."""
    inits = cfg.env.deploy_init_states[: args.episodes]
    source_id = rollout_image_source_id(encoder_id, cfg)
    out = {"sim only, no cameras (1 process)": (bare_steps_per_s(args.suite, args.task, inits, args.steps, cfg,
                                                                 cameras=False), os.getloadavg()[0]),
           "bare sim + render (1 process)": (bare_steps_per_s(args.suite, args.task, inits, args.steps, cfg),
                                             os.getloadavg()[0])}
    for workers in (1, 2):
        with RolloutPool(workers, num_threads=1) as pool:
            value = loop_steps_per_s(source[source_id], args.suite, args.task, inits, cfg, pool, source_id)
        out[f"closed loop: encoder + policy, {workers} worker{'s' if workers > 1 else ''}"] = (value, os.getloadavg()[0])
    return out


def _measure_arm(checkpoints: dict[str, str], args, cfg_dict: dict, encoder_id: str) -> dict[str, tuple[float, float]]:
    """``measure_profile`` in a fresh process: the renderer's thread count is fixed per process."""
    torch.set_num_threads(1)
    cfg = RunConfig.from_dict(cfg_dict)
    source = {sid: PolicySource.from_path(path) for sid, path in checkpoints.items()}
    return measure_profile(source, args, cfg, encoder_id)


def parse_threads(value: str) -> int | None:
    """A ``--render-threads`` value: "default" (Mesa's own count) or an integer >= 0."""
    if value == "default":
        return None
    try:
        threads = int(value)
        check_render_threads(threads)
    except (ValueError, ValidationError) as exc:
        raise argparse.ArgumentTypeError(f"expected 'default' or an integer >= 0; got {value!r}") from exc
    return threads


def positive_int(value: str) -> int:
    if not value.isdigit() or int(value) < 1:
        raise argparse.ArgumentTypeError(f"expected an integer >= 1; got {value!r}")
    return int(value)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--suite", default="libero_object")
    parser.add_argument("--task", type=int, default=0)
    parser.add_argument("--steps", type=int, default=60, help="steps per episode")
    parser.add_argument("--episodes", type=int, default=4, help="episodes per measurement")
    parser.add_argument("--render-profiles", nargs="+", default=[p.value for p in RenderProfile],
                        choices=RenderProfile.values())
    parser.add_argument("--substep-skips", choices=["on", "off", "both"], default="on",
                        help="EnvConfig.skip_redundant_substep_work; 'both' measures each profile without, then with")
    parser.add_argument("--rounds", type=positive_int, default=1,
                        help="measure every arm this many times, arms taking turns; the table shows medians")
    parser.add_argument("--render-threads", nargs="+", type=parse_threads, default=[None], metavar="N|default",
                        help="EnvConfig.render_threads arms (Mesa's LP_NUM_THREADS; 'default' = Mesa's own)")
    args = parser.parse_args(argv)
    if len(set(args.render_threads)) != len(args.render_threads):
        parser.error("--render-threads: each value once")
    if LP_NUM_THREADS in os.environ:  # so that the "default" arm is Mesa's own count, not the shell's
        print(f"ignoring {LP_NUM_THREADS}={os.environ.pop(LP_NUM_THREADS)} from the environment")
    skips = {"on": [True], "off": [False], "both": [False, True]}[args.substep_skips]

    torch.set_num_threads(1)
    cfg = RunConfig(suite=args.suite)
    cfg.env.step_caps = {s: args.steps for s in cfg.env.step_caps}
    encoder = get_image_encoder(cfg.encoder.image_encoder, num_threads=1)
    torch.manual_seed(0)
    policy = BCTransformerPolicy(cfg.policy, agentview_dim=encoder.dim, eye_in_hand_dim=encoder.dim).eval()
    ctx = mp.get_context("spawn")
    with tempfile.TemporaryDirectory() as tmp:
        # one checkpoint per profile (same weights): a rollout refuses a checkpoint of another profile
        checkpoints = {}
        for profile in args.render_profiles:
            cfg.env.render_profile = profile
            source_id = rollout_image_source_id(encoder.encoder_id, cfg)
            checkpoints[source_id] = str(save_checkpoint(Path(tmp) / f"policy-{profile}.pt", policy,
                                                         image_encoder_id=source_id, algorithm="er"))
        print(f"{args.suite} task {args.task}: {args.episodes} episodes x {args.steps} steps, "
              f"{cfg.env.camera_size}px, msaa {cfg.env.render_msaa_samples}, cpu cores {os.cpu_count()}")  # fmt: skip
        arms = []
        for profile in args.render_profiles:
            for skip in skips:
                for threads in args.render_threads:
                    name = profile
                    if len(skips) > 1:
                        name += f", skip {'on' if skip else 'off'}"
                    if len(args.render_threads) > 1:
                        name += f", render threads {'default' if threads is None else threads}"
                    arms.append((name, profile, skip, threads))
        rounds: dict[str, list[dict[str, tuple[float, float]]]] = {name: [] for name, *_ in arms}
        for round_index in range(args.rounds):  # the arms take turns, so a slow spell of the box hits all
            for name, profile, skip, threads in arms:
                cfg.env.render_profile, cfg.env.skip_redundant_substep_work = profile, skip
                cfg.env.render_threads = threads
                # a fresh process per arm (not a daemonic Pool worker: the arm starts rollout workers)
                with ProcessPoolExecutor(1, mp_context=ctx) as pool:
                    rows = pool.submit(_measure_arm, checkpoints, args, cfg.to_dict(), encoder.encoder_id).result()
                rounds[name].append(rows)
                print(f"  round {round_index + 1}/{args.rounds} {name}: "
                      + ", ".join(f"{1000 / v:.1f}" for v, _ in rows.values()) + " ms/step", flush=True)
        # the median over rounds of each figure (and the largest load seen)
        results = {name: {setting: (float(np.median([r[setting][0] for r in per_round])),
                                    max(r[setting][1] for r in per_round))
                          for setting in per_round[0]}
                   for name, per_round in rounds.items()}
    first = next(iter(results))
    width = max(len(arm) for arm in results)
    print(f"{'arm':<{width}} {'setting':<42} {'steps/s':>8} {'ms/step':>8} {'load1':>6}  x {first}")
    for profile, rows in results.items():
        for name, (value, load) in rows.items():
            ratio = value / results[first][name][0]
            print(f"{profile:<{width}} {name:<42} {value:8.2f} {1000 / value:8.1f} {load:6.1f} {ratio:9.2f}")
    for profile, rows in results.items():
        values = [v for v, _ in rows.values()]
        print(f"{profile}: ratio closed loop / bare (1 worker) {values[2] / values[1]:.2f}, "
              f"2 workers / 1 worker {values[3] / values[2]:.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
