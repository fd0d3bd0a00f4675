"""The reviewing and testing phases of RWLA: retrieval-based weighted local adaptation.

For one deployment scenario (suite, task, deployment init states, description) and the base
policy theta with its memory M (issue 5, section 1):

1. ``n_review_rollouts`` episodes with theta; each keeps its success and per-step agentview
   embeddings (``pipeline.lifelong.rollout``).
2. Retrieve ``k`` demos from M with D_R: the scene key is the scenario's initial agentview
   embedding (the first frame of the first review rollout, i.e. what the robot sees at deployment,
   encoded exactly like a demo's scene key), the language key is the description's MiniLM
   embedding; ``(alpha_v, alpha_l) = cfg.review.alphas(suite)``; M is the reviewed run's own
   memory (``retrieve_from_memory``).
3. Weights of every retrieved demo from up to ``max_failed_rollouts`` failed rollouts
   (``pipeline.review.adapt.compute_weights``; ``weighting="rula"`` = uniform).
4. Local adaptation: a deep copy of theta is fine-tuned for ``adapt_epochs`` on the retrieved
   demos with the per-frame weighted loss (``pipeline.review.adapt.adapt``).  theta is never
   modified: every scenario starts from the same weights (``ReviewResult.start_digest``).
5. ``n_test_episodes`` with the adapted copy and, with ``test_base``, with theta on the same init
   states, so that before/after is paired per episode.

Scenario init states: review rollouts use the first ``n_review_rollouts`` of
``EnvConfig.deploy_init_states`` and tests the first ``n_test_episodes`` (cycled when longer);
both only ever use deployment init states (asserted in ``pipeline.lifelong.rollout``).

``review_variants`` runs several variants (``pipeline.review.variants``) on one scenario and shares
what does not depend on the variant (review rollouts, retrieval, base-policy tests); each result is
labelled with the settings at which it equals the review's own config (``default_settings``).
``review_run`` reviews every task of a run and writes each result to its ``variant_dir``.
"""

from __future__ import annotations

import copy
import logging
import tempfile
import time
from pathlib import Path
from typing import Any, Iterator, Sequence

import numpy as np

from pipeline.core.config import ReviewConfig, RunConfig
from pipeline.core.errors import StoreError, ValidationError
from pipeline.lifelong.checkpoint import load_policy, param_digest
from pipeline.lifelong.episode import PolicySource, load_policy_source, save_policy_module, worker_meta
from pipeline.lifelong.episode_cache import EpisodeCache
from pipeline.lifelong.rollout import RolloutPool, describe_language, run_episodes, success_rate
from pipeline.review.adapt import (
    adapt,
    adaptation_key,
    band_note,
    compute_weights,
    feature_stats,
    frames_nll,
    per_demo_cameras,
    scenario_seed,
)
from pipeline.review.memory import (
    check_memory_not_empty,
    heldout_demo_ids,
    retrieval_alphas,
    retrieve_from_memory,
    run_memory_ids,
    run_optimizer_state,
)
from pipeline.review.results import ReviewData, ReviewResult, Scenario, default_settings, make_scenario, review_settings
from pipeline.review.variants import finished_results, method_names, variant_configs, variant_dir
from pipeline.review.weighting import edc_summary, embedding_distance_matrix
from pipeline.sim.suites import list_tasks
from store.search import gt_task_label, retrieval_accuracy

#: One INFO line per phase of a scenario (rollouts, retrieval, weighting, adaptation, tests), so a
#: review that runs for an hour without progress bars (in a flow worker) still shows where it is.
#: ``flows.common.forward_logs`` sends these lines to the Prefect run's log.
logger = logging.getLogger(__name__)


def gt_tasks_of(store, demo_ids: Sequence[str]) -> dict[str, str]:
    """Metric only: each demo's ground-truth task label ("<suite>/<task_name>")."""
    return dict(zip(demo_ids, store.gt_tasks_for_metrics(list(demo_ids))))


def episode_config(cfg: RunConfig) -> RunConfig:
    """The config review rollouts and tests run under: ``review.rollout_inference`` (when set)
    replaces the policy's inference mode."""
    if cfg.review.rollout_inference is None or cfg.review.rollout_inference == cfg.policy.inference:
        return cfg
    out = copy.deepcopy(cfg)
    out.policy.inference = cfg.review.rollout_inference
    return out


