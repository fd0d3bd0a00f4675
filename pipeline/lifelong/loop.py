"""The lifelong phase: train stage after stage on the store's arrival stream, with replay from M.

For every arrival stage (the store's ``stage`` column; by default one stage per task in the suite's
order) the algorithm trains on the stage's demos D_K (plus replay from M for ER/AGEM) for
``n_epochs``; every ``eval_every`` epochs an evaluator (if given) measures success on the tasks seen
so far and the best version is kept; then ``n_memory_per_stage`` random demos of D_K join M.

No training code path reads a task id.  Stage membership comes from the store; the run owns M (the
store's ``choose_memory`` draws a stage's demos, the run records them).  Only *measurement* maps
stage positions to the suite's tasks (``stage_tasks``), because the rollout evaluator has to know
which task to run; and PackNet, the task-ID reference, evaluates each task with its stage's weights.

After every stage ``<run_dir>/checkpoints/stage_XX.pt`` (policy + algorithm state, for evaluation)
and ``<run_dir>/checkpoints/resume.pt`` (everything needed to continue: optimizer state, memory
contents, RNG states of torch/numpy/python, loss curve, success matrix) are written atomically.  A
killed run started again with the same config resumes after the last finished stage and ends with
bit-identical weights.
"""

from __future__ import annotations

import copy
import json
import logging
import os
import random
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np
import torch
from tqdm.auto import tqdm

from models.policy import NORMALIZED_INPUTS, BCTransformerPolicy
from pipeline.core.algorithm_config import upgrade_layout
from pipeline.core.config import RunConfig, TrainConfig, fill_fields_added_later
from pipeline.core.errors import CheckpointError, EncoderMismatchError, StoreError
from pipeline.core.provenance import write_provenance
from pipeline.lifelong.algos import ALGORITHMS, Algorithm, make_algorithm
from pipeline.lifelong.checkpoint import load_checkpoint, load_policy, load_policy_state, save_checkpoint
from pipeline.lifelong.data import WindowDataset
from pipeline.sim.render_profile import render_profile_id, split_embedding_source_id
from pipeline.sim.suites import list_tasks

#: One INFO line per epoch and per evaluation (``flows.common.forward_logs`` sends them to the
#: Prefect run's log, where no progress bar shows).
logger = logging.getLogger(__name__)

#: ``evaluator(policy, tasks, meta) -> {task index: success rate}`` (pipeline.lifelong.rollout.make_evaluator).
Evaluator = Callable[..., dict[int, float]]

RESUME_NAME = "resume.pt"


@dataclass
class LifelongResult:
    run_dir: Path
    algorithm: str
    #: Arrival stage labels of the store, in training order.
    stages: list[int]
    #: Task evaluated for each stage position (measurement only).
    stage_tasks: list[int]
    #: (rows = training stages, cols = stage positions) success after each training stage on each
    #: stage's task; NaN where not evaluated (later stages, or no evaluator).  Multitask has one row.
    success_matrix: np.ndarray | None
    #: One entry per epoch: {"stage": position, "epoch": e, "loss": mean NLL}.
    loss_curve: list[dict[str, Any]]
    #: Every evaluation during training: {"stage", "epoch", "success": {task: rate}}.
    eval_log: list[dict[str, Any]]
    checkpoints: list[Path]
    memory_ids: list[str]
    resumed_from_stage: int | None = None

    @property
    def final_checkpoint(self) -> Path:
        return self.checkpoints[-1]


# ------------------------------------------------------------------------------------------------
# small pure helpers
# ------------------------------------------------------------------------------------------------


def stage_tasks(cfg: RunConfig, n_stages: int) -> list[int]:
    """The suite task evaluated for each stage position: ``cfg.tasks`` (or all tasks) in order.

    Measurement only (the evaluator needs to know which task to roll out)."""
    if cfg.tasks is not None:
        order = list(cfg.tasks)
    else:
        order = [t.index for t in list_tasks(cfg.suite)]
    if len(order) < n_stages:
        raise StoreError(
            f"the store has {n_stages} arrival stages but the config lists only {len(order)} tasks "
            f"of {cfg.suite} to evaluate them on (RunConfig.tasks = {cfg.tasks})"
        )
    return order[:n_stages]


