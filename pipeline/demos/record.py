"""Scripted demonstrations: record them in the real LIBERO sim, store them, generate many at once.

Recording (``DemoRecorder.record`` / ``record_demo``) runs in two passes, because rendering two
cameras costs ~10x a bare sim step:

1. the expert acts in an env without cameras from a package init state (``LiberoEnv.reset``);
   optional DART noise perturbs the *executed* action (clean + N(0, dart_noise_std), clipped),
   while the recorded label is the expert's clean action.  Only episodes in which the expert
   finished within the suite's step cap with the goal predicate holding at the end are kept;
2. both cameras are rendered by replaying the recorded sim states in an env with cameras
   (``LiberoEnv.set_sim_state``), exactly as LIBERO's own ``create_dataset.py`` renders its datasets,
   after giving that env the recording env's fixture layout (LIBERO samples fixture poses into the
   model at every reset; they are not in the sim state).  ``compare_replay_to_live`` checks that
   this equals a live rollout with cameras: bit for bit (docs/demos.md).

Generation (``generate_demos``, the ``lifelong generate`` command) writes one file per task,
``<out_dir>/<suite>/<task_name>_demo.hdf5`` (LIBERO's layout, ``pipeline.demos.hdf5``), in
parallel worker processes, and resumes: every finished demo is first written atomically as a shard
``<out_dir>/<suite>/.parts/<task_name>/init_<k>.hdf5`` (a failed init state leaves
``init_<k>.failed.json``); shards are merged into the task file atomically (temp + rename) and then
deleted.  A run killed at any point loses at most the demos in flight; re-running skips every demo
already in the task file or a shard.  Only ``cfg.env.train_init_states()`` are ever used; the
deployment init states stay unseen.
"""

from __future__ import annotations

import argparse
import concurrent.futures as futures
import contextlib
import dataclasses
import fcntl
import json
import logging
import multiprocessing
import os
import queue as queue_module
import re
import tempfile
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Protocol

import numpy as np

from pipeline.core.config import RunConfig
from pipeline.demos.hdf5 import (
    default_file_mode,
    Demo,
    DemoFileMeta,
    DemoFileReader,
    DemoIndexEntry,
    iter_demo_file,
    open_demo_file,
    read_demo_file,
    read_demo_file_meta,
    merge_demo_files,
    read_demo_index,
    write_demo_file,
)
from pipeline.core.errors import DemoFileError, ValidationError
from pipeline.sim.suites import TaskInfo, get_init_state, get_task, list_tasks, load_init_states, parse_task_spec, suite_seed_index
from pipeline.core.workers import exit_with_parent

__all__ = [
    "Demo",
    "DemoFileMeta",
    "DemoFileReader",
    "DemoRecorder",
    "GenerationReport",
    "Rollout",
    "TaskReport",
    "add_cli",
    "compare_replay_to_live",
    "demo_file_path",
    "demo_seed",
    "generate_demos",
    "iter_demo_file",
    "open_demo_file",
    "read_demo_file",
    "read_demo_file_meta",
    "read_demo_index",
    "record_demo",
    "write_demo_file",
]

log = logging.getLogger(__name__)

PARTS_DIR = ".parts"
_SHARD = re.compile(r"^init_(\d+)\.hdf5$")
_FAILED = re.compile(r"^init_(\d+)\.failed\.json$")


# --------------------------------------------------------------------------------------------
# Recording
# --------------------------------------------------------------------------------------------


@dataclass
class Rollout:
    """A camera-less episode: what the expert did and the sim states it went through."""

    states: np.ndarray  #: (T, S) state before action t
    actions: np.ndarray  #: (T, 7) clean expert actions
    executed_actions: np.ndarray  #: (T, 7) what the env executed
    success: bool  #: goal predicate holds after the last action
    success_step: int | None  #: first step after which the predicate held
    finished: bool  #: the expert said it was done (success + post-success steps, or gave up)
    model_body_pos: np.ndarray | None = None  #: (B, 3) body poses of the model during the episode
    model_body_quat: np.ndarray | None = None  #: (B, 4)

    @property
    def kept(self) -> bool:
        return self.finished and self.success

    @property
    def failure_reason(self) -> str | None:
        if self.kept:
            return None
        if not self.finished:
            return "step cap reached before the expert finished"
        if self.success_step is None:
            return "expert gave up without reaching the goal"
        return "goal predicate no longer held when the expert finished"


