"""The review: weighted loss, local adaptation that never touches theta, variants, end to end in the sim."""

from __future__ import annotations

import copy
import dataclasses
import hashlib
import json

import numpy as np
import pytest
import torch

from pipeline.core.config import ReviewConfig, RunConfig
from pipeline.core.errors import StoreError
from pipeline.lifelong.checkpoint import param_digest, save_checkpoint
from pipeline.lifelong.data import WindowDataset
from pipeline.lifelong.episode import EpisodeResult, load_policy_source
from pipeline.lifelong.rollout import RolloutPool
from pipeline.lifelong.train import dataset_nll, load_optimizer_moments, make_optimizer, prewarm_moments, train_epochs
from pipeline.review.adapt import adapt, adapt_policy, adaptation_key, adaptation_train_config, band_note, frames_nll
from pipeline.review.lora import LoRALinear, apply_lora, count_trainable, lora_finetune, lora_reference, merge_lora
from pipeline.review.memory import (
    check_memory_not_empty,
    heldout_demo_ids,
    memory_keys,
    retrieval_alphas,
    retrieve_from_memory,
    run_memory_ids,
)
from pipeline.review.results import (
    LABEL_SETTINGS,
    ReviewData,
    ReviewResult,
    default_settings,
    load_review_result,
    load_review_results,
    make_scenario,
    review_settings,
)
from pipeline.review.run import adapt_and_test, collected_reviews, review_episode_cache, review_variants
from pipeline.review.variants import PAPER_EDC_FEATURES, finished_results, method_names, variant_configs, variant_dir
from pipeline.review.weighting import demo_weighting, selective_weights
from store.memory import MemoryStore
from store.search import brute_force_top_k, gt_task_label, retrieval_accuracy, scale_aware_weights
from store.types import EncodedDemo, FrameArrays
from tests.factories import tiny_cfg, tiny_policy

DIM = 12


def synthetic_frames(lengths=(14, 9), dim: int = DIM, seed: int = 0):
    rng = np.random.default_rng(seed)
    ids, idx, lens = [], [], []
    for n, length in enumerate(lengths):
        ids += [f"demo{n}"] * length
        idx += list(range(length))
        lens += [length] * length
    n = len(ids)
    f32 = lambda *s: rng.standard_normal(s).astype(np.float32)  # noqa: E731
    return FrameArrays(
        demo_id=np.array(ids), frame_index=np.array(idx, np.int64), demo_length=np.array(lens, np.int64),
        agentview=f32(n, dim), eye_in_hand=f32(n, dim), joint_states=f32(n, 7), gripper_states=f32(n, 2),
        ee_pos=f32(n, 3), ee_ori=f32(n, 3), actions=np.tanh(f32(n, 7)),
        language={f"demo{i}": f32(384) for i in range(len(lengths))},
    )  # fmt: skip


def test_weighted_loss_matches_hand_computation():
    cfg = tiny_cfg()
    policy = tiny_policy(cfg, dim=DIM)
    frames = synthetic_frames()
    weights = {"demo0": np.linspace(0.5, 1.5, 14), "demo1": np.full(9, 2.0)}
    ds = WindowDataset(frames, cfg.policy.history, weights=weights)
    batch = ds.batch(np.arange(len(ds)))
    with torch.no_grad():
        log_prob = policy(batch).log_prob(batch["actions"]).double()  # (B, T)
        w = batch["weights"].double() * (~batch["pad_mask"]).double()
        hand = -(w * log_prob).sum() / w.sum()
        assert float(policy.loss(batch)) == pytest.approx(float(hand), rel=1e-5)
        # Uniform weights reproduce the unweighted loss.
        uniform = ds.with_weights(None).batch(np.arange(len(ds)))
        unweighted = -(log_prob * (~batch["pad_mask"]).double()).sum() / (~batch["pad_mask"]).sum()
        assert float(policy.loss(uniform)) == pytest.approx(float(unweighted), rel=1e-5)
        assert float(policy.loss(uniform, torch.ones_like(uniform["weights"]))) == pytest.approx(float(unweighted), rel=1e-5)


def test_adaptation_never_modifies_theta_and_each_scenario_starts_from_it():
    cfg = tiny_cfg()
    cfg.train.batch_size = 8
    theta = tiny_policy(cfg, dim=DIM)
    before = {k: v.clone() for k, v in theta.state_dict().items()}
    digest = param_digest(theta)
    frames = synthetic_frames()
    weights = {"demo0": np.ones(14, np.float32), "demo1": np.full(9, 1.0, np.float32)}
    adapted1, losses1 = adapt_policy(theta, frames, weights, cfg, epochs=2, seed=5)
    assert param_digest(theta) == digest
    for k, v in theta.state_dict().items():
        assert torch.equal(v, before[k]), k
    assert param_digest(adapted1) != digest and len(losses1) == 2
    # A second scenario in a row starts from theta again: same seed -> bit-identical adaptation.
    adapted2, _ = adapt_policy(theta, frames, weights, cfg, epochs=2, seed=5)
    assert param_digest(adapted2) == param_digest(adapted1)
    assert param_digest(theta) == digest
    # Weights matter: other weights, other adapted weights.
    other = {"demo0": np.linspace(0.1, 2.0, 14).astype(np.float32), "demo1": np.ones(9, np.float32)}
    adapted3, _ = adapt_policy(theta, frames, other, cfg, epochs=2, seed=5)
    assert param_digest(adapted3) != param_digest(adapted1)