#: (section, field) settings of how a run executes, not of what it computes: a run may resume on a
#: machine with another core count.  (Float reductions can differ with the thread count, so
#: bit-identical resumes assume the same count; the science fields must match exactly.)
EXECUTION_FIELDS: tuple[tuple[str, str], ...] = (
    ("train", "num_threads"),
    ("encoder", "num_threads"),
    ("encoder", "batch_size"),
    ("demos", "n_workers"),
    ("review", "n_workers"),
    ("store", "retrieval_ram_mb"),
    ("env", "render_threads"),  # the renderer's threads: the same pixels under any count
)

#: Sections a lifelong run records but does not read: they configure the reviews that start
#: from its checkpoints, so a run whose review defaults changed since it trained still resumes
#: (and its stage checkpoints can still be evaluated).
NOT_TRAINING_SECTIONS: tuple[str, ...] = ("review",)


def store_embedding_format(store) -> dict[str, Any]:
    """The checkpoint meta that records the memory's frame-embedding format (a coded format's
    rollouts code their live embeddings the same way: ``episode.embedding_input_coder``)."""
    tables = getattr(store, "tables", None)
    if tables is None:  # a store stand-in without the LanceDB layout (tests)
        return {}
    value_range = tables.value_range()
    return {"embedding_format": str(tables.dtype),
            "embedding_value_range": None if value_range is None else list(value_range)}


def comparable_config(cfg: RunConfig) -> dict[str, Any]:
    """The config a resumed run must share with the checkpoint (paths and execution settings
    may change)."""
    return _without_execution_fields(json.loads(json.dumps(cfg.to_dict(), sort_keys=True, default=str)))


def _without_execution_fields(data: dict[str, Any]) -> dict[str, Any]:
    """A copy of a config dict without paths and ``EXECUTION_FIELDS`` (also applied to the config
    a checkpoint recorded, which older versions wrote with them, and in the flat layout before the
    per-algorithm sections: ``upgrade_layout``)."""
    data = {k: dict(v) if isinstance(v, dict) else v for k, v in upgrade_layout(data).items()}
    data.pop("run_dir", None)
    data.get("store", {}).pop("uri", None)
    for section, name in EXECUTION_FIELDS:
        data.get(section, {}).pop(name, None)
    return fill_fields_added_later(data)


def _config_differences(ours: dict[str, Any], theirs: dict[str, Any]) -> list[str]:
    """``section.field`` names whose values differ (top-level names for non-sections)."""
    out = []
    for key in sorted(set(ours) | set(theirs)):
        a, b = ours.get(key), theirs.get(key)
        if isinstance(a, dict) and isinstance(b, dict):
            out += [f"{key}.{k}" for k in sorted(set(a) | set(b)) if a.get(k) != b.get(k)]
        elif a != b:
            out.append(key)
    return out


def rng_states(rng: np.random.Generator) -> dict[str, Any]:
    return {"numpy": rng.bit_generator.state, "torch": torch.get_rng_state(), "python": random.getstate()}


def restore_rng_states(rng: np.random.Generator, states: dict[str, Any]) -> None:
    rng.bit_generator.state = states["numpy"]
    torch.set_rng_state(states["torch"])
    python = states["python"]
    random.setstate((python[0], tuple(python[1]), python[2]))


#: The first step losses of every stage: does each stage's fresh AdamW throw the policy off the
#: way a review's adaptation does (docs/review.md)?  ``{"<stage>": [loss of step 1, 2, ...]}``.
STAGE_START_LOSSES = "stage_start_losses.json"
STAGE_START_STEPS = 100


def record_stage_start_losses(path: Path, stage: int, step_losses: list[float], n: int = STAGE_START_STEPS) -> None:
    """Add one stage's first ``n`` step losses to ``path`` (kept across resumes)."""
    data = json.loads(path.read_text()) if path.is_file() else {}
    data[str(stage)] = [float(x) for x in step_losses[:n]]
    _write_json(path, data)


def _write_json(path: Path, data: Any) -> None:
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    tmp.write_text(json.dumps(data, indent=2, sort_keys=True, default=str))
    os.replace(tmp, path)


def _matrix_to_list(rows: list[list[float | None]]) -> list[list[float | None]]:
    return [[None if v is None or (isinstance(v, float) and np.isnan(v)) else float(v) for v in row] for row in rows]


def success_matrix_array(rows: list[list[float | None]]) -> np.ndarray | None:
    """The success rows as stored in JSON (None = not evaluated) as a float matrix with NaN; None if empty."""
    if not rows:
        return None
    return np.array([[np.nan if v is None else v for v in row] for row in rows], dtype=float)


