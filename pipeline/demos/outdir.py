"""The output directory of demo generation: task files, their shards, what a run left on disk.

Layout under ``cfg.demos.out_dir``:

- ``<suite>/<task_name>_demo.hdf5``: a task's demos (LIBERO's file name, ``demo_file_path``), in
  init-state order, with the generation settings (``generation_settings``) in its metadata;
- ``<suite>/.parts/<task_name>/init_<k>.hdf5``: one finished demo not yet merged (a shard,
  ``shard_path``), written atomically;
- ``<suite>/.parts/<task_name>/init_<k>.failed.json``: the expert failed on init state ``k``
  (``failure_path``), with the reason.

``scan_task`` reads what is on disk for a task (``TaskState``), refusing files made with other
settings or holding deployment init states, and deleting temp files of killed writes;
``merge_task`` folds a task's shards into its file atomically and then deletes them, so a run
killed at any point leaves every finished demo either in the task file or in a shard.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import re
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pipeline.core.config import RunConfig
from pipeline.core.errors import DemoFileError
from pipeline.demos.hdf5 import DemoFileReader, default_file_mode, merge_demo_files, read_demo_file_meta, read_demo_index
from pipeline.demos.types import DemoFileMeta, DemoIndexEntry
from pipeline.sim.envs import CAMERA_NAMES
from pipeline.sim.render_profile import profile_of_generation, render_profile_id
from pipeline.sim.suites import TaskInfo

log = logging.getLogger(__name__)

PARTS_DIR = ".parts"
_SHARD = re.compile(r"^init_(\d+)\.hdf5$")
_FAILED = re.compile(r"^init_(\d+)\.failed\.json$")


def demo_file_path(out_dir: str | os.PathLike, suite: str, task_name: str) -> Path:
    """``<out_dir>/<suite>/<task_name>_demo.hdf5`` (LIBERO's file name for a task's demos)."""
    return Path(out_dir) / suite / f"{task_name}_demo.hdf5"


def parts_dir(out_dir: str | os.PathLike, suite: str, task_name: str) -> Path:
    """``<out_dir>/<suite>/.parts/<task_name>``: a task's shards and failure records."""
    return Path(out_dir) / suite / PARTS_DIR / task_name


def shard_path(parts: Path, init_state_index: int) -> Path:
    """The shard of the demo of one init state, in a task's ``parts_dir``."""
    return parts / f"init_{init_state_index}.hdf5"


def failure_path(parts: Path, init_state_index: int) -> Path:
    """The record of the expert's failure on one init state, in a task's ``parts_dir``."""
    return parts / f"init_{init_state_index}.failed.json"


def generation_settings(cfg: RunConfig, suite: str) -> dict[str, Any]:
    """Everything that changes what a demo looks like; a resumed run must use the same values."""
    d, e = cfg.demos, cfg.env
    return {
        "seed": cfg.seed,
        "dart_noise_std": d.dart_noise_std,
        "post_success_steps": d.post_success_steps,
        "timing_jitter": d.timing_jitter,
        "waypoint_jitter_m": d.waypoint_jitter_m,
        "camera_size": e.camera_size,
        "render_msaa_samples": e.render_msaa_samples,
        "render_profile": render_profile_id(e.render_profile),
        "settle_steps": e.settle_steps,
        "step_cap": e.step_cap(suite),
    }


def task_file_meta(task: TaskInfo, cfg: RunConfig) -> DemoFileMeta:
    """The LIBERO-layout ``data`` attributes of a task's demo file."""
    # LIBERO's bddl_utils imports its envs and robosuite (over 1 s): only writing a task file needs it.
    from libero.libero.envs.bddl_utils import get_problem_info

    problem = get_problem_info(task.bddl_file)
    env_kwargs = {
        "bddl_file_name": task.bddl_file,
        "robots": ["Panda"],
        "controller": "OSC_POSE",
        "control_freq": 20,
        "camera_names": list(CAMERA_NAMES),
        "camera_heights": cfg.env.camera_size,
        "camera_widths": cfg.env.camera_size,
        "render_msaa_samples": cfg.env.render_msaa_samples,
        "render_profile": render_profile_id(cfg.env.render_profile),
        "settle_steps": cfg.env.settle_steps,
    }
    return DemoFileMeta(
        language=task.language,
        suite=task.suite,
        task_name=task.name,
        bddl_file_name=task.bddl_file,
        bddl_file_content=Path(task.bddl_file).read_text(),
        problem_name=problem["problem_name"],
        domain_name=problem["domain_name"],
        env_name=problem["problem_name"],
        env_args={
            "type": 1,
            "env_name": problem["problem_name"],
            "problem_name": problem["problem_name"],
            "bddl_file": task.bddl_file,
            "env_kwargs": env_kwargs,
        },
        generation=generation_settings(cfg, task.suite),
    )