def test_adaptation_fits_the_policys_own_proprio_not_the_runs():
    # A checkpoint trained with the 9-d proprio of before keeps it under today's 12-d default.
    old = tiny_cfg()
    old.policy.proprio_keys = ["joint_states", "gripper_states"]
    theta = tiny_policy(old, dim=DIM)
    run_cfg = tiny_cfg()
    run_cfg.train.batch_size = 8
    assert len(run_cfg.policy.proprio_keys) == 3  # joint + gripper + hand position
    weights = {"demo0": np.ones(14, np.float32), "demo1": np.ones(9, np.float32)}
    adapted, losses = adapt_policy(theta, synthetic_frames(), weights, run_cfg, epochs=1, seed=3)
    assert len(losses) == 1 and np.isfinite(losses[0])
    assert adapted.cfg.proprio_keys == ["joint_states", "gripper_states"]


def test_variant_configs_and_scenarios():
    cfg = RunConfig()
    assert [v.review.weighting for v in variant_configs(cfg, "rula")] == ["rwla", "rula"]
    band = variant_configs(cfg, "band")
    assert [(v.review.weighting, v.review.band_reference) for v in band] == [
        ("rwla", "max"), ("rula", "max"), ("rwla", "range")
    ]  # fmt: skip
    epochs = variant_configs(cfg, "epochs")
    assert [(v.review.weighting, v.review.adapt_epochs) for v in epochs] == [
        ("rula", 15), ("rula", 20), ("rula", 25), ("rwla", 15), ("rwla", 20), ("rwla", 25)
    ]  # fmt: skip
    sens = variant_configs(cfg, "sensitivity")
    points = {(v.review.low_frac, v.review.high_frac, v.review.pad) for v in sens}
    assert (1 / 8, 1 / 3, 15) in points and (1 / 16, 1 / 3, 15) in points and (1 / 8, 1 / 3, 25) in points
    assert len(points) == 7  # one-at-a-time around the default
    assert cfg.review.adapt_epochs == 20  # variants never touch the caller's config
    with pytest.raises(Exception, match="unknown sweep"):
        variant_configs(cfg, "bogus")
    sc = make_scenario("libero_object", 0, cfg)
    assert set(sc.review_init_states) <= set(cfg.env.deploy_init_states)
    assert len(sc.review_init_states) == 10 and len(sc.test_init_states) == 20
    assert sc.description  # the task's instruction by default


def curve_far_from_the_demo(length: int, offset: float = 10.0) -> np.ndarray:
    """Demo embeddings whose distance to a one-frame rollout at the origin rises from ``offset`` to
    ~``offset`` + 0.02: never inside the paper's band (>= max / 3), always inside the range band."""
    emb = np.zeros((length, DIM), np.float32)
    emb[:, 0] = offset
    emb[:, 1] = np.linspace(0.0, 2.0, length)
    return emb


def test_variants_with_identical_weights_share_one_adaptation_and_its_tests(monkeypatch, tmp_path):
    cfg = tiny_cfg()
    cfg.train.batch_size = 8
    cfg.review.adapt_epochs = 2
    cfg.review.n_test_episodes = 3
    cfg.review.edc_features = "agentview"  # the curves below are raw agentview ones
    theta = tiny_policy(cfg, dim=DIM)
    scenario = make_scenario("libero_object", 0, cfg)
    frames = synthetic_frames(lengths=(60, 45))  # longer than 2 x pad, or the padded block is all of a demo
    failed = EpisodeResult("libero_object", scenario.task_name, 30, False, 1, np.zeros((1, DIM), np.float32))
    data = ReviewData(
        scenario=scenario, review_episodes=[failed], scene_emb=np.zeros(DIM, np.float32),
        lang_emb=np.zeros(384, np.float32), retrieved=[], frames=frames, retrieval_accuracy=1.0, gt_tasks={},
        demo_embs={"demo0": curve_far_from_the_demo(60), "demo1": curve_far_from_the_demo(45)},
        heldout_ids=["demo0"], heldout_frames=synthetic_frames(lengths=(30,), seed=3), heldout_theta_nll=1.5,
    )  # fmt: skip
    calls: list[list[int]] = []

    def fake_tests(source, suite, task, init_states, *args, **kwargs):
        calls.append(list(init_states))
        # Outcomes that depend on the adapted weights, so a wrongly shared result would show.
        policy, _ = load_policy_source(source)
        digest = int(param_digest(policy)[:8], 16)
        return [EpisodeResult(suite, scenario.task_name, s, bool((digest >> n) & 1), 5, np.zeros((5, DIM), np.float32))
                for n, s in enumerate(init_states)]  # fmt: skip

    monkeypatch.setattr("pipeline.review.run.run_episodes", fake_tests)
    rwla, rula, rwla_range = variant_configs(cfg, "band")
    done: dict = {}
    meta = {"algorithm": "er"}
    first = adapt_and_test(theta, meta, data, rwla, None, str(tmp_path), False, done, defaults=cfg.review)
    assert first.method == "ER-RWLA-low_lr" and first.n_no_band == 2 and first.tests_shared_with is None
    second = adapt_and_test(theta, meta, data, rula, None, str(tmp_path), False, done, defaults=cfg.review)
    # No band on any pair: RWLA's weights are RULA's uniform ones, so RULA reuses RWLA's tests.
    assert second.method == "ER-RULA-low_lr" and second.tests_shared_with == "ER-RWLA-low_lr"
    assert second.adapted_successes == first.adapted_successes and second.adapt_losses == first.adapt_losses
    assert len(calls) == 1
    # The held-out NLL is the adapted copy's, shared with the adaptation; theta's is the data's.
    assert (first.heldout_demo_ids, first.heldout_nll_theta) == (["demo0"], 1.5)
    assert np.isfinite(first.heldout_nll_adapted) and second.heldout_nll_adapted == first.heldout_nll_adapted
    # The reused result is what a real adaptation gives (CPU training is deterministic for a seed).
    alone = adapt_and_test(theta, meta, data, rula, None, str(tmp_path), False, None)
    assert alone.tests_shared_with is None and alone.adapted_successes == first.adapted_successes
    assert alone.adapt_losses == first.adapt_losses
    # The range band finds a block on these curves: other weights, its own adaptation and tests.
    third = adapt_and_test(theta, meta, data, rwla_range, None, str(tmp_path), False, done, defaults=cfg.review)
    assert third.method == "ER-RWLA-range-low_lr" and third.n_no_band == 0 and third.tests_shared_with is None
    assert len(calls) == 3
    assert not np.allclose(third.weights["demo0"], first.weights["demo0"])
    # Each result is labelled against the review's own config: where its variant departs from it.
    assert first.default_settings == list(LABEL_SETTINGS)
    assert "weighting" not in second.default_settings and "band_reference" not in third.default_settings
    assert alone.default_settings == list(LABEL_SETTINGS)  # no defaults given: the variant is its own


