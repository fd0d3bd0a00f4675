"""One closed-loop episode of a policy in the real LIBERO simulator, in the calling process.

An episode (``run_episode_in_process``): ``LiberoEnv.reset(init_state)``; then, every step, render
both cameras, encode them with the *same frozen image encoder that made the memory table* (its
``encoder_id`` is checked against the checkpoint's and, when given, the store's; a mismatch is
refused), feed the embeddings and the proprio state to the policy through ``PolicyRunner`` (rolling
window of the last ``history`` steps), step, and stop at the env's own success predicate or the
suite's step cap (``EnvConfig.step_caps``).  Every episode returns its per-step agentview (and
eye-in-hand) embeddings: the review's selective weighting compares them with the retrieved demos.

This module owns the request and result types (``EpisodeJob``, ``EpisodeResult``), where a policy
comes from (``PolicySource``: a checkpoint or a pickled module) and the per-process ``WorkerState``
that keeps one image encoder, one policy and one env alive across episodes (an env is rebuilt only
when the task changes, a policy only when its file changes).  Sampling inference draws from
``episode_rng``, fixed by (seed, task, init state, episode), never by the process that runs it.
"""

from __future__ import annotations

import hashlib
import io
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch

from models.encoders import get_image_encoder
from models.policy import PolicyRunner
from pipeline.core.config import RunConfig
from pipeline.core.errors import CheckpointError, EncoderMismatchError, ValidationError
from pipeline.lifelong.checkpoint import load_policy
from pipeline.sim.envs import LiberoEnv
from pipeline.sim.render_profile import embedding_source_id, render_profile_id, split_embedding_source_id
from store.codec import get_vector_format


@dataclass
class EpisodeResult:
    suite: str
    task_name: str
    init_state_index: int
    success: bool
    length: int  #: control steps taken (<= the suite's step cap)
    agentview_emb: np.ndarray  #: (length, Dv) float32: embedding of every observation acted on
    episode_index: int = 0  #: position in the request (seeds sampling inference)
    wall_s: float = 0.0
    #: (length, De) float32: the eye-in-hand embedding of every observation acted on.
    eye_in_hand_emb: np.ndarray | None = None
    #: (length, S) float64: the flattened MuJoCo state each observation was rendered from
    #: (privileged; diagnostics such as ``pipeline.review.divergence`` only, never the policy).
    sim_states: np.ndarray | None = None

    def camera_embeddings(self) -> dict[str, np.ndarray]:
        """The per-step embeddings by camera name (``agentview``, ``eye_in_hand`` when recorded)."""
        out = {"agentview": self.agentview_emb}
        if self.eye_in_hand_emb is not None:
            out["eye_in_hand"] = self.eye_in_hand_emb
        return out


@dataclass(frozen=True)
class PolicySource:
    """Where a worker gets the policy from: a project checkpoint or a pickled module file.

    ``key`` changes whenever the weights do (path + size + mtime), so workers reload exactly then.
    """

    kind: str  #: "checkpoint" (pipeline.lifelong.checkpoint.load_policy) or "module" (torch.save of an nn.Module)
    path: str
    key: str

    @classmethod
    def from_path(cls, path: str | os.PathLike, kind: str = "checkpoint") -> "PolicySource":
        p = Path(path)
        if not p.exists():
            raise CheckpointError(f"policy checkpoint {str(p)!r} does not exist")
        st = p.stat()
        return cls(kind=kind, path=str(p.resolve()), key=f"{p.resolve()}:{st.st_size}:{st.st_mtime_ns}")


@dataclass(frozen=True)
class EpisodeJob:
    policy: PolicySource
    suite: str
    task: int
    init_state_index: int
    episode_index: int
    language_emb: np.ndarray  #: (384,) the description's embedding, computed once by the caller
    cfg: dict  #: RunConfig.to_dict() (plain data crosses process boundaries cheaply)
    image_encoder_id: str | None  #: expected encoder id (the store's), None = the checkpoint's only


# ------------------------------------------------------------------------------------------------
# Policy and encoder loading (shared by workers and the in-process path)
# ------------------------------------------------------------------------------------------------


def checkpoint_image_encoder_id(meta: dict[str, Any]) -> str | None:
    """The image encoder id a checkpoint's metadata records (None if it records none)."""
    for key in ("image_encoder_id", "encoder_id"):
        if meta.get(key):
            return str(meta[key])
    enc = meta.get("encoders") or meta.get("encoder") or {}
    if isinstance(enc, dict):
        for key in ("image_encoder_id", "image", "image_encoder"):
            if enc.get(key):
                return str(enc[key])
    return None


