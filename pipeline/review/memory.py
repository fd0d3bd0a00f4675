"""The reviewed run's memory M and what the review reads from it: retrieval, held-out demos.

The run owns M (its ``resume.pt`` records ``memory_ids``); these functions read the run's state and
ask the store for demos by id.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from pipeline.core.config import ReviewConfig
from pipeline.core.errors import StoreError
from pipeline.lifelong.checkpoint import load_checkpoint
from store.search import brute_force_top_k, scale_aware_weights


def run_optimizer_state(checkpoint: str | os.PathLike) -> dict[str, Any] | None:
    """The optimiser state the lifelong run that wrote ``checkpoint`` ended with (its ``resume.pt``)."""
    resume = Path(checkpoint).parent / "resume.pt"
    return load_checkpoint(resume).get("optimizer_state") if resume.is_file() else None


def run_memory_ids(checkpoint: str | os.PathLike) -> list[str] | None:
    """The memory M of the lifelong run that wrote ``checkpoint`` (its ``resume.pt``), if recorded."""
    resume = Path(checkpoint).parent / "resume.pt"
    if not resume.is_file():
        return None
    state = load_checkpoint(resume).get("lifelong") or {}
    ids = state.get("memory_ids")
    return sorted(str(d) for d in ids) if ids is not None else None


def check_memory_not_empty(store, memory_ids: Sequence[str] | None, what: str) -> None:
    """Refuse a review whose memory M (the run's ``memory_ids``, else the store's flags) is empty,
    before any rollout is spent on it."""
    size = len(set(memory_ids)) if memory_ids is not None else store.memory_size()
    if size == 0:
        raise StoreError(f"{what}: the memory M to retrieve from is empty (store {getattr(store, 'uri', '?')!r}); "
                         "train a lifelong run on the store first")


def memory_keys(store, memory_ids: Sequence[str] | None) -> tuple[list[str], np.ndarray, np.ndarray]:
    """(demo ids, scene keys, language embeddings) of the memory M (the run's, else the store's flags)."""
    frame = store.demos_frame(columns=["demo_id", "scene_key", "language_emb", "in_memory"])
    if memory_ids is None:
        frame = frame[frame["in_memory"]]
    else:
        wanted = set(memory_ids)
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
    """The k demos of the reviewed run's M with the smallest D_R, and which path found them.

    Several lifelong runs (seeds, algorithms) can share one store, and each flags its own M in the
    ``in_memory`` column.  When the run's M (``memory_ids``, from its ``resume.pt``) equals the
    store's flags, the store's LanceDB search answers (``"store"``); otherwise the exact numpy D_R
    over the run's M does (``"run-memory"``: ``store.search.brute_force_top_k``, the
    reference the store's search is tested to equal).  The store is never modified.
    """
    if memory_ids is None or sorted(set(memory_ids)) == store.demo_ids(in_memory=True):
        return store.retrieve(scene_emb, lang_emb, k=k, alpha_v=alpha_v, alpha_l=alpha_l), "store"
    ids, scene_keys, lang_embs = memory_keys(store, memory_ids)
    found = brute_force_top_k(ids, scene_keys, lang_embs, scene_emb, lang_emb, k, alpha_v, alpha_l)
    return found, "run-memory"


def heldout_demo_ids(store, memory_ids: Sequence[str] | None, task_label: str) -> list[str]:
    """METRICS ONLY (reads the ground-truth task labels): the demos of ``task_label`` in the store
    that are not in the memory M (the run's ``memory_ids``, else the store's flags), sorted.  The
    lifelong run trained on them in their own stage, but retrieval can never return them, so they
    show whether a local adaptation generalises beyond the demos it was tuned on."""
    frame = store.demos_frame(columns=["demo_id", "in_memory"])
    ids = list(frame["demo_id"])
    in_memory = set(memory_ids) if memory_ids is not None else set(frame["demo_id"][frame["in_memory"]])
    labels = store.gt_tasks_for_metrics(ids)
    return sorted(d for d, label in zip(ids, labels) if label == task_label and d not in in_memory)
