"""Sequential fine-tuning: train on each stage's data only (the forgetting reference)."""

from __future__ import annotations

from pipeline.lifelong.algos.base import ALGORITHMS, Algorithm


@ALGORITHMS.register("seqft")
class SequentialFinetune(Algorithm):
    pass
