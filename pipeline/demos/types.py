"""The demonstration types: a ``Demo`` in memory, a demo file's metadata, a demo's index entry.

``Demo`` is validated on construction (shapes, dtypes, finite values; images uint8, everything
else cast to float64), so every ``Demo`` that exists is well formed; a bad field raises
``ValidationError`` naming it.  ``DemoFileMeta`` is the ``data`` group's attributes of a demo file
(LIBERO's and ours) and ``DemoIndexEntry`` a demo's attributes without its arrays; how both are
stored is ``pipeline.demos.hdf5``'s business.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from pipeline.core.errors import ValidationError

ACTION_DIM = 7
#: Low-dimensional observations and their widths.
LOW_DIM_WIDTHS: dict[str, int] = {
    "joint_states": 7,
    "gripper_states": 2,
    "ee_pos": 3,
    "ee_ori": 3,
}
#: The camera images, (T, H, W, 3) uint8 each.
IMAGE_FIELDS: tuple[str, ...] = ("agentview_rgb", "eye_in_hand_rgb")


# --------------------------------------------------------------------------------------------
# The in-memory demonstration
# --------------------------------------------------------------------------------------------


@dataclass
class Demo:
    """One demonstration: T aligned steps of observations, actions and sim states.

    Validated on construction: shapes, dtypes (images uint8; the rest are cast to float64) and
    finite values; a bad field raises ``ValidationError`` naming it.
    """

    agentview_rgb: np.ndarray  #: (T, H, W, 3) uint8, raw env orientation (LIBERO's datasets)
    eye_in_hand_rgb: np.ndarray  #: (T, H, W, 3) uint8
    joint_states: np.ndarray  #: (T, 7)
    gripper_states: np.ndarray  #: (T, 2)
    ee_pos: np.ndarray  #: (T, 3)
    ee_ori: np.ndarray  #: (T, 3) axis-angle
    actions: np.ndarray  #: (T, 7) clean expert actions (the training labels)
    states: np.ndarray  #: (T, S) flattened MuJoCo states; observation t is rendered from states[t]
    language: str  #: the task's original instruction
    suite: str
    task_name: str
    #: Index of the package init state the demo started from; None for demos of unknown origin
    #: (official LIBERO files are teleoperated and carry no index).
    init_state_index: int | None
    rewards: np.ndarray | None = None  #: (T,) optional
    dones: np.ndarray | None = None  #: (T,) optional
    #: (T, 7) the actions actually executed (clean + DART noise, clipped); None if unknown.
    executed_actions: np.ndarray | None = None
    expert_seed: int | None = None
    dart_noise_std: float | None = None
    #: (B, 3) / (B, 4) the MuJoCo model's body positions and quaternions during the demo.  LIBERO
    #: places fixtures (cabinets, stoves, racks) by writing ``model.body_pos`` at every reset, at
    #: random within their regions (~1 cm); that layout is not part of ``states``, so replaying the
    #: states needs it too.  None if unknown (official LIBERO files keep it in ``model_file``).
    model_body_pos: np.ndarray | None = None
    model_body_quat: np.ndarray | None = None
    #: The demo's key in the file it was read from (``demo_3``); None for a demo not yet stored.
    key: str | None = None
    #: Anything else worth keeping (e.g. the source file for imported demos).
    extra: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.validate()

    def __len__(self) -> int:
        return int(self.actions.shape[0])

    @property
    def ee_states(self) -> np.ndarray:
        """(T, 6) = [ee_pos, ee_ori], LIBERO's ``obs/ee_states``."""
        return np.concatenate([self.ee_pos, self.ee_ori], axis=1)

    def validate(self) -> None:
        """Check (and normalise dtypes of) every field; raise ``ValidationError`` naming the field."""
        where = f"demo {self.suite}/{self.task_name} init {self.init_state_index}"
        if not isinstance(self.language, str) or not self.language.strip():
            raise ValidationError(f"{where}: field 'language' must be a non-empty string; got {self.language!r}")
        for name in ("suite", "task_name"):
            if not isinstance(getattr(self, name), str) or not getattr(self, name):
                raise ValidationError(f"{where}: field {name!r} must be a non-empty string")
        if self.init_state_index is not None:
            if isinstance(self.init_state_index, bool) or not isinstance(self.init_state_index, (int, np.integer)):
                raise ValidationError(f"{where}: field 'init_state_index' must be an int or None")
            if self.init_state_index < 0:
                raise ValidationError(f"{where}: field 'init_state_index' must be >= 0; got {self.init_state_index}")
            self.init_state_index = int(self.init_state_index)

        self.actions = _float_array(where, "actions", self.actions, width=ACTION_DIM)
        n_steps = self.actions.shape[0]
        if n_steps < 1:
            raise ValidationError(f"{where}: field 'actions' has no steps")
        for name in IMAGE_FIELDS:
            value = getattr(self, name)
            if not isinstance(value, np.ndarray) or value.dtype != np.uint8:
                raise ValidationError(
                    f"{where}: field {name!r} must be a uint8 array; got {getattr(value, 'dtype', type(value))}"
                )
            if value.ndim != 4 or value.shape[-1] != 3:
                raise ValidationError(f"{where}: field {name!r} must have shape (T, H, W, 3); got {value.shape}")
        for name, width in LOW_DIM_WIDTHS.items():
            setattr(self, name, _float_array(where, name, getattr(self, name), width=width))
        self.states = _float_array(where, "states", self.states, width=None)
        if self.executed_actions is not None:
            self.executed_actions = _float_array(where, "executed_actions", self.executed_actions, width=ACTION_DIM)
        for name in ("rewards", "dones"):
            value = getattr(self, name)
            if value is not None:
                value = np.asarray(value)
                if value.ndim != 1:
                    raise ValidationError(f"{where}: field {name!r} must have shape (T,); got {value.shape}")
                if not np.all(np.isfinite(value.astype(np.float64))):
                    raise ValidationError(f"{where}: field {name!r} has NaN/inf values")
                setattr(self, name, value)
        lengths = {
            name: getattr(self, name).shape[0]
            for name in (*IMAGE_FIELDS, *LOW_DIM_WIDTHS, "states", "executed_actions", "rewards", "dones")
            if getattr(self, name) is not None
        }
        wrong = {name: n for name, n in lengths.items() if n != n_steps}
        if wrong:
            raise ValidationError(f"{where}: fields have lengths {wrong} but 'actions' has {n_steps} steps")
        for name, width in (("model_body_pos", 3), ("model_body_quat", 4)):
            if getattr(self, name) is not None:
                setattr(self, name, _float_array(where, name, getattr(self, name), width=width))
        if (self.model_body_pos is None) != (self.model_body_quat is None) or (
            self.model_body_pos is not None and len(self.model_body_pos) != len(self.model_body_quat)
        ):
            raise ValidationError(f"{where}: fields 'model_body_pos' and 'model_body_quat' must come together, one row per body")
        if self.dart_noise_std is not None:
            self.dart_noise_std = float(self.dart_noise_std)
        if self.expert_seed is not None:
            self.expert_seed = int(self.expert_seed)


