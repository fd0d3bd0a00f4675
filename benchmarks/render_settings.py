"""What cheaper offscreen-render settings buy, and whether the images stay faithful.

    .venv/bin/python benchmarks/render_settings.py --steps 40

For one task per suite, the same open-loop action sequence is stepped under each setting:
``bare`` (no renderer at all), ``default`` (the model's own MSAA, shadows, reflections),
``msaa0`` (no multisampling: ``EnvConfig.render_msaa_samples`` = 0), ``msaa0-noshadow-norefl``,
``msaa0-lowpoly`` (``EnvConfig.render_profile = "lowpoly"``: visual meshes simplified).
Physics is identical in all of them (checked: same final sim state), so the images of a setting
can be compared pixel by pixel with the ``--reference`` setting's (default ``default``): mean
absolute difference (0-255 scale) over both cameras and all steps, and the largest per-image mean.
One process, one env at a time.

    .venv/bin/python benchmarks/render_settings.py --steps 40 --settings bare msaa0 msaa0-lowpoly --reference msaa0
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402

SETTINGS: dict[str, dict] = {
    "bare": dict(cameras=False),
    "default": dict(cameras=True, msaa_samples=None, shadows=True, reflections=True),
    "msaa0": dict(cameras=True, msaa_samples=0, shadows=True, reflections=True),
    "msaa0-noshadow-norefl": dict(cameras=True, msaa_samples=0, shadows=False, reflections=False),
    # the lowpoly render profile (pipeline.sim.render_profile) on the project's MSAA setting
    "msaa0-lowpoly": dict(cameras=True, msaa_samples=0, shadows=True, reflections=True, render_profile="lowpoly"),
}
TASKS = [("libero_spatial", 0), ("libero_object", 0), ("libero_goal", 0), ("libero_different_scenes", 10)]


def action_sequence(n: int, seed: int = 0) -> np.ndarray:
    """A smooth, repeatable arm motion (so the images change from step to step)."""
    rng = np.random.default_rng(seed)
    t = np.arange(n)[:, None]
    phase = rng.uniform(0, 2 * np.pi, (1, 6))
    a = np.zeros((n, 7))
    a[:, :6] = 0.4 * np.sin(2 * np.pi * t / 25 + phase) * np.array([1, 1, 1, 0.3, 0.3, 0.3])
    a[:, 6] = np.where(t[:, 0] % 30 < 15, -1.0, 1.0)
    return a


def measure(suite: str, task: int, setting: str, actions: np.ndarray) -> dict:
    from pipeline.sim.envs import LiberoEnv

    t0 = time.perf_counter()
    env = LiberoEnv(suite, task, **SETTINGS[setting])
    create_s = time.perf_counter() - t0
    env.reset(0)
    images = []
    t0 = time.perf_counter()
    for a in actions:
        obs = env.step(a)
        if obs.agentview_rgb is not None:
            images.append(np.stack([obs.agentview_rgb, obs.eye_in_hand_rgb]))
    ms = 1000 * (time.perf_counter() - t0) / len(actions)
    state = env.get_sim_state()
    msaa = getattr(env, "msaa_samples", None)
    env.close()
    return dict(ms=ms, create_s=create_s, images=np.array(images) if images else None, state=state, msaa=msaa)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--steps", type=int, default=40)
    ap.add_argument("--out", default=None, help="write the markdown table here")
    ap.add_argument("--settings", nargs="+", default=list(SETTINGS), choices=list(SETTINGS))
    ap.add_argument("--reference", default="default", choices=[s for s in SETTINGS if SETTINGS[s]["cameras"]],
                    help="the setting others are compared with (one with cameras)")
    args = ap.parse_args(argv)
    settings = list(dict.fromkeys(["bare", args.reference] + args.settings))
    actions = action_sequence(args.steps)
    lines = [
        f"| task | setting | MSAA samples | ms/step | x bare | x {args.reference} | mean abs px diff vs {args.reference} | worst image |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for suite, task in TASKS:
        res = {s: measure(suite, task, s, actions) for s in settings}
        ref = res[args.reference]
        for s, r in res.items():
            assert np.allclose(r["state"], ref["state"]), f"{suite}/{task}: physics differs under {s}"
            if r["images"] is not None:
                diff = np.abs(r["images"].astype(np.int16) - ref["images"].astype(np.int16))
                mean, worst = f"{diff.mean():.3f}", f"{diff.mean(axis=(2, 3, 4)).max():.3f}"
            else:
                mean = worst = "-"
            lines.append(
                f"| {suite}/{task} | {s} | {r['msaa'] if r['msaa'] is not None else '-'} | {r['ms']:.1f} | "
                f"{r['ms'] / res['bare']['ms']:.1f} | {r['ms'] / ref['ms']:.2f} | {mean} | {worst} |"
            )
        print("\n".join(lines[-len(settings):]), flush=True)
    table = "\n".join(lines)
    print(table)
    if args.out:
        cmd = "python benchmarks/render_settings.py " + " ".join(argv if argv is not None else sys.argv[1:])
        Path(args.out).write_text(f"Command: `{cmd}` ({args.steps} steps per setting)\n\n{table}\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