def test_adaptation_key_changes_with_weights_epochs_and_seed():
    w = {"a": np.ones(5, np.float32), "b": np.ones(3, np.float32)}
    key = adaptation_key(w, 20, 1)
    assert adaptation_key({"b": w["b"].copy(), "a": w["a"].copy()}, 20, 1) == key  # order-free
    assert adaptation_key({**w, "a": np.array([1, 1, 1, 1, 1.001], np.float32)}, 20, 1) != key
    assert adaptation_key(w, 15, 1) != key and adaptation_key(w, 20, 21) != key
    assert adaptation_key({"a": w["a"]}, 20, 1) != key


def test_retrieval_accuracy_metric():
    # review scores retrieval with the store's one metric function on gt_task labels
    label = gt_task_label("libero_object", "t0")
    assert retrieval_accuracy([label, "libero_object/t1", label, "libero_goal/t0"], label) == 0.5


def _record_short_demos(suite, task, inits, n_steps, encoder, lang_encoder, rng):
    """Short real-sim trajectories with small random actions, encoded like ingested demos."""
    from pipeline.sim.envs import LiberoEnv  # local: LIBERO's simulator, only the slow sim tests need it

    demos = []
    with LiberoEnv(suite, task) as env:
        for i in inits:
            obs = env.reset(i)
            observations, actions = [], []
            for _ in range(n_steps):
                action = np.concatenate([0.3 * rng.standard_normal(6), [-1.0]])
                observations.append(obs)
                actions.append(action)
                obs = env.step(action)
            images = np.stack([o.agentview_rgb for o in observations] + [o.eye_in_hand_rgb for o in observations])
            emb = encoder.encode(images)
            desc = env.task.language
            demos.append(
                EncodedDemo(
                    content_hash=hashlib.sha256(f"{suite}/{task}/{i}".encode()).hexdigest(),
                    description=desc,
                    language_emb=lang_encoder.encode([desc])[0],
                    agentview_emb=emb[:n_steps], eye_in_hand_emb=emb[n_steps:],
                    joint_states=np.stack([o.joint_states for o in observations]),
                    gripper_states=np.stack([o.gripper_states for o in observations]),
                    ee_pos=np.stack([o.ee_pos for o in observations]),
                    ee_ori=np.stack([o.ee_ori for o in observations]),
                    actions=np.stack(actions), stage=0, source_file="test", source_demo=f"demo_{i}",
                    suite=suite, gt_task=f"{suite}/{env.task.name}",
                    image_encoder_id=encoder.encoder_id, language_encoder_id=lang_encoder.encoder_id,
                )  # fmt: skip
            )
    return demos


@pytest.mark.slow
@pytest.mark.sim
def test_review_end_to_end_in_the_real_simulator(tmp_path):
    from models.encoders import get_image_encoder, get_language_encoder  # local: real encoder weights, sim test only

    cfg = tiny_cfg(step_cap=20)
    cfg.run_dir = str(tmp_path / "run")
    cfg.train.batch_size = 16
    cfg.review.n_review_rollouts = 2
    cfg.review.k = 2
    cfg.review.max_failed_rollouts = 2
    cfg.review.adapt_epochs = 1
    cfg.review.n_test_episodes = 2
    cfg.review.n_workers = 1
    encoder = get_image_encoder(cfg.encoder.image_encoder, num_threads=1)
    lang = get_language_encoder()
    rng = np.random.default_rng(0)
    demos = _record_short_demos("libero_object", 0, [0, 1], 20, encoder, lang, rng)
    demos += _record_short_demos("libero_object", 1, [0], 20, encoder, lang, rng)
    store = MemoryStore.open(str(tmp_path / "memory"))
    for d in demos:
        assert store.add_demo(d)
    memory = store.choose_memory(store.demo_ids(), n_per_stage=3)  # the run's M

    # theta: a tiny policy trained for 2 epochs on the memory.
    theta = tiny_policy(cfg, dim=encoder.dim)
    frames = store.load_frames(memory)
    train_epochs(theta, WindowDataset(frames, cfg.policy.history), cfg.train, 2, np.random.default_rng(0), progress=False)
    theta.eval()
    ckpt = save_checkpoint(tmp_path / "theta.pt", theta, image_encoder_id=encoder.encoder_id, algorithm="er")
    source = str(ckpt)
    theta_bytes = ckpt.read_bytes()
    digest = param_digest(theta)

    scenario = make_scenario("libero_object", 0, cfg)
    variants = variant_configs(cfg, "rula")
    with RolloutPool(1) as pool:
        first = review_variants(source, store, scenario, cfg, variants, pool=pool, progress=False, memory_ids=memory)
        second = review_variants(source, store, scenario, cfg, variants[:1], pool=pool, progress=False,
                                 memory_ids=memory)
        lora = lora_reference(source, store, "libero_object", 0, cfg, pool=pool, progress=False)
    assert lora.method == "LoRA-FT" and len(lora.adapted_successes) == 2 and lora.start_digest == digest
    rwla, rula = first
    for res in (rwla, rula, second[0]):
        assert isinstance(res, ReviewResult)
        assert res.start_digest == digest  # every scenario starts from theta
        assert len(res.review_successes) == 2 and len(res.adapted_successes) == 2
        assert res.base_successes is not None and len(res.base_successes) == 2
        assert res.test_init_states == list(scenario.test_init_states)
        assert len(res.retrieved_ids) == 2 and 0.0 <= res.retrieval_accuracy <= 1.0
        gt = store.gt_tasks_for_metrics(res.retrieved_ids)
        assert res.retrieval_accuracy == pytest.approx(np.mean([g.endswith(scenario.task_name) for g in gt]))
        for demo_id, w in res.weights.items():
            assert w.mean() == pytest.approx(1.0, rel=1e-5) and w.max() <= cfg.review.clip_max + 1e-6
        assert res.wall_s["adaptation"] > 0
    assert (rwla.method, rula.method) == ("ER-RWLA-agentview_rel-low_lr", "ER-RULA-low_lr")
    for w in rula.weights.values():
        np.testing.assert_array_equal(w, 1.0)
    # Same rollouts and retrieval shared by the variants; the base tests too.
    assert rwla.retrieved_ids == rula.retrieved_ids and rwla.base_successes == rula.base_successes
    assert ckpt.read_bytes() == theta_bytes
    assert param_digest(theta) == digest
    # Results round-trip to disk for the report.
    path = rwla.write(tmp_path / "out")
    loaded = load_review_results(tmp_path / "out", ReviewConfig())
    assert len(loaded) == 1 and loaded[0]["method"] == rwla.method
    assert json.loads(path.read_text())["adapted_asr"] == rwla.adapted_asr
    with np.load(path.with_suffix(".npz")) as arrays:
        assert {f"weights/{d}" for d in rwla.weights} <= set(arrays.files)


