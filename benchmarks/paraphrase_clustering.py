"""How well do the MiniLM embeddings of demo descriptions still cluster by task?

For each suite: ``--n`` paraphrases per task (the template paraphraser, or ``--paraphraser
local-lm --model-dir DIR``), embedded with all-MiniLM-L6-v2; reports

- nearest-centroid accuracy, leave-one-out (each description's own task centroid is computed without
  it), by task and by distinct instruction (libero_different_scenes repeats three instructions
  across scenes, so by-task accuracy there is capped by design);
- nearest-source accuracy: the original instruction nearest to the description is its own;
- silhouette (cosine distance) of the task clusters;
- mean cosine similarity to the own source instruction vs to the nearest other one.

    .venv/bin/python benchmarks/paraphrase_clustering.py --n 20 --seed 0
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def loo_nearest_centroid_accuracy(emb: np.ndarray, labels: np.ndarray) -> float:
    """Leave-one-out nearest-centroid accuracy (cosine on unit vectors == L2 on unit vectors)."""
    classes = np.unique(labels)
    sums = np.stack([emb[labels == c].sum(axis=0) for c in classes])
    counts = np.array([(labels == c).sum() for c in classes], dtype=np.float64)
    own = np.searchsorted(classes, labels)
    correct = 0
    for i in range(len(emb)):
        centroids = sums / counts[:, None]
        if counts[own[i]] > 1:
            centroids = centroids.copy()
            centroids[own[i]] = (sums[own[i]] - emb[i]) / (counts[own[i]] - 1)
        d = np.linalg.norm(centroids - emb[i], axis=1)
        correct += int(classes[int(np.argmin(d))] == labels[i])
    return correct / len(emb)


def silhouette_cosine(emb: np.ndarray, labels: np.ndarray) -> float:
    """Mean silhouette with cosine distance; points of singleton clusters count 0."""
    unit = emb / np.linalg.norm(emb, axis=1, keepdims=True)
    dist = 1.0 - unit @ unit.T
    classes = np.unique(labels)
    scores = np.zeros(len(emb))
    for i in range(len(emb)):
        same = labels == labels[i]
        same[i] = False
        if not same.any():
            continue
        a = dist[i, same].mean()
        b = min(dist[i, labels == c].mean() for c in classes if c != labels[i])
        scores[i] = (b - a) / max(a, b)
    return float(scores.mean())


def evaluate_suite(suite: str, paraphraser, language_encoder, n: int, seed: int) -> dict[str, float]:
    from pipeline.sim.suites import list_tasks

    tasks = list_tasks(suite)
    texts, task_labels, instr_labels = [], [], []
    for t in tasks:
        rng = np.random.default_rng([seed, t.index])
        for text in paraphraser.paraphrase(t.language, n, rng):
            texts.append(text)
            task_labels.append(t.name)
            instr_labels.append(t.language)
    task_labels = np.array(task_labels)
    instr_labels = np.array(instr_labels)
    emb = language_encoder.encode(texts)
    sources = sorted({t.language for t in tasks})
    src_emb = language_encoder.encode(sources)
    sims = emb @ src_emb.T
    own = np.array([sources.index(s) for s in instr_labels])
    own_sim = sims[np.arange(len(emb)), own]
    other = sims.copy()
    other[np.arange(len(emb)), own] = -np.inf
    return {
        "tasks": len(tasks),
        "instructions": len(sources),
        "descriptions": len(texts),
        "distinct": len(set(texts)),
        "nc_acc_task": loo_nearest_centroid_accuracy(emb, task_labels),
        "nc_acc_instruction": loo_nearest_centroid_accuracy(emb, instr_labels),
        "nearest_source_acc": float((sims.argmax(axis=1) == own).mean()),
        "silhouette_task": silhouette_cosine(emb, task_labels),
        "cos_own_source": float(own_sim.mean()),
        "cos_nearest_other_source": float(other.max(axis=1).mean()),
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--n", type=int, default=20, help="paraphrases per task")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--paraphraser", default="template", choices=["template", "local-lm"])
    parser.add_argument("--model-dir", default=None, help="local-lm only: a save_pretrained directory")
    parser.add_argument("--suites", nargs="*", default=None)
    parser.add_argument("--num-threads", type=int, default=2)
    args = parser.parse_args(argv)

    import torch

    from models.encoders import get_language_encoder
    from pipeline.language.paraphrase import get_paraphraser
    from pipeline.sim.suites import SUITES

    torch.set_num_threads(args.num_threads)
    kwargs = {"seed": args.seed}
    if args.paraphraser == "local-lm":
        kwargs["model_dir"] = args.model_dir
    paraphraser = get_paraphraser(args.paraphraser, **kwargs)
    lang = get_language_encoder(num_threads=args.num_threads)
    t0 = time.perf_counter()
    rows = {s: evaluate_suite(s, paraphraser, lang, args.n, args.seed) for s in (args.suites or SUITES)}
    print(f"paraphraser={paraphraser.paraphraser_id} n={args.n}/task seed={args.seed} encoder={lang.encoder_id}")
    cols = [
        ("tasks", "tasks"),
        ("instructions", "instr"),
        ("distinct", "distinct"),
        ("nc_acc_task", "NC acc (task)"),
        ("nc_acc_instruction", "NC acc (instr)"),
        ("nearest_source_acc", "nearest src acc"),
        ("silhouette_task", "silhouette"),
        ("cos_own_source", "cos own src"),
        ("cos_nearest_other_source", "cos other src"),
    ]
    print("| suite | " + " | ".join(h for _, h in cols) + " |")
    print("|---" * (len(cols) + 1) + "|")
    for suite, r in rows.items():
        cells = [f"{r[k]}" if isinstance(r[k], int) else f"{r[k]:.3f}" for k, _ in cols]
        print(f"| {suite} | " + " | ".join(cells) + " |")
    print(f"({time.perf_counter() - t0:.1f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
