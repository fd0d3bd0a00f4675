"""What goes into and comes out of the memory store, and the checks a demo passes before it is written.

``EncodedDemo`` is one demonstration with its embeddings (built by ``pipeline.lifelong.ingest``);
``validate_encoded_demo`` raises ``ValidationError`` for anything the store cannot hold as is
(shapes, widths, NaN/inf, missing fields, float16 overflow), before anything is written.
``FrameArrays`` is what ``MemoryStore.load_frames`` returns: the frames of a set of demos, sorted by
(demo_id, frame_index).  A demo's id is a prefix of its content hash (``demo_id_from_hash``), so it
carries no task information.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from pipeline.core.errors import EncoderMismatchError, ValidationError
from store.codec import check_in_range, get_vector_format
from store.schema import GT_TASK_COLUMN, LOW_DIM_WIDTHS

_HEX64 = re.compile(r"^[0-9a-f]{64}$")


def demo_id_from_hash(content_hash: str) -> str:
    """A demo's id: a prefix of its content hash (so it says nothing about the task)."""
    return f"demo-{content_hash[:16]}"


@dataclass
class EncodedDemo:
    """One demonstration with its embeddings, ready to be written (built by pipeline.lifelong.ingest)."""

    content_hash: str
    description: str
    language_emb: np.ndarray  # (Dl,)
    agentview_emb: np.ndarray  # (T, Dv)
    eye_in_hand_emb: np.ndarray  # (T, Dw)
    joint_states: np.ndarray  # (T, 7)
    gripper_states: np.ndarray  # (T, 2)
    ee_pos: np.ndarray  # (T, 3)
    ee_ori: np.ndarray  # (T, 3)
    actions: np.ndarray  # (T, 7)
    stage: int
    source_file: str
    source_demo: str
    suite: str
    gt_task: str  # METRICS ONLY
    image_encoder_id: str
    language_encoder_id: str
    agentview_aug: np.ndarray | None = None  # (T, n_aug, Dv)
    eye_in_hand_aug: np.ndarray | None = None  # (T, n_aug, Dw)
    #: The image encoder's declared output range (``ImageEncoder.output_range``), which a
    #: quantised store format needs; None for an encoder without a bound.
    image_value_range: tuple[float, float] | None = None

    @property
    def demo_id(self) -> str:
        return demo_id_from_hash(self.content_hash)

    @property
    def length(self) -> int:
        return int(np.shape(self.agentview_emb)[0])


@dataclass
class FrameArrays:
    """Frames of a set of demos, sorted by (demo_id, frame_index)."""

    demo_id: np.ndarray  # (N,) str
    frame_index: np.ndarray  # (N,) int64
    demo_length: np.ndarray  # (N,) int64
    agentview: np.ndarray  # (N, Dv) float32
    eye_in_hand: np.ndarray  # (N, Dw) float32
    joint_states: np.ndarray  # (N, 7) float32
    gripper_states: np.ndarray  # (N, 2)
    ee_pos: np.ndarray  # (N, 3)
    ee_ori: np.ndarray  # (N, 3)
    actions: np.ndarray  # (N, 7)
    language: dict[str, np.ndarray] = field(default_factory=dict)  # demo_id -> (Dl,) float32
    agentview_aug: np.ndarray | None = None  # (N, n_aug, Dv) when the store has n_aug > 0
    eye_in_hand_aug: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.demo_id)

    def demo_slices(self) -> dict[str, slice]:
        """demo_id -> the slice of rows holding its frames (rows are contiguous per demo)."""
        out: dict[str, slice] = {}
        if len(self.demo_id) == 0:
            return out
        starts = np.flatnonzero(np.r_[True, self.demo_id[1:] != self.demo_id[:-1]])
        ends = np.r_[starts[1:], len(self.demo_id)]
        for s, e in zip(starts, ends):
            out[str(self.demo_id[s])] = slice(int(s), int(e))
        return out