# ------------------------------------------------------------------------------------------------
# LoRA-FT reference
# ------------------------------------------------------------------------------------------------


def test_lora_starts_from_the_pretrained_function_and_trains_only_adapters_and_head():
    cfg = tiny_cfg()
    cfg.train.batch_size = 8
    cfg.review.lora_epochs = 2
    pretrained = tiny_policy(cfg, dim=DIM)
    digest = param_digest(pretrained)
    frames = synthetic_frames()
    batch = WindowDataset(frames, cfg.policy.history).batch(np.arange(10))
    tuned = apply_lora(pretrained, cfg.review.lora_rank, cfg.review.lora_alpha).eval()
    with torch.no_grad():
        a, b = pretrained(batch), tuned(batch)
    torch.testing.assert_close(a.means, b.means)  # B = 0: the same function at the start
    assert 0 < count_trainable(tuned) < count_trainable(pretrained)
    assert all(p.requires_grad for p in tuned.head.parameters())
    assert not any(p.requires_grad for p in tuned.blocks[0].mlp.parameters())
    qkv = tuned.blocks[0].attn.qkv
    assert isinstance(qkv, LoRALinear) and len(qkv.slices) == 2

    merged, losses = lora_finetune(pretrained, frames, cfg, seed=3)
    assert len(losses) == 2 and param_digest(pretrained) == digest
    hd = cfg.policy.n_heads * cfg.policy.head_dim
    w0 = pretrained.blocks[0].attn.qkv.weight
    w1 = merged.blocks[0].attn.qkv.weight
    assert torch.equal(w0[hd : 2 * hd], w1[hd : 2 * hd])  # k untouched
    assert not torch.equal(w0[:hd], w1[:hd])  # q adapted
    assert torch.equal(pretrained.blocks[0].mlp[0].weight, merged.blocks[0].mlp[0].weight)  # frozen
    assert not torch.equal(pretrained.head.means.weight, merged.head.means.weight)  # head tuned
    # Merging is exact: the merged plain policy computes what the adapted one does.
    tuned2 = apply_lora(pretrained, 2, 4.0, seed=1)
    with torch.no_grad():
        for p in tuned2.parameters():
            if p.requires_grad:
                p.add_(0.05 * torch.randn_like(p))
        tuned2.eval()
        torch.testing.assert_close(tuned2(batch).means, merge_lora(tuned2)(batch).means, rtol=1e-4, atol=1e-5)


def six_demo_store(path, gt_tasks, rng, length: int = 5):
    """A store of ``len(gt_tasks)`` random 5-frame demos of stage 0 with these ground-truth labels."""
    store = MemoryStore.open(str(path))
    for i, gt in enumerate(gt_tasks):
        t = length
        store.add_demo(EncodedDemo(
            content_hash=hashlib.sha256(str(i).encode()).hexdigest(), description="d",
            language_emb=rng.standard_normal(384).astype(np.float32),
            agentview_emb=rng.standard_normal((t, DIM)).astype(np.float32),
            eye_in_hand_emb=rng.standard_normal((t, DIM)).astype(np.float32),
            joint_states=np.zeros((t, 7)), gripper_states=np.zeros((t, 2)), ee_pos=np.zeros((t, 3)),
            ee_ori=np.zeros((t, 3)), actions=np.zeros((t, 7)), stage=0, source_file="f", source_demo=f"demo_{i}",
            suite="libero_object", gt_task=gt, image_encoder_id="e", language_encoder_id="l",
        ))  # fmt: skip
    return store


