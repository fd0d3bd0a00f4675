"""Flow ``review``: RWLA review + test of deployment scenarios against a stored base checkpoint.

Each scenario (a task of the suite, on its deployment init states) is one Prefect task, mapped
over the chosen task runner (``flows.runners``: a local process pool by default, Dask for a
cluster), each calling ``pipeline.review.run.review_run`` for its task: review rollouts, retrieval from
M, selective weighting, local adaptation of a copy of theta, tests.  Results are written by the
review code under ``<base run dir>/review/...``; the flow then writes the report files
(``pipeline.report.write``) and publishes them as artifacts.
"""

from __future__ import annotations

import os
import re
from pathlib import Path
from typing import Any

import torch
from prefect import flow, get_run_logger, task

from flows.common import (
    SIM_RETRIES,
    Progress,
    artifact_key,
    base_run_dir,
    cfg_of,
    flow_config,
    forward_logs,
    publish_image,
    publish_markdown,
    publish_table,
    read_base_pointer,
    worker_name,
)
from flows.generate import json_safe, task_indices
from flows.runners import make_task_runner, on_runner, run_mapped
from pipeline.core.errors import CheckpointError
from pipeline.core.workers import exit_with_parent
from pipeline.report.write import write_report
from pipeline.review.memory import memory_ids_of_run, run_memory_ids
from pipeline.review.run import review_run
from pipeline.review.variants import scenario_results, variant_dir
from pipeline.sim.suites import resolve_tasks
from store.memory import MemoryStore

#: Columns of the per-scenario table artifact (ReviewResult summary fields).
SUMMARY_COLUMNS = ("task", "task_name", "method", "base_method", "seed", "base_asr", "adapted_asr",
                   "retrieval_accuracy", "n_failed_used", "adapt_epochs")


@task(name="review-scenario", tags=["sim", "review"], **SIM_RETRIES)
def review_scenario_task(checkpoint: str, cfg: dict[str, Any], task_index: int, sweep: str,
                         resume: bool = True) -> list[dict[str, Any]]:
    """Review one scenario; returns the JSON summaries of its results (one per variant).

    ``resume``: a scenario whose every variant already has its result from these weights and
    settings (a killed flow run's finished work) is not reviewed again; its results are read back
    (``"resumed": True``).  Episodes of an unfinished scenario come from the episode cache.
    """
    exit_with_parent()  # in a process-runner worker: do not outlive a killed flow

    run_cfg = cfg_of(cfg)
    torch.set_num_threads(run_cfg.train.num_threads)
    store = MemoryStore.reader(run_cfg.store)
    with forward_logs():  # no progress bars in a worker: one log line per review phase instead
        # A deployed copy of a checkpoint has no run beside it: its M is the base run's.
        memory_ids = run_memory_ids(checkpoint)
        if memory_ids is None:
            memory_ids = memory_ids_of_run(run_cfg.run_dir)
        results = review_run(checkpoint, store, run_cfg, tasks=[task_index], sweep=sweep, progress=False,
                             skip_done=resume, memory_ids=memory_ids)
    rows = [{**r.summary(), "result_dir": str(variant_dir(run_cfg.run_dir, r, sweep)), "resumed": False}
            for r in results]
    if not results:  # skipped by review_run: every variant was finished before this run
        rows = [{**data, "result_dir": str(path.parent), "resumed": True}
                for path, data in scenario_results(checkpoint, run_cfg, task_index, sweep) or []]
    return [json_safe({**row, "worker": worker_name()}) for row in rows]


def resolve_checkpoint(cfg, algorithm: str, seed: int, checkpoint: str | None) -> tuple[str, str]:
    """(checkpoint path, run dir): the given checkpoint, or the lifelong run's recorded one."""
    run_dir = base_run_dir(cfg, algorithm, seed)
    path = checkpoint or read_base_pointer(run_dir)["checkpoint"]
    if not Path(path).is_file():
        raise CheckpointError(f"base checkpoint {path!r} does not exist")
    return str(path), run_dir


def base_for_review(
    suite: str, protocol: str, overrides: dict[str, Any] | None, algorithm: str, seed: int | None,
    checkpoint: str | None,
) -> tuple[Any, int, str, str]:
    """(config with its seed set, seed, checkpoint path, run dir) of the base policy a review or
    monitor flow works on; ``seed=None`` takes the protocol's first seed."""
    cfg = flow_config(suite, protocol, overrides)
    cfg.seed = cfg.seeds[0] if seed is None else int(seed)
    ckpt, run_dir = resolve_checkpoint(cfg, algorithm, cfg.seed, checkpoint)
    return cfg, cfg.seed, ckpt, run_dir


@flow(name="review-scenarios")
def review_scenarios(checkpoint: str, cfg: dict[str, Any], tasks: list[int], sweep: str,
                     inline: bool = False, resume: bool = True) -> list[dict[str, Any]]:
    """Map ``review_scenario_task`` over ``tasks`` on this subflow's task runner (or inline)."""
    progress = Progress(len(tasks), f"review of {len(tasks)} scenario(s)")
    rows = run_mapped(review_scenario_task, [(checkpoint, cfg, t, sweep, resume) for t in tasks], inline, progress,
                      names=[f"review-task-{t}" for t in tasks])
    return [row for per_task in rows for row in per_task]


