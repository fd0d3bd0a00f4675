"""Closed-loop rollouts: a real env, the real image encoder and a tiny random policy."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from pipeline.core.config import RunConfig
from pipeline.core.errors import EncoderMismatchError, ValidationError
from models.encoders import get_image_encoder
from pipeline.lifelong import rollout
from pipeline.lifelong.checkpoint import save_checkpoint
from pipeline.lifelong.episode import (
    EpisodeResult,
    PolicySource,
    check_encoder_ids,
    checkpoint_image_encoder_id,
    embedding_input_coder,
    encode_observation,
    episode_rng,
    run_episode_in_process,
    save_policy_module,
    worker_meta,
    worker_state,
)
from pipeline.lifelong.episode_cache import EpisodeCache
from pipeline.lifelong.rollout import (
    RolloutPool,
    assert_deploy_init_states,
    cycled,
    episode_jobs,
    make_evaluator,
    run_episodes,
)
from tests.factories import tiny_cfg, tiny_policy


def test_deployment_init_states_only():
    cfg = RunConfig()
    assert_deploy_init_states([30, 49], cfg, "x")
    with pytest.raises(ValidationError, match=r"\[0, 29\]"):
        assert_deploy_init_states([0, 30, 29], cfg, "libero_object/task")
    with pytest.raises(ValidationError, match="not deployment"):
        run_episodes("unused.pt", "libero_object", 0, [3], "pick", cfg, n_workers=1)


def test_encoder_ids_must_match():
    check_encoder_ids("enc-a", "enc-a", None, "x")
    check_encoder_ids("enc-a", None, "enc-a", "x")
    with pytest.raises(EncoderMismatchError, match="checkpoint"):
        check_encoder_ids("enc-a", "enc-b", None, "task 0")
    with pytest.raises(EncoderMismatchError, match="memory store"):
        check_encoder_ids("enc-a", "enc-a", "enc-c", "task 0")
    assert checkpoint_image_encoder_id({"image_encoder_id": "e"}) == "e"
    assert checkpoint_image_encoder_id({"encoders": {"image": "e2"}}) == "e2"
    assert checkpoint_image_encoder_id({}) is None


def test_episode_rng_and_cycling_are_fixed():
    a = episode_rng(1, "libero_object", 0, 30, 2).integers(1 << 30, size=3)
    b = episode_rng(1, "libero_object", 0, 30, 2).integers(1 << 30, size=3)
    c = episode_rng(1, "libero_object", 0, 30, 3).integers(1 << 30, size=3)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    assert cycled([30, 31, 32], 5) == [30, 31, 32, 30, 31]


def test_policy_module_source_changes_key_with_weights(tmp_path):
    cfg = tiny_cfg()
    p = tiny_policy(cfg, dim=8)
    s1 = save_policy_module(p, {"image_encoder_id": "x"}, tmp_path)
    s2 = save_policy_module(p, {"image_encoder_id": "x"}, tmp_path)
    assert s1 == s2
    with torch.no_grad():
        next(p.parameters()).add_(1.0)
    assert save_policy_module(p, {}, tmp_path).key != s1.key
    with pytest.raises(Exception, match="does not exist"):
        PolicySource.from_path(tmp_path / "missing.pt")


@pytest.mark.sim
def test_rollout_smoke_real_env_encoder_policy(tmp_path):
    """A few closed-loop steps on libero_object task 0 with the real EfficientNet-Lite0."""
    cfg = tiny_cfg(step_cap=3)
    encoder = get_image_encoder(cfg.encoder.image_encoder, num_threads=1)
    policy = tiny_policy(cfg, dim=encoder.dim)
    source = save_policy_module(policy, {"image_encoder_id": encoder.encoder_id}, tmp_path)
    lang = np.random.default_rng(0).standard_normal(384).astype(np.float32)
    results = run_episodes(
        source, "libero_object", 0, [30], "pick up the thing", cfg, n_workers=1, progress=False,
        image_encoder_id=encoder.encoder_id, language_emb=lang,
    )  # fmt: skip
    assert len(results) == 1
    r = results[0]
    assert isinstance(r, EpisodeResult)
    assert r.init_state_index == 30 and r.length == 3 and r.success is False
    assert r.agentview_emb.shape == (3, encoder.dim) and r.agentview_emb.dtype == np.float32
    assert np.isfinite(r.agentview_emb).all()
    # The same encoder the memory would have used: the first frame equals encoding the reset image.
    env = worker_state().env  # the in-process worker's env, kept alive across episodes
    assert env is not None and env.task.index == 0
    first = encoder.encode(env.reset(30).agentview_rgb[None])[0]
    np.testing.assert_allclose(r.agentview_emb[0], first, rtol=1e-4, atol=1e-4)
    # The lifelong evaluator: success per task, from an in-memory policy.
    evaluator = make_evaluator(cfg, n_workers=1, n_episodes=1)
    try:
        assert evaluator(policy, [0], {"image_encoder_id": encoder.encoder_id}) == {0: 0.0}
    finally:
        evaluator.close()
    # A store made with another encoder is refused.
    with pytest.raises(EncoderMismatchError):
        run_episodes(
            source, "libero_object", 0, [30], "x", cfg, n_workers=1, progress=False,
            image_encoder_id="some-other-encoder", language_emb=lang,
        )  # fmt: skip
    # The on_step hook sees every step of the very same episode (what trace_episode.py prints).
    seen: list[tuple[int, np.ndarray, np.ndarray]] = []
    (job,) = episode_jobs(source, "libero_object", 0, [30], lang, cfg, encoder.encoder_id)
    again = run_episode_in_process(job, on_step=lambda step, env, obs, a: seen.append((step, obs.ee_pos, a)))
    assert [step for step, _, _ in seen] == [0, 1, 2]
    assert all(a.shape == (7,) and ee.shape == (3,) for _, ee, a in seen)
    np.testing.assert_array_equal(again.agentview_emb, r.agentview_emb)


@pytest.mark.slow
@pytest.mark.sim
def test_two_worker_processes_match_in_process(tmp_path):
    """Spawned workers give the same episodes as the in-process path (seeded sampling inference)."""
    cfg = tiny_cfg(step_cap=3)
    cfg.policy.inference = "sample"
    encoder = get_image_encoder(cfg.encoder.image_encoder, num_threads=1)
    source = save_policy_module(tiny_policy(cfg, dim=encoder.dim), {"image_encoder_id": encoder.encoder_id}, tmp_path)
    lang = np.zeros(384, np.float32)
    kwargs = dict(progress=False, language_emb=lang, image_encoder_id=encoder.encoder_id)
    parallel = run_episodes(source, "libero_object", 0, [31, 32], "x", cfg, n_workers=2, **kwargs)
    serial = run_episodes(source, "libero_object", 0, [31, 32], "x", cfg, n_workers=1, **kwargs)
    assert [r.init_state_index for r in parallel] == [31, 32]
    for p, s in zip(parallel, serial):
        assert (p.length, p.success) == (s.length, s.success)
        np.testing.assert_allclose(p.agentview_emb, s.agentview_emb, rtol=1e-4, atol=1e-4)


def test_worker_meta_keeps_encoder_ids_and_algorithm_only():
    meta = {"image_encoder_id": "e", "language_encoder_id": "l", "algorithm": "ewc", "fisher": np.ones(3)}
    assert worker_meta(meta) == {"image_encoder_id": "e", "language_encoder_id": "l", "algorithm": "ewc"}
    assert worker_meta({"algorithm": "er"}) == {"algorithm": "er"}


def test_episode_cache_runs_each_episode_once_and_reuses_deterministic_ones(monkeypatch, tmp_path):
    cfg = tiny_cfg()
    ckpt = save_checkpoint(tmp_path / "policy.pt", tiny_policy(cfg, dim=5, seed=0))
    source = PolicySource.from_path(ckpt)
    lang = np.ones(384, np.float32)
    ran: list[tuple[int, int]] = []

    def fake_episode(job, state=None, on_step=None):
        ran.append((job.init_state_index, job.episode_index))
        n = 3 + job.init_state_index % 2
        return EpisodeResult(job.suite, "task", job.init_state_index, job.init_state_index % 2 == 0, n,
                             np.full((n, 5), job.init_state_index, np.float32), job.episode_index, 0.1,
                             eye_in_hand_emb=np.zeros((n, 4), np.float32), sim_states=np.arange(n * 2.0).reshape(n, 2))

    monkeypatch.setattr(rollout, "run_episode_in_process", fake_episode)
    cache = EpisodeCache(tmp_path / "cache")
    with RolloutPool(1, cache=cache) as pool:
        first = pool.run(episode_jobs(source, "libero_object", 0, [30, 31, 32], lang, cfg), progress=False)
        assert ran == [(30, 0), (31, 1), (32, 2)]
        # Mode inference: the same init state at another position in a request is the same episode.
        again = pool.run(episode_jobs(source, "libero_object", 0, [32, 33, 30], lang, cfg), progress=False)
    assert ran[3:] == [(33, 1)]
    assert [e.init_state_index for e in again] == [32, 33, 30]
    cached = again[2]
    assert cached.success == first[0].success and cached.length == first[0].length
    np.testing.assert_array_equal(cached.agentview_emb, first[0].agentview_emb)
    np.testing.assert_array_equal(cached.sim_states, first[0].sim_states)
    assert cached.camera_embeddings().keys() == {"agentview", "eye_in_hand"}
    # Sampling inference keys on the episode index and seed too; other weights are other episodes.
    sample = tiny_cfg()
    sample.policy.inference = "sample"
    jobs = episode_jobs(source, "libero_object", 0, [30, 30], lang, sample)
    assert cache.key(jobs[0]) != cache.key(jobs[1])
    base_key = cache.key(episode_jobs(source, "libero_object", 0, [30], lang, cfg)[0])
    # The key is the weights: the same weights in another file (an evaluator's pickled module)
    # are the same episodes, other weights are not.
    same = save_policy_module(tiny_policy(cfg, dim=5, seed=0), {}, tmp_path)
    assert cache.key(episode_jobs(same, "libero_object", 0, [30], lang, cfg)[0]) == base_key
    other = save_checkpoint(tmp_path / "other.pt", tiny_policy(cfg, dim=5, seed=1))
    assert cache.key(episode_jobs(PolicySource.from_path(other), "libero_object", 0, [30], lang, cfg)[0]) != base_key
    other_env = tiny_cfg(step_cap=7)
    assert cache.key(episode_jobs(source, "libero_object", 0, [30], lang, other_env)[0]) != base_key
    # A policy trained on a coded memory codes its live inputs: other episodes than the same
    # weights on float inputs; a float memory's recorded format leaves the key as it was.
    coded_meta = {"embedding_format": "u5-sqrt", "embedding_value_range": [0.0, 6.0]}
    coded = save_policy_module(tiny_policy(cfg, dim=5, seed=0), coded_meta, tmp_path)
    assert cache.key(episode_jobs(coded, "libero_object", 0, [30], lang, cfg)[0]) != base_key
    floats = save_policy_module(tiny_policy(cfg, dim=5, seed=0),
                                {"embedding_format": "float32", "embedding_value_range": None}, tmp_path)
    assert cache.key(episode_jobs(floats, "libero_object", 0, [30], lang, cfg)[0]) == base_key


def test_encode_observation_codes_live_embeddings_for_a_coded_policy():
    class Encoder:
        def encode(self, images):  # one embedding per image, inside EfficientNet-Lite0's [0, 6]
            return images.reshape(len(images), -1)[:, :8].astype(np.float32) / 50.0

    class Obs:
        agentview_rgb = np.full((4, 4, 3), 7, np.uint8)
        eye_in_hand_rgb = np.full((4, 4, 3), 211, np.uint8)

    plain_av, plain_wrist = encode_observation(Encoder(), Obs())
    coder = embedding_input_coder({"embedding_format": "u5-sqrt", "embedding_value_range": [0.0, 6.0]})
    av, wrist = encode_observation(Encoder(), Obs(), coder)
    expected = coder(np.stack([plain_av, plain_wrist]))
    np.testing.assert_array_equal(av, expected[0])
    np.testing.assert_array_equal(wrist, expected[1])
    assert not np.array_equal(av, plain_av)  # 0.14 is not a 5-bit sqrt level of [0, 6]
