"""The instruction grammar of the template paraphraser: parse a LIBERO instruction, say it again.

``parse_instruction`` turns a LIBERO-style instruction into a meaning frame (``PickPlace``,
``Articulate``, ``TurnOn``, ``Push``, ``Sequence``; ``Unparsed`` keeps the words of anything else),
whose noun phrases (``NounPhrase``) carry a head from ``OBJECT_SYNONYMS``, a spatial qualifier and
an owner.  ``realise(action, rng)`` draws one surface form of a frame: verb and object synonyms,
particle shifts ("pick the bowl up"), possessives ("the cabinet's top drawer"), reordered
qualifiers, one- or two-verb forms, declarative forms ("the ketchup should go into the basket") and
polite / indirect frames ("could you ...?").  Every synonym set belongs to one object and the sets
are disjoint, so a realisation names the same objects and target as the instruction
(``noun_phrase_forms`` lists the sets a realisation must draw from).  Realisation is a pure
function of the frame and the generator's state.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np


def normalize_text(text: str) -> str:
    """Lowercase, single spaces, no trailing full stop: how instructions are compared."""
    return re.sub(r"\s+", " ", text.strip().lower()).rstrip(".").strip()


# --------------------------------------------------------------------------------------------
# The meaning frame
# --------------------------------------------------------------------------------------------

#: Object heads and their synonyms (first = the original word).  One set per object, disjoint
#: from the others, so a paraphrase names the same object the instruction names.
OBJECT_SYNONYMS: dict[str, tuple[str, ...]] = {
    "black bowl": ("black bowl", "dark bowl"),
    "bowl": ("bowl",),
    "left plate": ("left plate", "plate on the left", "left-hand plate"),
    "plate": ("plate", "dinner plate"),
    "ramekin": ("ramekin", "small ramekin"),
    "cookie box": ("cookie box", "box of cookies"),
    "wooden cabinet": ("wooden cabinet", "wood cabinet", "wooden cupboard"),
    "cabinet shelf": ("cabinet shelf", "shelf of the cabinet", "shelf in the cabinet"),
    "cabinet": ("cabinet", "cupboard"),
    "stove": ("stove", "stovetop", "cooktop"),
    "alphabet soup": ("alphabet soup", "can of alphabet soup", "alphabet soup can"),
    "cream cheese": ("cream cheese", "cream cheese box", "pack of cream cheese"),
    "salad dressing": ("salad dressing", "bottle of salad dressing", "salad dressing bottle"),
    "bbq sauce": ("bbq sauce", "barbecue sauce", "bottle of barbecue sauce"),
    "ketchup": ("ketchup", "ketchup bottle", "bottle of ketchup"),
    "tomato sauce": ("tomato sauce", "can of tomato sauce", "tomato sauce can"),
    "butter": ("butter", "box of butter", "butter package"),
    "milk": ("milk", "milk carton", "carton of milk"),
    "chocolate pudding": ("chocolate pudding", "chocolate pudding box", "pack of chocolate pudding"),
    "orange juice": ("orange juice", "orange juice carton", "carton of orange juice"),
    "basket": ("basket", "storage basket"),
    "wine bottle": ("wine bottle", "bottle of wine"),
    "rack": ("rack", "wine rack"),
    # Not "upper"/"lower": with three drawers those could mean the middle one.
    "top drawer": ("top drawer", "topmost drawer", "uppermost drawer"),
    "middle drawer": ("middle drawer", "center drawer"),
    "bottom drawer": ("bottom drawer", "bottommost drawer", "lowest drawer"),
    "drawer": ("drawer",),
    "microwave": ("microwave", "microwave oven"),
    "frying pan": ("frying pan", "skillet", "pan"),
    "right moka pot": ("right moka pot", "moka pot on the right", "right-hand moka pot"),
    "moka pot": ("moka pot", "moka coffee pot"),
    "tray": ("tray", "serving tray"),
    "red mug": ("red mug", "red cup", "red coffee mug"),
    "book": ("book",),
    "caddy": ("caddy", "desk caddy"),
    "front compartment": ("front compartment", "front section", "front slot"),
    "back compartment": ("back compartment", "back section", "rear compartment"),
    "table": ("table",),
}

#: Longest heads first so "black bowl" wins over "bowl" and "cabinet shelf" over "cabinet".
_HEADS_LONGEST_FIRST = sorted(OBJECT_SYNONYMS, key=len, reverse=True)

#: Relations between a moved object and its target, longest first for parsing.
RELATIONS: tuple[str, ...] = (
    "to the front of",
    "to the left of",
    "to the right of",
    "on top of",
    "in front of",
    "inside",
    "into",
    "onto",
    "on",
    "in",
)


@dataclass(frozen=True)
class NounPhrase:
    head: str  #: a key of OBJECT_SYNONYMS, or the raw words of an unknown object
    qualifier: "Qualifier | None" = None
    of: "NounPhrase | None" = None  #: "the top drawer *of the wooden cabinet*"


@dataclass(frozen=True)
class Qualifier:
    kind: str  #: "between", "next to", "on", "in", "table center", "position"
    objects: tuple[NounPhrase, ...] = ()
    position: str = ""  #: for kind "position": "on the left", "in the middle", ...


@dataclass(frozen=True)
class PickPlace:
    obj: NounPhrase
    relation: str  #: one of RELATIONS
    target: NounPhrase | None  #: None: "inside" the object of the preceding action
    explicit_pick: bool  #: the instruction said "pick up ... and place it ..."


@dataclass(frozen=True)
class Articulate:
    verb: str  #: "open" / "close"
    obj: NounPhrase


@dataclass(frozen=True)
class TurnOn:
    obj: NounPhrase


@dataclass(frozen=True)
class Push:
    obj: NounPhrase
    relation: str
    target: NounPhrase


@dataclass(frozen=True)
class Sequence:
    first: Articulate
    then: PickPlace


@dataclass(frozen=True)
class Unparsed:
    text: str


Action = PickPlace | Articulate | TurnOn | Push | Sequence | Unparsed

_REL = "|".join(re.escape(r) for r in RELATIONS)
_POSITIONS = ("on the left", "on the right", "in the middle", "in the center")


def parse_noun_phrase(text: str) -> NounPhrase:
    """'the black bowl next to the ramekin' -> NounPhrase('black bowl', Qualifier('next to', ...))."""
    text = text.strip()
    words = text.removeprefix("the ").strip()
    for head in _HEADS_LONGEST_FIRST:
        if words == head or words.startswith(head + " "):
            rest = words[len(head) :].strip()
            if not rest:
                return NounPhrase(head)
            if rest.startswith("of the "):
                return NounPhrase(head, of=parse_noun_phrase(rest[len("of ") :]))
            qualifier = _parse_qualifier(rest)
            if qualifier is not None:
                return NounPhrase(head, qualifier=qualifier)
            break
    return NounPhrase(words)  # unknown object: keep its words verbatim


def _parse_qualifier(rest: str) -> Qualifier | None:
    if rest in _POSITIONS:
        return Qualifier("position", position=rest)
    if rest in ("from table center", "from the table center", "at the table center"):
        return Qualifier("table center")
    m = re.fullmatch(r"between (the .+?) and (the .+)", rest)
    if m:
        return Qualifier("between", (parse_noun_phrase(m[1]), parse_noun_phrase(m[2])))
    for prep in ("next to", "on", "in"):
        if rest.startswith(prep + " the "):
            return Qualifier(prep, (parse_noun_phrase(rest[len(prep) + 1 :]),))
    return None


def parse_instruction(instruction: str) -> Action:
    """The meaning frame of a LIBERO-style instruction; ``Unparsed`` if no pattern fits."""
    text = normalize_text(instruction)
    m = re.fullmatch(rf"pick up (the .+?) and (?:place|put) it ({_REL}) (the .+)", text)
    if m:
        return PickPlace(parse_noun_phrase(m[1]), m[2], parse_noun_phrase(m[3]), explicit_pick=True)
    m = re.fullmatch(r"(open|close) (the .+?) and (?:put|place) (the .+?) (?:inside|in it|into it)", text)
    if m:
        first = Articulate(m[1], parse_noun_phrase(m[2]))
        return Sequence(first, PickPlace(parse_noun_phrase(m[3]), "inside", None, explicit_pick=False))
    m = re.fullmatch(rf"(?:put|place) (the .+?) ({_REL}) (the .+)", text)
    if m:
        return PickPlace(parse_noun_phrase(m[1]), m[2], parse_noun_phrase(m[3]), explicit_pick=False)
    m = re.fullmatch(r"(open|close) (the .+)", text)
    if m:
        return Articulate(m[1], parse_noun_phrase(m[2]))
    m = re.fullmatch(r"turn on (the .+)", text)
    if m:
        return TurnOn(parse_noun_phrase(m[1]))
    m = re.fullmatch(rf"push (the .+?) ({_REL}) (the .+)", text)
    if m:
        return Push(parse_noun_phrase(m[1]), m[2], parse_noun_phrase(m[3]))
    return Unparsed(text)


# --------------------------------------------------------------------------------------------
# Realisation
# --------------------------------------------------------------------------------------------


def _pick(rng: np.random.Generator, options: tuple[str, ...] | list[str]) -> str:
    return options[int(rng.integers(len(options)))]


def realise_noun_phrase(np_: NounPhrase, rng: np.random.Generator) -> str:
    """'the ...' with a synonym of the head and a rephrased qualifier / possessive."""
    head = _pick(rng, OBJECT_SYNONYMS.get(np_.head, (np_.head,)))
    if np_.of is not None:
        owner = realise_noun_phrase(np_.of, rng)
        # Possessive only where it reads naturally: a plain owner ("the wooden cabinet's").
        if " of " not in owner and " on the " not in owner and rng.random() < 0.5:
            return f"{owner}'s {head}"
        return f"the {head} of {owner}"
    if np_.qualifier is None:
        return f"the {head}"
    return f"the {head} {realise_qualifier(np_.qualifier, rng)}"


_POSITION_SYNONYMS: dict[str, tuple[str, ...]] = {
    "on the left": ("on the left", "on the left side", "on the left-hand side", "that is on the left"),
    "on the right": ("on the right", "on the right side", "on the right-hand side", "that is on the right"),
    "in the middle": ("in the middle", "in the center", "that is in the middle", "in the middle position"),
    "in the center": ("in the center", "in the middle", "that is in the center"),
}

_QUALIFIER_FRAMES: dict[str, tuple[str, ...]] = {
    "next to": ("next to {0}", "beside {0}", "by {0}", "right next to {0}", "that is next to {0}", "located next to {0}"),
    "on": ("on {0}", "on top of {0}", "sitting on {0}", "that is on {0}", "resting on {0}"),
    "in": ("in {0}", "inside {0}", "that is in {0}", "sitting in {0}"),
    "between": (
        "between {0} and {1}",
        "between {1} and {0}",
        "located between {0} and {1}",
        "that is between {0} and {1}",
        "sitting between {1} and {0}",
    ),
    "table center": (
        "from the table center",
        "at the center of the table",
        "in the middle of the table",
        "from the center of the table",
        "that is at the center of the table",
    ),
}


def realise_qualifier(q: Qualifier, rng: np.random.Generator) -> str:
    if q.kind == "position":
        return _pick(rng, _POSITION_SYNONYMS.get(q.position, (q.position,)))
    frame = _pick(rng, _QUALIFIER_FRAMES[q.kind])
    return frame.format(*(realise_noun_phrase(o, rng) for o in q.objects))


#: Relation -> ways to say it after a placing verb (motion) and as a resulting state.
_RELATION_MOTION: dict[str, tuple[str, ...]] = {
    "in": ("in", "into", "inside"),
    "into": ("into", "in", "inside"),
    "inside": ("inside", "into"),
    "on": ("on", "onto", "on top of"),
    "onto": ("onto", "on", "on top of"),
    "on top of": ("on top of", "onto the top of", "up on top of"),
    "to the left of": ("to the left of", "on the left side of", "just left of"),
    "to the right of": ("to the right of", "on the right side of", "just right of"),
    "to the front of": ("to the front of", "toward the front of", "up to the front of"),
    "in front of": ("in front of", "to the front of"),
}
_RELATION_STATE: dict[str, tuple[str, ...]] = {
    "in": ("in", "inside"),
    "into": ("in", "inside"),
    "inside": ("inside", "in"),
    "on": ("on", "on top of"),
    "onto": ("on", "on top of"),
    "on top of": ("on top of", "atop"),
    "to the left of": ("to the left of", "on the left side of"),
    "to the right of": ("to the right of", "on the right side of"),
    "to the front of": ("in front of", "right in front of"),
    "in front of": ("in front of",),
}

_PICK_VERBS = ("pick up", "grab", "take", "lift", "grasp", "pick up")
_PLACE_IT_VERBS = ("place", "put", "set")
_MOVE_VERBS = ("put", "place", "move", "set", "transfer")
#: Declarative verbs: motion ("go into") or resulting state ("end up in").
_GO_MOTION_VERBS = ("should go", "needs to go", "has to go")
_GO_STATE_VERBS = ("should end up", "needs to end up", "has to end up")
#: Verbs that read badly with a bare "on" / "in" ("transfer it on the plate").
_DIRECTIONAL_VERBS = ("move", "transfer")

#: Frames around an imperative clause; the original "{}" is among them.
_IMPERATIVE_FRAMES: tuple[str, ...] = (
    "{}",
    "please {}",
    "{}, please",
    "could you {}?",
    "can you {}?",
    "would you {}?",
    "I need you to {}",
    "I want you to {}",
    "I'd like you to {}",
    "your task is to {}",
    "the goal is to {}",
    "go ahead and {}",
    "now {}",
    "try to {}",
    "you should {}",
    "kindly {}",
    "it's time to {}",
    "robot, {}",
    "the robot should {}",
    "let's {}",
)
_DECLARATIVE_FRAMES: tuple[str, ...] = ("{}", "in this task, {}", "for this task, {}", "here, {}", "{}, please")


def _target_text(action: PickPlace, rng: np.random.Generator, state: bool, directional: bool = False) -> str:
    options = (_RELATION_STATE if state else _RELATION_MOTION)[action.relation]
    if directional:
        options = tuple(o for o in options if o not in ("on", "in")) or options
    rel = _pick(rng, options)
    if action.target is None:  # "put the bowl inside" (the drawer opened before)
        return rel if rel in ("inside",) and rng.random() < 0.5 else f"{rel} it"
    return f"{rel} {realise_noun_phrase(action.target, rng)}"


def _pick_place_clause(a: PickPlace, rng: np.random.Generator) -> tuple[str, bool]:
    """(clause, is_imperative)."""
    obj = realise_noun_phrase(a.obj, rng)
    # "pick the ketchup up" reads well; "pick the bowl between the plate and the ramekin up" does not.
    light_object = len(obj.split()) <= 4
    forms = ["one-verb", "state", "go", "end-up", "two-verb"] + (["particle"] if light_object else [])
    if a.explicit_pick:  # keep the original's two-step structure the most frequent
        forms.append("two-verb")
    form = _pick(rng, forms)
    if form == "one-verb":
        verb = _pick(rng, _MOVE_VERBS)
        return f"{verb} {obj} {_target_text(a, rng, state=False, directional=verb in _DIRECTIONAL_VERBS)}", True
    if form == "state":
        result = _pick(rng, ("is", "ends up", "sits"))
        return f"move {obj} so that it {result} {_target_text(a, rng, state=True)}", True
    if form == "go":
        return f"{obj} {_pick(rng, _GO_MOTION_VERBS)} {_target_text(a, rng, state=False)}", False
    if form == "end-up":
        return f"{obj} {_pick(rng, _GO_STATE_VERBS)} {_target_text(a, rng, state=True)}", False
    glue = _pick(rng, (" and", ", then", " and then"))
    place = _pick(rng, _PLACE_IT_VERBS)
    if form == "particle":
        return f"pick {obj} up{glue} {place} it {_target_text(a, rng, state=False)}", True
    lead = "first " if rng.random() < 0.25 else ""
    return f"{lead}{_pick(rng, _PICK_VERBS)} {obj}{glue} {place} it {_target_text(a, rng, state=False)}", True


_OPEN_VERBS: dict[str, tuple[str, ...]] = {
    "drawer": ("open", "pull open", "open up", "slide open"),
    "other": ("open", "open up", "swing open"),
}
_CLOSE_VERBS: dict[str, tuple[str, ...]] = {
    "drawer": ("close", "shut", "push shut", "slide shut"),
    "other": ("close", "shut", "swing shut"),
}


def _articulate_clause(a: Articulate, rng: np.random.Generator) -> tuple[str, bool]:
    obj = realise_noun_phrase(a.obj, rng)
    kind = "drawer" if "drawer" in a.obj.head else "other"
    verbs = (_OPEN_VERBS if a.verb == "open" else _CLOSE_VERBS)[kind]
    form = int(rng.integers(4))
    if form <= 1:
        return f"{_pick(rng, verbs)} {obj}", True
    if form == 2:
        verb = _pick(rng, verbs)
        if " " in verb:  # "pull open" -> "pull the drawer open"
            v, particle = verb.split(" ", 1)
            return f"{v} {obj} {particle}", True
        return f"make sure {obj} is {'open' if a.verb == 'open' else 'closed'}", True
    done = "opened" if a.verb == "open" else "closed"
    return f"{obj} {_pick(rng, ('should be', 'needs to be', 'has to be'))} {done}", False


def _turn_on_clause(a: TurnOn, rng: np.random.Generator) -> tuple[str, bool]:
    obj = realise_noun_phrase(a.obj, rng)
    form = int(rng.integers(4))
    if form == 0:
        return f"{_pick(rng, ('turn on', 'switch on', 'power on'))} {obj}", True
    if form == 1:
        return f"{_pick(rng, ('turn', 'switch'))} {obj} on", True
    if form == 2:
        return f"{_pick(rng, ('make sure', 'ensure'))} {obj} is {_pick(rng, ('on', 'turned on', 'switched on'))}", True
    return f"{obj} {_pick(rng, ('should be', 'needs to be'))} {_pick(rng, ('turned on', 'switched on'))}", False


def _push_clause(a: Push, rng: np.random.Generator) -> tuple[str, bool]:
    obj = realise_noun_phrase(a.obj, rng)
    tgt = realise_noun_phrase(a.target, rng)
    form = int(rng.integers(3))
    if form == 0:
        return f"{_pick(rng, ('push', 'slide', 'shove', 'nudge'))} {obj} {_pick(rng, _RELATION_MOTION[a.relation])} {tgt}", True
    if form == 1:
        return f"{_pick(rng, ('push', 'slide'))} {obj} until it is {_pick(rng, _RELATION_STATE[a.relation])} {tgt}", True
    return f"move {obj} {_pick(rng, _RELATION_MOTION[a.relation])} {tgt} by {_pick(rng, ('pushing', 'sliding'))} it", True


def _sequence_clause(a: Sequence, rng: np.random.Generator) -> tuple[str, bool]:
    first, _ = _articulate_clause(a.first, rng)
    while not _starts_imperative(first):  # both halves must be commands to join them
        first, _ = _articulate_clause(a.first, rng)
    obj = realise_noun_phrase(a.then.obj, rng)
    verb = _pick(rng, _MOVE_VERBS)
    then = f"{verb} {obj} {_target_text(a.then, rng, state=False, directional=verb in _DIRECTIONAL_VERBS)}"
    glue = _pick(rng, ("{} and {}", "{}, then {}", "first {}, then {}", "{} and then {}", "{}; after that, {}"))
    return glue.format(first, then), True


def _starts_imperative(clause: str) -> bool:
    return not clause.startswith("the ") and not clause.startswith("make sure")


def realise(action: Action, rng: np.random.Generator) -> str:
    """One random surface form of a meaning frame, with a random sentence frame around it."""
    if isinstance(action, PickPlace):
        clause, imperative = _pick_place_clause(action, rng)
    elif isinstance(action, Articulate):
        clause, imperative = _articulate_clause(action, rng)
    elif isinstance(action, TurnOn):
        clause, imperative = _turn_on_clause(action, rng)
    elif isinstance(action, Push):
        clause, imperative = _push_clause(action, rng)
    elif isinstance(action, Sequence):
        clause, imperative = _sequence_clause(action, rng)
    else:
        clause, imperative = action.text, True
    frame = _pick(rng, _IMPERATIVE_FRAMES if imperative else _DECLARATIVE_FRAMES)
    return re.sub(r"\s+", " ", frame.format(clause)).strip()


def noun_phrase_forms(np_: NounPhrase) -> list[tuple[str, ...]]:
    """The synonym sets a paraphrase of ``np_`` must draw from: head, owner and qualifier objects."""
    forms = [OBJECT_SYNONYMS.get(np_.head, (np_.head,))]
    if np_.of is not None:
        forms += noun_phrase_forms(np_.of)
    if np_.qualifier is not None:
        for o in np_.qualifier.objects:
            forms += noun_phrase_forms(o)
    return forms
