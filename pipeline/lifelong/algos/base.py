"""What every lifelong algorithm is: a ``StepRule`` for the shared trainer plus stage hooks.

``stage_index`` is the position of an arrival stage in the run (0, 1, ...): a stage *boundary*,
which EWC and PackNet use (they say so).  ER and AGEM only see stage data and the memory M, never a
task id.  An algorithm never touches the data pipeline or the optimiser; ``pipeline.lifelong.train`` does.

An algorithm with parameters names its config dataclass in ``config_class`` (defined next to it
and registered in ``pipeline.core.algorithm_config.ALGORITHM_CONFIGS`` under the same name); it
gets the shared ``TrainConfig`` as ``cfg`` and its own validated section as ``params``.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, Callable, ClassVar

import numpy as np
from torch import nn

from pipeline.core.algorithm_config import AlgorithmConfig, build_section
from pipeline.core.config import TrainConfig
from pipeline.core.errors import ValidationError
from pipeline.core.registry import Registry
from pipeline.lifelong.data import WindowDataset
from pipeline.lifelong.train import PlainStep, TrainResult, train_epochs

ALGORITHMS: Registry[type["Algorithm"]] = Registry("algorithm")


class Algorithm(PlainStep):
    #: Replay batches from the memory M are drawn every step (ER, AGEM).
    uses_memory: ClassVar[bool] = False
    #: All stages are trained at once as one stage (the multitask upper reference).
    joint_training: ClassVar[bool] = False
    #: Evaluation must know which stage's task it runs (PackNet: the task-ID reference).
    needs_task_id_at_eval: ClassVar[bool] = False
    #: The algorithm's own config dataclass (None: it has no parameters).
    config_class: ClassVar[type[AlgorithmConfig] | None] = None

    def __init__(
        self, policy: nn.Module, cfg: TrainConfig, params: AlgorithmConfig | Mapping[str, Any] | None = None
    ) -> None:
        self.policy = policy
        self.cfg = cfg
        self.params = self.build_params(params)
        self.stage_index = 0

    @classmethod
    def build_params(cls, params: AlgorithmConfig | Mapping[str, Any] | None) -> AlgorithmConfig | None:
        """``params`` as this algorithm's validated config (its defaults when None)."""
        if cls.config_class is None:
            if params:
                raise ValidationError(f"{cls.__name__} has no parameters; got {params!r}")
            return None
        return build_section(cls.config_class, params)

    # The StepRule (backward / after_step) is PlainStep's unless an algorithm overrides it.

    # ---- stage hooks -------------------------------------------------------------------------
    def begin_stage(self, stage_index: int) -> None:
        self.stage_index = stage_index

    def train_stage(
        self,
        dataset: WindowDataset,
        memory: WindowDataset | None,
        epochs: int,
        rng: np.random.Generator,
        *,
        on_epoch_end: Callable[[int, float], bool | None] | None = None,
        progress: bool = True,
    ) -> TrainResult:
        return train_epochs(
            self.policy, dataset, self.cfg, epochs, rng,
            rule=self, memory=memory if self.uses_memory else None,
            on_epoch_end=on_epoch_end, progress=progress, desc=f"stage {self.stage_index}",
        )

    def end_stage(self, dataset: WindowDataset, rng: np.random.Generator, *, progress: bool = True) -> bool:
        """Work after a stage's training (Fisher, pruning).  Returns True if it changed the weights."""
        return False

    def policy_for_stage(self, stage_index: int) -> nn.Module:
        """The network to evaluate on the tasks of ``stage_index`` (the same one unless PackNet)."""
        return self.policy

    # ---- checkpointing -----------------------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        return {"stage_index": self.stage_index}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.stage_index = int(state["stage_index"])


def make_algorithm(
    name: str, policy: nn.Module, cfg: TrainConfig, params: AlgorithmConfig | Mapping[str, Any] | None = None
) -> Algorithm:
    """Algorithm ``name`` on ``policy``; ``params``: its section (``RunConfig.algorithm_config``),
    None for its defaults."""
    return ALGORITHMS.get(name)(policy, cfg, params)