def collect_review(
    base: PolicySource, store, scenario: Scenario, cfg: RunConfig, pool: RolloutPool, progress: bool = True,
    memory_ids: Sequence[str] | None = None,
) -> ReviewData:
    """Steps 1-2 (and the base-policy tests of step 5): everything that does not depend on the variant."""
    start = time.perf_counter()
    check_memory_not_empty(store, memory_ids, scenario.task_name)
    lang_emb = describe_language(scenario.description)
    enc_id = getattr(store, "image_encoder_id", None)
    episodes = run_episodes(
        base, scenario.suite, scenario.task, list(scenario.review_init_states), scenario.description, episode_config(cfg),
        progress=progress, image_encoder_id=enc_id, pool=pool, language_emb=lang_emb,
    )  # fmt: skip
    if not episodes:
        raise ValidationError(f"{scenario.task_name}: n_review_rollouts must be >= 1 to get a scene key")
    logger.info("%s: %d review rollouts, %d failed (%.0f s)", scenario.task_name, len(episodes),
                sum(not e.success for e in episodes), time.perf_counter() - start)
    scene_emb = episodes[0].agentview_emb[0]
    alpha_v, alpha_l = retrieval_alphas(store, memory_ids, scenario.suite, cfg.review)
    retrieved, retrieval_path = retrieve_from_memory(store, memory_ids, scene_emb, lang_emb, cfg.review.k, alpha_v, alpha_l)
    if not retrieved:
        raise StoreError(f"retrieval for {scenario.task_name} returned no demos: the memory M is empty")
    ids = [r.demo_id for r in retrieved]
    frames = store.load_frames(ids)
    cams = per_demo_cameras(frames, ids)
    gt = gt_tasks_of(store, ids)
    task_label = gt_task_label(scenario.suite, scenario.task_name)
    accuracy = retrieval_accuracy([gt[d] for d in ids], task_label)
    logger.info("%s: retrieved %d demos from M (%s), retrieval accuracy %.2f", scenario.task_name, len(ids),
                retrieval_path, accuracy)
    heldout = heldout_demo_ids(store, memory_ids, task_label)
    base_tests = None
    if cfg.review.test_base:
        t0 = time.perf_counter()
        base_tests = run_episodes(
            base, scenario.suite, scenario.task, list(scenario.test_init_states), scenario.description, episode_config(cfg),
            progress=progress, image_encoder_id=enc_id, pool=pool, language_emb=lang_emb,
        )  # fmt: skip
        logger.info("%s: base policy tests %d/%d (%.0f s)", scenario.task_name, sum(e.success for e in base_tests),
                    len(base_tests), time.perf_counter() - t0)
    return ReviewData(
        scenario=scenario,
        review_episodes=episodes,
        scene_emb=scene_emb,
        lang_emb=lang_emb,
        retrieved=retrieved,
        demo_embs={d: c["agentview"] for d, c in cams.items()},
        demo_cams=cams,
        frames=frames,
        retrieval_accuracy=accuracy,
        gt_tasks=gt,
        base_tests=base_tests,
        retrieval_path=retrieval_path,
        retrieval_alphas=(float(alpha_v), float(alpha_l)),
        image_encoder_id=enc_id,
        wall_s=time.perf_counter() - start,
        heldout_ids=heldout,
        heldout_frames=store.load_frames(heldout) if heldout else None,
    )


def _fmt(value: float | None) -> str:
    return "-" if value is None else f"{value:.2f}"


