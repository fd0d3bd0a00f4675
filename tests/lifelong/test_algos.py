"""The six lifelong algorithms: their defining properties on tiny policies and synthetic embeddings."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from models.policy import BCTransformerPolicy
from pipeline.lifelong.algos import ALGORITHMS, make_algorithm
from pipeline.lifelong.algos.agem import agem_project, flat_grad
from pipeline.lifelong.algos.ewc import EWCConfig, ewc_penalty
from pipeline.lifelong.algos.er import ExperienceReplay
from pipeline.lifelong.algos.packnet import FREE, PackNetConfig, prune_free_weights
from pipeline.core.config import PolicyConfig, TrainConfig
from pipeline.lifelong.data import WindowDataset, synthetic_frame_arrays
from pipeline.core.errors import UnknownNameError, ValidationError

DIM = 16


def tiny_policy(seed: int = 0) -> BCTransformerPolicy:
    torch.manual_seed(seed)
    cfg = PolicyConfig(
        image_embed_dim=8, language_embed_dim=8, proprio_embed_dim=8, input_mlp_hidden=16, history=3,
        n_layers=1, n_heads=2, head_dim=4, mlp_dim=16, gmm_hidden=16, gmm_layers=1, gmm_modes=2,
    )
    return BCTransformerPolicy(cfg, DIM, DIM, language_dim=384)


def stage_data(seed: int, prefix: str, lengths=(8, 6)) -> WindowDataset:
    frames = synthetic_frame_arrays(list(lengths), np.random.default_rng(seed), agentview_dim=DIM,
                                    eye_in_hand_dim=DIM, demo_prefix=prefix)
    return WindowDataset(frames, 3)


TRAIN = TrainConfig(batch_size=4, replay_batch_size=3, lr=1e-3)
#: One post-prune fine-tuning epoch keeps the PackNet tests short.
PACKNET = PackNetConfig(post_prune_epochs=1)


def test_registry_has_the_six_algorithms():
    assert ALGORITHMS.names() == ["agem", "er", "ewc", "multitask", "packnet", "seqft"]
    with pytest.raises(UnknownNameError, match="known: agem"):
        ALGORITHMS.get("lwf")
    flags = {name: (cls.uses_memory, cls.needs_task_id_at_eval, cls.joint_training) for name, cls in
             ((n, ALGORITHMS.get(n)) for n in ALGORITHMS.names())}
    assert flags["er"] == flags["agem"] == (True, False, False)
    assert flags["packnet"] == (False, True, False) and flags["multitask"] == (False, False, True)
    assert flags["seqft"] == flags["ewc"] == (False, False, False)


# ---- AGEM ---------------------------------------------------------------------------------------


def test_agem_projection_removes_conflict_and_leaves_agreement_alone():
    gen = torch.Generator().manual_seed(0)
    for _ in range(20):
        g = torch.randn(50, generator=gen, dtype=torch.float64)
        g_ref = torch.randn(50, generator=gen, dtype=torch.float64)
        projected = agem_project(g, g_ref)
        if torch.dot(g, g_ref) < 0:
            assert torch.dot(projected, g_ref) >= -1e-12
            assert not torch.equal(projected, g)
        else:
            assert torch.equal(projected, g)
    g = torch.tensor([1.0, 0.0])
    assert agem_project(g, torch.tensor([1.0, 1.0])) is g
    assert torch.allclose(agem_project(g, torch.tensor([-1.0, 1.0])), torch.tensor([0.5, 0.5]))


def test_agem_step_gradient_never_opposes_the_memory_gradient():
    policy = tiny_policy()
    # No dropout: the memory gradient computed here must be the one AGEM computes inside.
    policy.eval()
    algo = make_algorithm("agem", policy, TRAIN)
    current, memory = stage_data(1, "cur"), stage_data(2, "mem")
    params = [p for p in policy.parameters() if p.requires_grad]
    for rows in ([0, 1, 2, 3], [5, 6, 7, 8], [9, 10, 11, 12]):
        mem_batch = memory.batch([0, 4, 9])
        policy.zero_grad()
        policy.loss(mem_batch).backward()
        g_ref = flat_grad(params)
        policy.zero_grad()
        algo.backward(policy, current.batch(rows), mem_batch)
        assert torch.dot(flat_grad(params), g_ref) >= -1e-6 * g_ref.norm() ** 2


# ---- EWC ----------------------------------------------------------------------------------------


def test_ewc_penalty_zero_at_anchor_positive_away():
    policy = tiny_policy()
    algo = make_algorithm("ewc", policy, TRAIN)
    assert algo.penalty().item() == 0.0  # no Fisher before the first stage ends
    data = stage_data(3, "a")
    algo.begin_stage(0)
    algo.end_stage(data, np.random.default_rng(0), progress=False)
    assert algo.fisher and all((f >= 0).all() for f in algo.fisher.values())
    assert algo.penalty().item() == 0.0
    with torch.no_grad():
        for p in policy.parameters():
            p.add_(0.01)
    assert algo.penalty().item() > 0
    first = {n: f.clone() for n, f in algo.fisher.items()}
    algo.end_stage(data, np.random.default_rng(0), progress=False)  # online: F <- gamma F + F_new
    name = next(iter(first))
    assert not torch.equal(algo.fisher[name], first[name])
    named = {"w": torch.tensor([1.0, 2.0])}
    assert ewc_penalty(named, {"w": torch.tensor([0.0, 2.0])}, {"w": torch.tensor([3.0, 5.0])}).item() == 3.0


def test_ewc_reads_its_own_section_and_validates_it_when_built():
    policy = tiny_policy()
    assert make_algorithm("ewc", policy, TRAIN).params == EWCConfig()  # the paper's lambda 5e4, gamma 0.9
    algo = make_algorithm("ewc", policy, TRAIN, {"lambda_": 2.0, "gamma": 0.5})
    assert algo.params == EWCConfig(lambda_=2.0, gamma=0.5)
    data = stage_data(3, "a")
    algo.end_stage(data, np.random.default_rng(0), progress=False)
    with torch.no_grad():
        for p in policy.parameters():
            p.add_(0.01)
    batch = data.batch([0, 1, 2])
    policy.eval()  # no dropout: both gradients below see the same network
    policy.zero_grad()
    loss = algo.backward(policy, batch, None)  # returns the NLL; the gradient is of NLL + 2.0 x penalty
    got = [p.grad.clone() for p in policy.parameters()]
    policy.zero_grad()
    (policy.loss(batch) + 2.0 * algo.penalty()).backward()
    assert all(torch.allclose(g, p.grad) for g, p in zip(got, policy.parameters()))
    assert torch.isclose(loss, policy.loss(batch).detach())
    changed = EWCConfig()
    changed.gamma = 3.0  # changed after it was built: the algorithm checks it again
    with pytest.raises(ValidationError, match=r"algorithms.ewc.gamma must be in \[0, 1\]; got 3.0"):
        make_algorithm("ewc", policy, TRAIN, changed)
    with pytest.raises(ValidationError, match="unknown EWCConfig field"):
        make_algorithm("ewc", policy, TRAIN, {"prune_ratio": 0.5})
    with pytest.raises(ValidationError, match="SequentialFinetune has no parameters"):
        make_algorithm("seqft", policy, TRAIN, {"lambda_": 1.0})
    assert make_algorithm("er", policy, TRAIN, None).params is None


# ---- PackNet ------------------------------------------------------------------------------------


def test_prune_keeps_the_largest_free_weights():
    w = torch.tensor([[0.1, -0.9, 0.5, 0.05], [2.0, -0.2, 0.3, 0.0]])
    owner = torch.tensor([[FREE, FREE, FREE, FREE], [0, FREE, FREE, FREE]], dtype=torch.int16)
    new_w, new_owner = prune_free_weights(w, owner, 1, 0.75)
    # 7 free weights, keep round(0.25 * 7) = 2: -0.9 and 0.5; weight of stage 0 untouched.
    assert new_owner.tolist() == [[FREE, 1, 1, FREE], [0, FREE, FREE, FREE]]
    assert torch.equal(new_w, torch.tensor([[0.0, -0.9, 0.5, 0.0], [2.0, 0.0, 0.0, 0.0]]))


def test_packnet_masks_disjoint_and_earlier_weights_bit_identical():
    policy = tiny_policy()
    algo = make_algorithm("packnet", policy, TRAIN, PACKNET)
    rng = np.random.default_rng(0)
    algo.begin_stage(0)
    algo.train_stage(stage_data(4, "s0"), None, 2, rng, progress=False)
    algo.end_stage(stage_data(4, "s0"), rng, progress=False)
    mask0 = algo.stage_mask(0)
    params = dict(policy.named_parameters())
    frozen0 = {n: params[n].detach()[m].clone() for n, m in mask0.items()}
    others0 = {n: p.detach().clone() for n, p in params.items() if n not in mask0}  # biases, norms
    kept = sum(int(m.sum()) for m in mask0.values()) / sum(m.numel() for m in mask0.values())
    assert 0.2 < kept < 0.3

    algo.begin_stage(1)
    algo.train_stage(stage_data(5, "s1"), None, 2, rng, progress=False)
    algo.end_stage(stage_data(5, "s1"), rng, progress=False)
    mask1 = algo.stage_mask(1)
    for n in mask0:
        assert torch.equal(algo.stage_mask(0)[n], mask0[n])
        assert not (mask0[n] & mask1[n]).any()
        assert torch.equal(params[n].detach()[mask0[n]], frozen0[n]), n
    assert any(int(m.sum()) > 0 for m in mask1.values())
    for n, before in others0.items():
        assert torch.equal(params[n].detach(), before), n

    # evaluation for stage 0 zeroes the weights of stage 1 (the task-ID reference)
    net0 = dict(algo.policy_for_stage(0).named_parameters())
    net1 = dict(algo.policy_for_stage(1).named_parameters())
    for n in mask0:
        assert (net0[n].detach()[mask1[n]] == 0).all()
        assert torch.equal(net1[n].detach()[mask1[n]], params[n].detach()[mask1[n]])
    state = algo.state_dict()
    fresh = make_algorithm("packnet", tiny_policy(1), TRAIN, PACKNET)
    fresh.load_state_dict(state)
    assert all(torch.equal(fresh.owner[n], algo.owner[n]) for n in algo.owner)


# ---- ER -----------------------------------------------------------------------------------------


class RecordingER(ExperienceReplay):
    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.memory_rows_per_step: list[int] = []
        self.memory_language: torch.Tensor | None = None

    def combine(self, batch, memory_batch):
        combined = super().combine(batch, memory_batch)
        lang = combined["language"]
        is_memory = (lang[:, None, :] == self.memory_language[None]).all(-1).any(-1)
        self.memory_rows_per_step.append(int(is_memory.sum()))
        return combined


def test_er_every_step_contains_memory_rows():
    policy = tiny_policy()
    algo = RecordingER(policy, TRAIN)
    current, memory = stage_data(6, "cur", (9, 7, 5)), stage_data(7, "mem")
    algo.memory_language = memory.language
    algo.train_stage(current, memory, 2, np.random.default_rng(0), progress=False)
    steps_per_epoch = -(-len(current) // TRAIN.batch_size)
    assert len(algo.memory_rows_per_step) == 2 * steps_per_epoch
    assert all(n == TRAIN.replay_batch_size for n in algo.memory_rows_per_step)
    # an empty memory means plain training, no replay rows
    algo.memory_rows_per_step.clear()
    algo.train_stage(current, None, 1, np.random.default_rng(0), progress=False)
    assert algo.memory_rows_per_step == [0] * steps_per_epoch


def test_seqft_ignores_memory_even_if_offered():
    policy = tiny_policy()
    algo = make_algorithm("seqft", policy, TRAIN)
    seen = []
    original = algo.backward

    def spy(p, batch, memory_batch):
        seen.append(memory_batch)
        return original(p, batch, memory_batch)

    algo.backward = spy
    algo.train_stage(stage_data(8, "cur"), stage_data(9, "mem"), 1, np.random.default_rng(0), progress=False)
    assert seen and all(m is None for m in seen)
