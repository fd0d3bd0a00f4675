"""Every flow under the Prefect test harness on the smoke protocol, asserting on what it wrote.

Demo files here are written by the project's own HDF5 writer from real init states of two
libero_object tasks with synthetic images (generating real demos costs ~1 min per demo on this
box; the real-sim ``generate-demos`` flow runs in the slow tests).  Everything downstream is real:
encoders, LanceDB, training, rollouts in the simulator (with a short step cap), the report.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from flows.common import read_base_pointer
from flows.ingest import ingest_flow
from flows.lifelong import lifelong_flow
from flows.monitor import monitor_flow
from flows.review import review_flow, share_cores
from pipeline.core.config import RunConfig

SUITE = "libero_object"
TASKS = [0, 1]
FRAMES = 24


def smoke_overrides(root: Path, **extra) -> dict:
    """Smoke protocol, everything written under ``root``, short rollouts."""
    out = {
        "tasks": TASKS,
        "run_dir": str(root / "runs"),
        "demos": {"out_dir": str(root / "demos")},
        "store": {"uri": str(root / "memory")},
        # Rollouts of an untrained policy run to the cap: 8 steps keep an episode to seconds.
        "env": {"step_caps": {SUITE: 8}},
    }
    out.update(extra)
    return out


def synthetic_demo_files(root: Path) -> list[str]:
    """Two demos per task, with the tasks' real init states and instructions, 64x64 noise images."""
    from pipeline.demos.hdf5 import write_demo_file
    from pipeline.demos.types import Demo
    from pipeline.sim.suites import get_task, load_init_states

    paths = []
    for task in TASKS:
        info = get_task(SUITE, task)
        state = load_init_states(info)[0]
        demos = []
        for i in range(2):
            rng = np.random.default_rng(100 * task + i)
            t = np.linspace(0, 1, FRAMES)[:, None]
            demos.append(Demo(
                agentview_rgb=rng.integers(0, 255, (FRAMES, 64, 64, 3), dtype=np.uint8),
                eye_in_hand_rgb=rng.integers(0, 255, (FRAMES, 64, 64, 3), dtype=np.uint8),
                joint_states=np.sin(t * np.arange(1, 8)) + 0.01 * rng.normal(size=(FRAMES, 7)),
                gripper_states=np.hstack([t, -t]) * 0.04,
                ee_pos=np.hstack([t, t, t]) * 0.1,
                ee_ori=np.zeros((FRAMES, 3)),
                actions=np.clip(rng.normal(scale=0.3, size=(FRAMES, 7)), -1, 1),
                states=np.repeat(state[None], FRAMES, axis=0),
                language=info.language, suite=SUITE, task_name=info.name, init_state_index=i,
            ))
        path = root / "official" / f"{info.name}_demo.hdf5"
        write_demo_file(path, demos)
        paths.append(str(path))
    return paths


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """One lifelong run (ingest + ER training, 2 stages) that the review and monitor tests share."""
    root = tmp_path_factory.mktemp("flows")
    files = synthetic_demo_files(root)
    overrides = smoke_overrides(root)
    out = lifelong_flow(suite=SUITE, protocol="smoke", algorithm="er", overrides=overrides, demo_files=files)
    return root, files, overrides, out


def store_stats(uri: str) -> dict:
    from store.memory import MemoryStore

    return MemoryStore.open(uri, create=False).stats()


def artifacts_with_key_prefix(prefix: str) -> list:
    from prefect.client.orchestration import get_client
    from prefect.client.schemas.filters import ArtifactFilter, ArtifactFilterKey

    with get_client(sync_client=True) as client:
        return client.read_artifacts(artifact_filter=ArtifactFilter(key=ArtifactFilterKey(like_=prefix)))


def run_log_messages() -> list[str]:
    """Every log message the harness's API holds (after flushing this process's log handler)."""
    from prefect.client.orchestration import get_client
    from prefect.logging.handlers import APILogWorker

    APILogWorker.drain_all(timeout=10)
    with get_client(sync_client=True) as client:
        return [log.message for log in client.read_logs()]


