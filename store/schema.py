"""Pydantic (LanceModel) schemas of the two LanceDB tables of the embedding memory.

``frames``: one row per demonstration frame (precomputed camera embeddings + low-dim state and the
action label).  ``demos``: one row per demonstration; it is also the commit marker of a demo: a
frame is visible to readers only if a ``demos`` row with the same ``demo_id`` and ``write_id``
exists (see ``store.memory``).  The tables record no memory M: the lifelong run that draws M owns it.

Vector widths come from the encoders, so the models are built per store by
``frames_model(...)`` / ``demos_model(...)``.  ``StoreConfig.dtype`` ("float32" or "float16")
applies to the frame embeddings (the bulk of the bytes); the per-demo retrieval vectors
(``scene_key``, ``language_emb``) stay float32 so retrieval distances keep full precision.

``gt_task`` is the ground-truth "suite/task_name" label of a demo.  It exists ONLY for metrics
(retrieval accuracy, per-task reports).  Training, memory selection and retrieval never read it;
``MemoryStore.demos_frame`` leaves it out unless it is asked for by name.
"""

from __future__ import annotations

import functools

import pyarrow as pa
import pydantic
from lancedb.pydantic import LanceModel, Vector

from pipeline.core.errors import ValidationError

FRAMES_TABLE = "frames"
DEMOS_TABLE = "demos"

#: Low-dim per-frame arrays and their widths (LIBERO's observation layout + 7-d OSC_POSE actions).
LOW_DIM_WIDTHS: dict[str, int] = {
    "joint_states": 7,
    "gripper_states": 2,
    "ee_pos": 3,
    "ee_ori": 3,
    "actions": 7,
}

#: The metrics-only ground-truth column.  Anything that trains, selects or retrieves must not read it.
GT_TASK_COLUMN = "gt_task"

#: A ``demos`` column of stores written before the run owned its memory M (it flagged M's
#: members).  Nothing reads it; new stores do not have it; new rows of an old store get False.
LEGACY_MEMORY_COLUMN = "in_memory"

VECTOR_DTYPES: dict[str, pa.DataType] = {"float32": pa.float32(), "float16": pa.float16()}


def vector_type(dtype: str) -> pa.DataType:
    if dtype not in VECTOR_DTYPES:
        raise ValidationError(f"store dtype must be one of {sorted(VECTOR_DTYPES)}; got {dtype!r}")
    return VECTOR_DTYPES[dtype]


def _vector(dim: int, value_type: pa.DataType = pa.float32()):
    if dim < 1:
        raise ValidationError(f"vector width must be >= 1; got {dim}")
    return Vector(dim, value_type=value_type, nullable=False)


@functools.lru_cache(maxsize=None)
def frames_model(
    agentview_dim: int, eye_in_hand_dim: int, n_aug: int = 0, dtype: str = "float32"
) -> type[LanceModel]:
    """The ``frames`` row model for the given encoder widths, augmentation count and dtype.

    With ``n_aug > 0`` each frame also stores ``n_aug`` embeddings of augmented images per camera,
    flattened row-major to one vector of ``n_aug * dim`` (``FrameArrays`` reshapes them back).
    """
    vt = vector_type(dtype)
    fields: dict[str, tuple] = {
        "demo_id": (str, ...),
        "write_id": (str, ...),  # the add_demo attempt that wrote the frame (commit protocol)
        "written_at": (float, ...),  # unix seconds, to age out orphans of crashed writes
        "frame_index": (int, ...),
        "demo_length": (int, ...),
        "agentview_emb": (_vector(agentview_dim, vt), ...),
        "eye_in_hand_emb": (_vector(eye_in_hand_dim, vt), ...),
        **{name: (_vector(width), ...) for name, width in LOW_DIM_WIDTHS.items()},
        "image_encoder_id": (str, ...),
    }
    if n_aug > 0:
        fields["agentview_aug"] = (_vector(n_aug * agentview_dim, vt), ...)
        fields["eye_in_hand_aug"] = (_vector(n_aug * eye_in_hand_dim, vt), ...)
    return pydantic.create_model(
        f"FrameRow_{agentview_dim}_{eye_in_hand_dim}_{n_aug}_{dtype}", __base__=LanceModel, **fields
    )


@functools.lru_cache(maxsize=None)
def demos_model(agentview_dim: int, language_dim: int) -> type[LanceModel]:
    """The ``demos`` row model: one row per demonstration, the commit marker of its frames."""
    fields: dict[str, tuple] = {
        "demo_id": (str, ...),  # derived from the content hash; carries no task information
        "write_id": (str, ...),
        "content_hash": (str, ...),
        "description": (str, ...),  # the demo's own paraphrased description (not the instruction)
        "language_emb": (_vector(language_dim), ...),
        "scene_key": (_vector(agentview_dim), ...),  # first frame's agentview embedding
        "length": (int, ...),
        "stage": (int, ...),  # arrival stage of the lifelong stream
        "source_file": (str, ...),
        "source_demo": (str, ...),  # the demo's key inside its file, e.g. "demo_3"
        "suite": (str, ...),
        GT_TASK_COLUMN: (str, ...),  # METRICS ONLY: ground-truth "suite/task_name"
        "image_encoder_id": (str, ...),
        "language_encoder_id": (str, ...),
        "n_aug": (int, ...),
        "ingested_at": (float, ...),
    }
    return pydantic.create_model(
        f"DemoRow_{agentview_dim}_{language_dim}", __base__=LanceModel, **fields
    )


def fixed_width(schema: pa.Schema, column: str) -> int:
    """The width of a fixed-size-list vector column of ``schema``."""
    field = schema.field(column)
    if not pa.types.is_fixed_size_list(field.type):
        raise ValidationError(f"column {column!r} is {field.type}, not a fixed-size vector")
    return field.type.list_size


def schema_dtype(schema: pa.Schema, column: str = "agentview_emb") -> str:
    value_type = schema.field(column).type.value_type
    for name, vt in VECTOR_DTYPES.items():
        if vt == value_type:
            return name
    raise ValidationError(f"column {column!r} has unsupported value type {value_type}")
