"""Closed-loop rollouts of a policy in the real LIBERO simulator: worker pools and entry points.

Episodes (``pipeline.lifelong.episode``) run in worker processes (``spawn``; default one per
core) of a ``RolloutPool``; each worker keeps its image encoder, its policy and its env alive
across episodes.  ``n_workers=1`` runs in-process, which tests use.  With an ``EpisodeCache``
(``pipeline.lifelong.episode_cache``) only the episodes not already on disk run.  Results come
back in request order.

``run_episodes`` plays a policy from given init states; ``make_evaluator`` is the success-rate
evaluator of lifelong training.  Deployment scenarios use only ``EnvConfig.deploy_init_states``
(asserted here); training demos never use them.  Evaluation during lifelong training measures
success on the seen tasks; being a metric it may know task labels.
"""

from __future__ import annotations

import contextlib
import multiprocessing as mp
import os
import tempfile
from typing import Callable, Iterable, Iterator, Sequence

import numpy as np
import torch
from tqdm import tqdm

from models.encoders import get_language_encoder
from pipeline.core.config import RunConfig
from pipeline.core.errors import ValidationError
from pipeline.core.workers import exit_with_parent
from pipeline.lifelong.episode import (
    EpisodeJob,
    EpisodeResult,
    PolicySource,
    run_episode_in_process,
    save_policy_module,
    worker_state,
)
from pipeline.lifelong.episode_cache import EpisodeCache
from pipeline.sim.suites import get_task

# ------------------------------------------------------------------------------------------------
# Worker processes
# ------------------------------------------------------------------------------------------------


def _worker_init(num_threads: int) -> None:
    exit_with_parent()  # the offscreen GL platform is set by importing pipeline.sim (above)
    torch.set_num_threads(num_threads)
    worker_state(num_threads)


def _worker_run(job: EpisodeJob) -> EpisodeResult:
    return run_episode_in_process(job)


# ------------------------------------------------------------------------------------------------
# Pools
# ------------------------------------------------------------------------------------------------


def default_workers(n_jobs: int) -> int:
    return max(1, min(n_jobs, os.cpu_count() or 1))


class RolloutPool:
    """Worker processes that keep encoder, policy and env alive across calls.

    ``n_workers=1`` runs every episode in this process (no pool).  Use as a context manager or
    call ``close()``.  ``num_threads``: torch threads per episode; by default 1 in each worker
    process, and in-process the caller's own torch thread count when the pool is made (a review
    scenario that shares the cores with others has set it to its share: several 2-thread torch
    processes on 2 cores spend their time in OpenMP spin waits).
    """

    def __init__(self, n_workers: int = 0, num_threads: int | None = None, cache: EpisodeCache | None = None) -> None:
        self.n_workers = n_workers if n_workers > 0 else (os.cpu_count() or 1)
        if num_threads is None:
            num_threads = torch.get_num_threads() if self.n_workers == 1 else 1
        self.num_threads = num_threads
        self.cache = cache
        self._pool = None

    def run(self, jobs: Sequence[EpisodeJob], progress: bool = True, desc: str = "rollouts") -> list[EpisodeResult]:
        """The episodes of ``jobs`` in request order; with a cache, only the missing ones run."""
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