def load_policy_source(source: PolicySource):
    """(policy in eval mode, meta dict) from a policy source."""
    if source.kind == "checkpoint":
        policy, meta = load_policy(source.path)
    elif source.kind == "module":
        payload = torch.load(source.path, map_location="cpu", weights_only=False)
        policy, meta = payload["policy"], dict(payload.get("meta") or {})
    else:
        raise CheckpointError(f"unknown policy source kind {source.kind!r} for {source.path!r}")
    policy.eval()
    return policy, dict(meta or {})


#: What a rollout worker needs of a checkpoint's meta: the encoder ids (checked against the
#: rollout encoder), the algorithm name, and the memory's embedding format the policy was trained
#: on (``embedding_input_coder``); not e.g. EWC's Fisher or PackNet's masks.
WORKER_META_KEYS: tuple[str, ...] = ("image_encoder_id", "language_encoder_id", "algorithm",
                                     "embedding_format", "embedding_value_range")


def embedding_input_coder(meta: dict[str, Any]) -> Callable[[np.ndarray], np.ndarray] | None:
    """What a policy trained on a coded memory does to its live image embeddings: the same code
    and decode (``store.codec``), so it sees at rollout the values it was trained on.  None for a
    float memory (or a checkpoint from before formats were recorded)."""
    name = meta.get("embedding_format")
    fmt = None if name is None else get_vector_format(name)
    if fmt is None or not fmt.quantised:
        return None
    value_range = tuple(meta["embedding_value_range"])
    return lambda emb: fmt.decode(fmt.encode(emb, value_range), emb.shape[-1], value_range)


def worker_meta(meta: dict[str, Any]) -> dict[str, Any]:
    """The part of ``meta`` worth shipping with an in-memory policy to rollout workers."""
    return {k: meta[k] for k in WORKER_META_KEYS if k in meta}


def save_policy_module(policy, meta: dict[str, Any], directory: str | os.PathLike) -> PolicySource:
    """Write an in-memory policy (with its meta) for workers to load; returns its source."""
    buf = io.BytesIO()
    torch.save({"policy": policy, "meta": dict(meta)}, buf)
    data = buf.getvalue()
    digest = hashlib.sha256(data).hexdigest()[:16]
    path = Path(directory) / f"policy-{digest}.pt"
    if not path.exists():
        tmp = path.with_suffix(".tmp")
        tmp.write_bytes(data)
        os.replace(tmp, path)
    return PolicySource(kind="module", path=str(path), key=f"module:{digest}")


def rollout_image_source_id(encoder_id: str, cfg: RunConfig) -> str:
    """What a rollout's image embeddings are: the encoder's id with the render profile of ``cfg``."""
    return embedding_source_id(encoder_id, render_profile_id(cfg.env.render_profile))


def check_encoder_ids(encoder_id: str, checkpoint_id: str | None, store_id: str | None, what: str) -> None:
    """Refuse to roll out a policy whose embeddings came from another image encoder or render
    profile (``encoder_id`` as ``rollout_image_source_id`` gives it)."""
    for other, whose in ((checkpoint_id, "checkpoint"), (store_id, "memory store")):
        if other is not None and other != encoder_id:
            hint = ""
            (enc, profile), (other_enc, other_profile) = split_embedding_source_id(encoder_id), split_embedding_source_id(other)
            if enc == other_enc:
                hint = (f" (its frames were drawn with render profile {other_profile!r}, the rollout's with "
                        f"{profile!r}: set env.render_profile to match)")
            raise EncoderMismatchError(
                f"{what}: the rollout image embeddings are {encoder_id!r} but the {whose} was made with {other!r}{hint}"
            )


# ------------------------------------------------------------------------------------------------
# The per-process cache: encoder, policy, env stay alive across episodes
# ------------------------------------------------------------------------------------------------


class WorkerState:
    """What one process keeps across episodes: image encoders, the last policy, the last env."""

    def __init__(self, num_threads: int) -> None:
        self.num_threads = num_threads
        self.encoders: dict[tuple, Any] = {}
        self.policy_key: str | None = None
        self.policy = None
        self.meta: dict[str, Any] = {}
        self.env_key: tuple | None = None
        self.env = None

    def encoder(self, cfg: RunConfig):
        key = (cfg.encoder.image_encoder, cfg.encoder.image_checkpoint)
        if key not in self.encoders:
            self.encoders[key] = get_image_encoder(
                cfg.encoder.image_encoder,
                checkpoint=cfg.encoder.image_checkpoint,
                num_threads=self.num_threads,
                batch_size=cfg.encoder.batch_size,
            )
        return self.encoders[key]

    def get_policy(self, source: PolicySource):
        if source.key != self.policy_key:
            self.policy, self.meta = load_policy_source(source)
            self.policy_key = source.key
        return self.policy, self.meta

    def get_env(self, suite: str, task: int, cfg: RunConfig):
        key = (suite, task, *LiberoEnv.settings(cfg.env).values())
        if key != self.env_key:
            if self.env is not None:
                self.env.close()
            self.env, self.env_key = None, None  # a refused env must not leave the closed one cached
            self.env = LiberoEnv.from_env_config(suite, task, cfg.env)
            self.env_key = key
        return self.env

    def close(self) -> None:
        if self.env is not None:
            self.env.close()
            self.env, self.env_key = None, None


