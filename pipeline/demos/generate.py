"""Generating many demos at once: parallel, resumable, one file per task (``generate_demos``).

``generate_demos(suite, tasks, cfg)`` records ``cfg.demos.n_demos_per_task`` demos of each task
into ``<out_dir>/<suite>/<task_name>_demo.hdf5`` (``pipeline.demos.outdir``), in parallel worker
processes (``spawn``; ``cfg.demos.n_workers``, 0 = one per core), one generation run per suite
directory at a time.  Every finished demo is first written atomically as a shard; a task's shards
are merged into its file once its jobs end.  A run killed at any point loses at most the demos in
flight; re-running skips every demo already in the task file or a shard, and an init state on
which the expert failed is not tried again.  Only ``cfg.env.train_init_states()`` are ever used;
the deployment init states stay unseen.  An episode that raises is logged and counted, not
fatal; a worker that crashes ends the run.
"""

from __future__ import annotations

import concurrent.futures as futures
import contextlib
import dataclasses
import fcntl
import logging
import multiprocessing
import os
import queue as queue_module
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable

import numpy as np
from tqdm import tqdm

from pipeline.core.config import RunConfig
from pipeline.core.errors import DemoFileError, ValidationError
from pipeline.core.workers import exit_with_parent
from pipeline.demos.hdf5 import read_demo_index, write_demo_file
from pipeline.demos.outdir import (
    TaskState,
    demo_file_path,
    failure_path,
    merge_task,
    parts_dir,
    scan_task,
    shard_path,
    task_file_meta,
    write_json_atomic,
)
from pipeline.demos.record import DemoRecorder, demo_seed
from pipeline.sim.suites import get_task, list_tasks, load_init_states

log = logging.getLogger(__name__)


@dataclass
class TaskReport:
    suite: str
    task_index: int
    task_name: str
    path: str
    requested: int
    written: int = 0  #: new demos this run
    skipped: int = 0  #: demos already on disk when the run started
    failed: int = 0  #: init states on which the expert failed (this run and earlier runs)
    errors: int = 0  #: init states that raised an exception (not marked failed; retried next run)
    failed_init_states: list[int] = field(default_factory=list)
    failure_reasons: dict[str, int] = field(default_factory=dict)
    n_demos: int = 0  #: demos in the task file after the run
    #: of those, demos recorded clean because the expert failed under DART noise
    #: (``rollout_with_clean_fallback``); 0 when generation is clean anyway
    clean_fallbacks: int = 0
    mean_length: float = float("nan")  #: mean steps per demo in the task file
    seconds: float = 0.0  #: wall time of the task in this run
    #: mean worker seconds per demo written in this run (expert pass + render pass + write)
    seconds_per_demo: float = float("nan")

    @property
    def complete(self) -> bool:
        return self.n_demos >= self.requested


@dataclass
class GenerationReport:
    tasks: list[TaskReport]
    seconds: float

    @property
    def written(self) -> int:
        return sum(t.written for t in self.tasks)

    @property
    def complete(self) -> bool:
        return all(t.complete for t in self.tasks)

    def summary(self) -> str:
        lines = [f"{'task':<72} {'demos':>5} {'new':>4} {'skip':>4} {'fail':>4} {'clean':>5} {'len':>6} {'s/demo':>6} "
                 f"{'sec':>7}"]
        for t in self.tasks:
            lines.append(
                f"{t.suite + '/' + t.task_name:<72.72} {t.n_demos:>5} {t.written:>4} {t.skipped:>4} "
                f"{t.failed:>4} {t.clean_fallbacks:>5} {t.mean_length:>6.1f} {t.seconds_per_demo:>6.1f} {t.seconds:>7.1f}"
            )
        lines.append(f"{self.written} new demos in {self.seconds:.1f} s; complete: {self.complete}")
        return "\n".join(lines)

    def to_dict(self) -> dict[str, Any]:
        return {"seconds": self.seconds, "tasks": [dataclasses.asdict(t) for t in self.tasks]}


@dataclass(frozen=True)
class _Job:
    suite: str
    task_index: int
    init_states: tuple[int, ...]  #: candidates, in order
    quota: int  #: demos to write from them


#: ``recorder_factory(suite, task_index, cfg)``: how workers record (``DemoRecorder`` by default;
#: tests pass other recorders with the same ``record(init, seed)`` / ``close()`` interface).
RecorderFactory = Callable[[str, int, RunConfig], Any]


