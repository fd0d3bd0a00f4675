"""Local adaptation from a converged policy: the loss spike of a fresh AdamW, with and without warmup.

    .venv/bin/python benchmarks/adaptation_warmup.py runs/cpu/libero_object/er/seed21/checkpoints/stage_02.pt \
        --store data/cpu/memory --warmup 0 --warmup 50 --epochs 3

A review fine-tunes a copy of the base policy theta with a fresh optimiser (``pipeline.review.adapt.adapt_policy``
-> ``pipeline.lifelong.train.train_epochs``).  For every task whose demos the run's memory M holds, this script
adapts copies of theta on those demos (uniform weights, as RULA) once per ``--warmup`` value
(``TrainConfig.warmup_steps``), all from the same seed, and prints side by side: theta's own NLL on the
demos (eval mode), and for each setting the worst step loss after the first update and the mean loss
of every epoch (train mode, so with dropout: a little above theta's eval-mode NLL even without any
spike).  No simulator, about a minute per task on one CPU core.
"""

from __future__ import annotations

import argparse
import copy
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402
import torch  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    from pipeline.lifelong.checkpoint import load_policy
    from pipeline.core.config import TrainConfig
    from pipeline.lifelong.data import WindowDataset
    from pipeline.review.memory import require_memory_ids, run_memory_ids
    from pipeline.lifelong.train import train_epochs
    from store.memory import MemoryStore

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("checkpoint", help="a lifelong run's checkpoint (its resume.pt names the memory M)")
    parser.add_argument("--store", required=True, help="the run's memory store URI")
    parser.add_argument("--warmup", type=int, action="append", help="warmup steps to compare (repeatable; default 0 and 50)")
    parser.add_argument("--epochs", type=int, default=3)
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args(argv)
    warmups = args.warmup or [0, 50]
    torch.set_num_threads(args.threads)

    theta, _ = load_policy(args.checkpoint)
    store = MemoryStore.open(args.store, create=False)
    memory = require_memory_ids(run_memory_ids(args.checkpoint), args.checkpoint)
    labels = store.gt_tasks_for_metrics(memory)  # metrics only: groups M's demos by task for the table
    by_task: dict[str, list[str]] = {}
    for demo_id, label in zip(memory, labels):
        by_task.setdefault(str(label), []).append(demo_id)

    header = ["task (metrics label)", "demos", "theta NLL (eval mode)",
              *[f"warmup {w}: worst step / epoch means (train mode)" for w in warmups]]
    print(f"| {' | '.join(header)} |\n|{'---|' * len(header)}", flush=True)
    for label, ids in sorted(by_task.items()):
        dataset = WindowDataset.for_policy(store.load_frames(ids), theta.cfg)
        with torch.no_grad():
            base_nll = float(theta.eval().loss(dataset.batch(np.arange(len(dataset)))))
        cells = [label.split("/")[-1][:40], str(len(ids)), f"{base_nll:.1f}"]
        for warmup in warmups:
            copy_ = copy.deepcopy(theta)
            torch.manual_seed(args.seed)
            cfg = TrainConfig(warmup_steps=warmup)
            result = train_epochs(copy_, dataset, cfg, args.epochs, np.random.default_rng(args.seed), progress=False)
            cells.append(f"{max(result.step_losses[1:]):.1f} / " + " / ".join(f"{x:.1f}" for x in result.epoch_losses))
        print(f"| {' | '.join(cells)} |", flush=True)  # row by row: each task takes a while on a loaded CPU
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