def test_heldout_demos_are_the_deployment_tasks_demos_outside_memory(tmp_path):
    store = six_demo_store(tmp_path / "mem", ["libero_object/t", "libero_object/u"] * 3, np.random.default_rng(1))
    ids = store.demo_ids()
    labels = dict(zip(ids, store.gt_tasks_for_metrics(ids)))
    of_t = sorted(d for d in ids if labels[d] == "libero_object/t")
    # The run's M decides (the store records none: several runs share it).
    assert heldout_demo_ids(store, of_t[:1], "libero_object/t") == of_t[1:]
    of_u = [d for d in ids if labels[d] == "libero_object/u"]
    assert heldout_demo_ids(store, of_u, "libero_object/t") == of_t  # M holds only task u
    assert heldout_demo_ids(store, ids, "libero_object/t") == []
    assert heldout_demo_ids(store, of_u, "libero_object/nope") == []
    with pytest.raises(StoreError, match="pass memory_ids="):
        heldout_demo_ids(store, None, "libero_object/t")
    # The NLL on them is dataset_nll over their windows, None without frames.
    cfg = tiny_cfg()
    policy = tiny_policy(cfg, dim=DIM)
    frames = store.load_frames(of_t)
    assert frames_nll(policy, frames) == dataset_nll(policy, WindowDataset.for_policy(frames, policy.cfg, None))
    assert frames_nll(policy, None) is None


def test_retrieval_searches_the_reviewed_runs_memory(tmp_path):
    rng = np.random.default_rng(0)
    store = six_demo_store(tmp_path / "mem", ["libero_object/t"] * 6, rng)
    ids = store.demo_ids()
    scene, lang = rng.standard_normal(DIM).astype(np.float32), rng.standard_normal(384).astype(np.float32)
    # Two runs' Ms in one store: each review searches exactly its own M with the store's LanceDB
    # search (prefiltered to the M's ids), which equals exact numpy D_R over that M.
    versions = store.tables.demos().version
    for run_m in (ids[:3], ids[2:]):
        found, path = retrieve_from_memory(store, run_m, scene, lang, 2, 1.0, 0.5)
        assert path == "store" and found == store.retrieve(scene, lang, k=2, alpha_v=1.0, alpha_l=0.5, among=run_m)
        frames = store.load_frames(run_m)
        keys = np.stack([frames.agentview[frames.demo_id == d][0] for d in run_m])
        langs = np.stack([frames.language[d] for d in run_m])
        assert found == brute_force_top_k(run_m, keys, langs, scene, lang, 2, 1.0, 0.5)
    assert store.tables.demos().version == versions  # the store is never written
    with pytest.raises(StoreError, match="not in the store"):
        retrieve_from_memory(store, ["demo-nope"], scene, lang, 2, 1.0, 0.5)
    # Without the run's M (a policy module, a checkpoint without its resume.pt) the review refuses
    # up front, in one line that says what to pass; an empty M or one the store lacks, too.
    for refuse in (lambda: check_memory_not_empty(store, None, "task t"), lambda: memory_keys(store, None),
                   lambda: retrieve_from_memory(store, None, scene, lang, 2, 1.0, 0.5)):
        with pytest.raises(StoreError, match="pass memory_ids=") as info:
            refuse()
        assert "\n" not in str(info.value)
    with pytest.raises(StoreError, match="empty"):
        check_memory_not_empty(store, [], "task t")
    with pytest.raises(StoreError, match="not in the store.*demo-nope"):
        check_memory_not_empty(store, [ids[0], "demo-nope"], "task t")
    check_memory_not_empty(store, ids[:2], "task t")
    # The run's M is read from the resume checkpoint next to a stage checkpoint.
    cfg = tiny_cfg()
    save_checkpoint(tmp_path / "ck" / "resume.pt", tiny_policy(cfg, dim=DIM), lifelong={"memory_ids": ids[1:3]})
    assert run_memory_ids(tmp_path / "ck" / "stage_00.pt") == sorted(ids[1:3])
    assert run_memory_ids(tmp_path / "elsewhere" / "stage_00.pt") is None


def test_band_note_counts_compared_pairs_and_says_uniform_when_none_were():
    rng = np.random.default_rng(0)
    demos = {f"d{i}": rng.normal(size=(30, 8)) for i in range(2)}
    failed = [rng.normal(size=(25, 8)) for _ in range(3)]
    rwla = {d: demo_weighting(e, failed, ReviewConfig(weighting="rwla")) for d, e in demos.items()}
    missing = sum(w.n_no_band for w in rwla.values())
    assert band_note(rwla) == f"{missing}/6 demo/rollout pairs without a band"
    rula = {d: demo_weighting(e, failed, ReviewConfig(weighting="rula")) for d, e in demos.items()}
    assert band_note(rula) == "uniform weights (no demo/rollout pair compared)"
    # RWLA with no failed rollout compares nothing either: its weights are uniform
    no_failures = {d: demo_weighting(e, [], ReviewConfig(weighting="rwla")) for d, e in demos.items()}
    assert band_note(no_failures) == "uniform weights (no demo/rollout pair compared)"


# ------------------------------------------------------------------------------------------------
# How the local adaptation starts (issue 17): the paper's fresh AdamW and the alternatives
# ------------------------------------------------------------------------------------------------


def test_prewarmed_moments_leave_the_weights_and_carried_moments_keep_the_configs_rate():
    cfg = tiny_cfg()
    cfg.train.batch_size = 8
    policy = tiny_policy(cfg, dim=DIM)
    ds = WindowDataset(synthetic_frames(), cfg.policy.history)
    digest = param_digest(policy)
    state = prewarm_moments(policy, ds, cfg.train, 5, np.random.default_rng(0))
    assert param_digest(policy) == digest
    steps = {float(s["step"]) for s in state["state"].values()}
    assert steps == {5.0}
    assert all(float(s["exp_avg_sq"].abs().sum()) > 0 for s in state["state"].values())
    # Loading moments keeps them but takes the learning rate and betas from the config.
    opt = make_optimizer(policy, cfg.train)
    state["param_groups"][0]["lr"] = 3e-7
    load_optimizer_moments(opt, state, cfg.train)
    assert opt.param_groups[0]["lr"] == cfg.train.lr and float(next(iter(opt.state.values()))["step"]) == 5.0
    with pytest.raises(ValueError, match="does not fit"):
        load_optimizer_moments(make_optimizer(tiny_policy(tiny_cfg(), dim=DIM + 1), cfg.train), state, cfg.train)
    # The reference NLL: the unweighted mean over every window and step, in eval mode.
    batch = ds.batch(np.arange(len(ds)))
    with torch.no_grad():
        lp = policy.eval()(batch).log_prob(batch["actions"])
        hand = float(-(lp * (~batch["pad_mask"])).sum() / (~batch["pad_mask"]).sum())
    policy.train()
    assert dataset_nll(policy, ds, batch_size=7) == pytest.approx(hand, rel=1e-5) and policy.training


