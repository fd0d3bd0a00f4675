"""Multitask: all stages' data trained together as one stage (the upper reference).

``joint_training`` tells ``run_lifelong`` to merge every arrival stage into one training set;
the step itself is plain weighted NLL.
"""

from __future__ import annotations

from pipeline.lifelong.algos.base import ALGORITHMS, Algorithm


@ALGORITHMS.register("multitask")
class Multitask(Algorithm):
    joint_training = True
