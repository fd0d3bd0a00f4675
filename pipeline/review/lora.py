"""LoRA-FT, the paper's parameter-efficient fine-tuning reference (appendix).

After a multitask pre-training, a copy of the policy is fine-tuned on *all* demos of one target
task with:

- low-rank adapters (LoRA, Hu et al. 2021: ``W x + (alpha / r) B A x``, ``A`` random, ``B`` zero so
  that training starts from the pre-trained function) on every Linear of the input projection MLPs
  (agentview, eye-in-hand, language, proprio: the "encoders' projection layers" of a policy on
  frozen embeddings) and on the query and value projections of every transformer block (the fused
  ``qkv`` Linear gets adapters on its q and v output slices only; k is untouched);
- the GMM head fully fine-tuned;
- everything else frozen.

Training goes through ``pipeline.lifelong.train.train_epochs`` (same optimiser settings; it only optimises
parameters with ``requires_grad``).  ``merge_lora`` folds the adapters back into plain Linear
weights, so the tuned policy is an ordinary ``BCTransformerPolicy`` for rollouts and checkpoints.

This reference uses the task identity to pick its training demos (``task_demo_ids`` reads the
metrics-only ``gt_task`` labels): like PackNet it is a task-ID reference, not a task-agnostic
method.  Constants: ``ReviewConfig.lora_rank``, ``lora_alpha``, ``lora_epochs``.
"""

from __future__ import annotations

import copy
import math
import tempfile
import time
from typing import Sequence

import numpy as np
import torch
from torch import Tensor, nn

from pipeline.core.config import RunConfig
from pipeline.core.errors import ValidationError
from pipeline.lifelong.checkpoint import param_digest
from pipeline.lifelong.data import WindowDataset
from pipeline.lifelong.episode import PolicySource, load_policy_source, save_policy_module, worker_meta
from pipeline.lifelong.rollout import RolloutPool, run_episodes, success_rate
from pipeline.lifelong.train import train_epochs
from pipeline.review.adapt import scenario_seed
from pipeline.review.results import ReviewResult, default_settings, make_scenario

#: The policy's input projection MLPs (names of BCTransformerPolicy attributes).
INPUT_PROJECTIONS: tuple[str, ...] = ("agentview_mlp", "eye_in_hand_mlp", "language_mlp", "proprio_mlp")


class LoRALinear(nn.Module):
    """A frozen ``nn.Linear`` plus rank-``r`` adapters on chosen output slices.

    ``slices``: half-open output ranges ``(start, stop)`` that get an adapter each (default: all
    outputs).  Outputs outside every slice are exactly the base layer's.
    """

    def __init__(self, base: nn.Linear, rank: int, alpha: float, slices: Sequence[tuple[int, int]] | None = None,
                 generator: torch.Generator | None = None) -> None:  # fmt: skip
        super().__init__()
        if rank < 1:
            raise ValidationError(f"LoRA rank must be >= 1; got {rank}")
        self.base = base
        for p in self.base.parameters():
            p.requires_grad_(False)
        self.rank, self.scale = int(rank), float(alpha) / float(rank)
        self.slices = sorted(tuple(map(int, s)) for s in (slices or [(0, base.out_features)]))
        previous = 0
        for start, stop in self.slices:
            if not previous <= start < stop <= base.out_features:
                raise ValidationError(f"LoRA slices {self.slices} must be disjoint ranges in 0..{base.out_features}")
            previous = stop
        self.lora_A = nn.ParameterList()
        self.lora_B = nn.ParameterList()
        for start, stop in self.slices:
            a = torch.empty(self.rank, base.in_features)
            # Kaiming-uniform A as in the LoRA reference implementation; B = 0.
            bound = 1.0 / math.sqrt(base.in_features)
            a.uniform_(-bound, bound, generator=generator)
            self.lora_A.append(nn.Parameter(a))
            self.lora_B.append(nn.Parameter(torch.zeros(stop - start, self.rank)))

    def delta_weight(self) -> Tensor:
        """The adapters as one (out, in) weight update: ``scale * B A`` placed on their slices."""
        delta = torch.zeros_like(self.base.weight)
        for (start, stop), a, b in zip(self.slices, self.lora_A, self.lora_B):
            delta[start:stop] = self.scale * (b @ a)
        return delta

    def forward(self, x: Tensor) -> Tensor:
        out = self.base(x)
        pieces = []
        covered = 0
        for (start, stop), a, b in zip(self.slices, self.lora_A, self.lora_B):
            if start > covered:
                pieces.append(out.new_zeros(*out.shape[:-1], start - covered))
            pieces.append(self.scale * (x @ a.t()) @ b.t())
            covered = stop
        if covered < self.base.out_features:
            pieces.append(out.new_zeros(*out.shape[:-1], self.base.out_features - covered))
        return out + torch.cat(pieces, dim=-1)

    def merged(self) -> nn.Linear:
        """A plain Linear with the adapters folded into its weight."""
        lin = nn.Linear(self.base.in_features, self.base.out_features, bias=self.base.bias is not None)
        with torch.no_grad():
            lin.weight.copy_(self.base.weight + self.delta_weight())
            if self.base.bias is not None:
                lin.bias.copy_(self.base.bias)
        return lin


def _replace_linears(module: nn.Module, rank: int, alpha: float, gen: torch.Generator) -> int:
    n = 0
    for name, child in list(module.named_children()):
        if isinstance(child, nn.Linear):
            setattr(module, name, LoRALinear(child, rank, alpha, generator=gen))
            n += 1
        else:
            n += _replace_linears(child, rank, alpha, gen)
    return n


