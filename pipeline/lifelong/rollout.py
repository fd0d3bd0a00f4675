"""Closed-loop rollouts of a policy in the real LIBERO simulator.

One episode: ``LiberoEnv.reset(init_state)``; then, every step, render both cameras, encode them with
the *same frozen image encoder that made the memory table* (its ``encoder_id`` is checked against
the checkpoint's and, when given, the store's; a mismatch is refused), feed the embeddings and the
proprio state to the policy through ``PolicyRunner`` (rolling window of the last ``history``
steps), step, and stop at the env's own success predicate or the suite's step cap
(``EnvConfig.step_caps``).  Every episode returns its per-step agentview embeddings: the review's
selective weighting compares them with the retrieved demos.

Episodes run in worker processes (``spawn``; default one per core).  Each worker keeps its image
encoder, its policy and its env alive across episodes (an env is rebuilt only when the task
changes, a policy only when its file changes).  ``n_workers=1`` runs in-process, which tests use.

Deployment scenarios use only ``EnvConfig.deploy_init_states`` (asserted here); training demos never
use them.  Evaluation during lifelong training (``make_evaluator``) measures success on the seen
tasks; being a metric it may know task labels.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import multiprocessing as mp
import os
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator, Sequence

import numpy as np

from pipeline.core.config import RunConfig
from pipeline.core.errors import CheckpointError, EncoderMismatchError, ValidationError
from pipeline.core.workers import exit_with_parent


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
    import torch

    if source.kind == "checkpoint":
        from pipeline.lifelong.checkpoint import load_policy

        policy, meta = load_policy(source.path)
    elif source.kind == "module":
        payload = torch.load(source.path, map_location="cpu", weights_only=False)
        policy, meta = payload["policy"], dict(payload.get("meta") or {})
    else:
        raise CheckpointError(f"unknown policy source kind {source.kind!r} for {source.path!r}")
    policy.eval()
    return policy, dict(meta or {})


#: What a rollout worker needs of a checkpoint's meta: the encoder ids (checked against the
#: rollout encoder) and the algorithm name; not e.g. EWC's Fisher or PackNet's masks.
WORKER_META_KEYS: tuple[str, ...] = ("image_encoder_id", "language_encoder_id", "algorithm")


def worker_meta(meta: dict[str, Any]) -> dict[str, Any]:
    """The part of ``meta`` worth shipping with an in-memory policy to rollout workers."""
    return {k: meta[k] for k in WORKER_META_KEYS if k in meta}


def save_policy_module(policy, meta: dict[str, Any], directory: str | os.PathLike) -> PolicySource:
    """Write an in-memory policy (with its meta) for workers to load; returns its source."""
    import io

    import torch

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


def check_encoder_ids(encoder_id: str, checkpoint_id: str | None, store_id: str | None, what: str) -> None:
    """Refuse to roll out a policy whose embeddings came from another image encoder."""
    for other, whose in ((checkpoint_id, "checkpoint"), (store_id, "memory store")):
        if other is not None and other != encoder_id:
            raise EncoderMismatchError(
                f"{what}: the rollout image encoder is {encoder_id!r} but the {whose} was made with {other!r}"
            )


# ------------------------------------------------------------------------------------------------
# The per-process cache: encoder, policy, env stay alive across episodes
# ------------------------------------------------------------------------------------------------


class _WorkerState:
    def __init__(self, num_threads: int) -> None:
        self.num_threads = num_threads
        self.encoders: dict[tuple, Any] = {}
        self.policy_key: str | None = None
        self.policy = None
        self.meta: dict[str, Any] = {}
        self.env_key: tuple | None = None
        self.env = None

    def encoder(self, cfg: RunConfig):
        from models.encoders import get_image_encoder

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
        from pipeline.sim.envs import LiberoEnv

        key = (suite, task, cfg.env.camera_size, cfg.env.render_msaa_samples, cfg.env.settle_steps)
        if key != self.env_key:
            if self.env is not None:
                self.env.close()
            self.env = LiberoEnv(
                suite,
                task,
                cameras=True,
                camera_size=cfg.env.camera_size,
                msaa_samples=cfg.env.render_msaa_samples,
                settle_steps=cfg.env.settle_steps,
            )
            self.env_key = key
        return self.env

    def close(self) -> None:
        if self.env is not None:
            self.env.close()
            self.env, self.env_key = None, None


_STATE: _WorkerState | None = None


def _state(num_threads: int = 1) -> _WorkerState:
    global _STATE
    if _STATE is None:
        _STATE = _WorkerState(num_threads)
    return _STATE


def _worker_init(num_threads: int) -> None:
    exit_with_parent()
    os.environ.setdefault("MUJOCO_GL", "egl")
    os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])
    import torch

    torch.set_num_threads(num_threads)
    _state(num_threads)


def episode_rng(seed: int, suite: str, task: int, init_state_index: int, episode_index: int) -> np.random.Generator:
    """The sampling RNG of one episode: fixed by (seed, task, init state, episode), not by worker."""
    salt = int.from_bytes(hashlib.sha256(f"{suite}/{task}".encode()).digest()[:4], "little")
    return np.random.default_rng([seed, salt, init_state_index, episode_index])


def encode_observation(encoder, obs) -> tuple[np.ndarray, np.ndarray]:
    """Both cameras of one observation through the image encoder, in one batch."""
    if obs.agentview_rgb is None or obs.eye_in_hand_rgb is None:
        raise ValidationError("rollouts need camera observations; the env was built without cameras")
    emb = encoder.encode(np.stack([obs.agentview_rgb, obs.eye_in_hand_rgb]))
    return emb[0], emb[1]


def run_episode_in_process(
    job: EpisodeJob,
    state: _WorkerState | None = None,
    on_step: Callable[[int, Any, Any, np.ndarray], None] | None = None,
) -> EpisodeResult:
    """One closed-loop episode with this process's cached encoder, policy and env.

    ``on_step(step, env, obs, action)``, when given, is called after every env step with the
    observation it produced (diagnostics such as ``benchmarks/trace_episode.py``)."""
    from models.policy import PolicyRunner

    state = state or _state()
    cfg = RunConfig.from_dict(job.cfg)
    start = time.perf_counter()
    encoder = state.encoder(cfg)
    policy, meta = state.get_policy(job.policy)
    check_encoder_ids(
        encoder.encoder_id, checkpoint_image_encoder_id(meta), job.image_encoder_id, f"{job.suite} task {job.task}"
    )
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
        agentview, eye_in_hand = encode_observation(encoder, obs)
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


def _worker_run(job: EpisodeJob) -> EpisodeResult:
    return run_episode_in_process(job)



# ------------------------------------------------------------------------------------------------
# The episode cache: a finished episode is never run twice
# ------------------------------------------------------------------------------------------------


#: Config sections and fields that decide an episode's outcome besides the policy and the init
#: state (the rollout loop reads nothing else of the config).
_EPISODE_CFG_FIELDS: tuple[tuple[str, ...], ...] = (
    ("env",),
    ("encoder", "image_encoder"),
    ("encoder", "image_checkpoint"),
    ("policy", "history"),
    ("policy", "inference"),
)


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
            from pipeline.lifelong.checkpoint import param_digest  # imports torch, which this module loads lazily

            self._digests[source.key] = param_digest(load_policy_source(source)[0])
        return self._digests[source.key]

    def key(self, job: EpisodeJob) -> str:
        cfg = job.cfg
        parts: list[Any] = [self._policy_digest(job.policy), job.suite, job.task, job.init_state_index,
                            job.image_encoder_id]
        for path in _EPISODE_CFG_FIELDS:
            node: Any = cfg
            for name in path:
                node = node[name]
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


# ------------------------------------------------------------------------------------------------
# Pools
# ------------------------------------------------------------------------------------------------


def default_workers(n_jobs: int) -> int:
    return max(1, min(n_jobs, os.cpu_count() or 1))


class RolloutPool:
    """Worker processes that keep encoder, policy and env alive across calls.

    ``n_workers=1`` runs every episode in this process (no pool).  Use as a context manager or
    call ``close()``.
    """

    def __init__(self, n_workers: int = 0, num_threads: int | None = None, cache: EpisodeCache | None = None) -> None:
        self.n_workers = n_workers if n_workers > 0 else (os.cpu_count() or 1)
        self.num_threads = num_threads if num_threads is not None else (2 if self.n_workers == 1 else 1)
        self.cache = cache
        self._pool = None

    def run(self, jobs: Sequence[EpisodeJob], progress: bool = True, desc: str = "rollouts") -> list[EpisodeResult]:
        """The episodes of ``jobs`` in request order; with a cache, only the missing ones run."""
        from tqdm import tqdm

        jobs = list(jobs)
        results: list[EpisodeResult | None] = [None] * len(jobs)
        if self.cache is not None:
            results = [self.cache.get(job) for job in jobs]
        todo = [n for n, r in enumerate(results) if r is None]
        with tqdm(total=len(jobs), initial=len(jobs) - len(todo), desc=desc, disable=not progress, leave=False) as bar:
            for n, res in zip(todo, self._run_missing([jobs[n] for n in todo])):
                if self.cache is not None:
                    self.cache.put(jobs[n], res)
                results[n] = res
                bar.update(1)
        return [r for r in results if r is not None]

    def _run_missing(self, jobs: list[EpisodeJob]) -> Iterator[EpisodeResult]:
        if self.n_workers == 1 or len(jobs) <= 1:
            import torch

            previous = torch.get_num_threads()
            torch.set_num_threads(self.num_threads)
            try:
                for job in jobs:
                    yield run_episode_in_process(job)
            finally:
                torch.set_num_threads(previous)
        else:
            if self._pool is None:
                ctx = mp.get_context("spawn")
                self._pool = ctx.Pool(self.n_workers, initializer=_worker_init, initargs=(self.num_threads,))
            # imap keeps the request order (results line up with jobs).
            yield from self._pool.imap(_worker_run, jobs, chunksize=1)

    def close(self) -> None:
        if self._pool is not None:
            self._pool.close()
            self._pool.join()
            self._pool = None

    def __enter__(self) -> "RolloutPool":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# ------------------------------------------------------------------------------------------------
# Public entry points
# ------------------------------------------------------------------------------------------------


def assert_deploy_init_states(init_states: Iterable[int], cfg: RunConfig, what: str) -> None:
    """Deployment scenarios may only use the init states reserved for deployment."""
    reserved = set(cfg.env.deploy_init_states)
    bad = sorted(set(int(i) for i in init_states) - reserved)
    if bad:
        raise ValidationError(
            f"{what}: init states {bad} are not deployment init states "
            f"(EnvConfig.deploy_init_states = {sorted(reserved)}); training demos may use them"
        )


def describe_language(description: str) -> np.ndarray:
    """The MiniLM embedding (384,) of a scenario description."""
    from models.encoders import get_language_encoder

    return np.asarray(get_language_encoder().encode([description])[0], dtype=np.float32)


def episode_jobs(
    source: PolicySource,
    suite: str,
    task: int,
    init_states: Sequence[int],
    language_emb: np.ndarray,
    cfg: RunConfig,
    image_encoder_id: str | None = None,
) -> list[EpisodeJob]:
    data = cfg.to_dict()
    return [
        EpisodeJob(source, suite, int(task), int(i), n, np.asarray(language_emb, np.float32), data, image_encoder_id)
        for n, i in enumerate(init_states)
    ]


def run_episodes(
    checkpoint: str | PolicySource,
    suite: str,
    task: int,
    init_states: list[int],
    description: str,
    cfg: RunConfig,
    n_workers: int = 0,
    progress: bool = True,
    *,
    deployment: bool = True,
    image_encoder_id: str | None = None,
    pool: RolloutPool | None = None,
    language_emb: np.ndarray | None = None,
) -> list[EpisodeResult]:
    """Closed-loop episodes of ``checkpoint`` on ``suite``/``task`` from the given init states.

    ``deployment=True`` (default) asserts the init states are deployment ones.  ``image_encoder_id``
    (e.g. ``store.image_encoder_id``) is checked against the rollout encoder.  ``n_workers=0`` = one
    worker per core (capped at the number of episodes); 1 = in this process.  A ``pool`` is reused
    instead (its envs and policies stay loaded).
    """
    from pipeline.sim.suites import get_task

    info = get_task(suite, task)
    if not init_states:
        return []
    if deployment:
        assert_deploy_init_states(init_states, cfg, f"{suite}/{info.name}")
    source = checkpoint if isinstance(checkpoint, PolicySource) else PolicySource.from_path(checkpoint)
    lang = describe_language(description) if language_emb is None else language_emb
    jobs = episode_jobs(source, suite, info.index, init_states, lang, cfg, image_encoder_id)
    if pool is not None:
        return pool.run(jobs, progress=progress, desc=f"{info.name[:40]}")
    with RolloutPool(n_workers if n_workers > 0 else default_workers(len(jobs))) as own:
        return own.run(jobs, progress=progress, desc=f"{info.name[:40]}")


def success_rate(results: Sequence[EpisodeResult]) -> float:
    return float(np.mean([r.success for r in results])) if results else float("nan")


def make_evaluator(
    cfg: RunConfig,
    *,
    n_workers: int = 0,
    n_episodes: int | None = None,
    image_encoder_id: str | None = None,
    progress: bool = False,
    cache: EpisodeCache | None = None,
) -> Callable[..., dict[int, float]]:
    """An evaluator for ``pipeline.lifelong.loop.run_lifelong``: success rate per seen task.

    ``evaluator(policy_or_checkpoint, tasks, meta=None) -> {task index: success rate}``, where the
    first argument is a checkpoint path or an in-memory ``nn.Module`` (then ``meta`` should carry its
    ``image_encoder_id``).  Each task runs ``n_episodes`` (default ``TrainConfig.eval_episodes``)
    episodes from the deployment init states, cycled when fewer.  The evaluator keeps one worker pool
    for the whole run; call ``evaluator.close()`` at the end (it also closes at interpreter exit).
    Being a measurement, it is told the task labels.  With a ``cache`` its episodes are kept
    (``EpisodeCache``): a review of the final checkpoint then reuses them as base-policy tests.
    """
    pool = RolloutPool(n_workers, cache=cache)
    episodes = n_episodes if n_episodes is not None else cfg.train.eval_episodes
    scratch = tempfile.TemporaryDirectory(prefix="rwla-eval-")
    lang_cache: dict[str, np.ndarray] = {}

    def evaluator(policy_or_checkpoint, tasks: Sequence[int], meta: dict | None = None) -> dict[int, float]:
        from pipeline.sim.suites import get_task

        if isinstance(policy_or_checkpoint, (str, os.PathLike)):
            source = PolicySource.from_path(policy_or_checkpoint)
        else:
            source = save_policy_module(policy_or_checkpoint, meta or {}, scratch.name)
        out: dict[int, float] = {}
        jobs: list[EpisodeJob] = []
        for task in tasks:
            info = get_task(cfg.suite, task)
            if info.language not in lang_cache:
                lang_cache[info.language] = describe_language(info.language)
            inits = cycled(cfg.env.deploy_init_states, episodes)
            jobs += episode_jobs(source, cfg.suite, info.index, inits, lang_cache[info.language], cfg, image_encoder_id)
        results = pool.run(jobs, progress=progress, desc="evaluate")
        for task in tasks:
            index = get_task(cfg.suite, task).index
            out[index] = success_rate([r for r, j in zip(results, jobs) if j.task == index])
        return out

    def close() -> None:
        pool.close()
        with contextlib.suppress(Exception):
            scratch.cleanup()

    evaluator.close = close  # type: ignore[attr-defined]
    return evaluator


def cycled(values: Sequence[int], n: int) -> list[int]:
    """The first ``n`` of ``values`` repeated cyclically (episodes beyond the list reuse init states)."""
    if not values:
        raise ValidationError("no deployment init states configured (EnvConfig.deploy_init_states is empty)")
    return [int(values[i % len(values)]) for i in range(n)]