def task_run_states(name: str) -> list[str]:
    """State names of the task runs called ``name``, oldest first."""
    from prefect.client.orchestration import get_client
    from prefect.client.schemas.filters import TaskRunFilter, TaskRunFilterName
    from prefect.client.schemas.sorting import TaskRunSort

    with get_client(sync_client=True) as client:
        runs = client.read_task_runs(task_run_filter=TaskRunFilter(name=TaskRunFilterName(any_=[name])),
                                     sort=TaskRunSort.EXPECTED_START_TIME_ASC)
    return [r.state.name for r in runs]


def test_lifelong_flow_ends_with_base_checkpoint_and_memory(trained):
    root, files, overrides, out = trained
    (run,) = out["runs"]
    assert Path(run["checkpoint"]).is_file() and run["stages"] == [0, 1]
    pointer = read_base_pointer(run["run_dir"])
    assert pointer["checkpoint"] == run["checkpoint"] and pointer["seed"] == 1
    stats = store_stats(overrides["store"]["uri"])
    assert stats["demos"] == 4 and stats["frames"] == 4 * FRAMES and stats["demos_per_stage"] == {0: 2, 1: 2}
    # smoke keeps 2 demos per stage in M: every demo of these 2-demo stages (the run records M)
    assert len(set(run["memory_ids"])) == 4 and not {"memory", "memory_per_stage"} & set(stats)
    assert (Path(run["run_dir"]) / "loss_curve.png").is_file()
    assert artifacts_with_key_prefix("lifelong-libero-object-smoke-er-seed1%")
    assert artifacts_with_key_prefix("ingest-libero-object-smoke%")
    # Each epoch of each stage reaches the run log (pipeline.lifelong.loop's logger, forwarded).
    messages = run_log_messages()
    assert any(m.startswith("er stage 2/2 epoch 1/1: loss") for m in messages)


def test_ingest_and_lifelong_twice_duplicate_nothing(trained):
    root, files, overrides, out = trained
    before = store_stats(overrides["store"]["uri"])
    again = ingest_flow(suite=SUITE, protocol="smoke", overrides=overrides, paths=files)
    assert [r["demos_skipped"] for r in again["reports"]] == [2, 2]
    assert [r["demos_added"] for r in again["reports"]] == [0, 0]
    rerun = lifelong_flow(suite=SUITE, protocol="smoke", algorithm="er", overrides=overrides, demo_files=files)
    after = store_stats(overrides["store"]["uri"])
    for key in ("demos", "frames", "frame_rows"):
        assert after[key] == before[key], key
    assert rerun["runs"][0]["checkpoint_sha256"] == out["runs"][0]["checkpoint_sha256"]


@pytest.mark.sim
def test_review_flow_writes_results_and_report(trained):
    root, files, overrides, out = trained
    result = review_flow(suite=SUITE, protocol="smoke", overrides=overrides, tasks=[0], task_runner="inline")
    (row,) = result["results"]
    assert row["task"] == 0 and row["method"] == "ER-RWLA-agentview_rel-low_lr"
    assert len(row["adapted_successes"]) == 1 and row["base_successes"] is not None
    assert Path(row["result_dir"], f"{row['task_name']}.json").is_file()
    report = Path(result["report_files"][0])
    assert report.name == "report.md" and "ER-RWLA" in report.read_text()
    assert artifacts_with_key_prefix("review-libero-object-smoke-seed1-report%")
    # The scenario's phases reach the run log (pipeline.review.run's logger, forwarded by the task).
    messages = run_log_messages()
    name = row["task_name"]
    for phase in ("review rollouts", "retrieved", "pairs without a band", "adapted 1 epochs", "adapted policy tests"):
        assert any(m.startswith(name) and phase in m for m in messages), phase