def demo_seed(base_seed: int, suite: str, task_index: int, init_state_index: int) -> int:
    """The seed of one demo: a pure function of (run seed, suite, task, init state), so a resumed
    or re-run generation records the same demo for the same init state."""
    seq = np.random.SeedSequence([int(base_seed), suite_seed_index(suite), int(task_index), int(init_state_index)])
    return int(seq.generate_state(1, dtype=np.uint32)[0])


def dart_perturb(action: np.ndarray, noise_std: float, rng: np.random.Generator) -> np.ndarray:
    """The executed action under DART noise: clean + N(0, noise_std), clipped to [-1, 1]."""
    action = np.asarray(action, dtype=np.float64)
    if noise_std <= 0:
        return np.clip(action, -1.0, 1.0)
    return np.clip(action + rng.normal(0.0, noise_std, size=action.shape), -1.0, 1.0)


class ActionSource(Protocol):
    """What a rollout needs from an expert (``pipeline.sim.experts.Expert``)."""

    def act(self) -> np.ndarray: ...

    @property
    def finished(self) -> bool: ...


def model_layout(env) -> tuple[np.ndarray, np.ndarray]:
    """The model's body positions and quaternions (copies).  LIBERO's reset writes fixture poses,
    sampled at random within their regions, into ``model.body_pos/body_quat``: two envs of one
    task (or two resets of one env) differ there by ~1 cm even at the same sim state."""
    model = env.sim.model
    return np.array(model.body_pos, dtype=np.float64), np.array(model.body_quat, dtype=np.float64)


def apply_model_layout(env, body_pos: np.ndarray, body_quat: np.ndarray) -> None:
    """Give ``env``'s model the body poses of another (same task) env, e.g. the one that recorded."""
    model = env.sim.model
    if model.body_pos.shape != np.shape(body_pos) or model.body_quat.shape != np.shape(body_quat):
        raise ValidationError(
            f"{env.task.name}: model has body_pos {model.body_pos.shape}, body_quat {model.body_quat.shape}; "
            f"got {np.shape(body_pos)}, {np.shape(body_quat)}"
        )
    model.body_pos[:] = body_pos
    model.body_quat[:] = body_quat
    env.sim.forward()


def run_rollout(
    env,
    init_state_index: int,
    make_actor: Callable[[Any], ActionSource],
    step_cap: int,
    dart_noise_std: float,
    noise_rng: np.random.Generator,
) -> Rollout:
    """Reset ``env`` (a ``LiberoEnv``) to an init state and let an actor act until it finishes or
    ``step_cap`` actions have been taken, recording the state before every action."""
    env.reset(init_state_index)
    body_pos, body_quat = model_layout(env)
    actor = make_actor(env)
    states, actions, executed = [], [], []
    success_step: int | None = None
    success = False
    for t in range(step_cap):
        states.append(env.get_sim_state())
        clean = np.asarray(actor.act(), dtype=np.float64).reshape(-1)
        if clean.shape != (7,) or not np.all(np.isfinite(clean)):
            raise ValidationError(f"{env.task.name}: expert action at step {t} must be 7 finite numbers; got {clean}")
        taken = dart_perturb(clean, dart_noise_std, noise_rng)
        env.step(taken)
        actions.append(clean)
        executed.append(taken)
        success = env.success()
        if success and success_step is None:
            success_step = t
        if actor.finished:
            break
    return Rollout(
        states=np.asarray(states),
        actions=np.asarray(actions),
        executed_actions=np.asarray(executed),
        success=success,
        success_step=success_step,
        finished=bool(actor.finished),
        model_body_pos=body_pos,
        model_body_quat=body_quat,
    )