def evaluate_seen(
    evaluator: Evaluator,
    algorithm: Algorithm,
    positions: Sequence[int],
    tasks: Sequence[int],
    meta: dict[str, Any],
) -> dict[int, float]:
    """Success per seen stage position.  PackNet (``needs_task_id_at_eval``) evaluates each task
    with its own stage's network; every other algorithm runs one network on all seen tasks."""
    if algorithm.needs_task_id_at_eval:
        out: dict[int, float] = {}
        for pos in positions:
            out[pos] = float(evaluator(algorithm.policy_for_stage(pos), [tasks[pos]], meta)[tasks[pos]])
        return out
    result = evaluator(algorithm.policy, [tasks[p] for p in positions], meta)
    return {pos: float(result[tasks[pos]]) for pos in positions}


# ------------------------------------------------------------------------------------------------
# the run
# ------------------------------------------------------------------------------------------------


def _stage_groups(store, algorithm_cls: type[Algorithm]) -> tuple[list[int], list[list[int]]]:
    stages = list(store.stages())
    if not stages:
        raise StoreError(f"the store at {getattr(store, 'uri', '?')} has no demos: nothing to train on")
    groups = [stages] if algorithm_cls.joint_training else [[s] for s in stages]
    return stages, groups


def _dataset(store, demo_ids: list[str], cfg: RunConfig) -> WindowDataset:
    return WindowDataset.for_policy(store.load_frames(demo_ids), cfg.policy)


def check_render_profile(cfg: RunConfig, image_source_id: str | None, whose: str) -> None:
    """Refuse, before any work, a config whose render profile is not the one the frames of
    ``image_source_id`` (a store's or checkpoint's image id) were drawn with: its rollouts would
    be refused only after training or at review."""
    if image_source_id is None:
        return
    theirs, ours = split_embedding_source_id(image_source_id)[1], render_profile_id(cfg.env.render_profile)
    if theirs != ours:
        raise EncoderMismatchError(f"{whose} holds frames drawn with render profile {theirs!r}, the config renders "
                                   f"{ours!r}: set env.render_profile to match")


