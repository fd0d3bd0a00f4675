"""The modes of the run configuration: one ``StrEnum`` per mode field, checked on assignment.

A mode is a field that takes one of a fixed set of names (``review.weighting``: ``rwla`` or
``rula``).  Each is a ``Mode`` (an ``enum.StrEnum``): a member is a ``str`` equal to its value, so
comparisons with strings, dict lookups, ``json.dumps``, f-strings and ``repr`` give what the
plain string gives.  ``ModeFields`` is the base of every config section: assigning a mode field
(in ``__init__``, ``dataclasses.replace`` or later) turns the value into its member or raises a
one-line ``ValidationError`` naming the field and listing the allowed values.
"""

from __future__ import annotations

import enum
import types
import typing
from typing import Any, ClassVar, Union

from pipeline.core.errors import ValidationError


class Mode(enum.StrEnum):
    """A named choice of a config field; its members are the allowed values."""

    def __repr__(self) -> str:  # as the plain string, so messages with !r read as before
        return repr(self.value)

    @classmethod
    def values(cls) -> tuple[str, ...]:
        """The allowed values, as plain strings, in declaration order."""
        return tuple(member.value for member in cls)


def parse_mode(mode: type[Mode], value: Any, what: str, *, optional: bool = False) -> Mode | None:
    """``value`` as a member of ``mode``; ``ValidationError`` naming ``what`` if it is none of them.

    ``optional``: None is allowed (and returned)."""
    if value is None and optional:
        return None
    if isinstance(value, str):
        try:
            return mode(value)
        except ValueError:
            pass
    allowed = ", ".join(mode.values())
    raise ValidationError(f"{what} must be {'null or ' if optional else ''}one of {allowed}; got {value!r}")


def _mode_of(hint: Any) -> tuple[type[Mode], bool] | None:
    """(mode, optional) of a field's type hint when it is a ``Mode`` or ``Mode | None``."""
    if isinstance(hint, type) and issubclass(hint, Mode):
        return hint, False
    if typing.get_origin(hint) in (Union, types.UnionType):
        args = typing.get_args(hint)
        modes = [a for a in args if isinstance(a, type) and issubclass(a, Mode)]
        if len(modes) == 1 and set(args) == {modes[0], type(None)}:
            return modes[0], True
    return None


class ModeFields:
    """Base of a config section whose ``Mode``-typed fields are parsed whenever they are set.

    ``section`` names the section in messages (``policy.head must be one of ...``)."""

    section: ClassVar[str] = ""
    _mode_fields: ClassVar[dict[type, dict[str, tuple[type[Mode], bool]]]] = {}

    @classmethod
    def mode_fields(cls) -> dict[str, tuple[type[Mode], bool]]:
        """Field name -> (its mode, whether None is allowed), from the type hints."""
        if cls not in ModeFields._mode_fields:
            hints = typing.get_type_hints(cls)
            ModeFields._mode_fields[cls] = {
                name: found for name, hint in hints.items() if (found := _mode_of(hint)) is not None
            }
        return ModeFields._mode_fields[cls]

    def __setattr__(self, name: str, value: Any) -> None:
        spec = type(self).mode_fields().get(name)
        if spec is not None:
            value = parse_mode(spec[0], value, f"{self.section}.{name}" if self.section else name, optional=spec[1])
        object.__setattr__(self, name, value)


def plain(value: Any) -> Any:
    """``value`` with every ``Mode`` member replaced by its plain string (containers copied,
    tuples kept as tuples): what a config writes, pickles into checkpoints or hands to JSON."""
    if isinstance(value, Mode):
        return value.value
    if isinstance(value, dict):
        return {k: plain(v) for k, v in value.items()}
    if isinstance(value, list):
        return [plain(v) for v in value]
    if isinstance(value, tuple):
        return tuple(plain(v) for v in value)
    return value


# --------------------------------------------------------------------------------------------
# Simulation (``EnvConfig``)
# --------------------------------------------------------------------------------------------


class RenderProfile(Mode):
    """What the offscreen cameras draw (``pipeline.sim.render_profile``): the package's meshes, or
    visual-only meshes simplified to a triangle budget (pixels only; physics is the same)."""

    FULL = "full"
    LOWPOLY = "lowpoly"


# --------------------------------------------------------------------------------------------
# Policy (``PolicyConfig``)
# --------------------------------------------------------------------------------------------


class VectorDtype(Mode):
    """How the store keeps frame embeddings (``store.codec``): floats as they are, or b-bit
    square-root-companded codes over the image encoder's output range."""

    FLOAT32 = "float32"
    FLOAT16 = "float16"
    U8_SQRT = "u8-sqrt"
    U5_SQRT = "u5-sqrt"


class Tokenization(Mode):
    """``modality``: one token per modality per step (LIBERO); ``concat``: one token per step."""

    MODALITY = "modality"
    CONCAT = "concat"


class InputNormalization(Mode):
    """``none``: inputs as stored; ``standardize``: per-dimension mean/std of the first stage."""

    NONE = "none"
    STANDARDIZE = "standardize"


class Head(Mode):
    """``gmm``: the paper's mixture head; ``deterministic``: one tanh mean, fixed unit std."""

    GMM = "gmm"
    DETERMINISTIC = "deterministic"


class Inference(Mode):
    """``mode``: mean of the most likely component; ``sample``: draw from the mixture."""

    MODE = "mode"
    SAMPLE = "sample"


# --------------------------------------------------------------------------------------------
# Review (``ReviewConfig``)
# --------------------------------------------------------------------------------------------


class Weighting(Mode):
    """``rwla``: selective per-frame weights; ``rula``: uniform weights."""

    RWLA = "rwla"
    RULA = "rula"


class RetrievalDistance(Mode):
    """``paper``: ``alpha_v * L2(scene) + alpha_l * L2(language)``; ``scaled``: each term first
    divided by its median pairwise distance over the memory M."""

    PAPER = "paper"
    SCALED = "scaled"


class BandReference(Mode):
    """What the band fractions are of: the smoothed EDC's ``max`` or its ``range`` (min to max)."""

    MAX = "max"
    RANGE = "range"


class EdcFeatures(Mode):
    """What the EDM compares (``pipeline.review.weighting.EDC_FEATURES`` implements each):
    ``<camera>`` raw pooled embeddings, ``<camera>_std`` standardised per dimension,
    ``<camera>_rel`` each frame minus its sequence's first frame; ``both``/``both_rel`` the two
    cameras standardised and concatenated."""

    AGENTVIEW = "agentview"
    AGENTVIEW_STD = "agentview_std"
    AGENTVIEW_REL = "agentview_rel"
    EYE_IN_HAND = "eye_in_hand"
    EYE_IN_HAND_STD = "eye_in_hand_std"
    EYE_IN_HAND_REL = "eye_in_hand_rel"
    BOTH = "both"
    BOTH_REL = "both_rel"


class WeightNorm(Mode):
    """``mean``: mean 1 per demo; ``l1``: sum 1 per demo."""

    MEAN = "mean"
    L1 = "l1"


class AdaptStart(Mode):
    """How the local adaptation's optimiser starts (``ReviewConfig.adapt_start``)."""

    FRESH = "fresh"
    WARMUP = "warmup"
    LOW_LR = "low_lr"
    PREWARMED = "prewarmed"
    CARRIED = "carried"