def render_states(env, states: np.ndarray, progress: bool = False) -> dict[str, np.ndarray]:
    """Observations of a camera env (a ``LiberoEnv``) at each sim state: images and low-dim obs."""
    from tqdm import tqdm

    keys = ("agentview_rgb", "eye_in_hand_rgb", "joint_states", "gripper_states", "ee_pos", "ee_ori")
    out: dict[str, list[np.ndarray]] = {k: [] for k in keys}
    for state in tqdm(states, desc="render", unit="step", disable=not progress, leave=False):
        obs = env.set_sim_state(state)
        for k in keys:
            out[k].append(getattr(obs, k))
    return {k: np.stack(v) for k, v in out.items()}


class DemoRecorder:
    """Records demos of one task; keeps its two envs (no cameras / cameras) alive across demos."""

    def __init__(self, suite: str, task: int | str, cfg: RunConfig) -> None:
        self.task: TaskInfo = get_task(suite, task)
        self.cfg = cfg
        self.step_cap = cfg.env.step_cap(suite)
        self._sim_env = None
        self._render_env = None

    def _env(self, cameras: bool):
        from pipeline.sim.envs import LiberoEnv

        return LiberoEnv(
            self.task.suite,
            self.task.index,
            cameras=cameras,
            camera_size=self.cfg.env.camera_size,
            msaa_samples=self.cfg.env.render_msaa_samples,
            settle_steps=self.cfg.env.settle_steps,
        )

    @property
    def sim_env(self):
        if self._sim_env is None:
            self._sim_env = self._env(cameras=False)
        return self._sim_env

    @property
    def render_env(self):
        if self._render_env is None:
            self._render_env = self._env(cameras=True)
        return self._render_env

    def _noise(self, dart_noise_std: float | None) -> float:
        """An explicit DART noise std, else the config's."""
        return self.cfg.demos.dart_noise_std if dart_noise_std is None else dart_noise_std

    def rollout(self, init_state_index: int, seed: int, dart_noise_std: float | None = None) -> Rollout:
        """Pass 1: the expert in the camera-less env (no images), under ``dart_noise_std``
        (default: the config's)."""
        get_init_state(self.task, init_state_index)  # fail fast on a bad index, before any env
        from pipeline.sim.experts import make_expert

        expert_ss, noise_ss = np.random.SeedSequence(seed).spawn(2)
        expert_rng = np.random.default_rng(expert_ss)
        return run_rollout(
            self.sim_env,
            init_state_index,
            lambda env: make_expert(env, expert_rng, self.cfg.demos, max_steps=self.step_cap),
            self.step_cap,
            self._noise(dart_noise_std),
            np.random.default_rng(noise_ss),
        )

    def to_demo(self, rollout: Rollout, init_state_index: int, seed: int | None,
                dart_noise_std: float | None = None) -> Demo:
        """Pass 2: render both cameras (and the low-dim obs) from the recorded states."""
        # A reset first: robosuite hides the gripper's visualisation sites only in reset(), so an
        # env that never was reset renders a green/red marker line no live rollout ever shows.
        # Then the recording env's fixture layout, which this reset re-sampled differently.
        self.render_env.reset(init_state_index)
        if rollout.model_body_pos is not None:
            apply_model_layout(self.render_env, rollout.model_body_pos, rollout.model_body_quat)
        obs = render_states(self.render_env, rollout.states)
        return Demo(
            **obs,
            actions=rollout.actions,
            states=rollout.states,
            executed_actions=rollout.executed_actions,
            language=self.task.language,
            suite=self.task.suite,
            task_name=self.task.name,
            init_state_index=init_state_index,
            expert_seed=seed,
            dart_noise_std=self._noise(dart_noise_std),
            model_body_pos=rollout.model_body_pos,
            model_body_quat=rollout.model_body_quat,
        )

    def record(self, init_state_index: int, seed: int) -> tuple[Demo | None, Rollout]:
        """One demo from an init state, or None (with the rollout saying why) if the expert failed.

        Under DART noise an expert that failed gets the same init state and seed once more without
        noise (``rollout_with_clean_fallback``); such a demo records ``dart_noise_std = 0``."""
        rollout, noise = rollout_with_clean_fallback(
            lambda std: self.rollout(init_state_index, seed, std), self.cfg.demos.dart_noise_std
        )
        if not rollout.kept:
            return None, rollout
        return self.to_demo(rollout, init_state_index, seed, noise), rollout

    def close(self) -> None:
        for env in (self._sim_env, self._render_env):
            if env is not None:
                env.close()
        self._sim_env = self._render_env = None

    def __enter__(self) -> "DemoRecorder":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def rollout_with_clean_fallback(run: Callable[[float], Rollout], dart_noise_std: float) -> tuple[Rollout, float]:
    """The expert's rollout under ``dart_noise_std`` and the noise it was recorded with; if the
    noisy rollout failed, the clean one (noise 0) when that succeeds.

    Why: DART noise (std 0.1 of the action range, ~5 mm a step) is harmless to the pick-and-place
    experts (30/30 demos per libero_object task) but pushes the drawer experts, whose approach
    tolerances are 6-8 mm, off the handle on every init state measured (libero_goal 0: 100% clean,
    0% noisy; docs/experts.md).  Without the fallback DART would leave such tasks with no demos;
    with it they keep clean ones and every demo says which it is."""
    rollout = run(dart_noise_std)
    if rollout.kept or dart_noise_std <= 0:
        return rollout, dart_noise_std
    clean = run(0.0)
    return (clean, 0.0) if clean.kept else (rollout, dart_noise_std)


