"""Flow ``generate-demos``: scripted-expert demonstrations of a suite's tasks (resumable).

One Prefect task per suite task, run one after the other (each ``generate_demos`` call already
uses ``cfg.demos.n_workers`` processes), retried when the simulator fails to start.  Files land in
``<demos.out_dir>/<suite>/<task_name>_demo.hdf5``; a rerun with the same parameters finds them and
records nothing twice (``generate_demos`` is resumable).
"""

from __future__ import annotations

import dataclasses
import os
from typing import Any

from prefect import flow, get_run_logger, task

from flows.common import SIM_RETRIES, Progress, cfg_of, flow_config, forward_logs, markdown_table, publish_markdown
from pipeline.core.workers import exit_with_parent
from pipeline.demos.generate import generate_demos
from pipeline.sim.suites import list_tasks, resolve_tasks


def task_indices(cfg) -> list[int]:
    """The task indices a run covers, in stage order (``cfg.tasks``, or every task of the suite)."""
    return list(cfg.tasks) if cfg.tasks is not None else list(range(len(list_tasks(cfg.suite))))


@task(name="generate-task-demos", tags=["sim", "demos"], **SIM_RETRIES)
def generate_task_demos(cfg: dict[str, Any], task_index: int) -> dict[str, Any]:
    """Demos of one task; returns the generation report as a dict (paths and counts only)."""
    exit_with_parent()  # in a process-runner worker: do not outlive a killed flow

    run_cfg = cfg_of(cfg)
    with forward_logs():  # one run-log line per recorded demo
        report = generate_demos(run_cfg.suite, [task_index], run_cfg, progress=False)
    return report_dict(report)


def report_dict(report: Any) -> dict[str, Any]:
    """A GenerationReport as plain data (its dataclass fields)."""
    if dataclasses.is_dataclass(report):
        return json_safe(dataclasses.asdict(report))
    return json_safe(dict(report))


def json_safe(value: Any) -> Any:
    if isinstance(value, dict):
        return {(k if isinstance(k, (str, int)) else str(k)): json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple, set)):
        return [json_safe(v) for v in value]
    if isinstance(value, os.PathLike):
        return os.fspath(value)
    if hasattr(value, "item") and callable(value.item):  # numpy scalars
        return value.item()
    return value


@flow(name="generate-demos", log_prints=True)
def generate_demos_flow(
    suite: str = "libero_object",
    protocol: str = "smoke",
    overrides: dict[str, Any] | None = None,
    tasks: list[int | str] | None = None,
) -> dict[str, Any]:
    """Generate the demos of ``tasks`` (indices or LIBERO names; default: the protocol's) of
    ``suite``; returns the reports."""
    logger = get_run_logger()
    cfg = flow_config(suite, protocol, overrides)
    if tasks is not None:
        cfg.tasks = resolve_tasks(cfg.suite, tasks)
    indices = task_indices(cfg)
    logger.info("generating %d demos per task for %s tasks %s (protocol %s) into %s",
                cfg.demos.n_demos_per_task, suite, indices, protocol, cfg.demos.out_dir)
    progress = Progress(len(indices), f"demos of {suite}")
    reports = []
    for index in indices:
        reports.append(generate_task_demos.with_options(task_run_name=f"demos-{suite}-{index}")(cfg.to_dict(), index))
        progress.advance()
    rows = [summary_row(index, r) for index, r in zip(indices, reports)]
    publish_markdown(f"demos-{suite}-{protocol}", f"# Demos of {suite} ({protocol})\n\n" + markdown_table(rows),
                     description="scripted-expert demonstrations")
    return {"suite": suite, "protocol": protocol, "tasks": indices, "reports": reports}


def summary_row(index: int, report: dict[str, Any]) -> dict[str, Any]:
    """One artifact row per task: every scalar field of its task report (written, skipped, ...)."""
    row: dict[str, Any] = {"task": index}
    for part in report.get("tasks") or [report]:
        row.update({k: v for k, v in part.items() if isinstance(v, (int, float, str, bool)) or v is None})
    return row
