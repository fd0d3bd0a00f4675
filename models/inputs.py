"""The policy's input format: which proprio fields it reads and how a window of steps is laid out.

Training (``pipeline.lifelong.data.WindowDataset``) and closed-loop inference
(``models.policy.PolicyRunner``) both build their inputs with these functions, so a step's input at
inference is the one it had in training: the same proprio concatenation (``proprio_vector``,
``PROPRIO_FIELD_DIMS``) and the same front padding of a window (``window_offsets``).
"""

from __future__ import annotations

from typing import Any, Mapping, Sequence

import numpy as np

from pipeline.core.errors import ValidationError

#: Dimensions of the FrameArrays fields that may make up the proprio input.
PROPRIO_FIELD_DIMS: dict[str, int] = {"joint_states": 7, "gripper_states": 2, "ee_pos": 3, "ee_ori": 3}


def proprio_dim(keys: Sequence[str]) -> int:
    unknown = [k for k in keys if k not in PROPRIO_FIELD_DIMS]
    if unknown:
        raise ValidationError(f"unknown proprio key(s) {unknown}; known: {sorted(PROPRIO_FIELD_DIMS)}")
    return sum(PROPRIO_FIELD_DIMS[k] for k in keys)


def proprio_vector(fields: Mapping[str, Any], keys: Sequence[str]) -> np.ndarray:
    """Concatenate the proprio fields ``keys`` (each ``(..., d)``) along the last axis as float32."""
    parts = []
    for key in keys:
        if key not in fields or fields[key] is None:
            raise ValidationError(f"proprio key {key!r} is missing (configured proprio keys: {list(keys)})")
        value = np.asarray(fields[key], dtype=np.float32)
        if value.shape[-1] != PROPRIO_FIELD_DIMS[key]:
            raise ValidationError(
                f"proprio field {key!r} has last dimension {value.shape[-1]}, expected {PROPRIO_FIELD_DIMS[key]}"
            )
        parts.append(value)
    return np.concatenate(parts, axis=-1)


def window_offsets(frame_index: np.ndarray, history: int) -> tuple[np.ndarray, np.ndarray]:
    """Row offsets and padding of the window ending at each frame.

    For a frame at position ``f`` of its demo, slot ``j`` of its window (``j = 0 .. history-1``,
    the last slot being the frame itself) is the frame ``f - (history - 1) + j``.  Slots before the
    demo's start are padding; their offset points at the demo's first frame (``-f``).

    Returns ``offsets (N, history)`` (add to the frame's row to get the slot's row) and
    ``pad (N, history)`` (True = padding).
    """
    if history < 1:
        raise ValidationError(f"history must be >= 1, got {history}")
    f = np.asarray(frame_index, dtype=np.int64)[:, None]
    rel = np.arange(-(history - 1), 1, dtype=np.int64)[None, :]
    pad = f + rel < 0
    offsets = np.where(pad, -f, rel)
    return offsets, pad
