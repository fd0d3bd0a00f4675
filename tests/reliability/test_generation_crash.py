"""Drill: kill -9 a real demonstration generation (the LIBERO sim, scripted expert, rendered
replays) midway, re-run it: the demos on disk equal those of an uninterrupted run with the same
seed, bit for bit, and no demo is recorded twice."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from drills import REPO, SUITE, report
from pipeline.core.config import RunConfig
from pipeline.demos.generate import generate_demos
from pipeline.demos.hdf5 import read_demo_file
from pipeline.demos.outdir import demo_file_path
from pipeline.sim.suites import get_task

ARRAYS = ("agentview_rgb", "eye_in_hand_rgb", "joint_states", "gripper_states", "ee_pos", "ee_ori", "actions",
          "states", "executed_actions")

GENERATE = textwrap.dedent("""
    import sys
    sys.path.insert(0, {repo!r})
    from pipeline.core.config import RunConfig
    from pipeline.demos.generate import generate_demos
    if __name__ == "__main__":
        generate_demos({suite!r}, [0], RunConfig.from_json({cfg!r}), progress=False)
""")


def generation_cfg(out_dir: Path, n_demos: int) -> RunConfig:
    cfg = RunConfig(suite=SUITE, seed=3)
    cfg.demos.out_dir = str(out_dir)
    cfg.demos.n_demos_per_task = n_demos
    cfg.demos.n_workers = 1
    return cfg


def generation_crash_drill(tmp_path, *, n_demos: int, kills: int) -> dict:
    start = time.perf_counter()
    task = get_task(SUITE, 0)
    reference = generate_demos(SUITE, [0], generation_cfg(tmp_path / "reference", n_demos), progress=False)
    assert reference.tasks[0].n_demos == n_demos
    reference_s = time.perf_counter() - start
    cfg = generation_cfg(tmp_path / "killed", n_demos)
    cfg_path = tmp_path / "generate.json"
    cfg_path.write_text(cfg.to_json())
    parts = tmp_path / "killed" / SUITE / ".parts" / task.name
    script = GENERATE.format(repo=str(REPO), suite=SUITE, cfg=str(cfg_path))
    n_kills = 0
    for k in range(kills):
        done_before = len(list(parts.glob("init_*.hdf5"))) if parts.exists() else 0
        proc = subprocess.Popen([sys.executable, "-c", script], cwd=REPO, env=dict(os.environ))
        try:
            deadline = time.time() + 400
            # kill once this run has written a new shard (mid-way through the task)
            while time.time() < deadline and proc.poll() is None and (
                    not parts.exists() or len(list(parts.glob("init_*.hdf5"))) <= done_before):
                time.sleep(0.05)
            time.sleep(0.5 * k)  # later kills land inside the next demo's recording
            if proc.poll() is None:
                proc.send_signal(signal.SIGKILL)
                n_kills += 1
            proc.wait(timeout=60)
        finally:
            if proc.poll() is None:
                proc.kill()
        if demo_file_path(tmp_path / "killed", SUITE, task.name).exists():
            break  # the task completed before this kill
    resumed = generate_demos(SUITE, [0], cfg, progress=False).tasks[0]
    ours = read_demo_file(resumed.path)
    theirs = read_demo_file(reference.tasks[0].path)
    same_inits = [d.init_state_index for d in ours] == [d.init_state_index for d in theirs]
    mismatched = sum(not np.array_equal(getattr(a, n), getattr(b, n)) for a, b in zip(ours, theirs) for n in ARRAYS
                     if getattr(a, n) is not None or getattr(b, n) is not None)
    survived = n_kills if (mismatched == 0 and same_inits and len(ours) == n_demos) else 0
    figures = report("generation-crash", kills=n_kills, survived=survived, demos=len(ours), demos_expected=n_demos,
                     resumed_skipped=resumed.skipped, resumed_written=resumed.written,
                     same_init_states=int(same_inits), arrays_mismatched=mismatched,
                     reference_s=reference_s, seconds=time.perf_counter() - start)
    assert n_kills >= 1 and len(ours) == len(theirs) == n_demos and same_inits, figures
    assert mismatched == 0, figures
    assert resumed.skipped >= 1  # the killed runs' demos were kept, not recorded again
    return figures


@pytest.mark.slow
@pytest.mark.sim
def test_generation_survives_a_kill(tmp_path):
    generation_crash_drill(tmp_path, n_demos=3, kills=2)
