"""Flow ``ingest``: demonstration HDF5 files -> frozen encoders -> the LanceDB memory.

Each file is one arrival stage (its position in the run's task list, or in ``paths``).  Ingestion
is idempotent by content hash (``pipeline.lifelong.ingest.ingest_demo_files``), so running the flow twice
adds no rows; the flow's artifact shows what was added and what was already there.
"""

from __future__ import annotations

from typing import Any

from prefect import flow, get_run_logger, task

from flows.common import Progress, cfg_of, flow_config, markdown_table, publish_markdown
from flows.generate import json_safe, report_dict, task_indices
from pipeline.demos.outdir import demo_file_path
from pipeline.lifelong.ingest import ingest_from_config, validate_demo_files
from pipeline.sim.suites import get_task
from store.memory import MemoryStore


def generated_demo_files(cfg) -> list[str]:
    """The demo files ``generate-demos`` writes for the run's tasks, in stage order."""

    return [str(demo_file_path(cfg.demos.out_dir, cfg.suite, get_task(cfg.suite, i).name)) for i in task_indices(cfg)]


@task(name="ingest-stage", tags=["encoders", "store"])
def ingest_stage(cfg: dict[str, Any], path: str, stage: int, n_demos: int) -> dict[str, Any]:
    """Encode one demo file (``n_demos`` demos, validated by ``validate_files``) into the store as
    ``stage``; returns the ingest report as a dict."""
    report = ingest_from_config([path], cfg_of(cfg), stage=stage, progress=False, validated={path: n_demos})
    get_run_logger().info("%s: %s", path, report.summary())
    return report_dict(report)


@task(name="validate-demo-files")
def validate_files(paths: list[str]) -> dict[str, int]:
    """Read and validate every demo of every file before any is encoded: one bad file writes nothing."""
    return validate_demo_files(paths)


@task(name="memory-stats", tags=["store"])
def memory_stats(store_uri: str) -> dict[str, Any]:
    return json_safe(MemoryStore.open(store_uri, create=False).stats())


@flow(name="ingest", log_prints=True)
def ingest_flow(
    suite: str = "libero_object",
    protocol: str = "smoke",
    overrides: dict[str, Any] | None = None,
    paths: list[str] | None = None,
) -> dict[str, Any]:
    """Ingest ``paths`` (default: the run's generated demo files) into the run's store."""
    logger = get_run_logger()
    cfg = flow_config(suite, protocol, overrides)
    files = list(paths) if paths is not None else generated_demo_files(cfg)
    logger.info("ingesting %d demo file(s) into %s", len(files), cfg.store.uri)
    counts = validate_files(files)
    logger.info("validated %d demos in %d file(s)", sum(counts.values()), len(files))
    progress = Progress(len(files), f"ingest into {cfg.store.uri}")
    reports = []
    for stage, path in enumerate(files):
        run_stage = ingest_stage.with_options(task_run_name=f"ingest-stage-{stage}")
        reports.append(run_stage(cfg.to_dict(), path, stage, counts[str(path)]))
        progress.advance()
    stats = memory_stats(cfg.store.uri)
    rows = [{"stage": s, "file": p, **{k: v for k, v in r.items() if isinstance(v, (int, float, str, bool))}}
            for s, (p, r) in enumerate(zip(files, reports))]
    publish_markdown(
        f"ingest-{suite}-{protocol}",
        f"# Ingest into `{cfg.store.uri}`\n\n" + markdown_table(rows) + "\n\n## Memory\n\n"
        + markdown_table([{k: v for k, v in stats.items() if not isinstance(v, (dict, list))}]),
        description="demo files encoded into the memory",
    )
    return {"store_uri": cfg.store.uri, "files": files, "reports": reports, "stats": stats}
