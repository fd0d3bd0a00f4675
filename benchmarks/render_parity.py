"""Does success depend on the render profile? (issue 20 item 3)  Two comparisons on the same
deployment init states, each paired against a policy trained and rolled out under ``full``:

1. **cross-profile rollout**: that same checkpoint rolled out under ``lowpoly``
   (``pipeline.sim.render_profile``).  Inference is the policy's mode, so a pair differs only by
   the pixels: does a policy trained on one profile tolerate the other?  The pipeline refuses
   such a rollout; this benchmark alone makes it, on a copy of the checkpoint relabelled with the
   lowpoly image id (``<work>/relabelled/``).
2. **retrained** (``--lowpoly-store``): the same set-up trained, with the same config and seed, on
   a store of the same demo trajectories rendered under ``lowpoly`` (``lifelong generate`` with
   ``--set env.render_profile='"lowpoly"'`` and the same generation seed records the same states),
   rolled out under ``lowpoly``.  This is the profile's parity for a pipeline that records its own
   demos; its pairs also carry training-run variance (two trainings on one data set already
   differ by 15-20 points here, docs/memory.md).

Episodes go through an episode cache, so the ``full`` arm reuses what the powered experiment
already played and reruns play nothing again.

    .venv/bin/python benchmarks/render_parity.py --protocol cpu_powered --suite libero_object \\
        --store data/cpu_powered/memory --run-dir runs/cpu_powered/libero_object/multitask/seed1 \\
        --lowpoly-store data/render_parity/memory \\
        --episode-cache runs/cpu_powered/libero_object/review/episodes \\
        --json results/cpu_powered/libero_object/render_parity.json
"""

from __future__ import annotations

import argparse
import copy
import hashlib
import json
import logging
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
os.environ.setdefault("MUJOCO_GL", "egl")

import torch  # noqa: E402

from format_parity import add_parity_arguments, multitask_config, play, summarise, train_arm  # noqa: E402
from pipeline.core.modes import RenderProfile  # noqa: E402
from pipeline.lifelong.episode import rollout_image_source_id  # noqa: E402
from pipeline.lifelong.episode_cache import EpisodeCache  # noqa: E402
from pipeline.lifelong.rollout import RolloutPool  # noqa: E402
from pipeline.sim.render_profile import split_embedding_source_id  # noqa: E402
from store.memory import MemoryStore  # noqa: E402

logger = logging.getLogger("benchmarks.render_parity")


def relabelled(checkpoint: str, image_id: str, work: Path) -> str:
    """A copy of ``checkpoint`` whose recorded image id is ``image_id`` (same weights)."""
    digest = hashlib.sha256(Path(checkpoint).read_bytes()).hexdigest()[:12]  # other weights, other copy
    out = work / "relabelled" / f"{Path(checkpoint).stem}-{digest}-{image_id.rsplit(':', 1)[-1]}.pt"
    if not out.is_file():
        payload = torch.load(checkpoint, map_location="cpu", weights_only=False)
        payload["image_encoder_id"] = image_id
        out.parent.mkdir(parents=True, exist_ok=True)
        torch.save(payload, out)
    return str(out)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_parity_arguments(parser, store_help="the store the run trained on")
    parser.add_argument("--run-dir", type=Path, required=True, help="a finished multitask run on --store")
    parser.add_argument("--lowpoly-store", default=None,
                        help="a store of the same demos rendered under lowpoly: also train and play the retrained arm")
    parser.add_argument("--episodes", type=int, default=10, help="per task and arm")
    parser.add_argument("--work", type=Path, default=Path("runs/render_parity"))
    args = parser.parse_args(argv)
    if len(args.seeds) != 1:
        parser.error("render_parity trains one seed per run; give one --seeds value")
    args.seed = args.seeds[0]
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s", datefmt="%H:%M:%S")

    cfg = multitask_config(args, args.seed)
    store = MemoryStore.open(args.store, create=False, clean=False)
    encoder_id, profile = split_embedding_source_id(store.image_encoder_id)
    if profile != RenderProfile.FULL.value:
        parser.error(f"{args.store} holds frames of render profile {profile!r}; this compares a full-profile policy")
    checkpoint = train_arm(cfg, store, args.run_dir)  # a finished run with this config resumes at once
    tasks = list(cfg.tasks)[:len(store.stages())]
    low = copy.deepcopy(cfg)
    low.env.render_profile = RenderProfile.LOWPOLY
    low_id = rollout_image_source_id(encoder_id, low)
    retrained = None
    if args.lowpoly_store is not None:
        low_store = MemoryStore.open(args.lowpoly_store, create=False, clean=False)
        if low_store.image_encoder_id != low_id:
            parser.error(f"{args.lowpoly_store} holds {low_store.image_encoder_id!r}; expected {low_id!r}")
        retrained = train_arm(low, low_store, args.work / "lowpoly" / "multitask" / f"seed{args.seed}")
    arms_to_play = [("full", checkpoint, cfg, store.image_encoder_id),
                    ("lowpoly rollout", relabelled(checkpoint, low_id, args.work), low, low_id)]
    if retrained is not None:
        arms_to_play.append(("lowpoly retrained", retrained, low, low_id))
    pool = RolloutPool(args.workers, cache=EpisodeCache(args.episode_cache or args.work / "episodes"))
    arms = {}
    try:
        for name, ckpt, arm_cfg, image_id in arms_to_play:
            t0 = time.perf_counter()
            result = play(pool, ckpt, arm_cfg, tasks, args.episodes, image_id)
            arms[name] = {str(t): {str(i): s for i, s in v.items()} for t, v in result.items()}
            logger.info("%s: %d/%d successes (%.0f s of episodes)", name, sum(sum(v.values()) for v in result.values()),
                        sum(len(v) for v in result.values()), time.perf_counter() - t0)
    finally:
        pool.close()
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"protocol": args.protocol, "suite": args.suite, "store": args.store,
                                         "lowpoly_store": args.lowpoly_store, "run_dir": str(args.run_dir),
                                         "checkpoint": checkpoint, "retrained_checkpoint": retrained,
                                         "seed": args.seed, "episodes_per_task": args.episodes,
                                         "image_encoder_id": encoder_id, "arms": arms}, indent=2) + "\n")
    print(f"render profiles; protocol {args.protocol} on {args.suite}, full-profile checkpoint {checkpoint}")
    for other in [name for name in arms if name != "full"]:
        print(f"\n{other} vs full:")
        print(summarise({"multitask": arms}, reference="full", other=other))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
