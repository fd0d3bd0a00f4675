"""Retrieval accuracy offline on every paper suite: does D_R find a deployment task's own demos?

Retrieval reads only a demo's scene key (its first frame's agentview embedding after the reset's
settling) and its description's embedding, so no expert and no episode is needed: for every task
of a suite the benchmark resets the env to init states, encodes the first agentview frame with the
configured image encoder, and paraphrases the instruction per demo as ingestion does
(``pipeline.language.paraphrase.demo_description``).

- M: ``--memory-per-task`` (8, the paper's) demos per task, drawn with ``--seed`` from the first
  ``DemoConfig.n_demos_per_task`` training init states, each with its own paraphrase;
- queries: the first frame of every deployment init state (30-49) with the task's instruction;
- distances: ``paper`` = ``alpha_v * L2(scene) + alpha_l * L2(language)`` with the suite's alphas,
  and ``scaled`` = the same with each term divided by its median pairwise distance in M
  (``store.search.scale_aware_weights``);
- accuracy: the fraction of the k = 8 retrieved demos that belong to the query's task (the review's
  ``retrieval_accuracy``), and top-1 accuracy.

Embeddings are cached per suite under ``--cache`` (rendering is the cost: ~25 resets per task), so
a rerun only renders what is missing.

    .venv/bin/python benchmarks/retrieval_accuracy.py --protocol paper --out results/retrieval_accuracy.json
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pipeline.language.paraphrase import demo_description  # noqa: E402
from pipeline.protocols import add_config_arguments, config_from_args  # noqa: E402
from store.search import brute_force_top_k, scale_aware_weights  # noqa: E402
from pipeline.sim.suites import SUITES, list_tasks  # noqa: E402


def first_frames(suite: str, cfg, init_states: list[int], cache: Path) -> dict[int, np.ndarray]:
    """task index -> (len(init_states), D) agentview embeddings of the reset frames (cached)."""
    from models.encoders import get_image_encoder
    from pipeline.sim.envs import LiberoEnv

    path = cache / f"{suite}_{cfg.encoder.image_encoder}_{cfg.env.camera_size}px.npz"
    have = dict(np.load(path)) if path.is_file() else {}
    encoder = None
    out: dict[int, np.ndarray] = {}
    for task in range(len(list_tasks(suite))):
        key = f"task{task}_inits{'-'.join(map(str, init_states))}"
        if key not in have:
            encoder = encoder or get_image_encoder(cfg.encoder.image_encoder, checkpoint=cfg.encoder.image_checkpoint)
            start = time.perf_counter()
            with LiberoEnv.from_env_config(suite, task, cfg.env) as env:
                images = np.stack([env.reset(i).agentview_rgb for i in init_states])
            have[key] = encoder.encode(images).astype(np.float32)
            path.parent.mkdir(parents=True, exist_ok=True)
            tmp = path.with_name(f".{path.stem}.tmp.npz")
            np.savez(tmp, **have)
            os.replace(tmp, path)
            print(f"  {suite} task {task}: {len(init_states)} first frames in {time.perf_counter() - start:.0f} s", flush=True)
        out[task] = have[key]
    return out


def evaluate_suite(suite: str, cfg, k: int, per_task: int, seed: int, cache: Path) -> dict:
    from models.encoders import get_language_encoder

    train_inits = cfg.env.train_init_states()[: cfg.demos.n_demos_per_task]
    deploy = list(cfg.env.deploy_init_states)
    frames = first_frames(suite, cfg, train_inits + deploy, cache)
    tasks = list_tasks(suite)
    lang = get_language_encoder()
    rng = np.random.default_rng(seed)
    ids, keys, descs, labels = [], [], [], []
    for t, info in enumerate(tasks):
        for j in sorted(rng.choice(len(train_inits), size=min(per_task, len(train_inits)), replace=False)):
            ids.append(f"{t}/demo_{j}")
            keys.append(frames[t][j])
            descs.append(demo_description(info.language, f"demo_{j}", cfg.store.description_seed, cfg.store.paraphraser))
            labels.append(t)
    scene_keys = np.stack(keys)
    lang_embs = np.asarray(lang.encode(descs), dtype=np.float32)
    labels_arr = np.array(labels)
    instr = np.asarray(lang.encode([info.language for info in tasks]), dtype=np.float32)
    a_v, a_l = cfg.review.alphas(suite)
    weights = {"paper": (a_v, a_l), "scaled": scale_aware_weights(scene_keys, lang_embs, a_v, a_l)}
    out = {"suite": suite, "n_tasks": len(tasks), "memory": len(ids), "k": k, "alphas": [a_v, a_l],
           "scaled_alphas": list(weights["scaled"]), "distances": {}}  # fmt: skip
    for name, (wv, wl) in weights.items():
        accs, top1, per_task_acc = [], [], []
        for t in range(len(tasks)):
            task_accs = []
            for q in range(len(train_inits), len(train_inits) + len(deploy)):
                found = brute_force_top_k(ids, scene_keys, lang_embs, frames[t][q], instr[t], k, wv, wl)
                got = np.array([labels_arr[ids.index(r.demo_id)] for r in found])
                task_accs.append(float(np.mean(got == t)))
                top1.append(float(got[0] == t))
            accs += task_accs
            per_task_acc.append(float(np.mean(task_accs)))
        out["distances"][name] = {"accuracy": float(np.mean(accs)), "top1": float(np.mean(top1)),
                                  "worst_task": float(np.min(per_task_acc)), "per_task": per_task_acc}  # fmt: skip
    d_v = np.linalg.norm(scene_keys[:, None] - scene_keys[None], axis=-1)
    d_l = np.linalg.norm(lang_embs[:, None] - lang_embs[None], axis=-1)
    same = labels_arr[:, None] == labels_arr[None]
    off = ~np.eye(len(ids), dtype=bool)
    out["median_scene_distance"] = {"same_task": float(np.median(d_v[same & off])), "other_task": float(np.median(d_v[~same]))}
    out["median_language_distance"] = {"same_task": float(np.median(d_l[same & off])), "other_task": float(np.median(d_l[~same]))}
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    add_config_arguments(parser)
    parser.add_argument("--suites", nargs="*", default=list(SUITES))
    parser.add_argument("--memory-per-task", type=int, default=8)
    parser.add_argument("--k", type=int, default=8)
    parser.add_argument("--seed", type=int, default=0, help="which training demos form M")
    parser.add_argument("--cache", default="runs/retrieval_accuracy", help="first-frame embedding cache directory")
    parser.add_argument("--out", required=True)
    args = parser.parse_args(argv)
    cfg = config_from_args(args)
    results = []
    for suite in args.suites:
        print(f"{suite}:", flush=True)
        results.append(evaluate_suite(suite, cfg, args.k, args.memory_per_task, args.seed, Path(args.cache)))
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"results": results, "n_demos_per_task": cfg.demos.n_demos_per_task}, indent=1))
    print("\n| suite | alphas (v, l) | accuracy paper | top-1 paper | worst task paper | accuracy scaled | top-1 scaled | "
          "worst task scaled | median scene dist same / other task | median language dist same / other |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for r in results:
        p, s = r["distances"]["paper"], r["distances"]["scaled"]
        print(f"| {r['suite']} | {r['alphas'][0]}, {r['alphas'][1]} | {p['accuracy']:.3f} | {p['top1']:.3f} | "
              f"{p['worst_task']:.3f} | {s['accuracy']:.3f} | {s['top1']:.3f} | {s['worst_task']:.3f} | "
              f"{r['median_scene_distance']['same_task']:.2f} / {r['median_scene_distance']['other_task']:.2f} | "
              f"{r['median_language_distance']['same_task']:.3f} / {r['median_language_distance']['other_task']:.3f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
