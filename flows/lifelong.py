"""Flow ``lifelong``: one suite, one algorithm, a list of seeds -> base checkpoints and M.

Steps (each a subflow or task that calls the plain functions):

1. ``generate-demos`` for the protocol's tasks (resumable: a rerun records nothing new), unless
   ``demo_files`` are given,
2. ``ingest`` into the protocol's memory (idempotent by content hash: a rerun adds no rows),
3. per seed, ``pipeline.lifelong.loop.run_lifelong`` in ``<run_dir>/<algorithm>/seed<seed>`` (it resumes
   a finished or interrupted run with the same config instead of training again), recording the
   final checkpoint in ``base.json`` for ``review`` and ``monitor``,
4. optionally (``review=True``; the quickstart does) the ``review`` flow on that checkpoint.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch
from prefect import flow, get_run_logger, task

from flows.common import (
    base_run_dir,
    cfg_of,
    file_digest,
    flow_config,
    forward_logs,
    markdown_table,
    publish_image,
    publish_markdown,
    write_base_pointer,
)
from flows.generate import generate_demos_flow
from flows.ingest import ingest_flow
from flows.review import review_flow
from pipeline.lifelong.loop import run_lifelong
from pipeline.lifelong.rollout import make_evaluator
from pipeline.protocols import apply_overrides
from store.memory import MemoryStore


def with_algorithm(overrides: dict[str, Any] | None, algorithm: str) -> dict[str, Any]:
    """The overrides with ``train.algorithm`` set (what every subflow of one run must agree on)."""
    out = {k: (dict(v) if isinstance(v, dict) else v) for k, v in (overrides or {}).items()}
    out.setdefault("train", {})
    out["train"] = {**out["train"], "algorithm": algorithm}
    return out


@task(name="train-lifelong", tags=["train"])
def train_lifelong(cfg: dict[str, Any]) -> dict[str, Any]:
    """``run_lifelong`` for one seed; returns paths and the small numbers (never weights)."""

    run_cfg = cfg_of(cfg)
    torch.set_num_threads(run_cfg.train.num_threads)
    store = MemoryStore.open(run_cfg.store.uri, dtype=run_cfg.store.dtype,
                             index_threshold=run_cfg.store.index_threshold, create=False)
    evaluator = None
    if run_cfg.train.eval_every > 0:
        evaluator = make_evaluator(run_cfg, n_workers=run_cfg.review.n_workers, image_encoder_id=store.image_encoder_id)
    try:
        with forward_logs():  # no progress bars in a flow: one log line per epoch instead
            result = run_lifelong(run_cfg, store, evaluator=evaluator, progress=False)
    finally:
        if evaluator is not None:
            evaluator.close()
    matrix = None if result.success_matrix is None else [
        [None if np.isnan(v) else float(v) for v in row] for row in result.success_matrix]
    checkpoint = str(result.final_checkpoint)
    return {
        "run_dir": str(result.run_dir),
        "algorithm": result.algorithm,
        "seed": run_cfg.seed,
        "checkpoint": checkpoint,
        "checkpoint_sha256": file_digest(checkpoint),
        "checkpoints": [str(p) for p in result.checkpoints],
        "stages": list(result.stages),
        "stage_tasks": list(result.stage_tasks),
        "success_matrix": matrix,
        "loss_curve": result.loss_curve,
        "memory_ids": list(result.memory_ids),
        "store_uri": run_cfg.store.uri,
        "resumed_from_stage": result.resumed_from_stage,
    }


def loss_plot(loss_curve: list[dict[str, Any]], path: Path, title: str) -> Path | None:
    """A PNG of the loss per epoch, one line per stage (None when there is no curve)."""
    if not loss_curve:
        return None
    # local: matplotlib costs ~1 s to import and only this artifact needs it; Agg before pyplot
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # noqa: E402 (after the backend is chosen)

    fig, ax = plt.subplots(figsize=(6, 3))
    for stage in sorted({e["stage"] for e in loss_curve}):
        points = [e for e in loss_curve if e["stage"] == stage]
        ax.plot([e["epoch"] for e in points], [e["loss"] for e in points], marker="o", label=f"stage {stage}")
    ax.set_xlabel("epoch")
    ax.set_ylabel("NLL")
    ax.set_title(title)
    ax.legend(fontsize=7)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90, bbox_inches="tight")
    plt.close(fig)
    return path


@flow(name="lifelong", log_prints=True)
def lifelong_flow(
    suite: str = "libero_object",
    protocol: str = "smoke",
    algorithm: str = "er",
    seeds: list[int] | None = None,
    overrides: dict[str, Any] | None = None,
    review: bool = False,
    demo_files: list[str] | None = None,
    task_runner: str = "process",
    max_workers: int | None = None,
    dask_address: str | None = None,
) -> dict[str, Any]:
    """The lifelong phase of ``suite`` with ``algorithm`` for ``seeds`` (default: the protocol's).

    Ends with one base checkpoint per seed and the memory M in the store; ``review=True`` then
    reviews the protocol's deployment scenarios with each base checkpoint.  ``demo_files`` (e.g.
    official LIBERO HDF5 files, one per stage) replaces demo generation.
    """
    logger = get_run_logger()
    overrides = with_algorithm(overrides, algorithm)
    cfg = flow_config(suite, protocol, overrides)
    seeds = list(seeds) if seeds is not None else list(cfg.seeds)
    if demo_files is None:
        generate_demos_flow(suite=suite, protocol=protocol, overrides=overrides)
    ingest_flow(suite=suite, protocol=protocol, overrides=overrides, paths=demo_files)
    runs = []
    for seed in seeds:
        seed_cfg = apply_overrides(cfg, {"seed": seed, "run_dir": base_run_dir(cfg, algorithm, seed)})
        logger.info("lifelong %s on %s, seed %d -> %s", algorithm, suite, seed, seed_cfg.run_dir)
        run = train_lifelong.with_options(task_run_name=f"train-{algorithm}-seed{seed}")(seed_cfg.to_dict())
        write_base_pointer(seed_cfg.run_dir, {**{k: run[k] for k in ("checkpoint", "checkpoint_sha256", "store_uri",
                                                                    "algorithm", "seed", "stage_tasks")},
                                              "config": seed_cfg.to_dict()})
        publish_run(run, suite, protocol)
        runs.append(run)
    reviews = []
    if review:
        for run in runs:
            reviews.append(review_flow(suite=suite, protocol=protocol, overrides=overrides, checkpoint=run["checkpoint"],
                                       algorithm=algorithm, seed=run["seed"], task_runner=task_runner,
                                       max_workers=max_workers, dask_address=dask_address))
    return {"suite": suite, "protocol": protocol, "algorithm": algorithm, "runs": runs, "reviews": reviews}


def publish_run(run: dict[str, Any], suite: str, protocol: str) -> None:
    """Artifacts of one seed: checkpoint, final losses, the success matrix, the loss plot."""
    key = f"lifelong-{suite}-{protocol}-{run['algorithm']}-seed{run['seed']}"
    last = {}
    for e in run["loss_curve"]:
        last[e["stage"]] = e
    lines = [f"# Lifelong {run['algorithm']} on {suite} ({protocol}, seed {run['seed']})",
             f"\nbase checkpoint `{run['checkpoint']}` (sha256 {run['checkpoint_sha256'][:12]}), "
             f"memory M: {len(run['memory_ids'])} demos in `{run['store_uri']}`\n",
             "## Last epoch of each stage\n", markdown_table(list(last.values()))]
    if run["success_matrix"]:
        rows = [{"after stage": i, **{f"task {t}": v for t, v in zip(run["stage_tasks"], row)}}
                for i, row in enumerate(run["success_matrix"])]
        lines += ["\n## Success (rows: after stage)\n", markdown_table(rows)]
    publish_markdown(key, "\n".join(lines), description="lifelong phase")
    plot = loss_plot(run["loss_curve"], Path(run["run_dir"]) / "loss_curve.png", f"{run['algorithm']} seed {run['seed']}")
    if plot is not None:
        publish_image(key + "-loss", plot, description="training loss per epoch")
