"""Does a trained policy's success depend on the render profile it is rolled out under? (issue 20 item 3)

One checkpoint, trained on frames of the ``full`` profile, plays the same deployment init states
twice: once rendered ``full`` (what it was trained on) and once rendered ``lowpoly``
(``pipeline.sim.render_profile``).  Inference is the policy's mode, so an episode is a function of
its init state and its pixels: a pair differs only by the profile.  This is the profile's parity
without retraining noise (two trainings on the same data already differ by 15-20 points here,
docs/memory.md): if a policy cannot tell the profiles apart, frames of either serve it alike.

The pipeline refuses such a cross-profile rollout; this benchmark alone makes it, on a copy of the
checkpoint relabelled with the lowpoly image id (``<work>/relabelled/``).  Episodes go through an
episode cache, so the ``full`` arm reuses what the powered experiment already played and reruns
play nothing again.

    .venv/bin/python benchmarks/render_parity.py --protocol cpu_powered --suite libero_object \\
        --store data/cpu_powered/memory --run-dir runs/cpu_powered/libero_object/multitask/seed1 \\
        --episode-cache runs/cpu_powered/libero_object/review/episodes \\
        --json results/cpu_powered/libero_object/render_parity.json
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
os.environ.setdefault("MUJOCO_GL", "egl")

import torch  # noqa: E402

from format_parity import play, summarise, train_arm  # noqa: E402
from pipeline.core.modes import RenderProfile  # noqa: E402
from pipeline.lifelong.episode import rollout_image_source_id  # noqa: E402
from pipeline.lifelong.episode_cache import EpisodeCache  # noqa: E402
from pipeline.lifelong.rollout import RolloutPool  # noqa: E402
from pipeline.protocols import get_protocol  # noqa: E402
from pipeline.sim.render_profile import split_embedding_source_id  # noqa: E402
from store.memory import MemoryStore  # noqa: E402

logger = logging.getLogger("benchmarks.render_parity")


def relabelled(checkpoint: str, image_id: str, work: Path) -> str:
    """A copy of ``checkpoint`` whose recorded image id is ``image_id`` (same weights)."""
    out = work / "relabelled" / f"{Path(checkpoint).stem}-{image_id.rsplit(':', 1)[-1]}.pt"
    if not out.is_file():
        payload = torch.load(checkpoint, map_location="cpu", weights_only=False)
        payload["image_encoder_id"] = image_id
        out.parent.mkdir(parents=True, exist_ok=True)
        torch.save(payload, out)
    return str(out)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--protocol", default="cpu_powered")
    parser.add_argument("--suite", default="libero_object")
    parser.add_argument("--store", default="data/cpu_powered/memory", help="the store the run trained on")
    parser.add_argument("--run-dir", type=Path, required=True, help="a finished multitask run on --store")
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--episodes", type=int, default=10, help="per task and arm")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--work", type=Path, default=Path("runs/render_parity"))
    parser.add_argument("--episode-cache", type=Path, default=None, help="default: <work>/episodes")
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s", datefmt="%H:%M:%S")

    cfg = get_protocol(args.protocol, args.suite)
    cfg.seed = args.seed
    cfg.train.algorithm = "multitask"
    cfg.train.num_threads = 2
    store = MemoryStore.open(args.store, create=False, clean=False)
    encoder_id, profile = split_embedding_source_id(store.image_encoder_id)
    if profile != "full":
        parser.error(f"{args.store} holds frames of render profile {profile!r}; this compares a full-profile policy")
    checkpoint = train_arm(cfg, store, args.run_dir)  # a finished run with this config resumes at once
    tasks = list(cfg.tasks)[:len(store.stages())]
    pool = RolloutPool(args.workers, cache=EpisodeCache(args.episode_cache or args.work / "episodes"))
    arms = {}
    try:
        for profile in RenderProfile:
            cfg.env.render_profile = profile
            image_id = rollout_image_source_id(encoder_id, cfg)
            ckpt = checkpoint if profile is RenderProfile.FULL else relabelled(checkpoint, image_id, args.work)
            t0 = time.perf_counter()
            arms[profile.value] = play(pool, ckpt, cfg, tasks, args.episodes, image_id)
            logger.info("%s: %d/%d successes (%.0f s of episodes)", profile.value,
                        sum(sum(v.values()) for v in arms[profile.value].values()),
                        sum(len(v) for v in arms[profile.value].values()), time.perf_counter() - t0)
    finally:
        pool.close()
    setups = {"multitask": {arm: {str(t): {str(i): s for i, s in v.items()} for t, v in result.items()}
                            for arm, result in arms.items()}}
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"protocol": args.protocol, "suite": args.suite, "store": args.store,
                                         "run_dir": str(args.run_dir), "checkpoint": checkpoint, "seed": args.seed,
                                         "episodes_per_task": args.episodes, "image_encoder_id": encoder_id,
                                         "setups": setups}, indent=2) + "\n")
    print(f"render profiles full vs lowpoly; protocol {args.protocol} on {args.suite}, {checkpoint}")
    print(summarise(setups, reference="full", other="lowpoly"))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