def run_lifelong(
    cfg: RunConfig,
    store,
    *,
    evaluator: Evaluator | None = None,
    progress: bool = True,
    resume: bool = True,
) -> LifelongResult:
    """Train ``cfg.train.algorithm`` over the store's arrival stages; see the module docstring.

    ``evaluator(policy, tasks, meta) -> {task: success}`` is called every ``eval_every`` epochs
    (and at a stage's last epoch) when given and ``eval_every > 0``.  ``resume``: continue from
    ``<run_dir>/checkpoints/resume.pt`` if it exists (CheckpointError if it was made by another
    config); otherwise start fresh.
    """
    check_render_profile(cfg, getattr(store, "image_encoder_id", None), f"store {getattr(store, 'uri', '?')!r}")
    torch.set_num_threads(cfg.train.num_threads)
    run_dir = Path(cfg.run_dir)
    ckpt_dir = run_dir / "checkpoints"
    ckpt_dir.mkdir(parents=True, exist_ok=True)
    algorithm_cls = ALGORITHMS.get(cfg.train.algorithm)
    stages, groups = _stage_groups(store, algorithm_cls)
    tasks = stage_tasks(cfg, len(stages))
    encoder_meta = {
        "image_encoder_id": getattr(store, "image_encoder_id", None),
        "language_encoder_id": getattr(store, "language_encoder_id", None),
        **store_embedding_format(store),
    }
    write_provenance(run_dir, cfg, {**encoder_meta, "algorithm": cfg.train.algorithm, "stages": stages})

    # Seeds first: the policy's initialisation draws from torch's generator.
    rng = np.random.default_rng(cfg.seed)
    torch.manual_seed(cfg.seed)
    random.seed(cfg.seed)

    resume_path = ckpt_dir / RESUME_NAME
    state: dict[str, Any] | None = load_checkpoint(resume_path) if resume and resume_path.exists() else None
    if state is not None:
        _check_resumable(state, cfg, stages, resume_path)
    start = int(state["lifelong"]["next_stage"]) if state else 0

    policy: BCTransformerPolicy | None = None
    algorithm: Algorithm | None = None
    memory_ids: list[str] = list(state["lifelong"]["memory_ids"]) if state else []
    loss_curve: list[dict[str, Any]] = list(state["lifelong"]["loss_curve"]) if state else []
    eval_log: list[dict[str, Any]] = list(state["lifelong"]["eval_log"]) if state else []
    success_rows: list[list[float | None]] = [list(r) for r in state["lifelong"]["success_rows"]] if state else []
    checkpoints: list[Path] = [ckpt_dir / name for name in state["lifelong"]["checkpoints"]] if state else []

    bar = tqdm(range(len(groups)), desc=f"{cfg.train.algorithm} stages", disable=not progress)
    for position in bar:
        if position < start:
            continue
        demo_ids = sorted({d for s in groups[position] for d in store.demo_ids(stage=s)})
        if not demo_ids:
            raise StoreError(f"arrival stage(s) {groups[position]} of the store have no demos")
        dataset = _dataset(store, demo_ids, cfg)
        if policy is None:
            policy = BCTransformerPolicy(
                cfg.policy, dataset.agentview_dim, dataset.eye_in_hand_dim, dataset.language_dim, dataset.proprio_dim
            )
            # The first stage's frames fix the input standardisation for the whole run (a
            # lifelong learner cannot see later stages); a resumed run reloads it with the weights.
            policy.fit_input_normalization({name: getattr(dataset, name) for name in NORMALIZED_INPUTS})
            algorithm = make_algorithm(cfg.train.algorithm, policy, cfg.train,
                                       cfg.algorithm_config(cfg.train.algorithm))
            if state is not None:
                load_policy_state(policy, state, source=f"checkpoint {resume_path}")
                algorithm.load_state_dict(state["algorithm_state"])
                restore_rng_states(rng, state["rng"])
        assert algorithm is not None
        memory = _dataset(store, memory_ids, cfg) if algorithm.uses_memory and memory_ids else None
        seen = list(range(len(stages))) if algorithm_cls.joint_training else list(range(position + 1))

        algorithm.begin_stage(position)
        best: dict[str, Any] = {"score": -1.0, "state": None, "success": None}

        def on_epoch_end(epoch: int, loss: float, _pos: int = position) -> None:
            loss_curve.append({"stage": _pos, "epoch": epoch, "loss": loss})
            logger.info("%s stage %d/%d epoch %d/%d: loss %.4f", cfg.train.algorithm, _pos + 1, len(groups), epoch,
                        cfg.train.n_epochs, loss)
            if evaluator is None or cfg.train.eval_every <= 0:
                return
            if epoch % cfg.train.eval_every != 0 and epoch != cfg.train.n_epochs:
                return
            success = evaluate_seen(evaluator, algorithm, seen, tasks, {**encoder_meta, "stage": _pos, "epoch": epoch})
            eval_log.append({"stage": _pos, "epoch": epoch, "success": {tasks[p]: v for p, v in success.items()}})
            logger.info("%s stage %d epoch %d: success %s", cfg.train.algorithm, _pos + 1, epoch,
                        {tasks[p]: round(v, 3) for p, v in success.items()})
            score = float(np.mean(list(success.values())))
            if score > best["score"]:  # keep the first of equally good versions
                best.update(score=score, state=copy.deepcopy(policy.state_dict()), success=success, epoch=epoch)

        train_result = algorithm.train_stage(
            dataset, memory, cfg.train.n_epochs, rng, on_epoch_end=on_epoch_end, progress=progress
        )
        if best["state"] is not None:
            policy.load_state_dict(best["state"])
        changed = algorithm.end_stage(dataset, rng, progress=progress)
        if evaluator is not None and cfg.train.eval_every > 0:
            success = best["success"]
            if changed or success is None:
                success = evaluate_seen(evaluator, algorithm, seen, tasks, {**encoder_meta, "stage": position})
            success_rows.append([success.get(p) if p in success else None for p in range(len(stages))])

        for s in groups[position]:
            stage_ids = store.demo_ids(stage=s)
            chosen = store.choose_memory(stage_ids, cfg.store.n_memory_per_stage, seed=int(rng.integers(2**31)))
            memory_ids += [d for d in chosen if d not in memory_ids]

        lifelong_state = {
            "next_stage": position + 1,
            "stages": stages,
            "memory_ids": memory_ids,
            "loss_curve": loss_curve,
            "eval_log": eval_log,
            "success_rows": _matrix_to_list(success_rows),
            "checkpoints": [p.name for p in checkpoints] + [f"stage_{position:02d}.pt"],
        }
        common = {
            "config": comparable_config(cfg),
            "algorithm": cfg.train.algorithm,
            "algorithm_state": algorithm.state_dict(),
            "stage_position": position,
            "stage_labels": groups[position],
            **encoder_meta,
        }
        checkpoints.append(save_checkpoint(ckpt_dir / f"stage_{position:02d}.pt", policy, **common))
        save_checkpoint(
            resume_path, policy, **common, lifelong=lifelong_state,
            optimizer_state=train_result.optimizer_state, rng=rng_states(rng),
        )
        _write_json(run_dir / "loss_curve.json", loss_curve)
        record_stage_start_losses(run_dir / STAGE_START_LOSSES, position, train_result.step_losses)
        _write_json(
            run_dir / "success_matrix.json",
            {"stage_tasks": tasks, "rows": _matrix_to_list(success_rows), "eval_log": eval_log},
        )

    return LifelongResult(
        run_dir=run_dir,
        algorithm=cfg.train.algorithm,
        stages=stages,
        stage_tasks=tasks,
        success_matrix=success_matrix_array(success_rows),
        loss_curve=loss_curve,
        eval_log=eval_log,
        checkpoints=checkpoints,
        memory_ids=memory_ids,
        resumed_from_stage=start if state else None,
    )


