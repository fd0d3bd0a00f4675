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
``ScriptedExpert`` base), ``registry``; the experts ``pick_place`` (with ``grasp`` planning,
``roofed`` for regions under a board, ``aside`` for putting an object out of a fixture's way,
``tip`` for laying down an object too tall for its region, ``lean`` for leaning a thin object
on a region's low wall),
``drawer``, ``hinge`` and ``push``.
"""

from __future__ import annotations

from typing import Iterator, Protocol

import numpy as np

from pipeline.core.config import DemoConfig, EnvConfig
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
    """One expert per goal predicate, in the order given (``make_expert``: ``achievement_order``),
    planned as a whole:

    - a predicate that already holds is skipped, and so is one that a later part's expert brings
      about on its way (``ExpertEntry.brings_about``: the drawer-then-place expert opens the
      drawer itself, and moves objects an opened drawer would block out of its way first);
    - each part gets a budget inside the whole one that leaves ``min_part_steps`` to every later
      part still to do, so one part that struggles cannot starve the rest;
    - after the last part every predicate is checked again, and the parts whose predicate no
      longer holds run once more (``passes`` in all), while the budget lasts."""

    #: post-success steps of intermediate predicates (release and back off before the next one)
    intermediate_post_steps = 10
    #: steps kept for each later part that still has to run
    min_part_steps = 120
    #: rounds over the parts (the later rounds redo what a later part undid)
    passes = 2

    def __init__(self, env, rng, cfg, parts: list[tuple[GoalPredicate, ExpertEntry]], **kwargs) -> None:
        super().__init__(env, rng, cfg, **kwargs)
        self.parts = parts
        #: the part's expert now running (None before the first and once it has finished)
        self.running: ScriptedExpert | None = None

    def _running_part(self) -> ScriptedExpert | None:
        sub = self.running
        return sub if sub is not None and not sub.finished else None

    def post_ready(self) -> bool:
        sub = self._running_part()
        return True if sub is None else sub.post_ready()

    def post_success_script(self) -> Iterator[np.ndarray]:
        sub = self._running_part()
        yield from (super() if sub is None else sub).post_success_script()

    def _to_do(self) -> list[int]:
        """Indices of the parts to run now: not holding, and not brought about by a later one."""
        todo = [k for k, (pred, _) in enumerate(self.parts) if not predicate_holds(self.env, pred)]
        return [
            k for k in todo
            if not any(self.parts[k][0] in self.parts[j][1].brings_about(self.parts[j][0]) for j in todo if j > k)
        ]

    def script(self) -> Iterator[np.ndarray]:
        for _ in range(self.passes):
            todo = self._to_do()
            if not todo:
                return
            for n, k in enumerate(todo):
                pred, entry = self.parts[k]
                if predicate_holds(self.env, pred):
                    continue
                left = self.max_steps - self.n_steps
                budget = max(self.min_part_steps, left - self.min_part_steps * (len(todo) - n - 1))
                sub = entry.build(
                    self.env,
                    pred,
                    self.ctx,
                    goal_check=lambda p=pred: predicate_holds(self.env, p),
                    max_steps=min(budget, max(1, left)),
                    post_success_steps=self.intermediate_post_steps,
                )
                self.running = sub
                while not sub.finished:
                    yield sub.act()
                self.running = None


def make_expert(env, rng: np.random.Generator, cfg: DemoConfig | None = None, *, max_steps: int | None = None):
    """The scripted expert for ``env``'s task, chosen from its BDDL goal predicates.

    ``max_steps`` (default: the suite's step cap) is the budget after which the expert gives up.
    """
    cfg = cfg or DemoConfig()
    preds = goal_of(env)
    budget = int(max_steps if max_steps is not None else EnvConfig().step_cap(env.task.suite))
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
