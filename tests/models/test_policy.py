"""The policy, its GMM head and loss, the training windows, inference and checkpoints."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from models.inputs import window_offsets
from models.policy import NORMALIZED_INPUTS, GMM, BCTransformerPolicy, PolicyRunner, attention_mask, weighted_nll
from pipeline.core.config import PolicyConfig, TrainConfig
from pipeline.core.errors import CheckpointError, ValidationError
from pipeline.lifelong.checkpoint import (
    architecture_diff,
    load_checkpoint,
    load_policy,
    load_policy_state,
    save_checkpoint,
)
from pipeline.lifelong.data import WindowDataset, concat_batches, synthetic_frame_arrays
from pipeline.lifelong.train import train_epochs, warmup_step

DIM = 24


def tiny_cfg(**kw) -> PolicyConfig:
    base = dict(
        image_embed_dim=16, language_embed_dim=16, proprio_embed_dim=16, input_mlp_hidden=32, history=4,
        n_layers=2, n_heads=2, head_dim=8, mlp_dim=32, gmm_hidden=32, gmm_layers=2, gmm_modes=3, dropout=0.1,
    )
    base.update(kw)
    return PolicyConfig(**base)


def tiny_policy(cfg: PolicyConfig | None = None, seed: int = 0) -> BCTransformerPolicy:
    torch.manual_seed(seed)
    return BCTransformerPolicy(cfg or tiny_cfg(), DIM, DIM, language_dim=384)


@pytest.fixture(scope="module")
def frames():
    return synthetic_frame_arrays([7, 5, 9], np.random.default_rng(0), agentview_dim=DIM, eye_in_hand_dim=DIM)


# ---- windows ------------------------------------------------------------------------------------


def test_window_offsets_pad_at_demo_start():
    offsets, pad = window_offsets(np.array([0, 1, 5]), 3)
    assert pad.tolist() == [[True, True, False], [True, False, False], [False, False, False]]
    assert offsets.tolist() == [[0, 0, 0], [-1, -1, 0], [-2, -1, 0]]


def test_window_dataset_gathers_consecutive_frames(frames):
    ds = WindowDataset(frames, history=4)
    assert len(ds) == 21
    b = ds.batch([0, 3, 8, 20])  # demo 0 frames 0 and 3; demo 1 frame 1; demo 2 frame 8
    # default proprio: joint 7 + gripper 2 + hand position 3
    assert b["agentview"].shape == (4, 4, DIM) and b["proprio"].shape == (4, 4, 12)
    assert b["pad_mask"].tolist() == [[True, True, True, False], [False] * 4, [True, True, False, False], [False] * 4]
    np.testing.assert_array_equal(b["actions"][1].numpy(), frames.actions[0:4])
    np.testing.assert_array_equal(b["actions"][2, 2:].numpy(), frames.actions[7:9])
    np.testing.assert_array_equal(b["agentview"][3].numpy(), frames.agentview[17:21])
    np.testing.assert_array_equal(b["language"][2].numpy(), frames.language["demo-001"])
    single = ds[8]
    assert single["agentview"].shape == (4, DIM)


def test_window_dataset_weights_and_errors(frames):
    w = {"demo-001": np.arange(5, dtype=np.float32)}
    ds = WindowDataset(frames, history=4, weights=w)
    b = ds.batch([11])  # demo 1, frame 4: window frames 1..4
    assert b["weights"][0].tolist() == [1.0, 2.0, 3.0, 4.0]
    assert ds.with_weights(None).batch([11])["weights"][0].tolist() == [1.0] * 4
    with pytest.raises(ValidationError, match="demo-001"):
        WindowDataset(frames, 4, weights={"demo-001": np.ones(3)})
    with pytest.raises(ValidationError, match="not in the dataset"):
        WindowDataset(frames, 4, weights={"nope": np.ones(3)})
    shuffled = synthetic_frame_arrays([4, 4], np.random.default_rng(1), agentview_dim=DIM, eye_in_hand_dim=DIM)
    shuffled.frame_index = shuffled.frame_index[::-1].copy()
    with pytest.raises(ValidationError, match="not contiguous"):
        WindowDataset(shuffled, 4)


def test_concat_batches(frames):
    ds = WindowDataset(frames, 4)
    both = concat_batches(ds.batch([0, 1]), ds.batch([2]))
    assert both["agentview"].shape[0] == 3 and both["language"].shape == (3, 384)


# ---- GMM and loss -------------------------------------------------------------------------------


def test_gmm_log_prob_matches_hand_computation():
    means = torch.tensor([[[0.0, 1.0], [0.5, -0.5]]])  # (1, K=2, A=2)
    scales = torch.tensor([[[1.0, 2.0], [0.5, 0.25]]])
    logits = torch.tensor([[0.3, -0.2]])
    a = torch.tensor([[0.2, 0.4]])
    got = GMM(means, scales, logits).log_prob(a).item()

    def normal(x, m, s):
        return math.exp(-0.5 * ((x - m) / s) ** 2) / (s * math.sqrt(2 * math.pi))

    p = [math.exp(0.3), math.exp(-0.2)]
    p = [v / sum(p) for v in p]
    density = p[0] * normal(0.2, 0.0, 1.0) * normal(0.4, 1.0, 2.0) + p[1] * normal(0.2, 0.5, 0.5) * normal(0.4, -0.5, 0.25)
    assert got == pytest.approx(math.log(density), abs=1e-5)
    assert GMM(means, scales, logits).mode().tolist() == [[0.0, 1.0]]


def test_gmm_head_bounds(frames):
    policy = tiny_policy()
    gmm = policy(WindowDataset(frames, 4).batch(np.arange(6)))
    assert gmm.means.shape == (6, 4, 3, 7) and gmm.logits.shape == (6, 4, 3)
    assert gmm.means.abs().max() < 1 and gmm.scales.min() >= 1e-4


def test_weighted_loss_equals_hand_computation_and_uniform_matches_unweighted(frames):
    policy = tiny_policy().eval()
    ds = WindowDataset(frames, 4)
    batch = ds.batch([0, 2, 9, 15])
    logp = policy(batch).log_prob(batch["actions"])
    valid = ~batch["pad_mask"]
    w = torch.rand(4, 4, generator=torch.Generator().manual_seed(3))
    hand = -(w * logp * valid).sum() / (w * valid).sum()
    assert policy.loss(batch, weights=w).item() == pytest.approx(hand.item(), rel=1e-6)
    unweighted = -logp[valid].mean()
    assert policy.loss(batch).item() == pytest.approx(unweighted.item(), rel=1e-6)
    assert policy.loss(batch, weights=torch.full((4, 4), 2.5)).item() == pytest.approx(unweighted.item(), rel=1e-6)
    # weights carried by the dataset act exactly like weights passed to loss()
    weighted_ds = ds.with_weights({"demo-002": np.linspace(0.1, 3.0, 9)})
    wb = weighted_ds.batch([0, 2, 9, 15])
    assert policy.loss(wb).item() == pytest.approx(policy.loss(batch, weights=wb["weights"]).item(), rel=1e-6)
    assert weighted_nll(logp, batch["pad_mask"], torch.zeros(4, 4)).item() == 0.0


# ---- causality ----------------------------------------------------------------------------------


@pytest.mark.parametrize("tokenization", ["modality", "concat"])
def test_changing_a_later_frame_never_changes_an_earlier_output(frames, tokenization):
    policy = tiny_policy(tiny_cfg(tokenization=tokenization)).eval()
    batch = WindowDataset(frames, 4).batch([5, 18])
    with torch.no_grad():
        before = policy(batch).means
        for t in range(1, 4):
            changed = {k: v.clone() for k, v in batch.items()}
            for key in ("agentview", "eye_in_hand", "proprio"):
                changed[key][:, t] += 5.0
            after = policy(changed).means
            assert torch.equal(after[:, :t], before[:, :t]), f"step < {t} changed"
            assert not torch.allclose(after[:, t], before[:, t])


def test_padding_content_is_invisible(frames):
    policy = tiny_policy().eval()
    batch = WindowDataset(frames, 4).batch([1])  # two padded slots
    changed = {k: v.clone() for k, v in batch.items()}
    changed["agentview"][:, :2] = 100.0
    with torch.no_grad():
        assert torch.allclose(policy(batch).means[:, 2:], policy(changed).means[:, 2:], atol=1e-6)


def test_attention_mask_is_block_causal():
    m = attention_mask(3, 2, torch.tensor([[True, False, False]]))[0, 0]
    # token 2 (step 1) sees step 1 tokens but not the padded step 0; padded tokens see themselves.
    assert m[2].tolist() == [False, False, True, True, False, False]
    assert m[0].tolist() == [True, True, False, False, False, False]
    assert m[5].tolist() == [False, False, True, True, True, True]


# ---- learning and inference ---------------------------------------------------------------------


def test_tiny_policy_overfits_small_dataset():
    torch.manual_seed(0)
    data = synthetic_frame_arrays([12, 12], np.random.default_rng(5), agentview_dim=DIM, eye_in_hand_dim=DIM)
    ds = WindowDataset(data, 4)
    policy = tiny_policy(tiny_cfg(dropout=0.0))
    cfg = TrainConfig(batch_size=8, lr=3e-3, weight_decay=0.0, lr_min=3e-3)
    start = policy.loss(ds.batch(np.arange(len(ds)))).item()
    result = train_epochs(policy, ds, cfg, 60, np.random.default_rng(0), progress=False)
    end = policy.eval().loss(ds.batch(np.arange(len(ds)))).item()
    assert len(result.epoch_losses) == 60 and result.optimizer_state is not None
    assert end < start - 8.0, (start, end)


def test_warmup_scales_the_first_adam_steps_and_leaves_the_schedule_alone():
    # Adam's first update is lr * m_hat / (sqrt(v_hat) + eps): linear in the learning rate, so a
    # warmup step at factor f moves every weight by f x the plain step (for the same gradient).
    moved = {}
    for factor in (1.0, 0.25):
        torch.manual_seed(0)
        layer = torch.nn.Linear(3, 2)
        start = layer.weight.detach().clone()
        opt = torch.optim.AdamW(layer.parameters(), lr=1e-2, weight_decay=0.0)
        layer(torch.ones(4, 3)).pow(2).sum().backward()
        warmup_step(opt, factor)
        moved[factor] = layer.weight.detach() - start
        assert opt.param_groups[0]["lr"] == 1e-2  # put back for the scheduler
    assert torch.allclose(moved[0.25], 0.25 * moved[1.0], rtol=1e-5, atol=1e-9)

    data = synthetic_frame_arrays([12, 12], np.random.default_rng(5), agentview_dim=DIM, eye_in_hand_dim=DIM)
    ds = WindowDataset(data, 4)
    runs = {}
    for warmup in (0, 3):
        policy = tiny_policy(tiny_cfg(dropout=0.0))
        cfg = TrainConfig(batch_size=8, warmup_steps=warmup)
        result = train_epochs(policy, ds, cfg, 3, np.random.default_rng(0), progress=False)
        runs[warmup] = (result, policy)
    # Other first steps; the same per-epoch cosine schedule afterwards (the optimizers' final lr).
    assert runs[0][0].step_losses[0] == runs[3][0].step_losses[0]  # step 1's loss precedes its update
    assert runs[0][0].step_losses[1] != runs[3][0].step_losses[1]
    lrs = [r.optimizer_state["param_groups"][0]["lr"] for r, _ in runs.values()]
    assert lrs[0] == pytest.approx(lrs[1])


def test_policy_runner_matches_the_training_window(frames):
    policy = tiny_policy().eval()
    ds = WindowDataset(frames, 4)
    runner = PolicyRunner(policy, frames.language["demo-002"], 4, "mode", np.random.default_rng(0))
    rows = range(12, 21)  # demo 2, frames 0..8
    for k, row in enumerate(rows):
        action = runner.act(frames.agentview[row], frames.eye_in_hand[row], frames.joint_states[row], frames.gripper_states[row],
                            frames.ee_pos[row])
        with torch.no_grad():
            want = policy(ds.batch([row])).last_step().mode()[0].numpy()
        np.testing.assert_allclose(action, want, atol=1e-6, err_msg=f"step {k}")
    runner.reset()
    assert len(runner.steps) == 0
    sampler = PolicyRunner(policy, frames.language["demo-002"], 4, "sample", np.random.default_rng(7))
    again = PolicyRunner(policy, frames.language["demo-002"], 4, "sample", np.random.default_rng(7))
    args = (frames.agentview[12], frames.eye_in_hand[12], frames.joint_states[12], frames.gripper_states[12],
            frames.ee_pos[12])
    np.testing.assert_array_equal(sampler.act(*args), again.act(*args))
    with pytest.raises(ValidationError, match="proprio key 'ee_pos'"):
        PolicyRunner(tiny_policy(tiny_cfg(proprio_keys=["joint_states", "ee_pos"])), frames.language["demo-002"]).act(
            frames.agentview[12], frames.eye_in_hand[12], frames.joint_states[12], frames.gripper_states[12]
        )


def test_policy_runner_acts_in_eval_mode_and_leaves_the_mode_as_it_was(frames):
    args = (frames.agentview[12], frames.eye_in_hand[12], frames.joint_states[12], frames.gripper_states[12],
            frames.ee_pos[12])
    training = tiny_policy(tiny_cfg(dropout=0.5))  # dropout on: a train-mode pass would differ
    evaluated = tiny_policy(tiny_cfg(dropout=0.5)).eval()
    want = PolicyRunner(evaluated, frames.language["demo-002"], 4, "mode").act(*args)
    assert training.training
    got = PolicyRunner(training, frames.language["demo-002"], 4, "mode").act(*args)
    np.testing.assert_array_equal(got, want)
    assert training.training and all(m.training for m in training.modules())
    # a policy already in eval mode is not walked again (eval()/train() cost ~1.5 ms a step)
    calls = []
    for m in evaluated.modules():
        m.train = lambda mode=True, m=m: calls.append(mode) or m
    PolicyRunner(evaluated, frames.language["demo-002"], 4, "mode").act(*args)
    assert calls == [] and not any(m.training for m in evaluated.modules())


# ---- checkpoints --------------------------------------------------------------------------------


def test_checkpoint_round_trip_and_refusals(tmp_path, frames):
    policy = tiny_policy(seed=3).eval()
    path = save_checkpoint(tmp_path / "p.pt", policy, note="x")
    loaded, meta = load_policy(path)
    batch = WindowDataset(frames, 4).batch([4, 10])
    with torch.no_grad():
        assert torch.equal(loaded(batch).means, policy(batch).means)
    assert meta["note"] == "x"
    other = tiny_policy(tiny_cfg(n_layers=1))
    with pytest.raises(CheckpointError, match="n_layers"):
        load_policy(path, expected_architecture=other.architecture())
    with pytest.raises(CheckpointError, match="different architecture"):
        load_policy_state(other, load_checkpoint(path))
    (tmp_path / "bad.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="unreadable"):
        load_policy(tmp_path / "bad.pt")
    with pytest.raises(CheckpointError, match="does not exist"):
        load_policy(tmp_path / "missing.pt")
    assert not list(tmp_path.glob(".*tmp*"))


def test_training_batches_sample_the_augmented_embeddings():
    data = synthetic_frame_arrays([6, 6], np.random.default_rng(2), agentview_dim=DIM, eye_in_hand_dim=DIM)
    n_aug = 2
    aug_rng = np.random.default_rng(3)
    data.agentview_aug = aug_rng.normal(size=(12, n_aug, DIM)).astype(np.float32)
    data.eye_in_hand_aug = aug_rng.normal(size=(12, n_aug, DIM)).astype(np.float32)
    ds = WindowDataset(data, 4)
    assert ds.n_aug == 2
    plain = ds.batch(np.arange(12))
    np.testing.assert_array_equal(plain["agentview"][:, -1].numpy(), data.agentview)
    augmented = ds.batch(np.arange(12), rng=np.random.default_rng(0))
    rows = ds.window_rows.numpy()
    candidates = np.concatenate([data.agentview[:, None], data.agentview_aug], axis=1)  # (N, 1 + n_aug, D)
    # every slot is the original or one of its own frame's variants, and every variant occurs
    match = (augmented["agentview"].numpy()[:, :, None, :] == candidates[rows]).all(-1)  # (B, T, 1 + n_aug)
    assert match.any(-1).all()
    assert match.any((0, 1)).all()
    again = ds.batch(np.arange(12), rng=np.random.default_rng(0))
    assert torch.equal(again["eye_in_hand"], augmented["eye_in_hand"])
    data.eye_in_hand_aug = None
    with pytest.raises(ValidationError, match="one camera"):
        WindowDataset(data, 4)


def test_deterministic_head_loss_is_half_the_squared_error(frames):
    policy = tiny_policy(tiny_cfg(head="deterministic")).eval()
    batch = WindowDataset(frames, 4).batch([3, 9, 16])
    gmm = policy(batch)
    assert gmm.means.shape[-2] == 1
    valid = ~batch["pad_mask"]
    sq = ((gmm.means[..., 0, :] - batch["actions"]) ** 2).sum(-1)
    want = (0.5 * sq + 3.5 * math.log(2 * math.pi))[valid].mean()
    assert policy.loss(batch).item() == pytest.approx(want.item(), rel=1e-5)
    with pytest.raises(ValidationError, match="policy.head must be one of gmm, deterministic; got 'flow'"):
        tiny_cfg(head="flow")


def test_checkpoint_predating_a_config_field_loads_with_its_default(tmp_path):
    policy = tiny_policy()
    old = policy.architecture()
    del old["policy"]["head"]  # a checkpoint written before PolicyConfig.head existed
    assert architecture_diff(policy.architecture(), old) == []
    assert architecture_diff(tiny_policy(tiny_cfg(head="deterministic")).architecture(), old)


def test_checkpoint_predating_input_normalization_loads_unnormalized(tmp_path):
    """The default became "standardize" after the field existed: a checkpoint without the field
    was made without normalisation (and has no statistics), and loads as such."""
    policy = tiny_policy(tiny_cfg(input_normalization="none")).eval()
    path = save_checkpoint(tmp_path / "old.pt", policy)
    payload = load_checkpoint(path)
    del payload["architecture"]["policy"]["input_normalization"]
    torch.save(payload, path)
    loaded, _ = load_policy(path, expected_architecture=policy.architecture())
    assert loaded.cfg.input_normalization == "none"
    assert PolicyConfig().input_normalization == "standardize"


# ---- input standardisation ----------------------------------------------------------------------


def _frame_inputs(ds: WindowDataset) -> dict[str, torch.Tensor]:
    return {name: getattr(ds, name) for name in NORMALIZED_INPUTS}


def test_standardized_policy_is_invariant_to_an_affine_rescaling_of_its_inputs(tmp_path, frames):
    """Fit on data X or on a*X + b: the same weights give the same outputs on X and on a*X + b,
    and the checkpoint carries the fitted statistics to the loaded policy and its runner."""
    cfg = tiny_cfg(input_normalization="standardize")
    ds = WindowDataset(frames, 4)
    plain, scaled = tiny_policy(cfg, seed=5).eval(), tiny_policy(cfg, seed=5).eval()
    plain.fit_input_normalization(_frame_inputs(ds))
    scale = torch.linspace(0.01, 30.0, DIM)
    shifted = {"agentview": ds.agentview * scale + 4.0, "eye_in_hand": ds.eye_in_hand * 0.005 - 1.0,
               "proprio": ds.proprio * 100.0 + 2.0}
    scaled.fit_input_normalization(shifted)
    assert torch.allclose(plain.proprio_mean, ds.proprio.mean(0))
    batch = ds.batch([3, 8, 19])
    rescaled = dict(batch, agentview=batch["agentview"] * scale + 4.0,
                    eye_in_hand=batch["eye_in_hand"] * 0.005 - 1.0, proprio=batch["proprio"] * 100.0 + 2.0)
    with torch.no_grad():
        assert torch.allclose(plain(batch).means, scaled(rescaled).means, atol=1e-4)
        unfitted = tiny_policy(cfg, seed=5).eval()
        assert not torch.allclose(plain(batch).means, unfitted(batch).means, atol=1e-4)
    loaded, _ = load_policy(save_checkpoint(tmp_path / "n.pt", plain))
    with torch.no_grad():
        assert torch.equal(loaded(batch).means, plain(batch).means)
    runner = PolicyRunner(loaded, frames.language["demo-000"], 4, "mode")
    action = runner.act(frames.agentview[0], frames.eye_in_hand[0], frames.joint_states[0], frames.gripper_states[0],
                        frames.ee_pos[0])
    with torch.no_grad():
        np.testing.assert_allclose(action, plain(ds.batch([0])).last_step().mode()[0].numpy(), atol=1e-6)


def test_standardization_floors_constant_dimensions_and_refuses_bad_input(frames):
    policy = tiny_policy(tiny_cfg(input_normalization="standardize"))
    inputs = _frame_inputs(WindowDataset(frames, 4))
    inputs["proprio"] = inputs["proprio"].clone()
    inputs["proprio"][:, 0] = 0.25  # a joint that never moved
    policy.fit_input_normalization(inputs)
    assert float(policy.proprio_std[0]) == pytest.approx(1e-3)
    with pytest.raises(ValidationError, match="proprio normalization"):
        policy.fit_input_normalization({**inputs, "proprio": inputs["proprio"][:, :3]})
    with pytest.raises(ValidationError, match="policy.input_normalization must be one of none, standardize"):
        tiny_cfg(input_normalization="minmax")
    unnormalized = tiny_policy(tiny_cfg(input_normalization="none"))
    unnormalized.fit_input_normalization(inputs)  # a no-op without standardisation
    assert not any("_mean" in name for name in unnormalized.state_dict())
