"""The base-policy quality bar (issue 4, section 7): single-task success per lever, with intervals.

    .venv/bin/python benchmarks/policy_levers.py --task 1 --variants base,ee_pose,deterministic \
        --demos data/levers/demos --demos dart=data/levers/demos_dart --episodes 20 --epochs 30

For every (variant, task, seed): one store per (demo set, task) under ``<work>/stores`` (ingested
once, reused), a single-task policy trained by the registered ``multitask`` algorithm on that
task's demos (``run_lifelong`` with one stage, no evaluation during training), then ``--episodes``
closed-loop episodes on the task's deployment init states (``EnvConfig.deploy_init_states``,
disjoint from the demos' init states).  Results are appended to ``<work>/results.jsonl`` after
every run, so a rerun skips what is done; the table (success with a 95% Wilson interval, mean
training loss, train and rollout seconds) is printed and written to ``<work>/levers.md``.

A variant is a named set of ``RunConfig`` overrides plus the demo set it trains on (``VARIANTS``
below); the demo sets are the ``--demos [name=]DIR`` directories (unnamed = ``clean``).  The sets
named ``clean`` and ``dart`` are checked against the DART noise their task files were generated
with (``DEMO_SET_NOISE``): DART noise 0.1 is the generation default since 2026-12-16, so clean
demos come from ``lifelong generate --dart-noise 0`` and the default set-up is ``norm_ee_pos_dart``.
``--paired BASELINE:VARIANT`` adds a table of the variant against its baseline, paired per init
state on every (task, seed) both ran.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Callable

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
os.environ.setdefault("MUJOCO_GL", "egl")

from pipeline.report.stats import paired_difference, wilson_interval  # noqa: E402
from pipeline.report.tables import markdown_table  # noqa: E402


@dataclass(frozen=True)
class Variant:
    description: str
    overrides: dict[str, Any] = field(default_factory=dict)
    demos: str = "clean"  #: which --demos set it trains on
    n_aug: int = 0  #: augmented embedding variants per frame in its store
    dtype: str = "float32"  #: its store's frame-embedding format (``store.codec``)


#: Every variant pins what the defaults changed after it was measured, so that its rows in
#: results.jsonl stay reproducible: the ones measured before input standardisation became the
#: default pin it off, the "norm*" ones pin it on, and all of them pin the joint + gripper proprio
#: of the time unless they set their own (the hand position joined the default proprio later:
#: "norm_ee_pos" is the default set-up now).
JOINT_GRIPPER = ["joint_states", "gripper_states"]
RAW = {"input_normalization": "none", "proprio_keys": JOINT_GRIPPER}
STANDARDIZED = {"input_normalization": "standardize", "proprio_keys": JOINT_GRIPPER}
#: The default set-up since 2026-12-15 (standardised inputs, joint + gripper + hand position), pinned
#: so that the levers measured on top of it stay reproducible if the defaults move again.
NORM_EE_POS = {**STANDARDIZED, "proprio_keys": ["joint_states", "gripper_states", "ee_pos"]}

VARIANTS: dict[str, Variant] = {
    "base": Variant("paper policy (GMM, mode), joint+gripper proprio, raw (unstandardised) inputs", {"policy": RAW}),
    "ee_pose": Variant("+ end-effector position and orientation in the proprio",
                       {"policy": {**RAW, "proprio_keys": ["joint_states", "gripper_states", "ee_pos", "ee_ori"]}}),
    "deterministic": Variant("deterministic (MSE) head instead of the 5-mode GMM", {"policy": {**RAW, "head": "deterministic"}}),
    "sample": Variant("GMM head, sampled actions instead of the most likely mode", {"policy": {**RAW, "inference": "sample"}}),
    "history5": Variant("history 5 instead of 10", {"policy": {**RAW, "history": 5}}),
    "concat": Variant("one concatenated token per step instead of one token per modality",
                      {"policy": {**RAW, "tokenization": "concat"}}),
    "dart": Variant("DART demos (noise on executed actions, clean labels)", {"policy": RAW}, demos="dart"),
    "aug2": Variant("2 augmented image embeddings per frame (random shift + colour jitter)", {"policy": RAW}, n_aug=2),
    "norm": Variant("inputs standardised per dimension (embeddings and proprio; stats of the training frames)",
                    {"policy": STANDARDIZED}),
    "norm_ee_pos": Variant("standardised inputs + end-effector position (no axis-angle: it wraps at +-pi), clean demos",
                           {"policy": NORM_EE_POS}),
    "norm_ee_pos_deterministic": Variant("the default set-up with a deterministic (MSE) head instead of the GMM",
                                         {"policy": {**NORM_EE_POS, "head": "deterministic"}}),
    "norm_ee_pos_history5": Variant("the default set-up with history 5 instead of 10",
                                    {"policy": {**NORM_EE_POS, "history": 5}}),
    "norm_ee_pos_dart": Variant("the default set-up since 2026-12-16: norm_ee_pos on DART demos", {"policy": NORM_EE_POS},
                                demos="dart"),
    "norm_ee_pos_dart_u5": Variant("the default set-up on a u5-sqrt memory (5-bit codes, 57x smaller than raw)",
                                   {"policy": NORM_EE_POS}, demos="dart", dtype="u5-sqrt"),
    "norm_history2": Variant("standardised inputs, history 2 (less room to copy the previous actions)",
                             {"policy": {**STANDARDIZED, "history": 2}}),
    "norm_dart": Variant("standardised inputs + DART demos", {"policy": STANDARDIZED},
                         demos="dart"),
    "ee_pose_dart": Variant("ee pose in the proprio + DART demos",
                            {"policy": {**RAW, "proprio_keys": ["joint_states", "gripper_states", "ee_pos", "ee_ori"]}},
                            demos="dart"),
}


#: What the named demo sets must have been generated with (the DART noise std a task file records
#: in its generation settings), so that a set's name cannot lie: since DART noise became the
#: generation default (2026-12-16), clean demos need ``lifelong generate --dart-noise 0``.
DEMO_SET_NOISE: dict[str, Callable[[float], bool]] = {"clean": lambda std: std == 0, "dart": lambda std: std > 0}


def demo_file(demo_dir: Path, suite: str, task: int) -> Path:
    from pipeline.sim.suites import get_task

    return demo_dir / suite / f"{get_task(suite, task).name}_demo.hdf5"


def demo_noise(path: Path, demo_set: str) -> float:
    """The DART noise std ``path`` was generated with, checked against what ``demo_set`` means."""
    from pipeline.demos.hdf5 import read_demo_file_meta

    if not path.exists():
        raise SystemExit(f"no demos at {path}: run `lifelong generate` first")
    std = float(read_demo_file_meta(path).generation.get("dart_noise_std") or 0.0)
    wants = DEMO_SET_NOISE.get(demo_set)
    if wants is not None and not wants(std):
        raise SystemExit(
            f"demo set {demo_set!r} ({path}) was generated with DART noise std {std}; clean demos need "
            "`lifelong generate --dart-noise 0`, DART demos a positive noise (pass them as dart=DIR)"
        )
    return std


def parse_demo_sets(items: list[str]) -> dict[str, Path]:
    sets: dict[str, Path] = {}
    for item in items:
        name, _, path = item.rpartition("=")
        sets[name or "clean"] = Path(path)
    return sets


def store_for(work: Path, demo_path: Path, demo_set: str, task: int, cfg, progress: bool = True) -> Any:
    """The store of one (demo set, task, ``cfg.store.n_aug``, ``cfg.store.dtype``), ingested from
    ``demo_path`` (the task file ``run_one`` checked with ``demo_noise``) on first use.  A coded
    store is converted from the float32 one (``store.convert``: what ingesting in that format would
    store, without encoding the images again)."""
    from models.encoders import get_image_encoder
    from pipeline.lifelong.ingest import ingest_from_config
    from store.convert import convert_store
    from store.memory import MemoryStore

    suffix = "" if cfg.store.dtype == "float32" else f"-{cfg.store.dtype}"
    uri = work / "stores" / f"{demo_set}-aug{cfg.store.n_aug}{suffix}" / f"task{task}"
    store = MemoryStore.open(uri, dtype=cfg.store.dtype, n_aug=cfg.store.n_aug,
                             index_threshold=cfg.store.index_threshold)
    if not store.demo_ids():
        if suffix:
            float_cfg = replace(cfg, store=replace(cfg.store, dtype="float32"))
            source = store_for(work, demo_path, demo_set, task, float_cfg, progress)
            encoder = get_image_encoder(cfg.encoder.image_encoder, num_threads=1)
            convert_store(source, store, value_range=encoder.output_range)
        else:
            ingest_from_config([demo_path], cfg, stage=0, store=store, progress=progress)
    return store


def run_one(args, variant_name: str, task: int, seed: int, demo_sets: dict[str, Path]) -> dict[str, Any]:
    import numpy as np

    from pipeline.lifelong.loop import run_lifelong
    from pipeline.protocols import apply_overrides, get_protocol
    from pipeline.lifelong.rollout import cycled, run_episodes
    from pipeline.sim.suites import get_task

    variant = VARIANTS[variant_name]
    cfg = apply_overrides(get_protocol("paper", args.suite), variant.overrides)
    cfg.tasks = [task]
    cfg.seed = seed
    cfg.train.algorithm = "multitask"
    cfg.train.eval_every = 0
    cfg.train.n_epochs = args.epochs
    cfg.store.n_aug = variant.n_aug
    cfg.store.dtype = variant.dtype
    cfg.train.num_threads = args.threads
    cfg.encoder.num_threads = args.threads
    # epochs are part of the row key, so they are part of the run dir: a 60-epoch run must not
    # resume (and be refused by) the 30-epoch run of the same variant, task and seed.
    cfg.run_dir = str(args.work / "runs" / variant_name / f"task{task}" / f"seed{seed}-epochs{args.epochs}")
    if variant.demos not in demo_sets:
        raise SystemExit(f"variant {variant_name!r} needs --demos {variant.demos}=DIR")
    demo_path = demo_file(demo_sets[variant.demos], cfg.suite, task)
    noise = demo_noise(demo_path, variant.demos)
    store = store_for(args.work, demo_path, variant.demos, task, cfg, progress=not args.no_progress)

    t0 = time.perf_counter()
    result = run_lifelong(cfg, store, progress=not args.no_progress)
    train_s = time.perf_counter() - t0
    losses = [r["loss"] for r in result.loss_curve]
    info = get_task(cfg.suite, task)
    inits = cycled(cfg.env.deploy_init_states, args.episodes)
    t0 = time.perf_counter()
    episodes = run_episodes(
        result.checkpoints[-1], cfg.suite, task, inits, info.language, cfg, n_workers=args.workers,
        progress=not args.no_progress, image_encoder_id=store.image_encoder_id,
    )
    rollout_s = time.perf_counter() - t0
    successes = int(sum(e.success for e in episodes))
    return dict(
        variant=variant_name, task=task, task_name=info.name, seed=seed, epochs=args.epochs,
        n_demos=len(store.demo_ids()), episodes=len(episodes), successes=successes,
        success_inits=[e.init_state_index for e in episodes if e.success],
        episode_inits=[e.init_state_index for e in episodes], demo_dart_noise_std=noise,
        mean_length=float(np.mean([e.length for e in episodes])),
        first_loss=losses[0], final_loss=losses[-1], train_s=train_s, rollout_s=rollout_s,
        checkpoint=str(result.checkpoints[-1]),
    )


def table(rows: list[dict[str, Any]]) -> str:
    header = ["variant", "task", "seed", "demos", "epochs", "success", "95% interval", "final loss",
              "train s", "rollout s", "what"]
    cells = []
    for r in rows:
        lo, hi = wilson_interval(r["successes"], r["episodes"])
        cells.append([
            r["variant"], str(r["task"]), str(r["seed"]), str(r["n_demos"]), str(r["epochs"]),
            f"{r['successes']}/{r['episodes']} ({100 * r['successes'] / r['episodes']:.0f}%)",
            f"{100 * lo:.0f}-{100 * hi:.0f}%", f"{r['final_loss']:.2f}", f"{r['train_s']:.0f}",
            f"{r['rollout_s']:.0f}", VARIANTS[r["variant"]].description,
        ])
    return markdown_table(header, cells)


def episode_outcomes(row: dict[str, Any]) -> dict[int, bool]:
    """Init state -> success of one run.  Rows written before ``episode_inits`` was recorded ran
    ``cycled(EnvConfig().deploy_init_states, episodes)``, as ``run_one`` does."""
    inits = row.get("episode_inits")
    if inits is None:
        from pipeline.core.config import EnvConfig
        from pipeline.lifelong.rollout import cycled

        inits = cycled(EnvConfig().deploy_init_states, row["episodes"])
    if len(set(inits)) != len(inits):
        raise SystemExit(f"{row['variant']} task {row['task']} seed {row['seed']}: repeated init states cannot be paired")
    solved = set(row["success_inits"])
    return {int(i): i in solved for i in inits}


def paired_rows(rows: list[dict[str, Any]], baseline: str, variant: str) -> list[dict[str, Any]]:
    """``variant`` against ``baseline`` on every (task, seed, epochs) both ran, paired per init
    state (``pipeline.report.stats.paired_difference``), plus a pooled row over all those pairs."""
    by_key = {(r["variant"], r["task"], r["seed"], r["epochs"]): r for r in rows}
    out, pooled_v, pooled_b = [], [], []
    for _, task, seed, epochs in sorted(k for k in by_key if k[0] == variant):
        base_row = by_key.get((baseline, task, seed, epochs))
        if base_row is None:
            continue
        mine, theirs = episode_outcomes(by_key[(variant, task, seed, epochs)]), episode_outcomes(base_row)
        shared = sorted(set(mine) & set(theirs))
        v, b = [mine[i] for i in shared], [theirs[i] for i in shared]
        pooled_v += v
        pooled_b += b
        out.append(dict(task=str(task), seed=str(seed), variant_successes=sum(v), base_successes=sum(b),
                        **paired_difference(v, b)))
    if len(out) > 1:
        out.append(dict(task="all", seed="all", variant_successes=sum(pooled_v), base_successes=sum(pooled_b),
                        **paired_difference(pooled_v, pooled_b)))
    return out


def paired_table(rows: list[dict[str, Any]], baseline: str, variant: str) -> str:
    header = ["task", "seed", baseline, variant, "difference (points)", "Wald 95%", "gained", "lost"]
    cells = [[p["task"], p["seed"], f"{p['base_successes']}/{p['n']}", f"{p['variant_successes']}/{p['n']}",
              f"{100 * p['diff']:+.0f}", f"[{100 * p['low']:+.0f}, {100 * p['high']:+.0f}]", str(p["b"]), str(p["c"])]
             for p in paired_rows(rows, baseline, variant)]
    return markdown_table(header, cells)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--suite", default="libero_object")
    ap.add_argument("--task", type=int, action="append", required=True, help="repeatable")
    ap.add_argument("--variants", default="base", help=f"comma-separated, of: {', '.join(VARIANTS)}")
    ap.add_argument("--seeds", default="1", help="comma-separated training seeds")
    ap.add_argument("--demos", action="append", default=[], help="[name=]DIR of `lifelong generate` output (repeatable)")
    ap.add_argument("--episodes", type=int, default=20)
    ap.add_argument("--epochs", type=int, default=50)
    ap.add_argument("--workers", type=int, default=1, help="rollout worker processes")
    ap.add_argument("--threads", type=int, default=1, help="torch threads for training and encoding")
    ap.add_argument("--work", type=Path, default=Path("runs/levers"))
    ap.add_argument("--no-progress", action="store_true")
    ap.add_argument("--paired", action="append", default=[], metavar="BASELINE:VARIANT",
                    help="also print VARIANT against BASELINE paired per init state on every task and seed both "
                    "ran (repeatable)")
    args = ap.parse_args(argv)
    pairs = [tuple(p.split(":", 1)) for p in args.paired]
    bad = [p for p in args.paired if ":" not in p] + [v for pair in pairs if len(pair) == 2 for v in pair if v not in VARIANTS]
    if bad:
        ap.error(f"--paired needs BASELINE:VARIANT of known variants; got {bad}")
    names = [v for v in args.variants.split(",") if v]
    unknown = [v for v in names if v not in VARIANTS]
    if unknown:
        ap.error(f"unknown variants {unknown}; known: {', '.join(VARIANTS)}")
    demo_sets = parse_demo_sets(args.demos or ["data/levers/demos"])
    args.work.mkdir(parents=True, exist_ok=True)
    results_path = args.work / "results.jsonl"
    rows = [json.loads(line) for line in results_path.read_text().splitlines() if line.strip()] if results_path.exists() else []
    done = {(r["variant"], r["task"], r["seed"], r["epochs"]) for r in rows}
    for name in names:
        for task in args.task:
            for seed in (int(s) for s in args.seeds.split(",")):
                if (name, task, seed, args.epochs) in done:
                    continue
                row = run_one(args, name, task, seed, demo_sets)
                rows.append(row)
                with open(results_path, "a") as fh:
                    fh.write(json.dumps(row) + "\n")
                print(f"{name} task {task} seed {seed}: {row['successes']}/{row['episodes']}", flush=True)
    text = table(rows)
    for baseline, variant in pairs:
        text += f"\n\n{variant} against {baseline}, paired per init state:\n\n" + paired_table(rows, baseline, variant)
    (args.work / "levers.md").write_text(text + "\n")
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