@dataclass
class TaskState:
    """What is on disk for one task."""

    task: TaskInfo
    path: Path
    parts: Path
    in_file: dict[int, DemoIndexEntry]  #: init index -> entry of the task file
    shards: dict[int, Path]  #: init index -> shard file (not yet merged)
    failed: dict[int, str]  #: init index -> failure reason
    #: init indices that raised an exception in this run (not retried until the next run)
    errored: set[int] = field(default_factory=set)

    @property
    def done(self) -> set[int]:
        return set(self.in_file) | set(self.shards)


def _check_generation(where: Path, found: dict[str, Any], wanted: dict[str, Any]) -> None:
    found = {**found, "render_profile": profile_of_generation(found)}  # files from before profiles: "full"
    diff = {k: (found.get(k), v) for k, v in wanted.items() if found.get(k) != v}
    if diff:
        details = ", ".join(f"{k}: file has {a!r}, asked {b!r}" for k, (a, b) in sorted(diff.items()))
        raise DemoFileError(
            f"{where} was generated with different settings ({details}); "
            "use another out_dir or delete it to regenerate"
        )


def _remove_stale_temps(directory: Path) -> None:
    """Temp files of writes killed midway (``write_demo_file`` names them ``.<name>.<random>.tmp``)."""
    if directory.is_dir():
        for tmp in directory.glob(".*.tmp"):
            with contextlib.suppress(FileNotFoundError):
                tmp.unlink()


def scan_task(out_dir: str, task: TaskInfo, cfg: RunConfig) -> TaskState:
    """What is on disk for ``task`` under ``out_dir``.  Deletes stale temp files and unreadable
    shards; raises ``DemoFileError`` for files made with other settings or holding demos of the
    config's deployment init states."""
    wanted = generation_settings(cfg, task.suite)
    path = demo_file_path(out_dir, task.suite, task.name)
    parts = parts_dir(out_dir, task.suite, task.name)
    _remove_stale_temps(path.parent)
    _remove_stale_temps(parts)
    in_file: dict[int, DemoIndexEntry] = {}
    if path.exists():
        with DemoFileReader(path) as reader:
            _check_generation(path, reader.meta.generation, wanted)
            for entry in reader.index():
                if entry.init_state_index is None:
                    raise DemoFileError(f"{path}: {entry.key} has no init_state_index; not a file this command wrote")
                in_file[entry.init_state_index] = entry
    shards: dict[int, Path] = {}
    failed: dict[int, str] = {}
    if parts.is_dir():
        for item in sorted(parts.iterdir()):
            if m := _SHARD.match(item.name):
                try:
                    _check_generation(item, read_demo_file_meta(item).generation, wanted)
                except DemoFileError as exc:
                    if "different settings" in str(exc):
                        raise
                    # Shards are written atomically, so this is damage from outside: redo that demo.
                    log.warning("discarding unreadable shard %s: %s", item, exc)
                    item.unlink()
                    continue
                shards[int(m.group(1))] = item
            elif m := _FAILED.match(item.name):
                record = json.loads(item.read_text())
                _check_generation(item, record.get("generation", {}), wanted)
                failed[int(m.group(1))] = record.get("reason", "")
    reserved = (set(in_file) | set(shards)) & set(cfg.env.deploy_init_states)
    if reserved:
        raise DemoFileError(
            f"{path}: has demos from init states {sorted(reserved)}, which the config reserves for deployment "
            "(env.deploy_init_states); use another out_dir"
        )
    return TaskState(task, path, parts, in_file, shards, failed)


def write_json_atomic(path: Path, payload: dict[str, Any]) -> None:
    """``payload`` as JSON at ``path``, atomically (temp file, fsync, rename)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.chmod(tmp, default_file_mode())
    with os.fdopen(fd, "w") as handle:
        json.dump(payload, handle, sort_keys=True)
        handle.flush()
        os.fsync(handle.fileno())
    os.replace(tmp, path)


def _shards_on_disk(parts: Path) -> dict[int, Path]:
    if not parts.is_dir():
        return {}
    return {int(m.group(1)): item for item in parts.iterdir() if (m := _SHARD.match(item.name))}


def merge_task(state: TaskState, cfg: RunConfig) -> None:
    """Fold the task's shards into its file (atomically), ordered by init-state index, then delete
    the shards.  Killed before the rename: the old file and the shards are intact; after it: the
    next scan finds the shards' demos in the file and the merge only deletes them."""
    state.shards.update(_shards_on_disk(state.parts))
    if not state.shards:
        return
    sources = {i: (state.path, e.key) for i, e in state.in_file.items()}
    for i, shard in state.shards.items():
        sources.setdefault(i, (shard, "demo_0"))
    ordered = [sources[i] for i in sorted(sources)]
    merge_demo_files(ordered, state.path, task_file_meta(state.task, cfg))
    for shard in state.shards.values():
        shard.unlink()
    for directory in (state.parts, state.parts.parent):  # .parts/<task>, then .parts, once empty
        with contextlib.suppress(OSError):
            directory.rmdir()
    state.in_file = {e.init_state_index: e for e in read_demo_index(state.path) if e.init_state_index is not None}
    state.shards.clear()
