"""The reviewed run's memory M and what the review reads from it: retrieval, held-out demos.

The run owns M: its ``resume.pt`` records ``memory_ids`` (``run_memory_ids``); the store records
no M (several runs share one store with different Ms).  Every read of M here takes those ids and
refuses without them (``require_memory_ids``): a review of a policy that comes without its
lifelong run (a policy module, a checkpoint without ``resume.pt`` beside it) must be given them.
The store is never modified.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from pipeline.core.config import ReviewConfig
from pipeline.core.errors import StoreError
from pipeline.lifelong.checkpoint import load_checkpoint
from store.search import scale_aware_weights


def run_optimizer_state(checkpoint: str | os.PathLike) -> dict[str, Any] | None:
    """The optimiser state the lifelong run that wrote ``checkpoint`` ended with (its ``resume.pt``)."""
    resume = Path(checkpoint).parent / "resume.pt"
    return load_checkpoint(resume).get("optimizer_state") if resume.is_file() else None


def run_memory_ids(checkpoint: str | os.PathLike) -> list[str] | None:
    """The memory M of the lifelong run that wrote ``checkpoint`` (its ``resume.pt``), if recorded."""
    return _recorded_memory_ids(Path(checkpoint).parent / "resume.pt")


def memory_ids_of_run(run_dir: str | os.PathLike) -> list[str] | None:
    """The memory M the lifelong run in ``run_dir`` recorded (``<run_dir>/checkpoints/resume.pt``):
    for a checkpoint that was copied away from its run (a deployed policy), given its run."""
    return _recorded_memory_ids(Path(run_dir) / "checkpoints" / "resume.pt")


def _recorded_memory_ids(resume: Path) -> list[str] | None:
    if not resume.is_file():
        return None
    state = load_checkpoint(resume).get("lifelong") or {}
    ids = state.get("memory_ids")
    return sorted(str(d) for d in ids) if ids is not None else None


def require_memory_ids(memory_ids: Sequence[str] | None, what: str) -> list[str]:
    """The run's M as sorted unique ids; a one-line ``StoreError`` saying what to pass when there is none."""
    if memory_ids is None:
        raise StoreError(f"{what}: no memory M to review with: the reviewed policy comes without its lifelong run "
                         "(no resume.pt beside the checkpoint); pass memory_ids= the run's M (its resume.pt's "
                         "lifelong.memory_ids, e.g. run_memory_ids(<a checkpoint of that run>))")
    return sorted({str(d) for d in memory_ids})


def check_memory_not_empty(store, memory_ids: Sequence[str] | None, what: str) -> None:
    """Refuse a review without the run's memory M, with an empty one or with one the store does not
    hold, before any rollout is spent on it."""
    ids = require_memory_ids(memory_ids, what)
    if not ids:
        raise StoreError(f"{what}: the memory M to retrieve from is empty (store {getattr(store, 'uri', '?')!r}); "
                         "train a lifelong run on the store first")
    stored = set(store.demo_ids())
    missing = [d for d in ids if d not in stored]
    if missing:
        raise StoreError(f"{what}: the reviewed run's memory M names demos not in the store "
                         f"{getattr(store, 'uri', '?')!r}{' (the store is empty)' if not stored else ''}: {missing[:5]}")


def memory_keys(store, memory_ids: Sequence[str] | None) -> tuple[list[str], np.ndarray, np.ndarray]:
    """(demo ids, scene keys, language embeddings) of the run's memory M, sorted by demo id."""
    wanted = set(require_memory_ids(memory_ids, "the memory's retrieval keys"))
    frame = store.demos_frame(columns=["demo_id", "scene_key", "language_emb"])
    frame = frame[frame["demo_id"].isin(wanted)]
    missing = sorted(wanted - set(frame["demo_id"]))
    if missing:
        raise StoreError(f"the reviewed run's memory M names demos not in the store: {missing[:5]}")
    scene_keys = np.stack(frame["scene_key"].to_numpy()).astype(np.float32)
    lang_embs = np.stack(frame["language_emb"].to_numpy()).astype(np.float32)
    return list(frame["demo_id"]), scene_keys, lang_embs


def retrieval_alphas(store, memory_ids: Sequence[str] | None, suite: str, review_cfg: ReviewConfig) -> tuple[float, float]:
    """The weights D_R uses: the suite's (alpha_v, alpha_l), divided by each term's median pairwise
    distance over M under ``retrieval_distance="scaled"`` (a memory of one demo keeps the suite's)."""
    alpha_v, alpha_l = review_cfg.alphas(suite)
    if review_cfg.retrieval_distance == "paper":
        return alpha_v, alpha_l
    _, scene_keys, lang_embs = memory_keys(store, memory_ids)
    if len(scene_keys) < 2:
        return alpha_v, alpha_l
    return scale_aware_weights(scene_keys, lang_embs, alpha_v, alpha_l)


def retrieve_from_memory(store, memory_ids: Sequence[str] | None, scene_emb: np.ndarray, lang_emb: np.ndarray,
                         k: int, alpha_v: float, alpha_l: float) -> tuple[list[Any], str]:  # fmt: skip
    """The k demos of the reviewed run's M with the smallest D_R, and the path that found them.

    The store's LanceDB search answers, prefiltered to the run's M (``MemoryStore.retrieve(...,
    among=memory_ids)``); the path is recorded as ``"store"``.
    """
    ids = require_memory_ids(memory_ids, "retrieval")
    return store.retrieve(scene_emb, lang_emb, k=k, alpha_v=alpha_v, alpha_l=alpha_l, among=ids), "store"


def heldout_demo_ids(store, memory_ids: Sequence[str] | None, task_label: str) -> list[str]:
    """METRICS ONLY (reads the ground-truth task labels): the demos of ``task_label`` in the store
    that are not in the run's memory M, sorted.  The lifelong run trained on them in their own
    stage, but retrieval can never return them, so they show whether a local adaptation
    generalises beyond the demos it was tuned on."""
    memory = set(require_memory_ids(memory_ids, "the held-out demos"))
    ids = list(store.demos_frame(columns=["demo_id"])["demo_id"])
    labels = store.gt_tasks_for_metrics(ids)
    return sorted(d for d, label in zip(ids, labels) if label == task_label and d not in memory)
