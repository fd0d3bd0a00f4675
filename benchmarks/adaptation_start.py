"""How each way of starting the local adaptation treats a converged base policy, on real reviews.

For every scenario (a base checkpoint x a task of the protocol) this runs the review's own first
steps (``pipeline.review.run.collect_review``: review rollouts from the review's episode cache, so
nothing is rendered again once ``powered_experiment.sh localise`` ran; retrieval from the run's M;
the weights of ``--weighting``), then adapts copies of theta on the retrieved demos with the real
``pipeline.review.adapt.adapt`` under every ``ReviewConfig.adapt_start``, all from the review's seed, and
prints side by side: theta's eval-mode NLL on the retrieved demos, the copy's eval-mode NLL after
epoch 1 and after the last epoch, and the worst train-mode step loss.

    .venv/bin/python benchmarks/adaptation_start.py --protocol cpu_powered --suite libero_object \\
        --checkpoints runs/cpu_powered/libero_object/er/seed{1,21,42}/checkpoints/stage_04.pt \\
        --epochs 3 --out results/cpu_powered/libero_object/adaptation_start.json

The issue-17 criterion: the first epoch's NLL is no worse than theta's.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pipeline.core.config import ADAPT_STARTS  # noqa: E402
from pipeline.protocols import add_config_arguments, config_from_args  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    import torch

    from pipeline.review.adapt import adapt, compute_weights, scenario_seed
    from pipeline.review.run import collected_reviews, review_episode_cache
    from pipeline.review.memory import run_optimizer_state
    from pipeline.lifelong.rollout import RolloutPool
    from store.memory import MemoryStore

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    add_config_arguments(parser)
    parser.add_argument("--checkpoints", nargs="+", required=True)
    parser.add_argument("--tasks", type=int, nargs="*", default=None)
    parser.add_argument("--store", default=None)
    parser.add_argument("--starts", nargs="*", default=list(ADAPT_STARTS), choices=list(ADAPT_STARTS))
    parser.add_argument("--epochs", type=int, default=3)
    parser.add_argument("--workers", type=int, default=2, help="rollout workers for episodes the cache lacks")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--out", required=True)
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    cfg = config_from_args(args)
    cfg.review = dataclasses.replace(cfg.review, test_base=False)
    store = MemoryStore.reader(cfg.store, args.store)
    tasks = args.tasks if args.tasks is not None else list(cfg.tasks or [])
    out_path = Path(args.out)
    # Resumable: the JSON is rewritten after every scenario, and a rerun keeps the rows it holds
    # for the same epochs and starts instead of adapting them again.
    rows = []
    if out_path.is_file():
        previous = json.loads(out_path.read_text())
        if previous.get("epochs") == args.epochs and previous.get("starts", list(args.starts)) == list(args.starts):
            rows = previous.get("rows", [])
    done = {(r["checkpoint"], r["task"]) for r in rows}
    print("| checkpoint | task | theta NLL | " + " | ".join(f"{s}: epoch 1 / last / worst step" for s in args.starts) + " |")
    print("|---|---|---|" + "---|" * len(args.starts), flush=True)
    carried: dict[str, dict | None] = {}
    with RolloutPool(args.workers, cache=review_episode_cache(cfg)) as pool:
        for ckpt, theta, scenario, data in collected_reviews(args.checkpoints, store, cfg, tasks, pool):
            if (ckpt, scenario.task) in done:
                continue
            if ckpt not in carried:
                carried[ckpt] = run_optimizer_state(ckpt)
            weights = {d: w.weights.astype(np.float32) for d, w in compute_weights(data, cfg.review).items()}
            row = {"checkpoint": ckpt, "task": scenario.task, "starts": {}}
            cells = []
            for start in args.starts:
                run_cfg = dataclasses.replace(cfg, review=dataclasses.replace(cfg.review, adapt_start=start))
                t0 = time.perf_counter()
                out = adapt(theta, data.frames, weights, run_cfg, args.epochs, scenario_seed(cfg, scenario),
                            carried_optimizer_state=carried[ckpt])  # fmt: skip
                row["theta_nll"] = out.theta_nll
                row["starts"][start] = {"nll_first_epoch": out.nll_first_epoch, "nll_last_epoch": out.nll_last_epoch,
                                        "epoch_losses": out.losses, "worst_step_loss": max(out.step_losses),
                                        "first_step_losses": out.step_losses[:20],
                                        "seconds": time.perf_counter() - t0}  # fmt: skip
                cells.append(f"{out.nll_first_epoch:.1f} / {out.nll_last_epoch:.1f} / {max(out.step_losses):.1f}")
            rows.append(row)
            print(f"| {Path(ckpt).parts[-3]} | {scenario.task} | {row['theta_nll']:.1f} | " + " | ".join(cells) + " |",
                  flush=True)  # fmt: skip
            write_rows(out_path, args, cfg, rows)
    summary = write_rows(out_path, args, cfg, rows)
    print("\n| start | first-epoch NLL - theta's, median | scenarios no worse than theta |\n|---|---|---|")
    for start, s in summary.items():
        print(f"| {start} | {s['median_first_epoch_minus_theta']:+.2f} | {s['no_worse_than_theta']}/{s['n']} |")
    return 0


def write_rows(out_path: Path, args: argparse.Namespace, cfg, rows: list[dict]) -> dict:
    """Write the rows so far and their per-start summary (atomically); returns the summary."""
    summary = {}
    for start in args.starts:
        diffs = [r["starts"][start]["nll_first_epoch"] - r["theta_nll"] for r in rows]
        summary[start] = {"median_first_epoch_minus_theta": float(np.median(diffs)),
                          "no_worse_than_theta": int(sum(d <= 0 for d in diffs)), "n": len(diffs)}  # fmt: skip
    out_path.parent.mkdir(parents=True, exist_ok=True)
    tmp = out_path.with_name(out_path.name + ".tmp")
    tmp.write_text(json.dumps({"epochs": args.epochs, "starts": list(args.starts), "weighting": cfg.review.weighting,
                               "edc_features": cfg.review.edc_features, "rows": rows, "summary": summary},
                              indent=1))  # fmt: skip
    tmp.replace(out_path)
    return summary


if __name__ == "__main__":
    raise SystemExit(main())