def _run_job(job: _Job, cfg_dict: dict[str, Any], out_dir: str, factory: RecorderFactory | None, events) -> dict[str, Any]:
    """Worker body: record up to ``job.quota`` demos, one shard file per demo."""
    cfg = RunConfig.from_dict(cfg_dict)
    task = get_task(job.suite, job.task_index)
    parts = parts_dir(out_dir, job.suite, task.name)
    parts.mkdir(parents=True, exist_ok=True)
    meta = task_file_meta(task, cfg)
    recorder = (factory or DemoRecorder)(job.suite, job.task_index, cfg)
    written = 0
    try:
        for init in job.init_states:
            if written >= job.quota:
                break
            seed = demo_seed(cfg.seed, job.suite, job.task_index, init)
            started = time.perf_counter()
            try:
                demo, rollout = recorder.record(init, seed)
            except Exception as exc:  # one broken episode must not end a long run; rebuild envs
                events.put(("error", job.task_index, init, f"{type(exc).__name__}: {exc}", traceback.format_exc()))
                recorder.close()
                recorder = (factory or DemoRecorder)(job.suite, job.task_index, cfg)
                continue
            if demo is None:
                reason = rollout.failure_reason or "rejected"
                write_json_atomic(
                    failure_path(parts, init),
                    {"reason": reason, "seed": seed, "steps": len(rollout.actions), "generation": meta.generation},
                )
                events.put(("failed", job.task_index, init, reason, None))
                continue
            write_demo_file(shard_path(parts, init), [demo], meta)
            written += 1
            events.put(("demo", job.task_index, init, len(demo), time.perf_counter() - started))
    finally:
        recorder.close()
    return {"task_index": job.task_index, "written": written}


