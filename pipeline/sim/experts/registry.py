"""The expert registry: ``EXPERTS`` maps a name to an ``ExpertEntry`` (claims, builder, priority).

An expert module registers its builder at import with
``@register_expert(name, claims=..., priority=...)``: ``claims(env, predicate)`` says whether it
can bring that goal predicate about in this scene, and the builder makes the expert:

    builder(env, predicate, ctx, *, goal_check, max_steps, post_success_steps) -> ScriptedExpert

Importing ``pipeline.sim.experts`` imports every expert module, so the registry is complete once
the package is imported; dispatch (``entry_for``, ``make_expert``) lives in the package itself.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

from pipeline.core.registry import Registry
from pipeline.sim.experts.goals import GoalPredicate
from pipeline.sim.experts.primitives import ScriptedExpert

Builder = Callable[..., ScriptedExpert]


def _nothing_else(pred: GoalPredicate) -> tuple[GoalPredicate, ...]:
    return ()


@dataclass(frozen=True)
class ExpertEntry:
    name: str
    claims: Callable[[object, GoalPredicate], bool]
    build: Builder
    priority: int = 0
    #: the other predicates this expert brings about on its way to ``pred`` (the drawer-then-place
    #: expert opens the drawer): a several-predicate goal need not run them separately
    brings_about: Callable[[GoalPredicate], tuple[GoalPredicate, ...]] = _nothing_else


EXPERTS: Registry[ExpertEntry] = Registry("expert")


def register_expert(
    name: str,
    *,
    claims: Callable[[object, GoalPredicate], bool],
    priority: int = 0,
    brings_about: Callable[[GoalPredicate], tuple[GoalPredicate, ...]] = _nothing_else,
):
    """Decorator registering an expert builder for the predicates ``claims`` accepts."""

    def decorator(build: Builder) -> Builder:
        EXPERTS.register(name)(ExpertEntry(name, claims, build, priority, brings_about))
        return build

    return decorator