@pytest.mark.parametrize("start", ["fresh", "warmup", "low_lr", "prewarmed", "carried"])
def test_every_adaptation_start_adapts_a_copy_and_reports_theta_and_epoch_nlls(start):
    cfg = tiny_cfg()
    cfg.train.batch_size = 8
    cfg.review = dataclasses.replace(cfg.review, adapt_start=start, adapt_warmup_steps=3, adapt_prewarm_steps=2)
    theta = tiny_policy(cfg, dim=DIM)
    digest = param_digest(theta)
    weights = {"demo0": np.ones(14, np.float32), "demo1": np.ones(9, np.float32)}
    carried = make_optimizer(theta, cfg.train).state_dict() if start == "carried" else None
    out = adapt(theta, synthetic_frames(), weights, cfg, 2, seed=1, carried_optimizer_state=carried)
    assert param_digest(theta) == digest and param_digest(out.policy) != digest
    assert len(out.losses) == 2 and all(np.isfinite([out.theta_nll, out.nll_first_epoch, out.nll_last_epoch]))
    assert len(out.step_losses) >= 2 and np.mean(out.step_losses) == pytest.approx(np.mean(out.losses), rel=1e-9)
    train = adaptation_train_config(cfg)
    assert (train.warmup_steps, train.lr) == {"warmup": (3, cfg.train.lr), "low_lr": (0, 1e-5)}.get(start, (0, cfg.train.lr))
    if start == "carried":
        with pytest.raises(Exception, match="resume.pt"):
            adapt(theta, synthetic_frames(), weights, cfg, 1, seed=1)


def test_review_modes_are_checked_when_the_config_is_built():
    for field, bad in (("adapt_start", "hot"), ("edc_features", None), ("weight_norm", "l2"), ("band_reference", "min"),
                       ("rollout_inference", "greedy"), ("adapt_prewarm_steps", 0), ("adapt_low_lr", 0.0)):  # fmt: skip
        if bad is None:
            continue
        with pytest.raises(ValueError, match=f"review.{field}"):
            dataclasses.replace(ReviewConfig(), **{field: bad})


def test_powered_and_start_sweeps_and_their_names_and_directories(tmp_path):
    cfg = RunConfig()
    cfg.review = dataclasses.replace(cfg.review, edc_features="eye_in_hand")
    arms = variant_configs(cfg, "powered")
    assert [(a.review.weighting, a.review.edc_features, a.review.adapt_start) for a in arms] == [
        ("rwla", "eye_in_hand", "low_lr"), ("rula", "eye_in_hand", "low_lr"), ("rwla", PAPER_EDC_FEATURES, "low_lr"),
        ("rwla", PAPER_EDC_FEATURES, "fresh")]  # fmt: skip
    assert [method_names({"algorithm": "er"}, a)[1] for a in arms] == [
        "ER-RWLA-eye_in_hand-low_lr", "ER-RULA-low_lr", "ER-RWLA-low_lr", "ER-RWLA"]  # only the paper's method is unmarked
    # With the paper's reading configured, the paper-band arm is the first one: not run twice.
    paper_reading = RunConfig()
    paper_reading.review = dataclasses.replace(paper_reading.review, edc_features=PAPER_EDC_FEATURES)
    assert len(variant_configs(paper_reading, "powered")) == 3 and len(variant_configs(RunConfig(), "powered")) == 4
    starts = variant_configs(cfg, "start")
    assert [v.review.adapt_start for v in starts] == ["fresh", "warmup", "low_lr", "prewarmed", "carried"]
    assert method_names({"algorithm": "er"}, starts[3])[1] == "ER-RWLA-eye_in_hand-prewarmed"
    fields = dict(method="ER-RWLA-eye_in_hand", base_method="ER", seed=1, suite="libero_object", task=0, task_name="t",
                  description="d", weighting="rwla", adapt_epochs=20, low_frac=0.125, high_frac=1 / 3, pad=15,
                  review_init_states=[], review_successes=[], retrieved_ids=[], retrieved_distances=[],
                  retrieval_accuracy=1.0, n_failed_used=0, n_no_band=0, test_init_states=[], adapted_successes=[],
                  base_successes=None, adapted_asr=0.0, base_asr=None, start_digest="x",
                  default_settings=list(LABEL_SETTINGS))  # fmt: skip
    res = ReviewResult(**fields, edc_features="eye_in_hand", adapt_start="warmup", weight_norm="l1")
    assert variant_dir(tmp_path, res, "powered").parts[-2] == "e20_lo0.1250_hi0.3333_pad15_eye_in_hand_warmup_l1"
    paper = ReviewResult(**{**fields, "method": "ER-RWLA"})
    assert variant_dir(tmp_path, paper, "powered").parts[-2] == "e20_lo0.1250_hi0.3333_pad15"


def test_l1_weights_sum_to_one_per_demo():
    cfg = dataclasses.replace(ReviewConfig(), weight_norm="l1", band_reference="range")
    demo = curve_far_from_the_demo(60)
    w = selective_weights(demo, [np.zeros((1, DIM), np.float32)], cfg)
    assert w.sum() == pytest.approx(1.0) and w.max() > w.min()
    uniform = selective_weights(demo, [], dataclasses.replace(cfg, weighting="rula"))
    np.testing.assert_allclose(uniform, 1 / 60)