def adapt_and_test(
    base_policy,
    meta: dict[str, Any],
    data: ReviewData,
    cfg: RunConfig,
    pool: RolloutPool,
    scratch_dir: str,
    progress: bool = True,
    done: dict[str, ReviewResult] | None = None,
    carried_optimizer_state: dict[str, Any] | None = None,
    *,
    defaults: ReviewConfig | None = None,
) -> ReviewResult:
    """Steps 3-5 for one variant (``cfg.review``) on collected review data.

    ``done`` maps ``adaptation_key`` -> the result of an earlier variant of the same scenario; a
    variant whose key is there reuses that adaptation and its tests (``tests_shared_with`` says
    whose) instead of running them again.  RWLA with no band on any pair has RULA's uniform
    weights, and this saves its test episodes, the expensive part of a review.  New results are
    added to ``done``.

    ``defaults``: the review config the variants vary around (the review's own ``cfg.review``);
    the result's label (``ReviewResult.default_settings``) names the settings at which this
    variant equals it.  None: the variant is its own default.
    """
    scenario = data.scenario
    t0 = time.perf_counter()
    weighting = compute_weights(data, cfg.review)
    weights = {d: w.weights.astype(np.float32) for d, w in weighting.items()}
    start_digest = param_digest(base_policy)
    seed = scenario_seed(cfg, scenario)
    t1 = time.perf_counter()
    base_method, method = method_names(meta, cfg)
    logger.info("%s %s: weights from %d failed rollout(s) over %d demos, %s",
                scenario.task_name, method, len(data.failed_embs), len(weighting), band_note(weighting))
    key = adaptation_key(weights, cfg.review.adapt_epochs, seed, cfg.review.adapt_start)
    earlier = done.get(key) if done is not None else None
    if earlier is not None:
        losses, adapted_successes, shared_with = list(earlier.adapt_losses), list(earlier.adapted_successes), earlier.method
        adapted_asr = earlier.adapted_asr
        nlls = (earlier.theta_nll, earlier.adapt_nll_first_epoch, earlier.adapt_nll_last_epoch)
        heldout_nll = earlier.heldout_nll_adapted
        t2 = t3 = time.perf_counter()
        logger.info("%s %s: same weights, epochs and seed as %s: its adaptation and tests %d/%d are reused",
                    scenario.task_name, method, shared_with, sum(adapted_successes), len(adapted_successes))
    else:
        shared_with = None
        adaptation = adapt(base_policy, data.frames, weights, cfg, cfg.review.adapt_epochs, seed, progress,
                           carried_optimizer_state=carried_optimizer_state)  # fmt: skip
        adapted, losses = adaptation.policy, adaptation.losses
        nlls = (adaptation.theta_nll, adaptation.nll_first_epoch, adaptation.nll_last_epoch)
        if param_digest(base_policy) != start_digest:  # a guard: theta must survive every adaptation
            raise RuntimeError(f"{scenario.task_name}: local adaptation modified the base policy theta")
        heldout_nll = frames_nll(adapted, data.heldout_frames)
        t2 = time.perf_counter()
        logger.info("%s %s: adapted %d epochs (%s start), loss %.3f -> %.3f; eval NLL theta %.2f, epoch 1 %.2f, "
                    "last %.2f; on %d demos outside M theta %s, adapted %s (%.0f s)", scenario.task_name, method,
                    cfg.review.adapt_epochs, cfg.review.adapt_start, losses[0] if losses else float("nan"),
                    losses[-1] if losses else float("nan"), *nlls, len(data.heldout_ids),
                    _fmt(data.heldout_theta_nll), _fmt(heldout_nll), t2 - t1)
        source = save_policy_module(adapted, worker_meta(meta), scratch_dir)
        tests = run_episodes(
            source, scenario.suite, scenario.task, list(scenario.test_init_states), scenario.description, episode_config(cfg),
            progress=progress, pool=pool, language_emb=data.lang_emb,
            image_encoder_id=data.image_encoder_id,
        )  # fmt: skip
        adapted_successes = [e.success for e in tests]
        adapted_asr = success_rate(tests)
        t3 = time.perf_counter()
        logger.info("%s %s: adapted policy tests %d/%d (%.0f s)", scenario.task_name, method,
                    sum(adapted_successes), len(adapted_successes), t3 - t2)
    first_demo = next(iter(data.demo_embs))
    failed = data.failed_embs
    edm = embedding_distance_matrix(data.demo_embs[first_demo], failed[0]).astype(np.float32) if failed else None
    base_successes = [e.success for e in data.base_tests] if data.base_tests is not None else None
    result = ReviewResult(
        method=method,
        base_method=base_method,
        seed=cfg.seed,
        suite=scenario.suite,
        task=scenario.task,
        task_name=scenario.task_name,
        description=scenario.description,
        weighting=cfg.review.weighting,
        adapt_epochs=cfg.review.adapt_epochs,
        low_frac=cfg.review.low_frac,
        high_frac=cfg.review.high_frac,
        pad=cfg.review.pad,
        review_init_states=list(scenario.review_init_states),
        review_successes=[e.success for e in data.review_episodes],
        retrieved_ids=[r.demo_id for r in data.retrieved],
        retrieved_distances=[float(r.distance) for r in data.retrieved],
        retrieval_accuracy=data.retrieval_accuracy,
        n_failed_used=sum(w.n_failed_used for w in weighting.values()),
        n_no_band=sum(w.n_no_band for w in weighting.values()),
        test_init_states=list(scenario.test_init_states),
        adapted_successes=adapted_successes,
        base_successes=base_successes,
        adapted_asr=adapted_asr,
        base_asr=success_rate(data.base_tests) if data.base_tests is not None else None,
        start_digest=start_digest,
        band_reference=cfg.review.band_reference,
        edc_features=cfg.review.edc_features,
        weight_norm=cfg.review.weight_norm,
        adapt_start=cfg.review.adapt_start,
        retrieval_distance=cfg.review.retrieval_distance,
        retrieval_alphas=list(data.retrieval_alphas) if data.retrieval_alphas else None,
        retrieval_path=data.retrieval_path,
        tests_shared_with=shared_with,
        adapt_losses=losses,
        theta_nll=nlls[0],
        adapt_nll_first_epoch=nlls[1],
        adapt_nll_last_epoch=nlls[2],
        heldout_demo_ids=list(data.heldout_ids),
        heldout_nll_theta=data.heldout_theta_nll,
        heldout_nll_adapted=heldout_nll,
        edc_stats={d: [list(edc_summary(e)) for e in w.edcs] for d, w in weighting.items()},
        wall_s={
            "review_and_base_tests": data.wall_s,
            "weighting": t1 - t0,
            "adaptation": t2 - t1,
            "adapted_tests": t3 - t2,
        },
        weights={d: np.asarray(w, np.float32) for d, w in weights.items()},
        segments={d: list(w.segments) for d, w in weighting.items()},
        edm_example=edm,
        edm_example_demo=first_demo if edm is not None else None,
        default_settings=default_settings(review_settings(cfg.review), defaults or cfg.review),
    )
    if done is not None and earlier is None:
        done[key] = result
    return result


