"""Flow ``monitor``: evaluate a deployed base policy and trigger ``review`` where success dropped.

Each task of the suite is evaluated on its deployment init states (episodes mapped over the task
runner, one Prefect task per task).  The evaluation is cached on the *content* of the checkpoint
and the episode settings, so a scheduled monitor of an unchanged policy costs nothing, and a new
checkpoint (even at the same path) is always evaluated.  Scenarios whose success rate is below
``threshold`` get a review: as a subflow by default, or, with ``review_deployment`` (e.g.
``"review/libero_object"``), as a run of that deployment (the serve process picks it up).
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

from prefect import flow, get_run_logger, task
from prefect.deployments import run_deployment

from flows.common import (
    SIM_RETRIES,
    Progress,
    cfg_of,
    content_cache_key,
    markdown_table,
    publish_markdown,
    worker_name,
    write_json,
)
from flows.generate import task_indices
from flows.review import base_for_review, review_flow
from flows.runners import make_task_runner, on_runner, run_mapped
from pipeline.core.workers import exit_with_parent
from pipeline.lifelong.rollout import cycled, run_episodes, success_rate
from pipeline.sim.suites import get_task


def below_threshold(success: dict[int, float], threshold: float) -> list[int]:
    """Tasks whose success rate is strictly below ``threshold``, in task order."""
    return sorted(t for t, rate in success.items() if rate < threshold)


@task(name="evaluate-task", tags=["sim", "monitor"], cache_key_fn=content_cache_key("checkpoint"), **SIM_RETRIES)
def evaluate_task(checkpoint: str, suite: str, task_index: int, init_states: list[int],
                  cfg: dict[str, Any]) -> dict[str, Any]:
    """Success of ``checkpoint`` on one task's deployment init states (episodes in this process)."""
    exit_with_parent()  # in a process-runner worker: do not outlive a killed flow

    run_cfg = cfg_of(cfg)
    info = get_task(suite, task_index)
    results = run_episodes(checkpoint, suite, task_index, init_states, info.language, run_cfg, n_workers=1,
                           progress=False)
    return {
        "task": info.index,
        "task_name": info.name,
        "success_rate": success_rate(results),
        "successes": [bool(r.success) for r in results],
        "lengths": [int(r.length) for r in results],
        "init_states": [int(i) for i in init_states],
        "worker": worker_name(),
    }


@flow(name="monitor-evaluate")
def evaluate_tasks(checkpoint: str, cfg: dict[str, Any], tasks: list[int], init_states: list[int],
                   inline: bool = False) -> list[dict[str, Any]]:
    """Map ``evaluate_task`` over ``tasks`` on this subflow's task runner (or inline)."""
    suite = cfg["suite"]
    progress = Progress(len(tasks), f"monitor {suite}")
    return run_mapped(evaluate_task, [(checkpoint, suite, t, init_states, cfg) for t in tasks], inline, progress,
                      names=[f"evaluate-task-{t}" for t in tasks])


@flow(name="monitor", log_prints=True)
def monitor_flow(
    suite: str = "libero_object",
    protocol: str = "smoke",
    overrides: dict[str, Any] | None = None,
    tasks: list[int] | None = None,
    checkpoint: str | None = None,
    algorithm: str = "er",
    seed: int | None = None,
    threshold: float = 0.5,
    n_episodes: int | None = None,
    trigger_review: bool = True,
    review_deployment: str | None = None,
    task_runner: str = "process",
    max_workers: int | None = None,
    dask_address: str | None = None,
) -> dict[str, Any]:
    """Evaluate the base policy on ``tasks``; review the ones with success below ``threshold``.

    ``n_episodes`` defaults to ``review.n_test_episodes``; episodes use the first deployment init
    states.  Writes ``<run dir>/monitor/<UTC time>.json``.
    """
    logger = get_run_logger()
    cfg, seed, ckpt, run_dir = base_for_review(suite, protocol, overrides, algorithm, seed, checkpoint)
    watched = list(tasks) if tasks is not None else task_indices(cfg)
    inits = cycled(cfg.env.deploy_init_states, n_episodes or cfg.review.n_test_episodes)
    runner = make_task_runner(task_runner, max_workers=max_workers, address=dask_address)
    mapper = on_runner(evaluate_tasks, runner)
    rows = mapper(ckpt, cfg.to_dict(), watched, inits, inline=runner is None)
    success = {r["task"]: r["success_rate"] for r in rows}
    dropped = below_threshold(success, threshold)
    logger.info("success per task %s; below %.2f: %s", success, threshold, dropped)
    stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())
    record = {"checkpoint": ckpt, "threshold": threshold, "results": rows, "dropped": dropped, "time": stamp}
    triggered: dict[str, Any] = {}
    if dropped and trigger_review:
        review_params = {"suite": suite, "protocol": protocol, "overrides": overrides, "tasks": dropped,
                         "checkpoint": ckpt, "algorithm": algorithm, "seed": seed, "task_runner": task_runner,
                         "max_workers": max_workers, "dask_address": dask_address}
        if review_deployment:
            run = run_deployment(review_deployment, parameters=review_params, timeout=0, as_subflow=False)
            triggered = {"deployment": review_deployment, "flow_run_id": str(run.id)}
        else:
            out = review_flow(**review_params)
            triggered = {"subflow": "review", "report_files": out["report_files"]}
    record["review"] = triggered
    path = write_json(Path(run_dir) / "monitor" / f"{stamp}.json", record)
    publish_markdown(
        f"monitor-{suite}-{protocol}-seed{seed}",
        f"# Monitor of {suite} ({protocol}, seed {seed})\n\ncheckpoint `{ckpt}`, threshold {threshold}\n\n"
        + markdown_table([{"task": r["task"], "task_name": r["task_name"], "success_rate": r["success_rate"],
                           "review": r["task"] in dropped} for r in rows])
        + f"\n\nreview triggered: `{triggered or 'no'}`\n",
        description="deployed-policy monitor",
    )
    return {**record, "record_file": path}