@flow(name="review", log_prints=True)
def review_flow(
    suite: str = "libero_object",
    protocol: str = "smoke",
    overrides: dict[str, Any] | None = None,
    tasks: list[int | str] | None = None,
    checkpoint: str | None = None,
    algorithm: str = "er",
    seed: int | None = None,
    sweep: str = "none",
    task_runner: str = "process",
    max_workers: int | None = None,
    dask_address: str | None = None,
    resume: bool = True,
) -> dict[str, Any]:
    """Review + test ``tasks`` (indices or LIBERO names; default: the protocol's) of ``suite`` with
    a base checkpoint.  ``suite`` is any suite ``pipeline.sim.suites.known_suites`` lists.

    ``resume`` (default): re-running a killed flow run with the same parameters skips the scenarios
    it finished (their results are read back) and reuses the finished episodes of the others;
    ``resume=False`` reviews every scenario again (episodes still come from the cache).

    ``checkpoint=None`` uses the base checkpoint the lifelong flow recorded for
    (protocol, suite, algorithm, seed).  ``sweep``: one of ``pipeline.review.variants.SWEEPS`` (none / rula / band / powered / start / epochs / sensitivity).
    """
    logger = get_run_logger()
    cfg, seed, ckpt, run_dir = base_for_review(suite, protocol, overrides, algorithm, seed, checkpoint)
    cfg.run_dir = run_dir
    scenario_tasks = resolve_tasks(cfg.suite, tasks) if tasks is not None else task_indices(cfg)
    runner = make_task_runner(task_runner, max_workers=max_workers, address=dask_address)
    if runner is not None:
        share_cores(cfg, len(scenario_tasks), max_workers)
    logger.info("reviewing %s scenarios %s with %s (%s)", suite, scenario_tasks, ckpt, task_runner)
    mapper = on_runner(review_scenarios, runner)
    rows = mapper(ckpt, cfg.to_dict(), scenario_tasks, sweep, inline=runner is None, resume=resume)
    resumed = sorted({r["task"] for r in rows if r.get("resumed")})
    if resumed:
        logger.info("scenarios %s were finished by an earlier run with these weights and settings: read back, "
                    "not reviewed again", resumed)
    table = [{c: r.get(c) for c in SUMMARY_COLUMNS} for r in rows]
    report_files = write_report_files(run_dir, cfg)
    key = f"review-{suite}-{protocol}-seed{seed}"
    publish_table(key, table, description=f"review of {suite} ({protocol}, seed {seed}): one row per scenario")
    publish_report(key + "-report", report_files, title=f"Review of {suite} ({protocol}, seed {seed}), base `{ckpt}`")
    return {"checkpoint": ckpt, "run_dir": run_dir, "results": rows, "report_files": report_files}


def share_cores(cfg, n_scenarios: int, max_workers: int | None, cores: int | None = None) -> None:
    """Settings for ``n_scenarios`` reviewed in parallel processes (at most ``max_workers``, else
    one per core): each scenario's rollouts stay in its own process (``review.n_workers = 1``) and
    its adaptation gets its share of the cores as torch threads.  Two 2-thread torch processes on
    2 cores spend most of their time in OpenMP spin waits (docs/policy.md).  One scenario keeps
    the config's settings."""
    if n_scenarios <= 1:
        return
    cores = cores or os.cpu_count() or 1
    parallel = min(n_scenarios, max_workers or cores)
    cfg.review.n_workers = 1
    cfg.train.num_threads = max(1, min(cfg.train.num_threads, cores // parallel))


def write_report_files(run_dir: str, cfg) -> list[str]:
    """``pipeline.report.write.write_report`` over the run's review results: report.md + its tables and plots."""
    report = write_report(run_dir, cfg.review)
    return [str(report)] + sorted(str(p) for p in report.parent.iterdir() if p != report and p.is_file())


def publish_report(key: str, report_files: list[str], title: str) -> None:
    """report.md as a markdown artifact (images referenced by name become image artifacts)."""
    report = Path(report_files[0])
    text = report.read_text()
    for png in (Path(f) for f in report_files if f.endswith(".png")):
        # The UI cannot read local files: each plot is its own image artifact, named in the text.
        publish_image(f"{key}-{png.stem}", png, description=f"{title}: {png.stem}")
        text = re.sub(rf"!\[([^\]]*)\]\({re.escape(png.name)}\)",
                      lambda m, s=png.stem: f"_{m.group(1)}: image artifact `{artifact_key(key, s)}`_", text)
    files = "\n".join(f"- `{f}`" for f in report_files)
    publish_markdown(key, f"# {title}\n\n{text}\n\n## Files\n\n{files}\n", description=title)
