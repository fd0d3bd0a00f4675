"""What a memory store holds, in numbers and as text: demos and frames per stage, bytes, layout.

``store_stats`` reads committed rows only (``frames`` counts the frames that ``demos`` rows name;
``frame_rows`` also counts uncommitted or orphan frame rows).  The store records no memory M (the
lifelong run that drew M owns it), so there is no M here.  ``format_stats`` is the text form
``lifelong memory stats`` and ``lifelong ingest`` print.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from store.schema import DEMOS_TABLE, FRAMES_TABLE
from store.tables import StoreTables
from store.vector_search import has_index


def bytes_on_disk(tables: StoreTables) -> dict[str, int]:
    """Bytes per table: the files under the table's directory for a local store (all kept
    versions), else the live data size LanceDB reports."""
    out: dict[str, int] = {}
    if not tables.exist():
        return out
    for name in (FRAMES_TABLE, DEMOS_TABLE):
        folder = Path(tables.uri) / f"{name}.lance"
        if "://" not in tables.uri and folder.is_dir():
            out[name] = sum(p.stat().st_size for p in folder.rglob("*") if p.is_file())
        else:
            out[name] = int(tables.table(name).stats()["total_bytes"])
    return out


def data_bytes(tables: StoreTables) -> dict[str, int]:
    """Bytes of the live data files of each table's current version (no old versions)."""
    if not tables.exist():
        return {}
    return {name: int(tables.table(name).stats()["total_bytes"]) for name in (FRAMES_TABLE, DEMOS_TABLE)}


def store_stats(tables: StoreTables) -> dict[str, Any]:
    """Rows, demos per stage, bytes on disk, encoder ids, layout."""
    if not tables.exist():
        return {"uri": tables.uri, "demos": 0, "frames": 0, "demos_per_stage": {}, "bytes_on_disk": {},
                "image_encoder_id": None, "language_encoder_id": None}
    demos = tables.demos().search().select(["stage", "length"]).limit(None).to_arrow()
    stages = demos["stage"].to_numpy()
    committed_frames = int(demos["length"].to_numpy().sum()) if demos.num_rows else 0
    frame_rows = tables.frames().count_rows()
    disk = bytes_on_disk(tables)
    live = data_bytes(tables)
    ids = tables.encoder_ids()
    return {
        "uri": tables.uri,
        "demos": int(demos.num_rows),
        "frames": committed_frames,
        "frame_rows": frame_rows,  # > frames while uncommitted/orphan frames exist
        "demos_per_stage": {int(s): int((stages == s).sum()) for s in np.unique(stages)},
        "bytes_on_disk": disk,
        "data_bytes": live,
        "bytes_per_frame": (live[FRAMES_TABLE] / committed_frames) if committed_frames else None,
        "dtype": tables.dtype,
        "n_aug": tables.n_aug,
        "dims": tables.dims(),
        "image_encoder_id": ids[0] if ids else None,
        "language_encoder_id": ids[1] if ids else None,
        "has_index": has_index(tables),
    }


def format_stats(stats: dict[str, Any]) -> str:
    """``store_stats`` as the lines ``lifelong memory stats`` prints."""
    lines = [f"memory store {stats['uri']}"]
    lines.append(f"  demos {stats['demos']}, frames {stats['frames']}"
                 + (f" (+{stats['frame_rows'] - stats['frames']} uncommitted frame rows)"
                    if stats.get("frame_rows", stats["frames"]) != stats["frames"] else ""))
    for stage, n in sorted(stats.get("demos_per_stage", {}).items()):
        lines.append(f"    stage {stage}: {n} demos")
    disk = stats.get("bytes_on_disk", {})
    if disk:
        lines.append("  bytes on disk: " + ", ".join(f"{k} {v / 1e6:.2f} MB" for k, v in disk.items()))
    if stats.get("bytes_per_frame"):
        lines.append(f"  bytes per stored frame: {stats['bytes_per_frame']:.0f} ({stats.get('dtype')})")
    lines.append(f"  image encoder: {stats.get('image_encoder_id')}")
    lines.append(f"  language encoder: {stats.get('language_encoder_id')}")
    if stats.get("dims"):
        lines.append(f"  widths: {stats['dims']}, n_aug {stats.get('n_aug', 0)}, "
                     f"ANN index: {'yes' if stats.get('has_index') else 'no'}")
    return "\n".join(lines)
