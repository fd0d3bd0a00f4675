"""Scripted experts: ``make_expert(env, rng, cfg)`` picks one from the task's BDDL goal.

Dispatch is on goal predicates, never on task names.  Every expert module registers an entry in
``registry.EXPERTS`` when it is imported (this package imports them all, ``EXPERT_MODULES``).  For
every goal predicate the claiming entry with the highest priority wins (so a specialised expert,
e.g. "put the bowl in the drawer", outranks the generic pick-and-place).  A goal with several
predicates (e.g. moka pot on the stove *and* stove on) becomes a ``SequenceExpert`` that runs one
expert per predicate, in the BDDL's order unless one part would undo or block another
(``goals.achievement_order``).

The ``Expert`` protocol (all experts are ``ScriptedExpert`` subclasses):
    ``act() -> (7,)`` the next clean action from privileged sim state; ``finished``.

Modules: ``goals`` (the BDDL goal as data), ``geometry`` (pure rotation / hand maths), ``scene``
(privileged sim reads), ``articulation`` (fixture joints), ``primitives`` (skills and the
``ScriptedExpert`` base), ``registry``; the experts ``pick_place`` (with ``grasp`` planning),
``drawer``, ``hinge`` and ``push``.
"""

from __future__ import annotations

from typing import Iterator, Protocol

import numpy as np

from pipeline.core.config import DEFAULT_STEP_CAPS, DemoConfig
from pipeline.core.errors import UnknownNameError
from pipeline.sim.experts import drawer, hinge, pick_place, push
from pipeline.sim.experts.goals import (GoalPredicate, achievement_order, describe_target, goal_holds, goal_of,
                                        predicate_holds)
from pipeline.sim.experts.primitives import ExpertContext, ScriptedExpert
from pipeline.sim.experts.registry import EXPERTS, ExpertEntry

#: The modules whose import registers the experts (dispatch sees exactly these).
EXPERT_MODULES = (pick_place, drawer, hinge, push)


class Expert(Protocol):
    def act(self) -> np.ndarray: ...

    @property
    def finished(self) -> bool: ...


def entry_for(env, pred: GoalPredicate) -> ExpertEntry:
    """The highest-priority registered expert that claims ``pred`` in this env's scene."""
    candidates = [EXPERTS.get(n) for n in EXPERTS.names()]
    claiming = [e for e in candidates if e.claims(env, pred)]
    if not claiming:
        raise UnknownNameError(
            f"{env.task.suite}/{env.task.name}: no scripted expert claims goal predicate {pred}; "
            f"registered experts: {', '.join(EXPERTS.names()) or '(none)'}"
        )
    return max(claiming, key=lambda e: (e.priority, e.name))


class SequenceExpert(ScriptedExpert):
    """One expert per goal predicate, in the order given (``make_expert``: ``achievement_order``);
    a predicate that already holds is skipped."""

    #: post-success steps of intermediate predicates (release and back off before the next one)
    intermediate_post_steps = 10

    def __init__(self, env, rng, cfg, parts: list[tuple[GoalPredicate, ExpertEntry]], **kwargs) -> None:
        super().__init__(env, rng, cfg, **kwargs)
        self.parts = parts

    def script(self) -> Iterator[np.ndarray]:
        for k, (pred, entry) in enumerate(self.parts):
            if predicate_holds(self.env, pred):
                continue
            sub = entry.build(
                self.env,
                pred,
                self.ctx,
                goal_check=lambda p=pred: predicate_holds(self.env, p),
                max_steps=max(1, self.max_steps - self.n_steps),
                post_success_steps=self.intermediate_post_steps,
            )
            while not sub.finished:
                yield sub.act()
            if not sub.succeeded:
                return


def make_expert(env, rng: np.random.Generator, cfg: DemoConfig | None = None, *, max_steps: int | None = None):
    """The scripted expert for ``env``'s task, chosen from its BDDL goal predicates.

    ``max_steps`` (default: the suite's step cap) is the budget after which the expert gives up.
    """
    cfg = cfg or DemoConfig()
    preds = goal_of(env)
    budget = int(max_steps if max_steps is not None else DEFAULT_STEP_CAPS.get(env.task.suite, 400))
    order = achievement_order(preds, lambda name: describe_target(env, name).body)
    parts = [(preds[i], entry_for(env, preds[i])) for i in order]
    ctx = ExpertContext.create(env, rng, cfg)
    if len(parts) == 1:
        pred, entry = parts[0]
        return entry.build(
            env, pred, ctx, goal_check=env.success, max_steps=budget, post_success_steps=cfg.post_success_steps
        )
    return SequenceExpert(
        env, rng, cfg, parts, goal_check=lambda: goal_holds(env, preds), max_steps=budget, ctx=ctx
    )


__all__ = [
    "EXPERT_MODULES",
    "Expert",
    "SequenceExpert",
    "entry_for",
    "make_expert",
]