def evaluate_stage_checkpoints(run_dir: str | Path, evaluator: Evaluator) -> list[list[float | None]]:
    """The success matrix of a trained run, measured afterwards on its saved stage checkpoints.

    Row ``i`` is ``checkpoints/stage_{i:02d}.pt`` evaluated on every stage task seen by then (all of
    them for joint training), through ``evaluate_seen`` (PackNet runs each task with its stage's
    network), so training never waits on rollouts.  The rows replace those in
    ``<run_dir>/success_matrix.json`` (training's ``eval_log`` is kept) and are returned.  With an
    episode-caching evaluator a rerun only plays the missing episodes.
    """
    run_dir = Path(run_dir)
    matrix_path = run_dir / "success_matrix.json"
    if not matrix_path.is_file():
        raise CheckpointError(f"{matrix_path} does not exist: train the run before evaluating its stages")
    recorded = json.loads(matrix_path.read_text())
    tasks = [int(t) for t in recorded["stage_tasks"]]
    paths = sorted((run_dir / "checkpoints").glob("stage_*.pt"))
    if not paths:
        raise CheckpointError(f"{run_dir / 'checkpoints'} has no stage_XX.pt checkpoints")
    rows: list[list[float | None]] = []
    for position, path in enumerate(paths):
        policy, meta = load_policy(path)
        algorithm = make_algorithm(meta["algorithm"], policy, TrainConfig())
        algorithm.load_state_dict(meta.pop("algorithm_state"))
        seen = list(range(len(tasks))) if algorithm.joint_training else list(range(position + 1))
        success = evaluate_seen(evaluator, algorithm, seen, tasks, {**meta, "stage": position})
        logger.info("%s %s: success %s", run_dir, path.name, {tasks[p]: round(v, 3) for p, v in success.items()})
        rows.append([success.get(p) for p in range(len(tasks))])
    _write_json(matrix_path, {**recorded, "rows": _matrix_to_list(rows), "rows_from": "stage checkpoints"})
    return rows


def _check_resumable(state: dict[str, Any], cfg: RunConfig, stages: list[int], path: Path) -> None:
    if "lifelong" not in state:
        raise CheckpointError(f"checkpoint {path} is not a resume checkpoint")
    ours = {k: v for k, v in comparable_config(cfg).items() if k not in NOT_TRAINING_SECTIONS}
    theirs = {k: v for k, v in _without_execution_fields(state.get("config", {})).items()
              if k not in NOT_TRAINING_SECTIONS}
    if ours != theirs:
        keys = _config_differences(ours, theirs)
        raise CheckpointError(
            f"{path} was written by a run with a different config (differs in: {', '.join(keys)}); "
            "use another run_dir or the same config"
        )
    if list(state["lifelong"]["stages"]) != list(stages):
        raise CheckpointError(
            f"{path} was trained on arrival stages {state['lifelong']['stages']}, the store now has {stages}"
        )