def test_collected_reviews_walk_every_checkpoint_and_task_with_feature_stats(monkeypatch, tmp_path):
    cfg = tiny_cfg()
    cfg.run_dir = str(tmp_path / "run")
    assert review_episode_cache(cfg).directory == tmp_path / "run" / "review" / "episodes"
    ckpts = [str(save_checkpoint(tmp_path / f"s{i}.pt", tiny_policy(cfg, dim=DIM, seed=i))) for i in (1, 2)]
    seen = []

    def fake_collect(source, store, scenario, cfg_, pool, progress=True, memory_ids=None):
        seen.append((source.path, scenario.task))
        return ReviewData(scenario=scenario, review_episodes=[], scene_emb=np.zeros(DIM), lang_emb=np.zeros(384),
                          retrieved=[], demo_embs={}, frames=synthetic_frames(), retrieval_accuracy=1.0, gt_tasks={})

    monkeypatch.setattr("pipeline.review.run.collect_review", fake_collect)
    with RolloutPool(1) as pool:
        out = list(collected_reviews(ckpts, None, cfg, [0, 2], pool))
    assert [(c, s.task) for c, _, s, _ in out] == [(ckpts[0], 0), (ckpts[0], 2), (ckpts[1], 0), (ckpts[1], 2)]
    assert len(seen) == 4 and all(set(d.stats) == {"agentview", "eye_in_hand"} for *_, d in out)


def test_retrieval_alphas_scale_each_term_over_the_runs_memory(tmp_path):
    rng = np.random.default_rng(1)
    store = MemoryStore.open(str(tmp_path / "mem"))
    for i in range(5):
        store.add_demo(EncodedDemo(
            content_hash=hashlib.sha256(str(i).encode()).hexdigest(), description="d",
            language_emb=(lambda v: v / np.linalg.norm(v))(rng.standard_normal(384)).astype(np.float32),  # as MiniLM
            agentview_emb=(10 * rng.standard_normal((4, DIM))).astype(np.float32),
            eye_in_hand_emb=rng.standard_normal((4, DIM)).astype(np.float32),
            joint_states=np.zeros((4, 7)), gripper_states=np.zeros((4, 2)), ee_pos=np.zeros((4, 3)),
            ee_ori=np.zeros((4, 3)), actions=np.zeros((4, 7)), stage=0, source_file="f", source_demo=f"demo_{i}",
            suite="libero_goal", gt_task="libero_goal/t", image_encoder_id="e", language_encoder_id="l",
        ))  # fmt: skip
    ids = store.demo_ids()
    run_m = ids[1:4]
    paper = dataclasses.replace(ReviewConfig(), retrieval_distance="paper")
    assert retrieval_alphas(store, run_m, "libero_goal", paper) == (0.5, 1.0)
    got_ids, keys, langs = memory_keys(store, run_m)
    assert got_ids == sorted(run_m) and keys.shape == (3, DIM) and langs.shape == (3, 384)
    scaled = retrieval_alphas(store, run_m, "libero_goal", ReviewConfig())
    assert ReviewConfig().retrieval_distance == "scaled"
    assert scaled == pytest.approx(scale_aware_weights(keys, langs, 0.5, 1.0))
    assert scaled[1] / scaled[0] > 10  # the language term counts again next to distances ~10x larger
    assert retrieval_alphas(store, run_m[:1], "libero_goal", ReviewConfig()) == (0.5, 1.0)  # one demo: no spread


def test_the_default_adaptation_start_refines_theta_instead_of_restarting():
    """Issue 17: a fresh AdamW at lr 1e-4 throws a converged base off its own demos (every weight
    moves by ~lr on the first step); the default start (lr ``adapt_low_lr``, docs/review.md) moves
    no weight by more than that on its first step, the paper's ``fresh`` by ten times more."""


    assert ReviewConfig().adapt_start == "low_lr"
    cfg = tiny_cfg()
    cfg.train.batch_size = 64  # one step per epoch over the 23 windows
    theta = tiny_policy(cfg, dim=DIM)
    before = {k: v.clone() for k, v in theta.state_dict().items()}
    weights = {"demo0": np.ones(14, np.float32), "demo1": np.ones(9, np.float32)}
    moved = {}
    for start in ("low_lr", "fresh"):
        c = dataclasses.replace(cfg, review=dataclasses.replace(cfg.review, adapt_start=start))
        out = adapt(theta, synthetic_frames(), weights, c, 1, seed=1)
        assert len(out.step_losses) == 1
        moved[start] = max(float((v - before[k]).abs().max()) for k, v in out.policy.state_dict().items()
                           if v.is_floating_point())
    assert 0 < moved["low_lr"] <= 1.05 * cfg.review.adapt_low_lr
    assert moved["fresh"] > 5 * cfg.review.adapt_low_lr


