"""Experience Replay: every step trains on the current batch concatenated with a batch from M.

As LIBERO's ER does, one replay batch (``replay_batch_size`` windows drawn uniformly from the memory
demos) is appended to each current batch; the weighted NLL is taken over the union.  M is whatever
demos the store marks as memory: no task id is read.
"""

from __future__ import annotations

from torch import Tensor, nn

from pipeline.lifelong.algos.base import ALGORITHMS, Algorithm
from pipeline.lifelong.data import Batch, concat_batches


@ALGORITHMS.register("er")
class ExperienceReplay(Algorithm):
    uses_memory = True

    def combine(self, batch: Batch, memory_batch: Batch | None) -> Batch:
        return batch if memory_batch is None else concat_batches(batch, memory_batch)

    def backward(self, policy: nn.Module, batch: Batch, memory_batch: Batch | None) -> Tensor:
        loss = policy.loss(self.combine(batch, memory_batch))
        loss.backward()
        return loss.detach()