@pytest.mark.sim
def test_monitor_flow_reviews_dropped_scenarios_and_caches_on_checkpoint_content(trained):
    root, files, overrides, out = trained
    ckpt = root / "deployed.pt"
    stage_0, stage_1 = out["runs"][0]["checkpoints"]
    ckpt.write_bytes(Path(stage_1).read_bytes())
    args = dict(suite=SUITE, protocol="smoke", overrides=overrides, tasks=[1], checkpoint=str(ckpt), n_episodes=1,
                task_runner="inline")
    # threshold above 1: the scenario counts as dropped, so a review must follow
    first = monitor_flow(threshold=1.01, **args)
    assert first["dropped"] == [1] and first["review"]["subflow"] == "review"
    record = json.loads(Path(first["record_file"]).read_text())
    assert record["results"][0]["task"] == 1 and len(record["results"][0]["successes"]) == 1
    assert any(Path(p).name == "report.md" for p in first["review"]["report_files"])
    # same checkpoint content: the evaluation comes from the cache, and nothing is below 0
    quiet = monitor_flow(threshold=0.0, **args)
    assert quiet["review"] == {} and quiet["results"] == first["results"]
    # new weights under the same path: evaluated again, never a stale cached result; this time the
    # review is triggered as a run of the served review deployment
    from prefect.client.orchestration import get_client

    from flows.serve import build_deployments

    (review_deployment,) = [d for d in build_deployments(suites=[SUITE]) if d.flow_name == "review"]
    review_deployment.apply()
    ckpt.write_bytes(Path(stage_0).read_bytes())
    third = monitor_flow(threshold=1.01, review_deployment=f"review/{SUITE}", **args)
    assert task_run_states("evaluate-task-1")[-3:] == ["Completed", "Cached", "Completed"]
    with get_client(sync_client=True) as client:
        run = client.read_flow_run(third["review"]["flow_run_id"])
        deployment = client.read_deployment(run.deployment_id)
    assert deployment.name == SUITE and run.parameters["tasks"] == [1]
    assert run.parameters["checkpoint"] == str(ckpt) and run.state.is_scheduled()


def test_failing_input_gives_a_failed_state_with_a_clear_message(tmp_path):
    missing = tmp_path / "nowhere.pt"
    state = review_flow(suite=SUITE, protocol="smoke", overrides=smoke_overrides(tmp_path), checkpoint=str(missing),
                        tasks=[0], task_runner="inline", return_state=True)
    assert state.is_failed()
    with pytest.raises(Exception, match="nowhere.pt.*does not exist"):
        state.result()
    no_run = review_flow(suite=SUITE, protocol="smoke", overrides=smoke_overrides(tmp_path), return_state=True)
    assert no_run.is_failed()
    with pytest.raises(Exception, match="no finished lifelong run"):
        no_run.result()
    bad_protocol = lifelong_flow(suite=SUITE, protocol="gpu", return_state=True)
    assert bad_protocol.is_failed()
    with pytest.raises(Exception, match="unknown protocol 'gpu'"):
        bad_protocol.result()


def test_review_schedule_is_registered_through_the_client():
    from prefect.client.orchestration import get_client

    from flows.serve import build_deployments

    deployments = {f"{d.flow_name}/{d.name}": d for d in
                   build_deployments(suites=[SUITE], review_cron="30 5 * * 1", monitor_cron="0 6 * * *")}
    assert set(deployments) == {f"lifelong/{SUITE}", "lifelong/quickstart", f"review/{SUITE}", f"monitor/{SUITE}"}
    for name in (f"review/{SUITE}", f"monitor/{SUITE}", "lifelong/quickstart"):
        deployments[name].apply()
    with get_client(sync_client=True) as client:
        review = client.read_deployment_by_name(f"review/{SUITE}")
        monitor = client.read_deployment_by_name(f"monitor/{SUITE}")
        quick = client.read_deployment_by_name("lifelong/quickstart")
    (schedule,) = review.schedules
    assert schedule.schedule.cron == "30 5 * * 1" and schedule.schedule.timezone == "UTC"
    assert schedule.active is False, "schedules are off unless --schedules-active"
    assert monitor.schedules[0].schedule.cron == "0 6 * * *"
    assert review.parameters["suite"] == SUITE and review.parameters["protocol"] == "paper"
    assert quick.parameters["protocol"] == "quickstart" and quick.parameters["review"] is True
    assert not quick.schedules