def record_demo(suite: str, task: int | str, init_state_index: int, cfg: RunConfig, seed: int) -> Demo | None:
    """One demo (both cameras rendered) or None if the expert failed on this init state."""
    with DemoRecorder(suite, task, cfg) as recorder:
        demo, _ = recorder.record(init_state_index, seed)
        return demo


# --------------------------------------------------------------------------------------------
# Replay versus live rendering
# --------------------------------------------------------------------------------------------


@dataclass
class ReplayComparison:
    """Per-step differences between stored (replay-rendered) observations and a live camera run."""

    steps: np.ndarray  #: compared step indices
    state_max_abs: np.ndarray  #: |live sim state - recorded state|, max per step
    joint_max_abs: np.ndarray
    gripper_max_abs: np.ndarray
    ee_pos_max_abs: np.ndarray
    #: images: max abs pixel difference and fraction of differing pixel values, per camera
    agentview_max_abs: np.ndarray
    agentview_frac_diff: np.ndarray
    eye_in_hand_max_abs: np.ndarray
    eye_in_hand_frac_diff: np.ndarray
    #: rendering the *live* state through set_sim_state in another env versus the live frame
    #: (0 = the render is a pure function of the state); empty without a render env
    rerender_agentview_max_abs: np.ndarray
    rerender_joint_max_abs: np.ndarray
    live_success: bool

    def summary(self) -> dict[str, float]:
        return {
            name: float(np.max(getattr(self, name))) if len(getattr(self, name)) else float("nan")
            for name in (
                "state_max_abs",
                "joint_max_abs",
                "gripper_max_abs",
                "ee_pos_max_abs",
                "agentview_max_abs",
                "agentview_frac_diff",
                "eye_in_hand_max_abs",
                "eye_in_hand_frac_diff",
                "rerender_agentview_max_abs",
                "rerender_joint_max_abs",
            )
        } | {"live_success": float(self.live_success), "n_steps_compared": float(len(self.steps))}


