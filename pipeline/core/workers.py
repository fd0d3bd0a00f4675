"""What every worker process of this project does: exit when the process that started it is gone.

Rollout pools, demo generators and Prefect's process task runner start workers with ``spawn``.
When their parent is killed with SIGKILL (an OOM kill, ``kill -9``, a cancelled CI job) nothing
tells them: a worker in the middle of an hour-long review keeps rendering and competing for the
cores with whatever runs next.  ``exit_with_parent`` starts a daemon thread that polls the
parent's pid and ends the worker once the parent has died (the worker is then re-parented, so
``os.getppid()`` changes).  Polling rather than ``prctl(PR_SET_PDEATHSIG)``: the death signal fires
when the parent *thread* that forked exits, and pools are often started from short-lived threads.
"""

from __future__ import annotations

import multiprocessing
import os
import threading
import time

#: Seconds between two checks of the parent pid: cheap, and an orphan lives at most this long.
PARENT_POLL_S = 2.0

_watched_parent: int | None = None
_lock = threading.Lock()


def exit_with_parent(poll_s: float = PARENT_POLL_S, exit_code: int = 70) -> int | None:
    """In a ``multiprocessing`` worker: exit (``os._exit(exit_code)``) soon after the parent dies.

    Does nothing in a process that ``multiprocessing`` did not start (a CLI or a flow started from
    a shell must outlive that shell: ``nohup``), so any task body may call it whether it runs
    inline or in a pool worker.  Idempotent per process.  Returns the parent pid being watched, or
    None.  ``os._exit`` on purpose: an orphan must not run atexit handlers that wait for pool
    queues whose other end is gone.
    """
    global _watched_parent
    parent_process = multiprocessing.parent_process()
    if parent_process is None:
        return None
    with _lock:
        if _watched_parent is not None:
            return _watched_parent
        # The OS parent, not ``parent_process.pid``: under forkserver they differ, and what
        # re-parenting changes is the OS parent.
        parent = os.getppid()
        _watched_parent = parent

    def watch() -> None:
        while True:
            time.sleep(poll_s)
            if os.getppid() != parent:
                os._exit(exit_code)

    threading.Thread(target=watch, name="exit-with-parent", daemon=True).start()
    return parent