def apply_lora(policy: nn.Module, rank: int, alpha: float, seed: int = 0) -> nn.Module:
    """A deep copy of ``policy`` with LoRA adapters in place, ready for fine-tuning.

    Trainable: the adapters and the GMM head.  Frozen: everything else.  ``policy`` is untouched.
    """
    tuned = copy.deepcopy(policy)
    for p in tuned.parameters():
        p.requires_grad_(False)
    gen = torch.Generator().manual_seed(int(seed))
    for name in INPUT_PROJECTIONS:
        if not hasattr(tuned, name):
            raise ValidationError(f"policy has no input projection {name!r} for LoRA")
        if _replace_linears(getattr(tuned, name), rank, alpha, gen) == 0:
            raise ValidationError(f"input projection {name!r} has no Linear layer for LoRA")
    for block in tuned.blocks:
        attn = block.attn
        hd = attn.n_heads * attn.head_dim
        # The fused projection's outputs are [q | k | v]; adapt q and v only.
        attn.qkv = LoRALinear(attn.qkv, rank, alpha, slices=[(0, hd), (2 * hd, 3 * hd)], generator=gen)
    for p in tuned.head.parameters():
        p.requires_grad_(True)
    return tuned


def merge_lora(policy: nn.Module) -> nn.Module:
    """A copy with every ``LoRALinear`` folded into a plain ``nn.Linear`` (all parameters trainable)."""
    merged = copy.deepcopy(policy)

    def fold(module: nn.Module) -> None:
        for name, child in list(module.named_children()):
            if isinstance(child, LoRALinear):
                setattr(module, name, child.merged())
            else:
                fold(child)

    fold(merged)
    for p in merged.parameters():
        p.requires_grad_(True)
    return merged.eval()


def count_trainable(policy: nn.Module) -> int:
    return sum(p.numel() for p in policy.parameters() if p.requires_grad)


def task_demo_ids(store, suite: str, task_name: str) -> list[str]:
    """TASK-ID REFERENCE: every stored demo of one task, from the metrics-only ``gt_task`` labels."""
    ids = store.demo_ids()
    labels = store.gt_tasks_for_metrics(ids)
    chosen = [d for d, g in zip(ids, labels) if g in (task_name, f"{suite}/{task_name}")]
    if not chosen:
        raise ValidationError(f"no demos of {suite}/{task_name} in the store")
    return chosen


def lora_finetune(pretrained: nn.Module, frames, cfg: RunConfig, seed: int, progress: bool = False):
    """LoRA-FT of a copy of ``pretrained`` on ``frames`` (all demos of the target task).

    Returns ``(merged tuned policy, epoch losses)``; ``pretrained`` is left untouched.
    """
    r = cfg.review
    tuned = apply_lora(pretrained, r.lora_rank, r.lora_alpha, seed=seed)
    torch.manual_seed(seed)
    dataset = WindowDataset.for_policy(frames, pretrained.cfg)
    result = train_epochs(tuned, dataset, cfg.train, r.lora_epochs, np.random.default_rng(seed), progress=progress,
                          desc="lora-ft")  # fmt: skip
    return merge_lora(tuned), [float(x) for x in result.epoch_losses]


def lora_reference(pretrained_checkpoint: str, store, suite: str, task: int, cfg: RunConfig, *, pool=None,
                   progress: bool = True):  # fmt: skip
    """LoRA-FT on one target task, then ``n_test_episodes`` on the scenario's test init states.

    Returns a ``pipeline.review.results.ReviewResult`` with method "LoRA-FT" (no retrieval, no
    weighting), so the report tabulates it next to the review variants; labelled against
    ``cfg.review`` like a review variant (its epochs are ``lora_epochs``).
    """
    scenario = make_scenario(suite, task, cfg)
    source = PolicySource.from_path(pretrained_checkpoint)
    pretrained, meta = load_policy_source(source)
    t0 = time.perf_counter()
    frames = store.load_frames(task_demo_ids(store, suite, scenario.task_name))
    seed = scenario_seed(cfg, scenario)
    tuned, losses = lora_finetune(pretrained, frames, cfg, seed, progress=progress)
    t1 = time.perf_counter()
    own = pool is None
    pool = pool or RolloutPool(cfg.review.n_workers)
    try:
        with tempfile.TemporaryDirectory(prefix="rwla-lora-") as scratch:
            tests = run_episodes(
                save_policy_module(tuned, worker_meta(meta), scratch),
                suite, scenario.task, list(scenario.test_init_states),
                scenario.description, cfg, progress=progress, pool=pool,
                image_encoder_id=getattr(store, "image_encoder_id", None),
            )  # fmt: skip
    finally:
        if own:
            pool.close()
    nan = float("nan")
    settings = dict(weighting="lora", adapt_epochs=cfg.review.lora_epochs, low_frac=cfg.review.low_frac,
                    high_frac=cfg.review.high_frac, pad=cfg.review.pad, band_reference="max")  # fmt: skip
    return ReviewResult(
        method="LoRA-FT", base_method=str(meta.get("algorithm") or "multitask").upper(), seed=cfg.seed, suite=suite,
        task=scenario.task, task_name=scenario.task_name, description=scenario.description, **settings,
        review_init_states=[], review_successes=[], retrieved_ids=[], retrieved_distances=[],
        retrieval_accuracy=nan, n_failed_used=0, n_no_band=0, test_init_states=list(scenario.test_init_states),
        adapted_successes=[e.success for e in tests], base_successes=None, adapted_asr=success_rate(tests),
        base_asr=None, start_digest=param_digest(pretrained), adapt_losses=losses,
        wall_s={"adaptation": t1 - t0, "adapted_tests": time.perf_counter() - t1},
        default_settings=default_settings(settings, cfg.review),
    )  # fmt: skip
