"""Pydantic (LanceModel) schemas of the two LanceDB tables of the embedding memory.

``frames``: one row per demonstration frame (precomputed camera embeddings + low-dim state and the
action label).  ``demos``: one row per demonstration; it is also the commit marker of a demo: a
frame is visible to readers only if a ``demos`` row with the same ``demo_id`` and ``write_id``
exists (see ``store.memory``).  The tables record no memory M: the lifelong run that draws M owns it.

Vector widths come from the encoders, so the models are built per store by
``frames_model(...)`` / ``demos_model(...)``; ``frames_schema`` is the Arrow schema a store's
``frames`` table is created with.  ``StoreConfig.dtype`` (a ``store.codec`` format: float32,
float16, u8-sqrt, u5-sqrt) applies to the frame embeddings (the bulk of the bytes); the per-demo
retrieval vectors (``scene_key``, ``language_emb``) stay float32 so retrieval distances keep full
precision.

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
from store.codec import column_layout, column_metadata, get_vector_format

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
    flattened row-major to one vector of ``n_aug`` stored vectors (``FrameArrays`` reshapes them
    back).  A quantised dtype stores ``column_width(dim)`` bytes per vector; its format, width and
    range live in the field metadata that ``frames_schema`` adds.
    """
    fmt = get_vector_format(dtype)
    vt = fmt.value_type
    wv, ww = fmt.column_width(agentview_dim), fmt.column_width(eye_in_hand_dim)
    fields: dict[str, tuple] = {
        "demo_id": (str, ...),
        "write_id": (str, ...),  # the add_demo attempt that wrote the frame (commit protocol)
        "written_at": (float, ...),  # unix seconds, to age out orphans of crashed writes
        "frame_index": (int, ...),
        "demo_length": (int, ...),
        "agentview_emb": (_vector(wv, vt), ...),
        "eye_in_hand_emb": (_vector(ww, vt), ...),
        **{name: (_vector(width), ...) for name, width in LOW_DIM_WIDTHS.items()},
        "image_encoder_id": (str, ...),
    }
    if n_aug > 0:
        fields["agentview_aug"] = (_vector(n_aug * wv, vt), ...)
        fields["eye_in_hand_aug"] = (_vector(n_aug * ww, vt), ...)
    return pydantic.create_model(
        f"FrameRow_{agentview_dim}_{eye_in_hand_dim}_{n_aug}_{dtype}", __base__=LanceModel, **fields
    )


#: The frames columns that hold image embeddings, with the camera whose width they decode to.
EMBEDDING_COLUMNS: dict[str, str] = {
    "agentview_emb": "agentview", "eye_in_hand_emb": "eye_in_hand",
    "agentview_aug": "agentview", "eye_in_hand_aug": "eye_in_hand",
}


def frames_schema(agentview_dim: int, eye_in_hand_dim: int, n_aug: int = 0, dtype: str = "float32",
                  value_range: tuple[float, float] | None = None) -> pa.Schema:
    """The Arrow schema of a new ``frames`` table: ``frames_model``'s, with each embedding column's
    format metadata (``store.codec.column_metadata``) for a quantised dtype."""
    fmt = get_vector_format(dtype)
    schema = frames_model(agentview_dim, eye_in_hand_dim, n_aug, dtype).to_arrow_schema()
    dims = {"agentview": agentview_dim, "eye_in_hand": eye_in_hand_dim}
    for column, camera in EMBEDDING_COLUMNS.items():
        if column in schema.names:
            i = schema.get_field_index(column)
            schema = schema.set(i, schema.field(i).with_metadata(column_metadata(fmt, dims[camera], value_range)))
    return schema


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
    """The storage format (``store.codec`` name) of a frames embedding column."""
    return column_layout(schema.field(column)).format.name