def _float_array(where: str, name: str, value: Any, width: int | None) -> np.ndarray:
    try:
        array = np.asarray(value)
    except Exception as exc:  # ragged lists and the like
        raise ValidationError(f"{where}: field {name!r} is not an array ({exc})") from None
    if not (np.issubdtype(array.dtype, np.floating) or np.issubdtype(array.dtype, np.integer)):
        raise ValidationError(f"{where}: field {name!r} must be numeric; got dtype {array.dtype}")
    array = array.astype(np.float64, copy=False)
    if array.ndim != 2 or (width is not None and array.shape[1] != width):
        expected = f"(T, {width})" if width is not None else "(T, S)"
        raise ValidationError(f"{where}: field {name!r} must have shape {expected}; got {array.shape}")
    if not np.all(np.isfinite(array)):
        bad = int(np.argwhere(~np.isfinite(array))[0][0])
        raise ValidationError(f"{where}: field {name!r} has NaN/inf values (first at step {bad})")
    return array


# --------------------------------------------------------------------------------------------
# File-level metadata
# --------------------------------------------------------------------------------------------


@dataclass
class DemoFileMeta:
    """The ``data`` group's attributes of a demo file."""

    language: str  #: problem_info["language_instruction"]
    suite: str
    task_name: str
    bddl_file_name: str = ""
    bddl_file_content: str = ""
    problem_name: str = ""
    domain_name: str = "robosuite"
    env_name: str = ""
    env_args: dict[str, Any] = field(default_factory=dict)
    #: Our generation settings (seed, DART noise, jitter, ...): resume refuses to mix different ones.
    generation: dict[str, Any] = field(default_factory=dict)
    #: True if the file carries our ``rwla_format`` attribute (False: an official LIBERO file).
    ours: bool = True


def default_meta(demos: list[Demo], **overrides: Any) -> DemoFileMeta:
    """File metadata taken from the demos themselves (all must be of one task)."""
    if not demos:
        raise ValidationError("cannot derive file metadata from an empty list of demos")
    first = demos[0]
    return DemoFileMeta(language=first.language, suite=first.suite, task_name=first.task_name, **overrides)


@dataclass(frozen=True)
class DemoIndexEntry:
    """A demo's attributes only (no arrays): what resuming needs to know about a file."""

    key: str
    num_samples: int
    init_state_index: int | None
    expert_seed: int | None
    #: the DART noise this demo was recorded with (None: not recorded, e.g. an official LIBERO file)
    dart_noise_std: float | None = None