def _plan_jobs(states: dict[int, TaskState], needs: dict[int, int], cfg: RunConfig, n_workers: int) -> list[_Job]:
    """Split each unfinished task's unused train init states over the workers."""
    pending = [i for i, need in needs.items() if need > 0]
    jobs: list[_Job] = []
    splits = max(1, -(-n_workers // max(1, len(pending))))  # ceil: idle workers share a task
    for task_index in pending:
        state = states[task_index]
        n_init = len(load_init_states(state.task))
        unusable = state.done | set(state.failed) | state.errored
        candidates = [i for i in cfg.env.train_init_states(n_init) if i not in unusable]
        need = needs[task_index]
        k = max(1, min(splits, need, len(candidates)))
        for j in range(k):
            part = tuple(candidates[j::k])
            quota = need // k + (1 if j < need % k else 0)
            if part and quota:
                jobs.append(_Job(state.task.suite, task_index, part, quota))
    return jobs


@contextlib.contextmanager
def _exclusive(out_dir: Path, suite: str):
    """One generation run per suite directory at a time (stale temp files are deleted on start)."""
    lock_dir = out_dir / suite
    lock_dir.mkdir(parents=True, exist_ok=True)
    with open(lock_dir / ".generate.lock", "w") as handle:
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise DemoFileError(f"another generate run is writing {lock_dir}") from None
        try:
            yield
        finally:
            fcntl.flock(handle, fcntl.LOCK_UN)


def resolve_workers(n_workers: int) -> int:
    """``DemoConfig.n_workers``: 0 means one per core."""
    if n_workers < 0:
        raise ValueError(f"n_workers must be >= 0; got {n_workers}")
    return n_workers or (os.cpu_count() or 1)


def generate_demos(
    suite: str,
    tasks: Iterable[int | str] | None,
    cfg: RunConfig,
    progress: bool = True,
    *,
    recorder_factory: RecorderFactory | None = None,
) -> GenerationReport:
    """Record ``cfg.demos.n_demos_per_task`` demos for each task (None = all tasks of the suite)
    into ``cfg.demos.out_dir``, in parallel, resuming whatever an earlier run left."""
    started = time.perf_counter()
    all_tasks = list_tasks(suite)
    chosen = [get_task(suite, t) for t in (range(len(all_tasks)) if tasks is None else tasks)]
    if len({t.index for t in chosen}) != len(chosen):
        raise ValidationError(f"tasks listed twice: {[t.name for t in chosen]}")
    n_requested = cfg.demos.n_demos_per_task
    if n_requested < 1:
        raise ValidationError(f"demos.n_demos_per_task must be >= 1; got {n_requested}")
    out_dir = Path(cfg.demos.out_dir)
    n_workers = resolve_workers(cfg.demos.n_workers)
    reports = {
        t.index: TaskReport(suite, t.index, t.name, str(demo_file_path(out_dir, suite, t.name)), n_requested)
        for t in chosen
    }
    task_started = {t.index: time.perf_counter() for t in chosen}
    with _exclusive(out_dir, suite):
        states = {t.index: scan_task(str(out_dir), t, cfg) for t in chosen}
        for i, state in states.items():
            reports[i].skipped = min(len(state.done), n_requested)
        needs = {i: max(0, n_requested - len(s.done)) for i, s in states.items()}
        bar = tqdm(total=sum(needs.values()), desc=f"demos {suite}", unit="demo", disable=not progress)
        demo_seconds: dict[int, list[float]] = {i: [] for i in reports}

        def on_event(event: tuple) -> None:
            kind, task_index, init, value, extra = event
            report = reports[task_index]
            if kind == "demo":
                report.written += 1
                states[task_index].shards[init] = shard_path(parts_dir(out_dir, suite, report.task_name), init)
                demo_seconds[task_index].append(extra)
                bar.update(1)
                # One line per demo for log readers (a flow run's log, `--no-progress`), like the bar.
                log.info("%s/%s: demo %d/%d recorded (init state %d, %.1f s)", suite, report.task_name,
                         report.skipped + report.written, n_requested, init, extra)
            elif kind == "failed":
                states[task_index].failed[init] = value
            else:
                report.errors += 1
                states[task_index].errored.add(init)
                log.error("%s/%s init %d raised %s\n%s", suite, report.task_name, init, value, extra)
            bar.set_postfix(failed=sum(len(s.failed) for s in states.values()), errors=sum(r.errors for r in reports.values()))

        try:
            while True:
                needs = {i: max(0, n_requested - len(s.done)) for i, s in states.items()}
                jobs = _plan_jobs(states, needs, cfg, n_workers)
                if not jobs:
                    break
                # Each round uses up candidates (written, failed or errored), so this terminates.
                _run_jobs(jobs, cfg, str(out_dir), recorder_factory, n_workers, on_event, states)
            for state in states.values():
                merge_task(state, cfg)
        finally:
            bar.close()
        for i, state in states.items():
            report = reports[i]
            report.failed = len(state.failed)
            report.failed_init_states = sorted(state.failed)
            report.failure_reasons = _count(state.failed.values())
            if state.path.exists():
                entries = read_demo_index(state.path)
                report.n_demos = len(entries)
                if cfg.demos.dart_noise_std > 0:
                    report.clean_fallbacks = sum(1 for e in entries if e.dart_noise_std == 0)
                report.mean_length = float(np.mean([e.num_samples for e in entries]))
            report.seconds = time.perf_counter() - task_started[i]
            if demo_seconds[i]:
                report.seconds_per_demo = float(np.mean(demo_seconds[i]))
    return GenerationReport(tasks=[reports[t.index] for t in chosen], seconds=time.perf_counter() - started)


def _count(values: Iterable[str]) -> dict[str, int]:
    counts: dict[str, int] = {}
    for v in values:
        counts[v] = counts.get(v, 0) + 1
    return counts


def _run_jobs(
    jobs: list[_Job],
    cfg: RunConfig,
    out_dir: str,
    factory: RecorderFactory | None,
    n_workers: int,
    on_event: Callable[[tuple], None],
    states: dict[int, TaskState],
) -> None:
    """Run jobs in-process (one worker) or in spawned processes; merge each task once its jobs end."""
    cfg_dict = cfg.to_dict()
    remaining = _count(str(j.task_index) for j in jobs)

    def job_done(task_index: int) -> None:
        remaining[str(task_index)] -= 1
        if remaining[str(task_index)] == 0:
            merge_task(states[task_index], cfg)

    if n_workers == 1 or len(jobs) == 1:
        events = _DirectQueue(on_event)
        for job in jobs:
            _run_job(job, cfg_dict, out_dir, factory, events)
            job_done(job.task_index)
        return
    ctx = multiprocessing.get_context("spawn")  # EGL/GL contexts do not survive fork
    with ctx.Manager() as manager:
        events = manager.Queue()
        with futures.ProcessPoolExecutor(max_workers=min(n_workers, len(jobs)), mp_context=ctx,
                                         initializer=exit_with_parent) as pool:
            pending = {pool.submit(_run_job, job, cfg_dict, out_dir, factory, events): job for job in jobs}
            while pending:
                done, _ = futures.wait(pending, timeout=0.5, return_when=futures.FIRST_COMPLETED)
                _drain(events, on_event)
                for fut in done:
                    job = pending.pop(fut)
                    fut.result()  # a worker crash (not an episode error) ends the run loudly
                    job_done(job.task_index)
        _drain(events, on_event)


class _DirectQueue:
    """The queue interface for in-process jobs: events are handled immediately."""

    def __init__(self, handler: Callable[[tuple], None]) -> None:
        self.handler = handler

    def put(self, item: tuple) -> None:
        self.handler(item)


def _drain(events, on_event: Callable[[tuple], None]) -> None:
    while True:
        try:
            on_event(events.get_nowait())
        except queue_module.Empty:
            return