def compare_replay_to_live(
    demo: Demo, live_env, render_env=None, steps: Iterable[int] | None = None
) -> ReplayComparison:
    """Step ``live_env`` (a camera ``LiberoEnv``) with the demo's executed actions from its init
    state and compare what it shows with the demo's stored observations at ``steps`` (all by
    default); with a ``render_env``, also re-render each live state there to separate physics
    drift from rendering differences."""
    if demo.init_state_index is None or demo.executed_actions is None:
        raise ValidationError("compare_replay_to_live needs a demo with init_state_index and executed_actions")
    wanted = set(range(len(demo)) if steps is None else steps)
    rows: dict[str, list[float]] = {f.name: [] for f in dataclasses.fields(ReplayComparison) if f.name != "live_success"}
    if render_env is live_env:
        raise ValueError("compare_replay_to_live: render_env must be another env than live_env")
    obs = live_env.reset(demo.init_state_index)
    if render_env is not None:
        render_env.reset(demo.init_state_index)  # hides the gripper sites, as in to_demo
    if demo.model_body_pos is not None:
        # Same fixture layout as the recording, and its exact post-settle start state (the
        # settle steps above ran with this reset's own layout).
        for env in (live_env, render_env) if render_env is not None else (live_env,):
            apply_model_layout(env, demo.model_body_pos, demo.model_body_quat)
        obs = live_env.set_sim_state(demo.states[0])
    for t in range(len(demo)):
        if t in wanted:
            state = live_env.get_sim_state()
            rows["steps"].append(t)
            rows["state_max_abs"].append(float(np.max(np.abs(state - demo.states[t]))))
            rows["joint_max_abs"].append(float(np.max(np.abs(obs.joint_states - demo.joint_states[t]))))
            rows["gripper_max_abs"].append(float(np.max(np.abs(obs.gripper_states - demo.gripper_states[t]))))
            rows["ee_pos_max_abs"].append(float(np.max(np.abs(obs.ee_pos - demo.ee_pos[t]))))
            for cam, stored in (("agentview", demo.agentview_rgb[t]), ("eye_in_hand", demo.eye_in_hand_rgb[t])):
                live = getattr(obs, f"{cam}_rgb").astype(np.int16)
                diff = np.abs(live - stored.astype(np.int16))
                rows[f"{cam}_max_abs"].append(float(diff.max()))
                rows[f"{cam}_frac_diff"].append(float(np.mean(diff > 0)))
            if render_env is not None:
                again = render_env.set_sim_state(state)
                rows["rerender_agentview_max_abs"].append(
                    float(np.max(np.abs(again.agentview_rgb.astype(np.int16) - obs.agentview_rgb.astype(np.int16))))
                )
                rows["rerender_joint_max_abs"].append(float(np.max(np.abs(again.joint_states - obs.joint_states))))
        obs = live_env.step(demo.executed_actions[t])
    return ReplayComparison(**{k: np.asarray(v) for k, v in rows.items()}, live_success=live_env.success())


# --------------------------------------------------------------------------------------------
# Files of a generation run
# --------------------------------------------------------------------------------------------


def demo_file_path(out_dir: str | os.PathLike, suite: str, task_name: str) -> Path:
    """``<out_dir>/<suite>/<task_name>_demo.hdf5`` (LIBERO's file name for a task's demos)."""
    return Path(out_dir) / suite / f"{task_name}_demo.hdf5"


def _parts_dir(out_dir: str | os.PathLike, suite: str, task_name: str) -> Path:
    return Path(out_dir) / suite / PARTS_DIR / task_name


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
        "settle_steps": e.settle_steps,
        "step_cap": e.step_cap(suite),
    }


def task_file_meta(task: TaskInfo, cfg: RunConfig) -> DemoFileMeta:
    """The LIBERO-layout ``data`` attributes of a task's demo file."""
    from libero.libero.envs.bddl_utils import get_problem_info

    from pipeline.sim.envs import CAMERA_NAMES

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
class _TaskState:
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


def _scan_task(out_dir: str, task: TaskInfo, cfg: RunConfig) -> _TaskState:
    wanted = generation_settings(cfg, task.suite)
    path = demo_file_path(out_dir, task.suite, task.name)
    parts = _parts_dir(out_dir, task.suite, task.name)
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
    return _TaskState(task, path, parts, in_file, shards, failed)


def _write_json_atomic(path: Path, payload: dict[str, Any]) -> None:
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


def _merge_task(state: _TaskState, cfg: RunConfig) -> None:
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


# --------------------------------------------------------------------------------------------
# Generation
# --------------------------------------------------------------------------------------------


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
    parts = _parts_dir(out_dir, job.suite, task.name)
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
                _write_json_atomic(
                    parts / f"init_{init}.failed.json",
                    {"reason": reason, "seed": seed, "steps": len(rollout.actions), "generation": meta.generation},
                )
                events.put(("failed", job.task_index, init, reason, None))
                continue
            write_demo_file(parts / f"init_{init}.hdf5", [demo], meta)
            written += 1
            events.put(("demo", job.task_index, init, len(demo), time.perf_counter() - started))
    finally:
        recorder.close()
    return {"task_index": job.task_index, "written": written}


