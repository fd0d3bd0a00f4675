"""Averaged Gradient Episodic Memory (Chaudhry et al. 2019), as LIBERO implements it.

g = gradient on the current batch, g_ref = gradient on a batch from the memory M; when they conflict
(g . g_ref < 0) the step uses g - (g . g_ref / g_ref . g_ref) g_ref, whose dot product with g_ref is 0.
No task id is read: M is the store's memory demos.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from pipeline.lifelong.algos.base import ALGORITHMS, Algorithm
from pipeline.lifelong.data import Batch


def agem_project(g: Tensor, g_ref: Tensor) -> Tensor:
    """Project the flat gradient ``g`` so that it no longer opposes ``g_ref``."""
    dot = torch.dot(g, g_ref)
    ref_sq = torch.dot(g_ref, g_ref)
    if dot >= 0 or ref_sq <= 0:
        return g
    return g - (dot / ref_sq) * g_ref


def flat_grad(params: list[nn.Parameter]) -> Tensor:
    return torch.cat([(p.grad if p.grad is not None else torch.zeros_like(p)).reshape(-1) for p in params])


def assign_flat_grad(params: list[nn.Parameter], flat: Tensor) -> None:
    offset = 0
    for p in params:
        n = p.numel()
        p.grad = flat[offset : offset + n].view_as(p).clone()
        offset += n


@ALGORITHMS.register("agem")
class AGEM(Algorithm):
    uses_memory = True

    def backward(self, policy: nn.Module, batch: Batch, memory_batch: Batch | None) -> Tensor:
        params = [p for p in policy.parameters() if p.requires_grad]
        loss = policy.loss(batch)
        loss.backward()
        if memory_batch is None:
            return loss.detach()
        g = flat_grad(params)
        for p in params:
            p.grad = None
        policy.loss(memory_batch).backward()
        g_ref = flat_grad(params)
        assign_flat_grad(params, agem_project(g, g_ref))
        return loss.detach()
