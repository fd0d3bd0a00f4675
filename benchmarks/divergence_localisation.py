"""How well each candidate EDC finds where a rollout left a demo, against privileged sim state.

For every reviewed scenario (a base checkpoint x a task of the protocol): the review rollouts and
the retrieval exactly as ``lifelong review`` runs them (``pipeline.review.run.collect_review``, with the
review's episode cache under ``<run_dir>/review/episodes``, so the review later reuses these
rollouts).  For every pair of a review rollout and a retrieved demo *of the same task* (the
metrics-only ``gt_task`` label; a foreign demo has no meaningful divergence frame):

- the true divergence frame from the gripper/goal-object relations of both (``pipeline.review.divergence``:
  the first demo frame after which the rollout never again comes within ``--threshold`` metres);
- for every candidate = EDC features (``pipeline.review.weighting.EDC_FEATURES``) x band reference
  ("max" = the paper's, "range"): the smoothed EDC, its band, and whether the padded segment
  covers the true frame, and by how much the band's start misses it.

Failed rollouts are the pairs RWLA weights; successful rollouts (no divergence) show how often a
candidate finds a band where there is nothing to find.

    .venv/bin/python benchmarks/divergence_localisation.py --protocol cpu_powered --suite libero_object \\
        --checkpoints runs/cpu_powered/libero_object/er/seed{1,21,42}/checkpoints/stage_04.pt \\
        --out results/cpu_powered/libero_object/divergence_summary.json

Prints one table row per candidate, best first by score = (share of failed pairs whose padded
segment covers the true divergence frame) - (share of successful pairs with a band), and writes
the summary to ``--out`` (JSON) and every pair's numbers beside it (``<out>_pairs.json.gz``).
"""

from __future__ import annotations

import argparse
import dataclasses
import gzip
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pipeline.review.divergence import (  # noqa: E402
    DEFAULT_DIVERGENCE_THRESHOLD_M,
    goal_along,
    keypoints_along,
    localise,
    relation_distance_curve,
    relations,
    true_divergence_frame,
)
from pipeline.core.config import BAND_REFERENCES  # noqa: E402
from pipeline.demos.hdf5 import open_demo_file  # noqa: E402
from pipeline.protocols import add_config_arguments, config_from_args  # noqa: E402
from store.search import gt_task_label  # noqa: E402
from pipeline.lifelong.rollout import RolloutPool  # noqa: E402
from pipeline.review.weighting import (  # noqa: E402
    EDC_FEATURES,
    edc_features,
    edc_summary,
    embedding_distance_curve,
    embedding_distance_matrix,
    smooth,
)


def candidate_names() -> list[tuple[str, str]]:
    return [(f, b) for f in EDC_FEATURES.names() for b in BAND_REFERENCES]


def summarise(pairs: list[dict], candidates: list[tuple[str, str]]) -> list[dict]:
    """Per candidate: band-hit and coverage rates on failed pairs with a true divergence frame,
    the band's start error (median absolute, frames), and the band rate on successful pairs."""
    rows = []
    failed = [p for p in pairs if not p["rollout_success"] and p["divergence"] is not None]
    succeeded = [p for p in pairs if p["rollout_success"]]
    for feat, ref in candidates:
        key = f"{feat}/{ref}"
        locs = [p["candidates"][key] for p in failed]
        errors = [abs(x["start_error"]) for x in locs if x["start_error"] is not None]
        rows.append({
            "features": feat, "band_reference": ref, "n_failed_pairs": len(locs),
            "band_hits": sum(x["band"] for x in locs), "covered": sum(x["covered"] for x in locs),
            # what a segment of the same lengths placed at random in each demo would cover
            "chance_covered": float(sum(x.get("segment_frac", 0.0) for x in locs)),
            "median_abs_start_error": float(np.median(errors)) if errors else None,
            "n_success_pairs": len(succeeded),
            "success_pairs_with_band": sum(p["candidates"][key]["band"] for p in succeeded),
        })  # fmt: skip
        r = rows[-1]
        # The choice of default: how often the weighted segment covers a real divergence, minus
        # how often a band appears where the rollout did not diverge at all.
        r["score"] = (r["covered"] / r["n_failed_pairs"] if r["n_failed_pairs"] else 0.0) - (
            r["success_pairs_with_band"] / r["n_success_pairs"] if r["n_success_pairs"] else 0.0)
    return rows


