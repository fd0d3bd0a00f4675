"""The task runner that rollouts and per-scenario reviews are mapped over.

``make_task_runner(spec)``:

- ``"process"`` (default): a local process pool, one worker per core unless ``max_workers`` says
  otherwise.  Rendering is single-threaded CPU work, so processes, not threads, scale it
  (two rendering processes gave ~1.7x the throughput of one on 2 cores).
- ``"inline"``: no pool: the mapped tasks run one after the other in the flow's own thread
  (``make_task_runner`` returns None).  For a single scenario, debugging and tests: it keeps the
  rollout worker state (env, encoder, policy) warm between flows in one process.  There is
  deliberately no thread-pool choice: a simulator's EGL context is bound to the thread that made it
  current, so rollouts in pool threads fail with ``EGL_BAD_ACCESS`` once a second thread touches a
  cached env.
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

from prefect.futures import as_completed
from prefect.task_runners import ProcessPoolTaskRunner

from pipeline.core.errors import UnknownNameError

RUNNER_KINDS = ("process", "inline", "dask")

#: Environment variable naming a Dask scheduler; used when ``address`` is not given.
DASK_ADDRESS_ENV = "LIFELONG_DASK_ADDRESS"

#: Seconds the Dask client waits to connect; closing waits twice as long (distributed's rule).
#: distributed's default is 30 s, so a client gives up closing after 60 s and raises TimeoutError,
#: which Prefect reports as a TimedOut flow although every task finished.  Workers that render and
#: run torch on a loaded box (two training jobs beside a two-worker cluster here) took longer
#: than that to shut down.
DASK_CLIENT_TIMEOUT_S = 300


def make_task_runner(kind: str = "process", *, max_workers: int | None = None, address: str | None = None) -> Any:
    """A fresh Prefect task runner of ``kind`` (``process`` or ``dask``); None for ``inline``."""
    if kind not in RUNNER_KINDS:
        raise UnknownNameError(f"unknown task runner {kind!r}; known: {', '.join(RUNNER_KINDS)}")
    workers = max_workers or os.cpu_count() or 1
    if kind == "process":
        return ProcessPoolTaskRunner(max_workers=workers)
    if kind == "inline":
        return None
    # local: dask and distributed cost seconds to import, and only task_runner="dask" uses them
    from prefect_dask import DaskTaskRunner

    address = address or os.environ.get(DASK_ADDRESS_ENV) or None
    client_kwargs = {"timeout": DASK_CLIENT_TIMEOUT_S}
    if address:
        return DaskTaskRunner(address=address, client_kwargs=client_kwargs)
    # One thread per worker: each worker renders and runs torch single-threaded.
    return DaskTaskRunner(
        cluster_class="distributed.LocalCluster",
        cluster_kwargs={"n_workers": workers, "threads_per_worker": 1, "processes": True, "dashboard_address": None},
        client_kwargs=client_kwargs,
    )


def on_runner(subflow: Any, runner: Any) -> Any:
    """``subflow`` set to map its tasks on ``runner``; unchanged for ``inline`` (runner None)."""
    return subflow if runner is None else subflow.with_options(task_runner=runner)


def run_mapped(task: Any, calls: list[tuple], inline: bool, progress: Any = None, names: list[str] | None = None) -> list:
    """Run ``task`` once per argument tuple: submitted to the current flow's task runner, or (inline)
    called one after the other in this thread.  Results come back in call order; ``progress``
    (a ``flows.common.Progress``) advances as each finishes."""
    named = [task.with_options(task_run_name=n) for n in names] if names else [task] * len(calls)
    if inline:
        results = []
        for t, args in zip(named, calls):
            results.append(t(*args))
            if progress is not None:
                progress.advance()
        return results
    futures = [t.submit(*args) for t, args in zip(named, calls)]
    for _ in as_completed(futures):
        if progress is not None:
            progress.advance()
    return [f.result() for f in futures]
