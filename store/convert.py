"""Copy a memory store into another frame-embedding format (``store.codec``) without re-encoding.

``convert_store`` reads every committed demo of the source (its frames decoded to float32),
rebuilds each ``EncodedDemo`` with the same content hash, description, stage, source and encoder
ids, and writes it to the destination through the ordinary ``add_demos`` path, so the destination
passes the same validation and commit protocol as an ingest, and demo ids (hence a lifelong run's
memory M) are the same in both stores.  Converting float32 to a quantised format gives exactly
what ingesting with that format would have stored; converting from a quantised source cannot
restore the precision it dropped.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np

from pipeline.core.errors import StoreError
from store.memory import MemoryStore
from store.schema import GT_TASK_COLUMN, LOW_DIM_WIDTHS
from store.types import EncodedDemo

#: The ``demos`` columns an ``EncodedDemo`` is rebuilt from (besides its frames).
_DEMO_COLUMNS = ("demo_id", "content_hash", "description", "language_emb", "stage", "source_file",
                 "source_demo", "suite", GT_TASK_COLUMN, "image_encoder_id", "language_encoder_id")


def convert_store(
    src: MemoryStore,
    dst: MemoryStore,
    *,
    value_range: tuple[float, float] | None = None,
    demo_ids: Sequence[str] | None = None,
    demos_per_commit: int = 8,
    progress: Callable[[int, int], None] | None = None,
) -> int:
    """Write every committed demo of ``src`` into ``dst`` (in ``dst``'s dtype); returns the demos
    written (demos ``dst`` already holds are skipped by content hash, so a killed conversion
    resumes).  ``value_range``: the image encoder's output range, needed when ``dst`` is quantised
    and ``src`` records none (a float store); it must match the one ``src`` records, if any.
    ``demo_ids`` limits the copy to those demos (e.g. one arrival stage's).  ``progress(done,
    total)`` is called after each commit."""
    if demos_per_commit < 1:
        raise StoreError(f"demos_per_commit must be >= 1; got {demos_per_commit}")
    if src.uri == dst.uri:
        raise StoreError(f"source and destination are the same store ({src.uri!r})")
    recorded = src.tables.value_range()
    if recorded is not None and value_range is not None and tuple(map(float, value_range)) != recorded:
        raise StoreError(f"store {src.uri!r} was coded for the range {recorded}; got value_range={value_range}")
    value_range = recorded if recorded is not None else value_range
    rows = src.arrow_table("demos", list(_DEMO_COLUMNS)).sort_by("demo_id").to_pylist()
    if demo_ids is not None:
        wanted = set(demo_ids)
        missing = wanted - {r["demo_id"] for r in rows}
        if missing:
            raise StoreError(f"{len(missing)} of the demo ids are not in {src.uri!r}, e.g. {sorted(missing)[0]}")
        rows = [r for r in rows if r["demo_id"] in wanted]
    total, written = len(rows), 0
    n_aug = src.n_aug
    for start in range(0, total, demos_per_commit):
        chunk = rows[start:start + demos_per_commit]
        frames = src.load_frames([r["demo_id"] for r in chunk])
        slices = frames.demo_slices()
        demos = []
        for row in chunk:
            s = slices[row["demo_id"]]
            demos.append(EncodedDemo(
                content_hash=row["content_hash"], description=row["description"],
                language_emb=np.asarray(row["language_emb"], np.float32),
                agentview_emb=frames.agentview[s], eye_in_hand_emb=frames.eye_in_hand[s],
                **{name: getattr(frames, name)[s] for name in LOW_DIM_WIDTHS},
                stage=int(row["stage"]), source_file=row["source_file"], source_demo=row["source_demo"],
                suite=row["suite"], gt_task=row[GT_TASK_COLUMN],
                image_encoder_id=row["image_encoder_id"], language_encoder_id=row["language_encoder_id"],
                agentview_aug=frames.agentview_aug[s] if n_aug else None,
                eye_in_hand_aug=frames.eye_in_hand_aug[s] if n_aug else None,
                image_value_range=value_range,
            ))
        written += sum(dst.add_demos(demos))
        if progress is not None:
            progress(min(start + demos_per_commit, total), total)
    return written