_STATE: WorkerState | None = None


def worker_state(num_threads: int = 1) -> WorkerState:
    """This process's ``WorkerState`` (made on first use with ``num_threads``)."""
    global _STATE
    if _STATE is None:
        _STATE = WorkerState(num_threads)
    return _STATE


def episode_rng(seed: int, suite: str, task: int, init_state_index: int, episode_index: int) -> np.random.Generator:
    """The sampling RNG of one episode: fixed by (seed, task, init state, episode), not by worker."""
    salt = int.from_bytes(hashlib.sha256(f"{suite}/{task}".encode()).digest()[:4], "little")
    return np.random.default_rng([seed, salt, init_state_index, episode_index])


def encode_observation(encoder, obs, coder: Callable[[np.ndarray], np.ndarray] | None = None,
                       ) -> tuple[np.ndarray, np.ndarray]:
    """Both cameras of one observation through the image encoder, in one batch, then through
    ``coder`` (``embedding_input_coder``: a policy trained on a coded memory) when given."""
    if obs.agentview_rgb is None or obs.eye_in_hand_rgb is None:
        raise ValidationError("rollouts need camera observations; the env was built without cameras")
    emb = encoder.encode(np.stack([obs.agentview_rgb, obs.eye_in_hand_rgb]))
    if coder is not None:
        emb = coder(emb)
    return emb[0], emb[1]


def run_episode_in_process(
    job: EpisodeJob,
    state: WorkerState | None = None,
    on_step: Callable[[int, Any, Any, np.ndarray], None] | None = None,
) -> EpisodeResult:
    """One closed-loop episode with this process's cached encoder, policy and env.

    ``on_step(step, env, obs, action)``, when given, is called after every env step with the
    observation it produced (diagnostics such as ``benchmarks/trace_episode.py``)."""
    state = state or worker_state()
    cfg = RunConfig.from_dict(job.cfg)
    start = time.perf_counter()
    encoder = state.encoder(cfg)
    policy, meta = state.get_policy(job.policy)
    check_encoder_ids(rollout_image_source_id(encoder.encoder_id, cfg), checkpoint_image_encoder_id(meta),
                      job.image_encoder_id, f"{job.suite} task {job.task}")
    coder = embedding_input_coder(meta)
    env = state.get_env(job.suite, job.task, cfg)
    runner = PolicyRunner(
        policy,
        language_emb=np.asarray(job.language_emb, dtype=np.float32),
        history=cfg.policy.history,
        inference=cfg.policy.inference,
        rng=episode_rng(cfg.seed, job.suite, job.task, job.init_state_index, job.episode_index),
    )
    runner.reset()
    cap = cfg.env.step_cap(job.suite)
    obs = env.reset(job.init_state_index)
    embeddings: list[np.ndarray] = []
    wrist_embeddings: list[np.ndarray] = []
    sim_states: list[np.ndarray] = []
    success = False
    steps = 0
    while steps < cap:
        agentview, eye_in_hand = encode_observation(encoder, obs, coder)
        embeddings.append(agentview)
        wrist_embeddings.append(eye_in_hand)
        sim_states.append(env.get_sim_state())
        action = runner.act(
            agentview_emb=agentview,
            eye_in_hand_emb=eye_in_hand,
            joint_states=obs.joint_states,
            gripper_states=obs.gripper_states,
            ee_pos=obs.ee_pos,
            ee_ori=obs.ee_ori,
        )
        obs = env.step(action)
        if on_step is not None:
            on_step(steps, env, obs, action)
        steps += 1
        if env.success():
            success = True
            break
    return EpisodeResult(
        suite=job.suite,
        task_name=env.task.name,
        init_state_index=job.init_state_index,
        success=success,
        length=steps,
        agentview_emb=np.stack(embeddings).astype(np.float32),
        episode_index=job.episode_index,
        wall_s=time.perf_counter() - start,
        eye_in_hand_emb=np.stack(wrist_embeddings).astype(np.float32),
        sim_states=np.stack(sim_states),
    )
