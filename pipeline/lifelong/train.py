"""The one optimisation loop: lifelong stages, every baseline and the review's local adaptation use it.

AdamW (lr, betas, weight decay from ``TrainConfig``), gradient-norm clipping, and a cosine schedule
over the epochs of one call (LIBERO builds a fresh optimizer and schedule per task: T_max = epochs,
eta_min = ``lr_min``).  Per-frame loss weights are first-class: they ride in every batch
(``batch["weights"]``) and ``weights=`` replaces the dataset's weights for one call.

What differs between algorithms is one ``StepRule``: how a step turns (batch, replay batch) into
gradients, and what to enforce after the optimizer moved the weights.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable, Mapping, Protocol

import numpy as np
import torch
from torch import Tensor, nn
from tqdm.auto import tqdm

from pipeline.core.config import TrainConfig
from pipeline.lifelong.data import Batch, WindowDataset, epoch_batches, sample_replay_indices


class StepRule(Protocol):
    def backward(self, policy: nn.Module, batch: Batch, memory_batch: Batch | None) -> Tensor:
        """Leave the step's gradients in ``.grad`` and return the (detached) loss to log."""
        ...

    def after_step(self) -> None:
        """Called after every optimizer step (e.g. to restore frozen weights)."""
        ...


class PlainStep:
    """Weighted NLL of the current batch; the replay batch (if any) is ignored."""

    def backward(self, policy: nn.Module, batch: Batch, memory_batch: Batch | None) -> Tensor:
        loss = policy.loss(batch)
        loss.backward()
        return loss.detach()

    def after_step(self) -> None:
        return None


@dataclass
class TrainResult:
    epoch_losses: list[float] = field(default_factory=list)
    step_losses: list[float] = field(default_factory=list)
    optimizer_state: dict[str, Any] | None = None
    stopped_early: bool = False


def trainable_parameters(policy: nn.Module) -> list[nn.Parameter]:
    return [p for p in policy.parameters() if p.requires_grad]


def make_optimizer(policy: nn.Module, cfg: TrainConfig) -> torch.optim.AdamW:
    return torch.optim.AdamW(
        trainable_parameters(policy), lr=cfg.lr, betas=tuple(cfg.betas), weight_decay=cfg.weight_decay
    )


def make_scheduler(optimizer: torch.optim.Optimizer, cfg: TrainConfig, epochs: int):
    return torch.optim.lr_scheduler.CosineAnnealingLR(optimizer, T_max=max(1, epochs), eta_min=cfg.lr_min)


def load_optimizer_moments(optimizer: torch.optim.Optimizer, state: Mapping[str, Any], cfg: TrainConfig) -> None:
    """Start ``optimizer`` from another optimiser's state (its Adam moments and step counts) at
    ``cfg``'s learning rate, betas and weight decay: only the moments carry over, not the rate an
    earlier schedule ended at."""
    try:
        optimizer.load_state_dict(dict(state))
    except (ValueError, KeyError) as exc:
        raise ValueError(f"the optimiser state does not fit this policy's parameters: {exc}") from None
    for group in optimizer.param_groups:
        group.update(lr=cfg.lr, initial_lr=cfg.lr, betas=tuple(cfg.betas), weight_decay=cfg.weight_decay)
        for p in group["params"]:  # torch checks counts only; a moment of another shape is another policy
            moment = optimizer.state.get(p, {}).get("exp_avg")
            if moment is not None and moment.shape != p.shape:
                raise ValueError(f"the optimiser state does not fit this policy's parameters: a moment of shape "
                                 f"{tuple(moment.shape)} for a parameter of shape {tuple(p.shape)}")


def prewarm_moments(
    policy: nn.Module, dataset: WindowDataset, cfg: TrainConfig, steps: int, rng: np.random.Generator
) -> dict[str, Any]:
    """An AdamW state whose moments were filled over ``steps`` batches of ``dataset`` at lr 0.

    AdamW's update and its decoupled weight decay both scale with lr, so the weights do not move
    (checked); only the first and second moments (and the step count behind the bias correction)
    see the data.  The first real step then has a step size matched to the gradients' scale
    instead of ~lr on every weight.  Dropout is on (train mode), as in the steps that follow.
    """
    params = trainable_parameters(policy)
    before = [p.detach().clone() for p in params]
    optimizer = make_optimizer(policy, cfg)
    for group in optimizer.param_groups:
        group["lr"] = 0.0
    was_training = policy.training
    policy.train()
    done = 0
    while done < steps:
        for indices in epoch_batches(len(dataset), cfg.batch_size, rng):
            optimizer.zero_grad(set_to_none=True)
            policy.loss(dataset.batch(indices, rng=rng)).backward()
            torch.nn.utils.clip_grad_norm_(params, cfg.grad_clip)
            optimizer.step()
            done += 1
            if done >= steps:
                break
    optimizer.zero_grad(set_to_none=True)
    policy.train(was_training)
    if any(not torch.equal(a, p.detach()) for a, p in zip(before, params)):
        raise RuntimeError("pre-warming the optimiser moments moved the weights")
    return optimizer.state_dict()


