"""End to end: scripts/quickstart.sh starts a Prefect server, serves the deployments, runs
``python -m flows.watch lifelong/quickstart`` (printing the run's phases) and leaves nothing running."""

from __future__ import annotations

import json
import os
import re
import socket
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True


@pytest.mark.slow
@pytest.mark.sim
@pytest.mark.ci
def test_quickstart_script_runs_the_deployment_and_cleans_up(tmp_path):
    port = free_port()
    env = {**os.environ, "LIFELONG_SKIP_SETUP": "1", "LIFELONG_PREFECT_HOME": str(tmp_path / "prefect"),
           "LIFELONG_PREFECT_PORT": str(port)}
    env.pop("PREFECT_API_URL", None)
    # The quickstart deployment with the smoke counts, writing under tmp_path (the default
    # parameters are the same flow with the quickstart protocol's counts).
    params = {"protocol": "smoke", "overrides": {"run_dir": str(tmp_path / "runs"),
                                                 "demos": {"out_dir": str(tmp_path / "demos")},
                                                 "store": {"uri": str(tmp_path / "memory")}}}
    proc = subprocess.run(["bash", "scripts/quickstart.sh", "--params", json.dumps(params)], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=2400)
    tail = proc.stdout[-4000:] + proc.stderr[-2000:]
    assert proc.returncode == 0, tail
    assert "lifelong/quickstart Completed." in proc.stdout, tail
    # the phases of the run and its subflows, as they logged, with the elapsed time
    for phase in (r"ingest/\S+: .*demos added", r"lifelong/\S+: er stage 1/1 epoch 1/1: loss",
                  r"review-scenarios/\S+: .*adapted policy tests", r"review-scenarios/\S+: review of 1 scenario\(s\): 1/1 done, \d+ s"):
        assert re.search(r"^\[\+\d\d:\d\d\] " + phase, proc.stdout, re.M), phase
    run_dir = tmp_path / "runs" / "er" / "seed1"
    base = json.loads((run_dir / "base.json").read_text())
    assert Path(base["checkpoint"]).is_file()
    assert (run_dir / "report" / "report.md").is_file()
    assert list((run_dir / "review").rglob("*.json")), "no review result written"
    # serve stopped, then the server; neither is left running, the port is free again
    stopped = re.findall(r"quickstart: (?:stopped|killed) (serve|Prefect server) \(pid (\d+)\)", proc.stdout)
    assert [name for name, _ in stopped] == ["serve", "Prefect server"], proc.stdout[-2000:]
    assert not any(pid_alive(int(pid)) for _, pid in stopped)
    with socket.socket() as s:
        assert s.connect_ex(("127.0.0.1", port)) != 0, "the Prefect server still listens"
