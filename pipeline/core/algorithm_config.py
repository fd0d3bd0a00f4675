"""Per-algorithm config sections: the registry the lifelong algorithms put their parameters in.

An algorithm with parameters (EWC's lambda, PackNet's prune ratio) defines its own config
dataclass next to it (``pipeline/lifelong/algos/<algo>.py``), subclassing ``AlgorithmConfig``
and registered under the algorithm's name in ``ALGORITHM_CONFIGS``; the class's defaults are
the only defaults of those parameters, and its ``validate`` runs at construction.
``RunConfig.algorithms`` maps algorithm name -> section (``resolve_sections``): a registered
section is built and validated with the run config; a section whose class is not registered in
this process (``pipeline.lifelong.algos`` not imported) stays the plain dict it was given and is
validated when the algorithm is built (``build_section``).

``upgrade_layout`` turns a config dict of the flat layout (before these sections: EWC and PackNet
fields in ``train``) into the current one, so old config, checkpoint and result files load to
the same values.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any, ClassVar

from pipeline.core.errors import ValidationError
from pipeline.core.registry import Registry


class AlgorithmConfig:
    """Base of an algorithm's config dataclass: ``validate`` runs when it is built.

    ``name`` is the algorithm's registered name (messages say ``algorithms.<name>.<field>``)."""

    name: ClassVar[str] = ""

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        """Raise ``ValidationError`` naming the field when a value is out of range."""

    def field_name(self, field: str) -> str:
        return f"algorithms.{self.name}.{field}"


#: Algorithm name -> its config class (``@ALGORITHM_CONFIGS.register("ewc")``).
ALGORITHM_CONFIGS: Registry[type[AlgorithmConfig]] = Registry("algorithm config")


def register_algorithm_config(name: str):
    """Class decorator: register an ``AlgorithmConfig`` dataclass as algorithm ``name``'s section."""

    def decorator(cls: type[AlgorithmConfig]) -> type[AlgorithmConfig]:
        if not (isinstance(cls, type) and issubclass(cls, AlgorithmConfig) and dataclasses.is_dataclass(cls)):
            raise TypeError(f"{cls!r} must be an AlgorithmConfig dataclass")
        cls.name = name
        return ALGORITHM_CONFIGS.register(name)(cls)

    return decorator


def build_section(cls: type[AlgorithmConfig], value: AlgorithmConfig | Mapping[str, Any] | None) -> AlgorithmConfig:
    """``value`` as a validated ``cls``: None gives the defaults, a dict its fields (unknown ones
    refused), an instance is validated again (it may have been changed since it was built)."""
    if value is None:
        return cls()
    if isinstance(value, cls):
        value.validate()
        return value
    if isinstance(value, Mapping):
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(value) - known)
        if unknown:
            raise ValidationError(f"unknown {cls.__name__} field(s) of algorithms.{cls.name}: {unknown}; "
                                  f"known: {', '.join(sorted(known))}")
        return cls(**value)
    raise ValidationError(f"algorithms.{cls.name} must be a {cls.__name__} or a dict; got {type(value).__name__}")


def resolve_sections(sections: Mapping[str, Any] | None) -> dict[str, Any]:
    """Every registered algorithm's section, built and validated (defaults where none is given),
    plus the given sections of algorithms not registered in this process, as given."""
    sections = dict(sections or {})
    registered = ALGORITHM_CONFIGS.names()
    out: dict[str, Any] = {}
    for name in registered:
        out[name] = build_section(ALGORITHM_CONFIGS.get(name), sections.pop(name, None))
    if registered and sections:
        raise ValidationError(f"algorithms has section(s) {sorted(sections)} of no algorithm with parameters; "
                              f"known: {', '.join(registered)}")
    for name, value in sections.items():
        if not isinstance(value, Mapping):
            raise ValidationError(f"algorithms.{name} must be a dict; got {type(value).__name__}")
        out[name] = dict(value)
    return out


#: Fields of ``TrainConfig`` in the flat layout -> (algorithm, field of its section).
FLAT_TRAIN_FIELDS: dict[str, tuple[str, str]] = {
    "ewc_lambda": ("ewc", "lambda_"),
    "ewc_gamma": ("ewc", "gamma"),
    "packnet_prune_ratio": ("packnet", "prune_ratio"),
    "packnet_post_prune_epochs": ("packnet", "post_prune_epochs"),
}


def upgrade_layout(data: Mapping[str, Any]) -> dict[str, Any]:
    """A copy of a ``RunConfig`` dict with the flat layout's ``train.<algo>_<field>`` entries
    (``FLAT_TRAIN_FIELDS``) moved to ``algorithms.<algo>.<field>``; a dict of the current layout
    comes back equal.  A value given both ways must agree."""
    out = dict(data)
    train = out.get("train")
    if not isinstance(train, Mapping) or not set(train) & set(FLAT_TRAIN_FIELDS):
        return out
    train = dict(train)
    algorithms = {k: dict(v) if isinstance(v, Mapping) else v for k, v in (out.get("algorithms") or {}).items()}
    for old in [k for k in train if k in FLAT_TRAIN_FIELDS]:
        algo, name = FLAT_TRAIN_FIELDS[old]
        value = train.pop(old)
        section = algorithms.setdefault(algo, {})
        if name in section and section[name] != value:
            raise ValidationError(f"train.{old} = {value!r} and algorithms.{algo}.{name} = {section[name]!r} disagree")
        section[name] = value
    out["train"], out["algorithms"] = train, algorithms
    return out