def test_watch_prints_the_logs_of_a_run_and_all_its_subflows_with_elapsed_time(trained):
    import io

    from prefect import flow, get_run_logger
    from prefect.client.orchestration import get_client
    from prefect.client.schemas.filters import FlowFilter, FlowFilterName
    from prefect.client.schemas.sorting import FlowRunSort

    from flows.watch import follow_flow_run, parse_params

    @flow(name="watched-inner")
    def inner(i: int) -> None:
        get_run_logger().info("inner step %d", i)

    @flow(name="watched-outer")
    def outer() -> None:
        get_run_logger().info("outer starts")
        for i in range(2):
            inner(i)

    state = outer(return_state=True)
    out = io.StringIO()
    final = follow_flow_run(state.state_details.flow_run_id, poll_s=0.1, out=out, final_grace_s=3)
    lines = out.getvalue().splitlines()
    assert final.is_completed() and all(line.startswith("[+00:") for line in lines)
    assert any("watched-outer/" in line and "outer starts" in line for line in lines)
    assert sum("watched-inner/" in line and "inner step" in line for line in lines) == 2
    # The lifelong flow of the fixture: ingest per stage, each training epoch, progress counts.
    with get_client(sync_client=True) as client:
        (run,) = client.read_flow_runs(flow_filter=FlowFilter(name=FlowFilterName(any_=["lifelong"])),
                                       sort=FlowRunSort.START_TIME_ASC, limit=1)
    out = io.StringIO()
    follow_flow_run(run.id, poll_s=0.1, out=out, final_grace_s=0)
    text = out.getvalue()
    assert "ingest/" in text and "demos added" in text and "ingest into" in text and "2/2 done" in text
    assert "lifelong/" in text and "er stage 2/2 epoch 1/1: loss" in text
    assert parse_params(["protocol=cpu", "seeds=[1, 2]"], '{"suite": "libero_goal"}') == {
        "suite": "libero_goal", "protocol": "cpu", "seeds": [1, 2]}


def kill_flow_run_when(call: str, ready, timeout_s: float = 600) -> None:
    """Run ``call`` (Python source calling a flow) in a subprocess against this session's harness
    server and SIGKILL its whole process group as soon as ``ready()`` holds: a flow run killed
    mid-way, as a crashed machine or ``kill -9`` leaves it."""
    from prefect.settings import PREFECT_API_URL

    env = dict(os.environ, PREFECT_API_URL=str(PREFECT_API_URL.value()))
    repo = Path(__file__).resolve().parents[2]
    proc = subprocess.Popen([sys.executable, "-c", call], cwd=repo, env=env, start_new_session=True)
    try:
        deadline = time.time() + timeout_s
        while not ready() and time.time() < deadline and proc.poll() is None:
            time.sleep(0.05)
        assert proc.poll() is None, f"the flow run ended (rc {proc.returncode}) before it could be killed"
        assert ready(), "the flow run never reached the point where it is to be killed"
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(timeout=60)


@pytest.mark.sim
def test_a_killed_review_flow_run_resumes_without_reviewing_finished_scenarios_again(trained):
    from pipeline.sim.suites import get_task

    root, files, overrides, out = trained
    run_dir = Path(out["runs"][0]["run_dir"])
    names = [get_task(SUITE, t).name for t in TASKS]
    args = dict(suite=SUITE, protocol="smoke", overrides=overrides, tasks=TASKS, sweep="rula", task_runner="inline")

    def results_of(name: str) -> list[Path]:
        return sorted((run_dir / "review" / "rula").rglob(f"{name}.json"))

    kill_flow_run_when(f"from flows.review import review_flow; review_flow(**{args!r})",
                       lambda: len(results_of(names[0])) == 2)  # both variants (RWLA, RULA) of the first scenario
    assert not results_of(names[1])  # killed inside the second scenario
    finished = {p: p.stat().st_mtime_ns for p in results_of(names[0])}
    result = review_flow(**args)
    rows = {(r["task"], r["method"]): r for r in result["results"]}
    assert sorted(rows) == [(t, m) for t in TASKS for m in ("ER-RULA-low_lr", "ER-RWLA-agentview_rel-low_lr")]
    assert all(rows[(TASKS[0], m)]["resumed"] for m in ("ER-RULA-low_lr", "ER-RWLA-agentview_rel-low_lr"))
    assert not any(rows[(TASKS[1], m)]["resumed"] for m in ("ER-RULA-low_lr", "ER-RWLA-agentview_rel-low_lr"))
    assert {p: p.stat().st_mtime_ns for p in results_of(names[0])} == finished  # not reviewed again
    assert len(results_of(names[1])) == 2
    messages = run_log_messages()
    assert any(names[0] in m and "already reviewed" in m for m in messages)
    assert any("read back, not reviewed again" in m for m in messages)