def review_variants(
    base_checkpoint: str | PolicySource,
    store,
    scenario: Scenario,
    cfg: RunConfig,
    variants: Sequence[RunConfig] | None = None,
    *,
    pool: RolloutPool | None = None,
    progress: bool = True,
    memory_ids: Sequence[str] | None = None,
    carried_optimizer_state: dict[str, Any] | None = None,
) -> list[ReviewResult]:
    """Review one scenario under several variant configs that share rollouts, retrieval and base tests.

    ``variants`` defaults to ``[cfg]``; they must agree with ``cfg`` on everything that shapes the
    shared part (suite, env, review rollouts, k, alphas, test episodes).  ``cfg.review`` is the
    variants' default: each result's label names the settings at which it equals it.
    """
    variants = list(variants) if variants else [cfg]
    for v in variants:
        for name in ("n_review_rollouts", "k", "retrieval_weights", "retrieval_distance", "n_test_episodes", "test_base",
                     "rollout_inference"):
            if getattr(v.review, name) != getattr(cfg.review, name):
                raise ValidationError(f"variant changes review.{name}, which the variants share; run it separately")
    source = base_checkpoint if isinstance(base_checkpoint, PolicySource) else PolicySource.from_path(base_checkpoint)
    base_policy, meta = load_policy_source(source)
    own_pool = pool is None
    pool = pool or RolloutPool(cfg.review.n_workers)
    try:
        with tempfile.TemporaryDirectory(prefix="rwla-review-") as scratch:
            data = collect_review(source, store, scenario, cfg, pool, progress, memory_ids=memory_ids)
            data.stats = feature_stats(base_policy, data.frames)
            data.heldout_theta_nll = frames_nll(base_policy, data.heldout_frames)
            done: dict[str, ReviewResult] = {}
            return [adapt_and_test(base_policy, meta, data, v, pool, scratch, progress, done, carried_optimizer_state,
                                   defaults=cfg.review)
                    for v in variants]  # fmt: skip
    finally:
        if own_pool:
            pool.close()


