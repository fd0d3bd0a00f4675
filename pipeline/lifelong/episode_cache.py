"""Finished episodes on disk: a rollout whose outcome is already known is never run twice.

``EpisodeCache`` keeps one ``.npz`` per episode under a directory, keyed by everything that decides
the episode (the policy's weights, the task, the init state, the description's embedding and the
config fields the rollout loop reads; under sampling inference also the seed and episode index).
``RolloutPool(cache=...)`` reads it before running and writes each episode as it finishes
(atomically), so a killed review resumes from the episodes that finished and a review of a
checkpoint reuses the lifelong evaluation's episodes of the same weights.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.core.config import without_fields_at_their_earlier_value
from pipeline.core.errors import CheckpointError
from pipeline.lifelong.checkpoint import param_digest
from pipeline.lifelong.episode import (EpisodeJob, EpisodeResult, PolicySource, embedding_input_coder,
                                       load_policy_source)

#: Config sections and fields that decide an episode's outcome besides the policy and the init
#: state (the rollout loop reads nothing else of the config).
_EPISODE_CFG_FIELDS: tuple[tuple[str, ...], ...] = (
    ("env",),
    ("encoder", "image_encoder"),
    ("encoder", "image_checkpoint"),
    ("policy", "history"),
    ("policy", "inference"),
)

#: Fields of those sections that cannot change an episode, left out of its key: the CPU
#: renderer's thread count draws the same pixels under any value (tests/sim/test_render_threads.py).
_OUTCOME_NEUTRAL_FIELDS: frozenset[tuple[str, str]] = frozenset({("env", "render_threads")})


class EpisodeCache:
    """Finished episodes on disk, one ``.npz`` per episode, keyed by everything that decides it.

    The key covers the policy's weights (``param_digest``: a lifelong evaluation of an in-memory
    policy and a review of the checkpoint it was saved to share episodes), the suite, task, init
    state, the description's embedding and the config fields the rollout loop reads
    (``_EPISODE_CFG_FIELDS``).  Under ``inference="mode"`` an episode is deterministic, so the
    episode index and seed are left out: a base-policy test on an init state that a review rollout
    already ran is that rollout (the review's base tests on init states 30-34 reuse its review
    rollouts).  Under ``"sample"`` the key adds the seed and episode index that fix its RNG.

    A killed review resumes from the episodes that finished: ``RolloutPool(cache=...)`` writes each
    as it completes (atomically) and runs only the missing ones.
    """

    def __init__(self, directory: str | os.PathLike) -> None:
        self.directory = Path(directory)
        self._digests: dict[str, str] = {}

    def _policy_digest(self, source: PolicySource) -> str:
        if source.key not in self._digests:
            policy, meta = load_policy_source(source)
            digest = param_digest(policy)
            if embedding_input_coder(meta) is not None:  # coded inputs are other episodes (float keys unchanged)
                digest += f"/{meta['embedding_format']}/{meta['embedding_value_range']}"
            self._digests[source.key] = digest
        return self._digests[source.key]

    def key(self, job: EpisodeJob) -> str:
        cfg = job.cfg
        parts: list[Any] = [self._policy_digest(job.policy), job.suite, job.task, job.init_state_index,
                            job.image_encoder_id]
        for path in _EPISODE_CFG_FIELDS:
            node: Any = cfg
            for name in path:
                node = node[name]
            if len(path) == 1:  # a whole section: episodes cached before a field was added keep their keys
                node = {name: value for name, value in without_fields_at_their_earlier_value(path[0], node).items()
                        if (path[0], name) not in _OUTCOME_NEUTRAL_FIELDS}
            parts.append([".".join(path), node])
        if cfg["policy"]["inference"] != "mode":
            parts += [cfg["seed"], job.episode_index]
        h = hashlib.sha256(json.dumps(parts, sort_keys=True, default=str).encode())
        h.update(np.ascontiguousarray(job.language_emb, dtype=np.float32).tobytes())
        return h.hexdigest()[:32]

    def path(self, job: EpisodeJob) -> Path:
        return self.directory / f"{self.key(job)}.npz"

    def get(self, job: EpisodeJob) -> EpisodeResult | None:
        path = self.path(job)
        if not path.is_file():
            return None
        try:
            with np.load(path, allow_pickle=False) as data:
                meta = json.loads(str(data["meta"]))
                arrays = {name: data[name] for name in ("agentview_emb", "eye_in_hand_emb", "sim_states") if name in data}
        except (OSError, ValueError, KeyError) as exc:  # a foreign or damaged file: refuse, naming it
            raise CheckpointError(f"episode cache file {str(path)!r} is unreadable ({exc}); delete it") from exc
        return EpisodeResult(
            suite=meta["suite"], task_name=meta["task_name"], init_state_index=meta["init_state_index"],
            success=meta["success"], length=meta["length"], episode_index=job.episode_index, wall_s=meta["wall_s"],
            **arrays,
        )  # fmt: skip

    def put(self, job: EpisodeJob, result: EpisodeResult) -> None:
        self.directory.mkdir(parents=True, exist_ok=True)
        meta = {k: getattr(result, k) for k in ("suite", "task_name", "init_state_index", "success", "length", "wall_s")}
        arrays = {"agentview_emb": result.agentview_emb}
        if result.eye_in_hand_emb is not None:
            arrays["eye_in_hand_emb"] = result.eye_in_hand_emb
        if result.sim_states is not None:
            arrays["sim_states"] = result.sim_states
        path = self.path(job)
        tmp = path.with_name(f".{path.stem}.tmp.npz")
        np.savez_compressed(tmp, meta=np.array(json.dumps(meta)), **arrays)
        os.replace(tmp, path)
