"""Scripted experts: ``make_expert(env, rng, cfg)`` picks one from the task's BDDL goal.

Dispatch is on goal predicates, never on task names.  Each expert module registers an entry in
``EXPERTS`` with ``register_expert(name, claims=..., priority=...)``: ``claims(env, predicate)``
says whether it can bring that predicate about in this scene, and the decorated builder makes the
expert.  For every goal predicate the claiming entry with the highest priority wins (so a
specialised expert, e.g. "put the bowl in the drawer", outranks the generic pick-and-place).  A
goal with several predicates (e.g. moka pot on the stove *and* stove on) becomes a
``SequenceExpert`` that runs one expert per predicate in the BDDL's order.

    builder(env, predicate, ctx, *, goal_check, max_steps, post_success_steps) -> ScriptedExpert

The ``Expert`` protocol (all experts are ``ScriptedExpert`` subclasses):
    ``act() -> (7,)`` the next clean action from privileged sim state; ``finished``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Iterator, Protocol

import numpy as np

from pipeline.core.config import DEFAULT_STEP_CAPS, DemoConfig
from pipeline.core.errors import UnknownNameError
from pipeline.sim.experts.goals import GoalPredicate, goal_holds, goal_of, predicate_holds
from pipeline.sim.experts.primitives import ExpertContext, ScriptedExpert
from pipeline.core.registry import Registry


class Expert(Protocol):
    def act(self) -> np.ndarray: ...

    @property
    def finished(self) -> bool: ...


Builder = Callable[..., ScriptedExpert]


@dataclass(frozen=True)
class ExpertEntry:
    name: str
    claims: Callable[[object, GoalPredicate], bool]
    build: Builder
    priority: int = 0


EXPERTS: Registry[ExpertEntry] = Registry("expert")


def register_expert(name: str, *, claims: Callable[[object, GoalPredicate], bool], priority: int = 0):
    """Decorator registering an expert builder for the predicates ``claims`` accepts."""

    def decorator(build: Builder) -> Builder:
        EXPERTS.register(name)(ExpertEntry(name, claims, build, priority))
        return build

    return decorator


def entry_for(env, pred: GoalPredicate) -> ExpertEntry:
    """The highest-priority registered expert that claims ``pred`` in this env's scene."""
    _load_expert_modules()
    candidates = [EXPERTS.get(n) for n in EXPERTS.names()]
    claiming = [e for e in candidates if e.claims(env, pred)]
    if not claiming:
        raise UnknownNameError(
            f"{env.task.suite}/{env.task.name}: no scripted expert claims goal predicate {pred}; "
            f"registered experts: {', '.join(EXPERTS.names()) or '(none)'}"
        )
    return max(claiming, key=lambda e: (e.priority, e.name))


class SequenceExpert(ScriptedExpert):
    """One expert per goal predicate, in order; a predicate that already holds is skipped."""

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


def _load_expert_modules() -> None:
    """Importing an expert module registers its experts (one import line per module)."""
    from pipeline.sim.experts import pick_place  # noqa: F401
    from pipeline.sim.experts import articulated, push  # noqa: F401


def make_expert(env, rng: np.random.Generator, cfg: DemoConfig | None = None, *, max_steps: int | None = None):
    """The scripted expert for ``env``'s task, chosen from its BDDL goal predicates.

    ``max_steps`` (default: the suite's step cap) is the budget after which the expert gives up.
    """
    _load_expert_modules()
    cfg = cfg or DemoConfig()
    preds = goal_of(env)
    budget = int(max_steps if max_steps is not None else DEFAULT_STEP_CAPS.get(env.task.suite, 400))
    parts = [(p, entry_for(env, p)) for p in preds]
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
    "EXPERTS",
    "Expert",
    "ExpertEntry",
    "SequenceExpert",
    "entry_for",
    "make_expert",
    "register_expert",
]
