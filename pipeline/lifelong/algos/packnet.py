"""PackNet (Mallya & Lazebnik 2018), as LIBERO implements it: the task-ID reference.

Every Linear weight has an owner: the stage it belongs to, or -1 (free).  A stage trains only the
free weights; afterwards ``prune_ratio`` (75%) of them, smallest magnitude first, are zeroed and
left free for later stages, the rest become the stage's, and the stage's weights are fine-tuned for
``post_prune_epochs`` (default: as many as the stage trained, LIBERO's); both are ``PackNetConfig``,
the ``algorithms.packnet`` section of the run config.  Biases and norm parameters are trained in the
first stage only.
Weights owned by earlier stages are restored after every optimizer step, so they stay bit-identical.

Evaluating stage j's tasks uses only the weights of stages <= j (later ones are zeroed): evaluation
needs the task's stage, i.e. the task id.  That is why PackNet is the task-ID reference and why
``needs_task_id_at_eval`` is set.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from pipeline.core.algorithm_config import AlgorithmConfig, register_algorithm_config
from pipeline.core.errors import ValidationError
from pipeline.lifelong.algos.base import ALGORITHMS, Algorithm
from pipeline.lifelong.data import WindowDataset
from pipeline.lifelong.train import train_epochs

FREE = -1


@register_algorithm_config("packnet")
@dataclass
class PackNetConfig(AlgorithmConfig):
    #: Fraction of a stage's free weights zeroed (and left free) after the stage.
    prune_ratio: float = 0.75
    #: Post-prune fine-tuning epochs; None = the stage's ``n_epochs`` (LIBERO's PackNet fine-tunes
    #: as long as it trained: 50 under the paper's protocol).
    post_prune_epochs: int | None = None

    def validate(self) -> None:
        if not 0.0 <= self.prune_ratio <= 1.0:
            raise ValidationError(f"{self.field_name('prune_ratio')} must be in [0, 1]; got {self.prune_ratio}")
        if self.post_prune_epochs is not None and self.post_prune_epochs < 0:
            raise ValidationError(f"{self.field_name('post_prune_epochs')} must be null or >= 0; "
                                  f"got {self.post_prune_epochs}")


def linear_weight_names(policy: nn.Module) -> list[str]:
    return [f"{name}.weight" for name, m in policy.named_modules() if isinstance(m, nn.Linear)]


def prune_free_weights(weight: Tensor, owner: Tensor, stage: int, prune_ratio: float) -> tuple[Tensor, Tensor]:
    """Give the largest ``1 - prune_ratio`` of the free weights to ``stage``; zero the rest.

    Returns the new (weight, owner).  Exactly ``round((1 - prune_ratio) * n_free)`` weights are kept
    (ties broken by position, deterministically)."""
    free = torch.nonzero(owner.reshape(-1) == FREE).squeeze(1)
    n_keep = int(round((1.0 - prune_ratio) * free.numel()))
    magnitude = weight.reshape(-1)[free].abs()
    order = torch.sort(magnitude, descending=True, stable=True).indices
    keep = free[order[:n_keep]]
    drop = free[order[n_keep:]]
    new_owner = owner.clone().reshape(-1)
    new_owner[keep] = stage
    new_weight = weight.detach().clone().reshape(-1)
    new_weight[drop] = 0.0
    return new_weight.view_as(weight), new_owner.view_as(owner)


@ALGORITHMS.register("packnet")
class PackNet(Algorithm):
    needs_task_id_at_eval = True
    config_class = PackNetConfig
    params: PackNetConfig

    def __init__(self, policy: nn.Module, cfg, params: PackNetConfig | dict | None = None) -> None:
        super().__init__(policy, cfg, params)
        params = dict(policy.named_parameters())
        self.weight_names = linear_weight_names(policy)
        self.owner: dict[str, Tensor] = {n: torch.full_like(params[n], FREE, dtype=torch.int16) for n in self.weight_names}
        self.pruned_through = -1  # last stage already pruned
        self._trainable: dict[str, Tensor] = {}
        self._frozen_values: dict[str, Tensor] = {}

    # ---- which weights move ------------------------------------------------------------------
    def _freeze_all_but(self, trainable: dict[str, Tensor]) -> None:
        params = dict(self.policy.named_parameters())
        self._trainable = trainable
        self._frozen_values = {n: params[n].detach().clone() for n in self.weight_names}

    def begin_stage(self, stage_index: int) -> None:
        super().begin_stage(stage_index)
        if stage_index > 0:  # biases and norms belong to the first stage
            for name, p in self.policy.named_parameters():
                if name not in self.owner:
                    p.requires_grad_(False)
        self._freeze_all_but({n: o == FREE for n, o in self.owner.items()})

    def after_step(self) -> None:
        with torch.no_grad():
            for name, p in self.policy.named_parameters():
                if name in self._trainable:
                    p.copy_(torch.where(self._trainable[name], p, self._frozen_values[name]))

    # ---- pruning and post-prune fine-tuning ----------------------------------------------------
    def end_stage(self, dataset: WindowDataset, rng: np.random.Generator, *, progress: bool = True) -> bool:
        stage = self.stage_index
        params = dict(self.policy.named_parameters())
        with torch.no_grad():
            for name in self.weight_names:
                weight, owner = prune_free_weights(params[name], self.owner[name], stage, self.params.prune_ratio)
                params[name].copy_(weight)
                self.owner[name] = owner
        self.pruned_through = stage
        self._freeze_all_but({n: o == stage for n, o in self.owner.items()})
        post_epochs = self.cfg.n_epochs if self.params.post_prune_epochs is None else self.params.post_prune_epochs
        if post_epochs > 0:
            train_epochs(
                self.policy, dataset, self.cfg, post_epochs, rng,
                rule=self, progress=progress, desc=f"stage {stage} post-prune",
            )
        return True

    def policy_for_stage(self, stage_index: int) -> nn.Module:
        """A copy with the weights of later stages (and, once pruned, free weights) zeroed."""
        masked = copy.deepcopy(self.policy)
        params = dict(masked.named_parameters())
        with torch.no_grad():
            for name, owner in self.owner.items():
                keep = (owner >= 0) & (owner <= stage_index)
                if stage_index > self.pruned_through:  # the stage in training owns the free weights
                    keep |= owner == FREE
                params[name].mul_(keep.to(params[name].dtype))
        return masked

    def stage_mask(self, stage_index: int) -> dict[str, Tensor]:
        return {n: o == stage_index for n, o in self.owner.items()}

    # ---- checkpointing -----------------------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        return {**super().state_dict(), "owner": self.owner, "pruned_through": self.pruned_through}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        super().load_state_dict(state)
        self.owner = dict(state["owner"])
        self.pruned_through = int(state["pruned_through"])