def test_finished_results_find_every_variants_json_from_the_same_weights_and_settings(tmp_path):
    cfg = RunConfig(seed=21)
    scenario = make_scenario("libero_object", 0, cfg)
    arms = variant_configs(cfg, "rula")
    meta = {"algorithm": "er"}
    assert finished_results(tmp_path, arms, meta, "abc", scenario, "rula") is None
    for arm in arms:
        r = arm.review
        res = ReviewResult(
            method=method_names(meta, arm)[1], base_method="ER", seed=21, suite="libero_object", task=0,
            task_name=scenario.task_name, description="d", weighting=r.weighting, adapt_epochs=r.adapt_epochs,
            low_frac=r.low_frac, high_frac=r.high_frac, pad=r.pad, review_init_states=list(scenario.review_init_states),
            review_successes=[], retrieved_ids=[f"d{i}" for i in range(r.k)], retrieved_distances=[],
            retrieval_accuracy=1.0, n_failed_used=0, n_no_band=0, test_init_states=list(scenario.test_init_states),
            adapted_successes=[], base_successes=None, adapted_asr=0.0, base_asr=None, start_digest="abc",
            band_reference=r.band_reference, edc_features=r.edc_features, weight_norm=r.weight_norm,
            adapt_start=r.adapt_start, retrieval_distance=r.retrieval_distance,
            default_settings=default_settings(review_settings(r), cfg.review),
        )  # fmt: skip
        # the directory a config predicts is the one its result is written to
        assert variant_dir(tmp_path, res, "rula") == variant_dir(tmp_path, r, "rula", res.method, 21)
        res.write(variant_dir(tmp_path, res, "rula"))
        if arm is arms[0]:
            assert finished_results(tmp_path, arms, meta, "abc", scenario, "rula") is None  # RULA still missing
    found = finished_results(tmp_path, arms, meta, "abc", scenario, "rula")
    assert [d["weighting"] for _, d in found] == ["rwla", "rula"]
    assert [path.parent for path, _ in found] == [variant_dir(tmp_path, a.review, "rula", method_names(meta, a)[1], 21)
                                                  for a in arms]
    assert finished_results(tmp_path, arms, meta, "other weights", scenario, "rula") is None
    changed = [dataclasses.replace(a, review=dataclasses.replace(a.review, retrieval_distance="paper")) for a in arms]
    assert finished_results(tmp_path, changed, meta, "abc", scenario, "rula") is None
    # results of full-profile episodes (these record no image id: from before profiles) are not
    # a lowpoly review's
    lowpoly = [copy.deepcopy(a) for a in arms]
    for a in lowpoly:
        a.env.render_profile = "lowpoly"
    assert finished_results(tmp_path, lowpoly, meta, "abc", scenario, "rula") is None
    with pytest.raises(Exception, match="method and the seed"):
        variant_dir(tmp_path, cfg.review, "rula")


# ------------------------------------------------------------------------------------------------
# Result labels: stored at write time, inferred only for files written before they existed
# ------------------------------------------------------------------------------------------------


def _labelled_result(**settings):
    """A result summary (as written) with the default settings unless ``settings`` says otherwise."""
    r = ReviewConfig()
    fields = dict(method="ER-RWLA", base_method="ER", seed=1, suite="libero_object", task=0, task_name="t",
                  description="d", weighting=r.weighting, adapt_epochs=r.adapt_epochs, low_frac=r.low_frac,
                  high_frac=r.high_frac, pad=r.pad, review_init_states=[], review_successes=[], retrieved_ids=[],
                  retrieved_distances=[], retrieval_accuracy=1.0, n_failed_used=0, n_no_band=0, test_init_states=[],
                  adapted_successes=[], base_successes=None, adapted_asr=0.0, base_asr=None, start_digest="x",
                  band_reference=r.band_reference)  # fmt: skip
    fields.update(settings)
    return ReviewResult(**fields, default_settings=default_settings(fields, r))


def test_a_new_result_keeps_its_stored_label_when_the_defaults_change(tmp_path):
    at_defaults, longer = _labelled_result(task_name="a"), _labelled_result(task_name="b", adapt_epochs=25)
    assert at_defaults.default_settings == list(LABEL_SETTINGS)
    assert longer.default_settings == [s for s in LABEL_SETTINGS if s != "adapt_epochs"]
    for res in (at_defaults, longer):
        res.write(tmp_path)
    # Tomorrow's defaults (25 epochs, another band) relabel nothing that was written with a label.
    changed = dataclasses.replace(ReviewConfig(), adapt_epochs=25, band_reference="range", low_frac=0.2)
    loaded = {d["task_name"]: d for d in load_review_results(tmp_path, changed)}
    assert loaded["a"]["default_settings"] == at_defaults.default_settings
    assert loaded["b"]["default_settings"] == longer.default_settings
    # Every JSON field of before is still written, the label beside them.
    data = json.loads((tmp_path / "a.json").read_text())
    assert set(data) == {f.name for f in dataclasses.fields(ReviewResult)} - {"weights", "edm_example"}


def test_a_legacy_result_file_gets_the_label_the_report_always_gave_it(tmp_path):
    for name, settings in {"same": {}, "epochs": {"adapt_epochs": 15}, "rula": {"weighting": "rula"},
                           "close": {"low_frac": 1 / 8 + 1e-12}, "range": {"band_reference": "range"}}.items():  # fmt: skip
        data = _labelled_result(task_name=name, **settings).summary()
        del data["default_settings"]  # written before results carried a label
        if name == "same":
            del data["band_reference"]  # older still: a missing band is the paper's "max"
        (tmp_path / f"{name}.json").write_text(json.dumps(data))
    (tmp_path / "other.json").write_text(json.dumps({"not": "a result"}))
    today = ReviewConfig()
    loaded = {d["task_name"]: d["default_settings"] for d in load_review_results(tmp_path, today)}
    assert loaded == {
        "same": list(LABEL_SETTINGS),
        "epochs": [s for s in LABEL_SETTINGS if s != "adapt_epochs"],
        "rula": [s for s in LABEL_SETTINGS if s != "weighting"],
        "close": list(LABEL_SETTINGS),  # fractions compare with math.isclose, as the report did
        "range": [s for s in LABEL_SETTINGS if s != "band_reference"],
    }
    # The legacy label follows the defaults it is given (the report's), as the report's comparison did.
    other = dataclasses.replace(today, adapt_epochs=15)
    assert "adapt_epochs" in load_review_result(tmp_path / "epochs.json", other)["default_settings"]
    assert load_review_result(tmp_path / "other.json", today) is None