@torch.no_grad()
def dataset_nll(policy: nn.Module, dataset: WindowDataset, batch_size: int = 256) -> float:
    """Unweighted mean NLL over every (window, step) of ``dataset`` in eval mode (no dropout);
    the policy's mode is restored.  The reference an adaptation's losses are read against."""
    was_training = policy.training
    policy.eval()
    total, count = 0.0, 0.0
    try:
        for start in range(0, len(dataset), batch_size):
            batch = dataset.batch(np.arange(start, min(len(dataset), start + batch_size)))
            mask = batch.get("pad_mask")  # True marks padding
            ones = torch.ones(batch["actions"].shape[:2])
            n = float(ones.sum() if mask is None else (~mask).sum())
            total += float(policy.loss(batch, weights=ones)) * n
            count += n
    finally:
        policy.train(was_training)
    return total / count if count else float("nan")


def warmup_step(optimizer: torch.optim.Optimizer, factor: float) -> None:
    """One optimizer step at ``factor`` x each group's current learning rate.  The rate is put
    back afterwards, so the epoch-level cosine schedule (chainable: it updates the groups' own
    ``lr``) continues exactly as without warmup."""
    saved = [group["lr"] for group in optimizer.param_groups]
    for group in optimizer.param_groups:
        group["lr"] = group["lr"] * factor
    try:
        optimizer.step()
    finally:
        for group, lr in zip(optimizer.param_groups, saved):
            group["lr"] = lr


def train_epochs(
    policy: nn.Module,
    dataset: WindowDataset,
    cfg: TrainConfig,
    epochs: int,
    rng: np.random.Generator,
    weights: Mapping[str, np.ndarray] | None = None,
    *,
    rule: StepRule | None = None,
    memory: WindowDataset | None = None,
    on_epoch_end: Callable[[int, float], bool | None] | None = None,
    progress: bool = True,
    desc: str = "train",
    optimizer_state: Mapping[str, Any] | None = None,
) -> TrainResult:
    """Train ``policy`` for ``epochs`` passes over ``dataset``.

    - ``weights`` (demo id -> per-frame array) replace the dataset's weights for this call.
    - ``memory``: when given and non-empty, every step also draws ``cfg.replay_batch_size`` windows
      from it (uniformly, with replacement) and hands them to ``rule`` as the replay batch.
    - ``on_epoch_end(epoch, mean_loss)`` runs after each epoch (1-based); returning True stops.
    - ``optimizer_state``: start AdamW from these moments (``load_optimizer_moments``) instead of
      zeros; the learning rate and schedule are still ``cfg``'s.
    Randomness: batch order, replay draws and the choice among augmented embeddings (when the
    store keeps ``n_aug`` variants per frame) from ``rng``; dropout from torch's global generator.
    """
    if weights is not None:
        dataset = dataset.with_weights(weights)
    rule = rule or PlainStep()
    params = trainable_parameters(policy)
    optimizer = make_optimizer(policy, cfg)
    if optimizer_state is not None:
        load_optimizer_moments(optimizer, optimizer_state, cfg)
    scheduler = make_scheduler(optimizer, cfg, epochs)
    use_memory = memory is not None and len(memory) > 0
    warmup = max(0, int(cfg.warmup_steps))
    step = 0
    result = TrainResult()
    policy.train()
    bar = tqdm(range(1, epochs + 1), desc=desc, disable=not progress, leave=False)
    for epoch in bar:
        losses: list[float] = []
        for indices in epoch_batches(len(dataset), cfg.batch_size, rng):
            batch = dataset.batch(indices, rng=rng)
            memory_batch = (
                memory.batch(sample_replay_indices(len(memory), cfg.replay_batch_size, rng), rng=rng)
                if use_memory
                else None
            )
            optimizer.zero_grad(set_to_none=True)
            loss = rule.backward(policy, batch, memory_batch)
            torch.nn.utils.clip_grad_norm_(params, cfg.grad_clip)
            if step < warmup:
                warmup_step(optimizer, (step + 1) / warmup)
            else:
                optimizer.step()
            step += 1
            rule.after_step()
            losses.append(float(loss))
        scheduler.step()
        mean_loss = float(np.mean(losses))
        result.step_losses += losses
        result.epoch_losses.append(mean_loss)
        bar.set_postfix(loss=f"{mean_loss:.3f}")
        if on_epoch_end is not None and on_epoch_end(epoch, mean_loss):
            result.stopped_early = True
            break
    result.optimizer_state = optimizer.state_dict()
    return result
