"""The task runner that rollouts and per-scenario reviews are mapped over.

``make_task_runner(spec)``:

- ``"process"`` (default): a local process pool, one worker per core unless ``max_workers`` says
  otherwise.  Rendering is single-threaded CPU work, so processes, not threads, scale it
  (two rendering processes gave ~1.7x the throughput of one on 2 cores).
- ``"thread"``: Prefect's thread pool; for cheap, I/O-bound maps and for debugging.
- ``"dask"``: ``prefect_dask.DaskTaskRunner``.  With ``address`` (``tcp://host:8786``, or the
  ``LIFELONG_DASK_ADDRESS`` environment variable) it submits to an existing Dask cluster, so the
  same flow runs across machines; without one it starts a ``distributed.LocalCluster`` of
  ``max_workers`` single-threaded worker processes.

Tasks mapped over any of these receive and return only small JSON-able values (paths, ids, config
dicts), so nothing large is pickled between processes or machines.
"""

from __future__ import annotations

import os
from typing import Any

from pipeline.errors import UnknownNameError

RUNNER_KINDS = ("process", "thread", "dask")

#: Environment variable naming a Dask scheduler; used when ``address`` is not given.
DASK_ADDRESS_ENV = "LIFELONG_DASK_ADDRESS"


def make_task_runner(kind: str = "process", *, max_workers: int | None = None, address: str | None = None) -> Any:
    """A fresh Prefect task runner of ``kind`` (``process``, ``thread`` or ``dask``)."""
    if kind not in RUNNER_KINDS:
        raise UnknownNameError(f"unknown task runner {kind!r}; known: {', '.join(RUNNER_KINDS)}")
    workers = max_workers or os.cpu_count() or 1
    if kind == "process":
        from prefect.task_runners import ProcessPoolTaskRunner

        return ProcessPoolTaskRunner(max_workers=workers)
    if kind == "thread":
        from prefect.task_runners import ThreadPoolTaskRunner

        return ThreadPoolTaskRunner(max_workers=workers)
    from prefect_dask import DaskTaskRunner

    address = address or os.environ.get(DASK_ADDRESS_ENV) or None
    if address:
        return DaskTaskRunner(address=address)
    # One thread per worker: each worker renders and runs torch single-threaded.
    return DaskTaskRunner(
        cluster_class="distributed.LocalCluster",
        cluster_kwargs={"n_workers": workers, "threads_per_worker": 1, "processes": True, "dashboard_address": None},
    )
