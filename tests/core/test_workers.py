"""``pipeline.core.workers.exit_with_parent``: a pool worker ends soon after its parent is SIGKILLed,
and without it the same worker would live on (the control)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from pipeline.core.workers import PARENT_POLL_S, exit_with_parent

REPO = Path(__file__).resolve().parents[2]

# A parent with one spawned pool worker that writes its pid and then sleeps far past the test.
PARENT = textwrap.dedent("""
    import multiprocessing as mp, os, sys, time
    sys.path.insert(0, {repo!r})
    from pipeline.core.workers import exit_with_parent

    def sleeper(path):
        with open(path, "w") as fh:
            fh.write(str(os.getpid()))
        time.sleep(120)

    if __name__ == "__main__":
        ctx = mp.get_context("spawn")
        pool = ctx.Pool(1, initializer=exit_with_parent if {watch} else None)
        pool.apply_async(sleeper, ({pid_file!r},))
        time.sleep(120)
""")


def alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    # A zombie still answers kill(0); it has exited for our purpose.
    stat = Path(f"/proc/{pid}/stat")
    return not (stat.exists() and stat.read_text().split(")")[-1].split()[0] == "Z")


def orphan_survives(tmp_path: Path, watch: bool, wait_s: float) -> tuple[bool, int]:
    pid_file = tmp_path / f"worker-{watch}.pid"
    # A file, not ``-c``: spawn re-imports the parent's main module in the worker.
    script = tmp_path / f"parent-{watch}.py"
    script.write_text(PARENT.format(repo=str(REPO), watch=watch, pid_file=str(pid_file)))
    parent = subprocess.Popen([sys.executable, str(script)])
    try:
        deadline = time.time() + 60
        while not (pid_file.exists() and pid_file.read_text()):
            assert time.time() < deadline, "the pool worker never started"
            time.sleep(0.1)
        worker = int(pid_file.read_text())
        parent.send_signal(signal.SIGKILL)
        parent.wait()
        end = time.time() + wait_s
        while time.time() < end and alive(worker):
            time.sleep(0.2)
        return alive(worker), worker
    finally:
        parent.kill()


def test_exit_with_parent_is_a_no_op_outside_a_multiprocessing_worker():
    # pytest's own process was not started by multiprocessing: it must never be made to exit.
    assert exit_with_parent() is None


@pytest.mark.parametrize("watch", [True, False])
def test_a_pool_worker_exits_soon_after_its_parent_is_killed_only_when_watched(tmp_path, watch):
    survived, worker = orphan_survives(tmp_path, watch, wait_s=3 * PARENT_POLL_S + 2)
    try:
        assert survived is (not watch)
    finally:
        if alive(worker):
            os.kill(worker, signal.SIGKILL)
