"""Online Elastic Weight Consolidation (Kirkpatrick et al. 2017; online form as in LIBERO).

After each stage the batch-level empirical Fisher (mean over the stage's batches of the squared
loss gradient) is folded into the running Fisher, ``F <- gamma * F + F_new``, and the weights are
anchored (theta*).  Later stages add ``lambda * sum F (theta - theta*)^2`` to the loss.
Uses stage boundaries (when to compute the Fisher), not task ids.  Its parameters (lambda, gamma)
are ``EWCConfig``, the ``algorithms.ewc`` section of the run config.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn
from tqdm.auto import tqdm

from pipeline.core.algorithm_config import AlgorithmConfig, register_algorithm_config
from pipeline.core.errors import ValidationError
from pipeline.lifelong.algos.base import ALGORITHMS, Algorithm
from pipeline.lifelong.data import Batch, WindowDataset, epoch_batches


@register_algorithm_config("ewc")
@dataclass
class EWCConfig(AlgorithmConfig):
    #: Weight of the penalty ``sum F (theta - theta*)^2`` added to the NLL (LIBERO's EWC).
    lambda_: float = 5e4
    #: Decay of the running Fisher per stage: ``F <- gamma * F + F_new`` (online EWC).
    gamma: float = 0.9

    def validate(self) -> None:
        if not self.lambda_ >= 0:
            raise ValidationError(f"{self.field_name('lambda_')} must be >= 0; got {self.lambda_}")
        if not 0.0 <= self.gamma <= 1.0:
            raise ValidationError(f"{self.field_name('gamma')} must be in [0, 1]; got {self.gamma}")


def ewc_penalty(named_params: dict[str, Tensor], anchor: dict[str, Tensor], fisher: dict[str, Tensor]) -> Tensor:
    """sum over parameters of F * (theta - theta*)^2 (0 when there is no anchor yet)."""
    total = torch.zeros(())
    for name, fisher_p in fisher.items():
        total = total + (fisher_p * (named_params[name] - anchor[name]).pow(2)).sum()
    return total


def empirical_fisher(
    policy: nn.Module, dataset: WindowDataset, batch_size: int, rng: np.random.Generator, progress: bool = True
) -> dict[str, Tensor]:
    """Mean over the dataset's batches of grad(loss)^2 per parameter (dropout off)."""
    params = {n: p for n, p in policy.named_parameters() if p.requires_grad}
    fisher = {n: torch.zeros_like(p) for n, p in params.items()}
    was_training = policy.training
    policy.eval()
    batches = epoch_batches(len(dataset), batch_size, rng)
    for indices in tqdm(batches, desc="ewc fisher", disable=not progress, leave=False):
        policy.zero_grad(set_to_none=True)
        policy.loss(dataset.batch(indices)).backward()
        for n, p in params.items():
            if p.grad is not None:
                fisher[n] += p.grad.detach().pow(2)
    policy.zero_grad(set_to_none=True)
    policy.train(was_training)
    return {n: f / len(batches) for n, f in fisher.items()}


@ALGORITHMS.register("ewc")
class EWC(Algorithm):
    config_class = EWCConfig
    params: EWCConfig

    def __init__(self, policy: nn.Module, cfg, params: EWCConfig | dict | None = None) -> None:
        super().__init__(policy, cfg, params)
        self.fisher: dict[str, Tensor] = {}
        self.anchor: dict[str, Tensor] = {}

    def penalty(self) -> Tensor:
        return ewc_penalty(dict(self.policy.named_parameters()), self.anchor, self.fisher)

    def backward(self, policy: nn.Module, batch: Batch, memory_batch: Batch | None) -> Tensor:
        nll = policy.loss(batch)
        loss = nll + self.params.lambda_ * self.penalty() if self.fisher else nll
        loss.backward()
        return nll.detach()

    def end_stage(self, dataset: WindowDataset, rng: np.random.Generator, *, progress: bool = True) -> bool:
        new = empirical_fisher(self.policy, dataset, self.cfg.batch_size, rng, progress)
        gamma = self.params.gamma
        self.fisher = {n: gamma * self.fisher[n] + f if n in self.fisher else f for n, f in new.items()}
        self.anchor = {n: p.detach().clone() for n, p in self.policy.named_parameters() if n in self.fisher}
        return False

    def state_dict(self) -> dict[str, Any]:
        return {**super().state_dict(), "fisher": self.fisher, "anchor": self.anchor}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        super().load_state_dict(state)
        self.fisher = dict(state["fisher"])
        self.anchor = dict(state["anchor"])