def _check_array(name: str, value: Any, shape: tuple[int | None, ...], who: str) -> np.ndarray:
    if value is None:
        raise ValidationError(f"{who}: field {name!r} is missing")
    arr = np.asarray(value)
    if arr.dtype.kind not in "fiu":
        raise ValidationError(f"{who}: field {name!r} must be numeric; got dtype {arr.dtype}")
    if arr.ndim != len(shape) or any(s is not None and s != a for s, a in zip(shape, arr.shape)):
        want = "(" + ", ".join("?" if s is None else str(s) for s in shape) + ")"
        raise ValidationError(f"{who}: field {name!r} has shape {arr.shape}, expected {want}")
    if not np.isfinite(arr).all():
        raise ValidationError(f"{who}: field {name!r} contains NaN or inf")
    return arr


def _check_text(name: str, value: Any, who: str) -> str:
    if not isinstance(value, str) or not value.strip():
        raise ValidationError(f"{who}: field {name!r} must be a non-empty string; got {value!r}")
    return value


def validate_encoded_demo(
    demo: EncodedDemo,
    *,
    agentview_dim: int | None = None,
    eye_in_hand_dim: int | None = None,
    language_dim: int | None = None,
    n_aug: int = 0,
    dtype: str = "float32",
    value_range: tuple[float, float] | None = None,
) -> None:
    """Raise ``ValidationError`` if ``demo`` cannot be stored as is (nothing is written).

    ``value_range`` is the range a quantised table was created for (None before its creation):
    the demo's encoder must declare the same one (``EncoderMismatchError`` otherwise), and every
    embedding must lie inside it."""
    who = f"demo {getattr(demo, 'source_file', '?')}:{getattr(demo, 'source_demo', '?')}"
    if not isinstance(demo.content_hash, str) or not _HEX64.match(demo.content_hash):
        raise ValidationError(f"{who}: content_hash must be 64 lowercase hex chars; got {demo.content_hash!r}")
    for name in ("description", "source_file", "source_demo", "suite", GT_TASK_COLUMN,
                 "image_encoder_id", "language_encoder_id"):
        _check_text(name, getattr(demo, name), who)
    if not isinstance(demo.stage, (int, np.integer)) or demo.stage < 0:
        raise ValidationError(f"{who}: stage must be an int >= 0; got {demo.stage!r}")
    av = _check_array("agentview_emb", demo.agentview_emb, (None, agentview_dim), who)
    T = av.shape[0]
    if T < 1:
        raise ValidationError(f"{who}: a demo needs at least one frame")
    _check_array("eye_in_hand_emb", demo.eye_in_hand_emb, (T, eye_in_hand_dim), who)
    _check_array("language_emb", demo.language_emb, (language_dim,), who)
    for name, width in LOW_DIM_WIDTHS.items():
        _check_array(name, getattr(demo, name), (T, width), who)
    if n_aug > 0:
        _check_array("agentview_aug", demo.agentview_aug, (T, n_aug, av.shape[1]), who)
        _check_array("eye_in_hand_aug", demo.eye_in_hand_aug,
                     (T, n_aug, np.shape(demo.eye_in_hand_emb)[1]), who)
    elif demo.agentview_aug is not None or demo.eye_in_hand_aug is not None:
        raise ValidationError(f"{who}: augmented embeddings given but the store has n_aug = 0")
    fmt = get_vector_format(dtype)
    if fmt.quantised:
        if demo.image_value_range is None:
            raise ValidationError(f"{who}: store dtype {dtype!r} needs the image encoder's output range; "
                                  f"{demo.image_encoder_id!r} declares none (use float32 or float16)")
        if value_range is not None and tuple(map(float, demo.image_value_range)) != tuple(value_range):
            raise EncoderMismatchError(f"{who}: image encoder output range {tuple(demo.image_value_range)} "
                                       f"differs from the store's {tuple(value_range)}")
        for name in ("agentview_emb", "eye_in_hand_emb", "agentview_aug", "eye_in_hand_aug"):
            value = getattr(demo, name)
            if value is not None:
                check_in_range(value, dtype, demo.image_value_range, f"{who}: field {name!r}")
    if dtype == "float16":
        limit = float(np.finfo(np.float16).max)
        for name in ("agentview_emb", "eye_in_hand_emb", "agentview_aug", "eye_in_hand_aug"):
            value = getattr(demo, name)
            if value is not None and np.abs(value).max() > limit:
                raise ValidationError(f"{who}: field {name!r} overflows float16 (|x| > {limit})")