# ------------------------------------------------------------------------------------------------
# Slow: the task runners that scale out, and real demo generation
# ------------------------------------------------------------------------------------------------


def assert_tasks_ran_on_two_other_workers(rows: list[dict]) -> None:
    """The flow's per-task rows came back for tasks 0 and 1 from two workers, neither this process."""
    from flows.common import worker_name

    assert [r["task"] for r in rows] == [0, 1]
    workers = {r["worker"] for r in rows}
    assert worker_name() not in workers and len(workers) == 2, workers


@pytest.mark.slow
@pytest.mark.sim
@pytest.mark.ci
def test_review_flow_maps_scenarios_over_a_process_pool(trained):
    root, files, overrides, out = trained
    result = review_flow(suite=SUITE, protocol="smoke", overrides=overrides, tasks=[0, 1], task_runner="process",
                         max_workers=2)
    assert_tasks_ran_on_two_other_workers(result["results"])


@pytest.mark.slow
@pytest.mark.sim
@pytest.mark.ci
def test_monitor_flow_on_a_dask_local_cluster_of_two_workers(trained):
    root, files, overrides, out = trained
    # 2 episodes per task: a different cache key from the default tests, so both tasks really run
    result = monitor_flow(suite=SUITE, protocol="smoke", overrides=overrides, tasks=[0, 1], n_episodes=2,
                          threshold=0.0, task_runner="dask", max_workers=2)
    assert_tasks_ran_on_two_other_workers(result["results"])
    assert all(len(r["successes"]) == 2 for r in result["results"])


@pytest.mark.slow
@pytest.mark.sim
@pytest.mark.ci
def test_generate_demos_flow_records_real_demos_once(tmp_path):
    from flows.generate import generate_demos_flow
    from pipeline.demos.hdf5 import read_demo_index

    overrides = {"tasks": [0], "demos": {"out_dir": str(tmp_path / "demos"), "n_demos_per_task": 1}}
    first = generate_demos_flow(suite=SUITE, protocol="smoke", overrides=overrides)
    (task_report,) = first["reports"][0]["tasks"]
    assert task_report["written"] == 1 and task_report["n_demos"] == 1
    assert len(read_demo_index(task_report["path"])) == 1
    again = generate_demos_flow(suite=SUITE, protocol="smoke", overrides=overrides)
    (rerun,) = again["reports"][0]["tasks"]
    assert rerun["written"] == 0 and rerun["skipped"] == 1 and len(read_demo_index(rerun["path"])) == 1
    assert artifacts_with_key_prefix("demos-libero-object-smoke%")