def _plan_jobs(states: dict[int, _TaskState], needs: dict[int, int], cfg: RunConfig, n_workers: int) -> list[_Job]:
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
    from tqdm import tqdm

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
        states = {t.index: _scan_task(str(out_dir), t, cfg) for t in chosen}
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
                states[task_index].shards[init] = _parts_dir(out_dir, suite, report.task_name) / f"init_{init}.hdf5"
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
                _merge_task(state, cfg)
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
    states: dict[int, _TaskState],
) -> None:
    """Run jobs in-process (one worker) or in spawned processes; merge each task once its jobs end."""
    cfg_dict = cfg.to_dict()
    remaining = _count(str(j.task_index) for j in jobs)

    def job_done(task_index: int) -> None:
        remaining[str(task_index)] -= 1
        if remaining[str(task_index)] == 0:
            _merge_task(states[task_index], cfg)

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


# --------------------------------------------------------------------------------------------
# Command line
# --------------------------------------------------------------------------------------------


def add_cli(subparsers) -> argparse.ArgumentParser:
    """``lifelong generate``: record scripted demos for a suite's tasks (parallel, resumable)."""
    from pipeline.protocols import add_config_arguments

    parser = subparsers.add_parser(
        "generate",
        help="record scripted demonstrations in LIBERO's HDF5 layout (parallel, resumable)",
        description="Record cfg.demos.n_demos_per_task scripted-expert demos per task into "
        "<out-dir>/<suite>/<task>_demo.hdf5, from the train init states only. Re-running resumes: demos "
        "already written are skipped. Exit status 1 if a task ended with fewer demos than asked.",
    )
    parser.add_argument("--tasks", type=str, default=None,
                        help="task indices or names, comma-separated (default: the config's tasks, else all)")
    parser.add_argument("--n-demos", type=int, default=None, help="demos per task (default: the config's)")
    parser.add_argument("--out-dir", type=str, default=None, help="output directory (default: the config's)")
    parser.add_argument("--workers", type=int, default=None, help="worker processes; 0 = one per core")
    parser.add_argument("--dart-noise", type=float, default=None,
                        help="std of DART noise on executed actions (default: DemoConfig.dart_noise_std, 0.1; "
                        "0 records the clean expert)")
    parser.add_argument("--seed", type=int, default=None, help="generation seed (default: the config's)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_config_arguments(parser)
    parser.set_defaults(func=run_generate_cli)
    return parser


def parse_task_list(text: str | None) -> list[int | str] | None:
    """``"0,2,pick_up_the_ketchup_and_place_it_in_the_basket"`` -> ``[0, 2, "pick_up_..."]``."""
    if text is None or not text.strip():
        return None
    return [parse_task_spec(t) for t in text.split(",") if t.strip()]


def generate_config_from_args(args: argparse.Namespace) -> RunConfig:
    """The run config (protocol / --config / --set) with the command's own options applied."""
    from pipeline.protocols import config_from_args

    cfg = config_from_args(args)
    if args.n_demos is not None:
        cfg.demos.n_demos_per_task = args.n_demos
    if args.out_dir is not None:
        cfg.demos.out_dir = args.out_dir
    if args.workers is not None:
        cfg.demos.n_workers = args.workers
    if args.dart_noise is not None:
        cfg.demos.dart_noise_std = args.dart_noise
    if args.seed is not None:
        cfg.seed = args.seed
    return cfg


def run_generate_cli(args: argparse.Namespace) -> int:
    cfg = generate_config_from_args(args)
    tasks = parse_task_list(args.tasks)
    if tasks is None and cfg.tasks is not None:
        tasks = list(cfg.tasks)
    report = generate_demos(cfg.suite, tasks, cfg, progress=not args.no_progress)
    print(report.summary())
    return 0 if report.complete else 1