def review_scenario(
    base_checkpoint: str | PolicySource,
    store,
    scenario: Scenario,
    cfg: RunConfig,
    *,
    pool: RolloutPool | None = None,
    progress: bool = True,
    memory_ids: Sequence[str] | None = None,
) -> ReviewResult:
    """Review, adapt and test one deployment scenario (issue 5, section 1) under ``cfg.review``;
    ``memory_ids``: the reviewed run's M (``pipeline.review.memory``)."""
    return review_variants(base_checkpoint, store, scenario, cfg, [cfg], pool=pool, progress=progress,
                           memory_ids=memory_ids)[0]



def review_episode_cache(cfg: RunConfig) -> EpisodeCache:
    """The episode cache every review of ``cfg.run_dir`` shares: ``<run_dir>/review/episodes``."""
    return EpisodeCache(Path(cfg.run_dir) / "review" / "episodes")


def collected_reviews(
    checkpoints: Sequence[str], store, cfg: RunConfig, tasks: Sequence[int], pool: RolloutPool
) -> Iterator[tuple[str, Any, Scenario, ReviewData]]:
    """``(checkpoint, theta, scenario, review data with feature stats)`` for every checkpoint x task:
    the shared first steps of ``lifelong review`` (``collect_review``), for diagnostics that study
    them (benchmarks/divergence_localisation.py, benchmarks/adaptation_start.py)."""
    for ckpt in checkpoints:
        theta, _ = load_policy(ckpt)
        memory_ids = run_memory_ids(ckpt)
        for task in tasks:
            scenario = make_scenario(cfg.suite, task, cfg)
            data = collect_review(PolicySource.from_path(ckpt), store, scenario, cfg, pool, progress=False,
                                  memory_ids=memory_ids)  # fmt: skip
            data.stats = feature_stats(theta, data.frames)
            yield ckpt, theta, scenario, data


def review_run(
    base_checkpoint: str,
    store,
    cfg: RunConfig,
    *,
    tasks: Sequence[int] | None = None,
    sweep: str = "none",
    progress: bool = True,
    episode_cache: bool = True,
    skip_done: bool = False,
    memory_ids: Sequence[str] | None = None,
) -> list[ReviewResult]:
    """Review every task of ``cfg.tasks`` (or ``tasks``) as a deployment scenario; write the results.

    ``skip_done``: leave out a scenario whose every variant already has its result, made from the
    same weights and settings (``finished_results``), so a resumed sweep does not adapt again;
    only the newly reviewed results are returned.

    Retrieval searches the reviewed run's own M (``retrieve_from_memory``): ``memory_ids``, or by
    default the M recorded beside ``base_checkpoint`` (``run_memory_ids``); without either the
    review is refused before any rollout.
    With ``episode_cache`` every finished episode is kept under ``<run_dir>/review/episodes``
    (``EpisodeCache``): a killed review resumes where it stopped, and base-policy tests on the
    review rollouts' init states reuse those rollouts (mode inference is deterministic).
    """
    task_ids = list(tasks if tasks is not None else (cfg.tasks if cfg.tasks is not None else range(len(list_tasks(cfg.suite)))))
    variants = variant_configs(cfg, sweep)
    if memory_ids is None and not isinstance(base_checkpoint, PolicySource):
        memory_ids = run_memory_ids(base_checkpoint)
    carried = None
    if any(v.review.adapt_start == "carried" for v in variants) and not isinstance(base_checkpoint, PolicySource):
        carried = run_optimizer_state(base_checkpoint)
    cache = review_episode_cache(cfg) if episode_cache else None
    results: list[ReviewResult] = []
    theta_meta: tuple[dict[str, Any], str] | None = None
    if skip_done and not isinstance(base_checkpoint, PolicySource):
        theta, meta = load_policy(base_checkpoint)
        theta_meta = (meta, param_digest(theta))
    with RolloutPool(cfg.review.n_workers, cache=cache) as pool:
        for task in task_ids:
            scenario = make_scenario(cfg.suite, task, cfg)
            if theta_meta is not None and finished_results(cfg.run_dir, variants, *theta_meta, scenario, sweep):
                logger.info("%s: every variant of sweep %r already reviewed from these weights; skipped",
                            scenario.task_name, sweep)
                continue
            for res in review_variants(base_checkpoint, store, scenario, cfg, variants, pool=pool, progress=progress,
                                       memory_ids=memory_ids, carried_optimizer_state=carried):  # fmt: skip
                res.write(variant_dir(cfg.run_dir, res, sweep))
                results.append(res)
    return results
