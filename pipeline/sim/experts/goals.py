"""A task's goal as data: the BDDL ``(:goal (And ...))`` predicates, parsed by LIBERO's own parser.

``parse_goal(bddl_file)`` reads a BDDL file; ``goal_of(env)`` takes the goal of a built env (the
same parse LIBERO's ``_check_success`` evaluates).  ``predicate_holds(env, p)`` evaluates one
predicate with LIBERO's predicate functions, so a multi-part goal can be tracked part by part.
``describe_target(env, name)`` says what a predicate argument is in the scene (a movable object,
a fixture, or a region site and the body it belongs to).
"""

from __future__ import annotations

import contextlib
import functools
import io
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from pipeline.core.errors import ValidationError

#: Predicates LIBERO's BDDL goals use (lower case, as LIBERO's parser returns them).
BINARY_PREDICATES = frozenset({"on", "in", "stack", "incontact"})
UNARY_PREDICATES = frozenset({"open", "close", "turnon", "turnoff", "up"})


@dataclass(frozen=True)
class GoalPredicate:
    name: str  #: lower-case predicate, e.g. "on", "in", "open", "turnon"
    args: tuple[str, ...]  #: object / region names as in the BDDL

    @property
    def subject(self) -> str:
        return self.args[0]

    @property
    def target(self) -> str | None:
        return self.args[1] if len(self.args) > 1 else None

    def __str__(self) -> str:
        return f"({self.name} {' '.join(self.args)})"


#: Predicates that move their subject onto or into their target.
PLACEMENTS = frozenset({"on", "in", "stack"})


def achievement_order(preds: Sequence[GoalPredicate], body_of: Callable[[str], str]) -> list[int]:
    """The order in which to bring a several-predicate goal about, as indices into ``preds``.

    One predicate must come before another when doing them the other way round undoes or blocks
    the first:

    - a placement that moves the body another placement puts something on comes first (put the
      bowl in the tray, then stack the other bowl on it; stacking first would carry a stack);
    - ``open R`` comes before putting something ``in R``, and putting something ``in R`` before
      ``close R``.

    ``body_of(name)`` is the body a predicate argument belongs to (an object is its own body, a
    region the body it is part of).  Otherwise the BDDL order stands (a stable topological
    order); a cycle of such constraints also leaves the BDDL order.
    """
    n = len(preds)
    after: dict[int, set[int]] = {i: set() for i in range(n)}  # after[i]: what must precede i
    for i, a in enumerate(preds):
        for j, b in enumerate(preds):
            if i == j:
                continue
            onto = body_of(a.target) if a.name in PLACEMENTS else None
            if onto is not None and b.name in PLACEMENTS and onto == body_of(b.subject):
                after[i].add(j)  # b moves what a places onto
            elif a.name == "in" and b.name == "open" and a.target == b.subject:
                after[i].add(j)
            elif a.name == "close" and b.name == "in" and b.target == a.subject:
                after[i].add(j)
    order: list[int] = []
    while len(order) < n:
        ready = [i for i in range(n) if i not in order and after[i] <= set(order)]
        if not ready:
            return list(range(n))
        order.append(ready[0])
    return order


def _to_predicates(goal_state: list, source: str) -> tuple[GoalPredicate, ...]:
    preds = []
    for state in goal_state:
        if not state or not all(isinstance(s, str) for s in state):
            raise ValidationError(f"{source}: cannot read goal predicate {state!r}")
        name = state[0].lower()
        args = tuple(state[1:])
        if name in BINARY_PREDICATES and len(args) != 2 or name in UNARY_PREDICATES and len(args) != 1:
            raise ValidationError(f"{source}: predicate {name!r} has {len(args)} arguments: {state!r}")
        preds.append(GoalPredicate(name, args))
    if not preds:
        raise ValidationError(f"{source}: the goal has no predicates")
    return tuple(preds)


@functools.lru_cache(maxsize=None)
def parse_goal(bddl_file: str) -> tuple[GoalPredicate, ...]:
    """The goal predicates of a BDDL file, in the file's order."""
    # local: bddl_utils imports robosuite (~3 s); only parsing a file needs it, not a built env's goal
    import libero.libero.envs.bddl_utils as bddl_utils

    try:
        with contextlib.redirect_stdout(io.StringIO()):
            problem = bddl_utils.robosuite_parse_problem(bddl_file)
    except FileNotFoundError as exc:
        raise ValidationError(f"BDDL file not found: {bddl_file}") from exc
    return _to_predicates(problem["goal_state"], bddl_file)


def goal_of(env) -> tuple[GoalPredicate, ...]:
    """The goal of a built ``LiberoEnv`` (LIBERO's parsed problem)."""
    return _to_predicates(env.raw.env.parsed_problem["goal_state"], env.task.bddl_file)


def predicate_holds(env, pred: GoalPredicate) -> bool:
    """Evaluate one goal predicate with LIBERO's own predicate functions."""
    return bool(env.raw.env._eval_predicate([pred.name, *pred.args]))


def goal_holds(env, preds: tuple[GoalPredicate, ...]) -> bool:
    return all(predicate_holds(env, p) for p in preds)


@dataclass(frozen=True)
class TargetInfo:
    name: str
    kind: str  #: "object" (movable), "fixture", or "site" (a region)
    body: str | None  #: the object/fixture name that carries it (itself for objects/fixtures)
    #: region half sizes (site frame) for sites, else None
    half_size: np.ndarray | None = None


def describe_target(env, name: str) -> TargetInfo:
    """What a predicate argument names in the scene; unknown names raise a ValidationError."""
    inner = env.raw.env
    if name in inner.objects_dict:
        return TargetInfo(name, "object", name)
    if name in inner.fixtures_dict:
        return TargetInfo(name, "fixture", name)
    if name in inner.object_sites_dict:
        site = inner.object_sites_dict[name]
        state = inner.object_states_dict.get(name)
        parent = getattr(state, "parent_name", None) or getattr(site, "parent_name", None)
        return TargetInfo(name, "site", parent, np.abs(np.asarray(site.size, dtype=np.float64)))
    raise ValidationError(
        f"{env.task.suite}/{env.task.name}: goal names {name!r}, which is neither an object, a fixture"
        " nor a region of the scene"
    )