def score_scenario(ckpt: str, scenario, data, cfg, sources, candidates: list[tuple[str, str]], threshold: float) -> list[dict]:
    """Every (review rollout, same-task retrieved demo) pair of one scenario, scored against its
    privileged divergence frame under every candidate."""
    from pipeline.sim.envs import LiberoEnv

    # Every distinct episode once: base tests on the review rollouts' init states are those rollouts.
    episodes = {e.init_state_index: e for e in [*data.review_episodes, *(data.base_tests or [])]}
    episodes = [episodes[i] for i in sorted(episodes)]
    label = gt_task_label(scenario.suite, scenario.task_name)
    own = [d for d in data.demo_cams if data.gt_tasks[d] == label]
    with LiberoEnv(cfg.suite, scenario.task, cameras=False, settle_steps=cfg.env.settle_steps) as env:
        env.reset(scenario.review_init_states[0])
        demo_rel, demo_goal = {}, {}
        for d in own:
            with open_demo_file(sources.loc[d, "source_file"]) as reader:
                states = reader.states(sources.loc[d, "source_demo"])
            demo_rel[d] = relations(keypoints_along(env, states))
            reached = np.flatnonzero(goal_along(env, states))
            demo_goal[d] = int(reached[0]) if len(reached) else len(states) - 1
        roll_rel = [relations(keypoints_along(env, e.sim_states)) for e in episodes]
    features = sorted({f for f, _ in candidates})
    demo_feats = {(d, f): edc_features(f, data.demo_cams[d], data.stats) for d in own for f in features}
    pairs = []
    for n, episode in enumerate(episodes):
        roll_feats = {f: edc_features(f, episode.camera_embeddings(), data.stats) for f in features}
        for d in own:
            divergence = true_divergence_frame(relation_distance_curve(demo_rel[d], roll_rel[n]), threshold, demo_goal[d])
            pair = {"checkpoint": ckpt, "task": scenario.task, "init_state": episode.init_state_index,
                    "demo_id": d, "rollout_success": bool(episode.success), "rollout_length": episode.length,
                    "demo_length": len(demo_rel[d]), "demo_goal_frame": demo_goal[d], "divergence": divergence,
                    "candidates": {}}  # fmt: skip
            edcs = {f: smooth(embedding_distance_curve(embedding_distance_matrix(demo_feats[d, f], roll_feats[f])),
                              cfg.review.smooth_window) for f in features}  # fmt: skip
            for feat, ref in candidates:
                edc = edcs[feat]
                loc = localise(edc, divergence if divergence is not None else -1, cfg.review.low_frac,
                               cfg.review.high_frac, cfg.review.pad, ref)  # fmt: skip
                floor, peak, argmax = edc_summary(edc)
                pair["candidates"][f"{feat}/{ref}"] = {**dataclasses.asdict(loc), "edc_floor_frac": floor,
                                                       "edc_max": peak, "edc_argmax": argmax}  # fmt: skip
            pairs.append(pair)
    return pairs


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    add_config_arguments(parser)
    parser.add_argument("--checkpoints", nargs="+", required=True, help="base checkpoints (one per seed)")
    parser.add_argument("--tasks", type=int, nargs="*", default=None, help="task indices (default: the config's)")
    parser.add_argument("--store", default=None, help="memory store URI (default: the config's)")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--threshold", type=float, default=DEFAULT_DIVERGENCE_THRESHOLD_M,
                        help="metres (default: %(default)s)")
    parser.add_argument("--with-base-tests", action="store_true",
                        help="also score the base policy's test episodes (init states 30-49; run and cached if missing)")
    parser.add_argument("--out", required=True, help="JSON file of every pair and the summary")
    args = parser.parse_args(argv)

    from pipeline.review.run import collected_reviews, review_episode_cache
    from store.memory import MemoryStore

    cfg = config_from_args(args)
    # The review rollouts and retrieval; with --with-base-tests also the base policy's test
    # episodes (the review's own, from the cache once it ran): more failed rollouts to score.
    cfg.review = dataclasses.replace(cfg.review, test_base=args.with_base_tests)
    store = MemoryStore.reader(cfg.store, args.store)
    sources = store.demos_frame(columns=["demo_id", "source_file", "source_demo"]).set_index("demo_id")
    tasks = args.tasks if args.tasks is not None else list(cfg.tasks or [])
    candidates = candidate_names()
    pairs: list[dict] = []
    start = time.perf_counter()
    with RolloutPool(args.workers, cache=review_episode_cache(cfg)) as pool:
        for ckpt, _theta, scenario, data in collected_reviews(args.checkpoints, store, cfg, tasks, pool):
            pairs += score_scenario(ckpt, scenario, data, cfg, sources, candidates, args.threshold)
            n_failed = sum(not e.success for e in data.review_episodes)
            print(f"[{time.perf_counter() - start:6.0f} s] {Path(ckpt).parts[-3]} task {scenario.task}: "
                  f"{n_failed}/{len(data.review_episodes)} rollouts failed", flush=True)  # fmt: skip
    summary = summarise(pairs, candidates)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    pairs_path = out.with_name(f"{out.stem}_pairs.json.gz")
    payload = {"threshold_m": args.threshold, "review": dataclasses.asdict(cfg.review), "checkpoints": args.checkpoints,
               "tasks": tasks, "summary": summary, "n_pairs": len(pairs), "pairs_in": pairs_path.name}  # fmt: skip
    tmp = pairs_path.with_name(f".{pairs_path.name}.tmp")
    with gzip.open(tmp, "wt") as f:  # every pair's numbers: ~2 MB as plain JSON, ~0.2 MB compressed
        json.dump(pairs, f)
    os.replace(tmp, pairs_path)
    tmp = out.with_name(f".{out.name}.tmp")
    tmp.write_text(json.dumps(payload, indent=1))
    os.replace(tmp, out)
    n_failed = summary[0]["n_failed_pairs"] if summary else 0
    print(f"\n{len(pairs)} pairs; {n_failed} failed-rollout pairs with a true divergence frame; "
          f"{summary[0]['n_success_pairs'] if summary else 0} successful-rollout pairs")  # fmt: skip
    print("| EDC features | band | band found (failed) | covers the divergence | by chance | median abs start error "
          "(frames) | band on successful pairs | score |")
    print("|---|---|---|---|---|---|---|---|")
    for r in sorted(summary, key=lambda r: -r["score"]):
        err = "-" if r["median_abs_start_error"] is None else f"{r['median_abs_start_error']:.0f}"
        print(f"| {r['features']} | {r['band_reference']} | {r['band_hits']}/{r['n_failed_pairs']} | "
              f"{r['covered']}/{r['n_failed_pairs']} | {r['chance_covered']:.1f} | {err} | "
              f"{r['success_pairs_with_band']}/{r['n_success_pairs']} | {r['score']:+.2f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