@pytest.mark.slow
@pytest.mark.ci
def test_a_killed_lifelong_flow_run_resumes_from_its_last_finished_stage(tmp_path):
    files = synthetic_demo_files(tmp_path)
    # Enough epochs that a stage takes seconds, so the kill lands inside the second stage.
    overrides = smoke_overrides(tmp_path, train={"n_epochs": 300})
    checkpoints = tmp_path / "runs" / "er" / "seed1" / "checkpoints"
    args = dict(suite=SUITE, protocol="smoke", algorithm="er", overrides=overrides, demo_files=files)
    kill_flow_run_when(f"from flows.lifelong import lifelong_flow; lifelong_flow(**{args!r})",
                       lambda: (checkpoints / "stage_00.pt").is_file() and (checkpoints / "resume.pt").is_file())
    assert not (checkpoints / "stage_01.pt").exists()
    stage_0 = (checkpoints / "stage_00.pt").stat().st_mtime_ns
    out = lifelong_flow(**args)
    (run,) = out["runs"]
    assert run["resumed_from_stage"] == 1 and len(run["checkpoints"]) == 2
    assert (checkpoints / "stage_00.pt").stat().st_mtime_ns == stage_0  # the finished stage was not trained again


@pytest.mark.slow
@pytest.mark.sim
def test_a_libero_90_task_by_name_from_demos_to_review_through_the_cli_and_the_flows(tmp_path, capsys):
    """libero_90 is none of the paper's suites: one of its tasks, named by its LIBERO name, goes
    through generation (flow, then the CLI, which finds the flow's demo), ingest, training and a
    review from the CLI and through the review flow."""
    from flows.generate import generate_demos_flow
    from pipeline.cli.app import main
    from pipeline.sim.suites import get_task

    suite, name = "libero_90", "KITCHEN_SCENE3_turn_on_the_stove"
    info = get_task(suite, name)
    root = tmp_path
    overrides = {"tasks": [name], "run_dir": str(root / "runs"), "demos": {"out_dir": str(root / "demos"),
                 "n_demos_per_task": 1}, "store": {"uri": str(root / "memory")}}
    first = generate_demos_flow(suite=suite, protocol="smoke", overrides=overrides, tasks=[name])
    (report,) = first["reports"][0]["tasks"]
    assert report["written"] == 1 and report["task_name"] == name
    common = ["--suite", suite, "--protocol", "smoke", "--set", f"run_dir={json.dumps(str(root / 'runs'))}",
              "--set", f"store.uri={json.dumps(str(root / 'memory'))}"]
    assert main(["generate", "--tasks", name, "--n-demos", "1", "--out-dir", str(root / "demos"), "--no-progress",
                 *common]) == 0
    assert "0 new demos" in capsys.readouterr().out  # the flow's demo is found, not recorded again
    demo_file = report["path"]
    assert main(["ingest", demo_file, *common]) == 0
    run_dir = root / "runs" / "er" / "seed1"
    assert main(["train", "--algorithm", "er", "--run-dir", str(run_dir), "--no-progress", *common,
                 "--set", f"tasks={json.dumps([name])}"]) == 0
    checkpoint = run_dir / "checkpoints" / "stage_00.pt"
    short = ["--set", 'env.step_caps={"libero_90": 12}', "--set", f"run_dir={json.dumps(str(run_dir))}"]
    assert main(["review", "--checkpoint", str(checkpoint), "--tasks", name, "--no-progress", *common, *short]) == 0
    assert name in capsys.readouterr().out
    result = review_flow(suite=suite, protocol="smoke", checkpoint=str(checkpoint), tasks=[name], task_runner="inline",
                         overrides={**overrides, "env": {"step_caps": {suite: 12}}}, resume=False)
    (row,) = result["results"]
    assert row["task"] == info.index and row["task_name"] == name and row["suite"] == suite and not row["resumed"]
    assert Path(row["result_dir"]).is_relative_to(run_dir)


def test_scenarios_reviewed_in_parallel_share_the_cores():
    cfg = RunConfig()
    cfg.train.num_threads, cfg.review.n_workers = 2, 0
    share_cores(cfg, 1, None, cores=2)  # one scenario: its rollouts may use every core
    assert (cfg.train.num_threads, cfg.review.n_workers) == (2, 0)
    share_cores(cfg, 2, None, cores=2)
    assert (cfg.train.num_threads, cfg.review.n_workers) == (1, 1)
    cfg.train.num_threads = 4
    share_cores(cfg, 3, 2, cores=8)  # two processes at a time on 8 cores: 4 threads each
    assert cfg.train.num_threads == 4
