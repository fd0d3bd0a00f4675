"""Compare two output trees of `scripts/smoke_outputs.sh` (or any two runs of one command) value by value.

    .venv/bin/python scripts/compare_outputs.py BEFORE AFTER [--ignore-key REGEX ...]

What a refactor must leave unchanged is the science: demo arrays, the memory's tables, checkpoint
tensors, review results, report tables.  What may differ between two runs of the same code is
bookkeeping: wall-clock times, dates, host names, absolute paths under the two roots, LanceDB's
internal file names, a write's random id, the git revision.  Keys matching ``--ignore-key``
(default: those) are skipped; the two roots are replaced by ``<ROOT>`` in every string before
comparing.  Run configs (dicts with ``train``, ``policy`` and ``review``) are compared in the
current layout (``pipeline.core.algorithm_config.upgrade_layout``), so a config written before
the per-algorithm sections compares by its values.  Exit status 0
when every compared value is equal (floats and tensors bit for bit), 1 otherwise; each difference
is printed as ``path: what differs``.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from pathlib import Path
from typing import Any

import h5py
import numpy as np
import torch

from pipeline.core.algorithm_config import upgrade_layout

#: Bookkeeping keys: wall-clock durations and timestamps, machine identity.
DEFAULT_IGNORE = (r"(^|_)(wall|seconds|elapsed|time|timestamp|date|created|started|finished|host|hostname|pid)(_|s?$)",
                  r"_s$", r"_at$", r"^when$", r"^duration", r"^write_id$", r"^git_revision$")


class Comparer:
    def __init__(self, roots: tuple[Path, Path], ignore: list[str], aliases: list[tuple[str, str]] = ()):
        self.roots = roots
        self.aliases = list(aliases)
        self.ignore = [re.compile(p) for p in ignore]
        self.differences: list[str] = []
        self.compared = 0

    def differ(self, where: str, what: str) -> None:
        self.differences.append(f"{where}: {what}")

    def ignored(self, key: str) -> bool:
        return any(p.search(key) for p in self.ignore)

    def norm(self, value: Any, side: int) -> Any:
        if isinstance(value, str):
            if side == 0:
                for old, new in self.aliases:
                    value = value.replace(old, new)
            return value.replace(str(self.roots[side].resolve()), "<ROOT>").replace(str(self.roots[side]), "<ROOT>")
        return value

    def values(self, where: str, a: Any, b: Any) -> None:
        self.compared += 1
        if isinstance(a, dict) and isinstance(b, dict):
            if {"train", "policy", "review"} <= set(a) and {"train", "policy", "review"} <= set(b):
                a, b = upgrade_layout(a), upgrade_layout(b)
            for key in sorted(set(a) | set(b), key=str):
                if self.ignored(str(key)):
                    continue
                if key not in a or key not in b:
                    self.differ(f"{where}.{key}", "only in " + ("after" if key not in a else "before"))
                    continue
                self.values(f"{where}.{key}", a[key], b[key])
            return
        if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
            if len(a) != len(b):
                self.differ(where, f"length {len(a)} != {len(b)}")
                return
            for i, (x, y) in enumerate(zip(a, b)):
                self.values(f"{where}[{i}]", x, y)
            return
        if isinstance(a, torch.Tensor) or isinstance(b, torch.Tensor):
            a, b = (x.numpy() if isinstance(x, torch.Tensor) else x for x in (a, b))
        if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
            a, b = np.asarray(a), np.asarray(b)
            if a.shape != b.shape or a.dtype != b.dtype:
                self.differ(where, f"array {a.shape} {a.dtype} != {b.shape} {b.dtype}")
            elif a.dtype.kind in "fc" and not np.array_equal(a, b, equal_nan=True):
                self.differ(where, f"arrays differ (max abs diff {np.nanmax(np.abs(a - b)):.3g})")
            elif a.dtype.kind not in "fc" and not np.array_equal(a, b):
                self.differ(where, "arrays differ")
            return
        a, b = self.norm(a, 0), self.norm(b, 1)
        if isinstance(a, float) and isinstance(b, float) and np.isnan(a) and np.isnan(b):
            return
        if a != b:
            self.differ(where, f"{a!r:.120} != {b!r:.120}")

    # -- files -----------------------------------------------------------------------------------

    def json_file(self, rel: str, a: Path, b: Path) -> None:
        def load(p: Path) -> Any:
            text = p.read_text()
            try:
                return json.loads(text)
            except json.JSONDecodeError:  # JSON lines
                return [json.loads(line) for line in text.splitlines() if line.strip()]
        self.values(rel, load(a), load(b))

    def torch_file(self, rel: str, a: Path, b: Path) -> None:
        self.values(rel, torch.load(a, map_location="cpu", weights_only=True),
                    torch.load(b, map_location="cpu", weights_only=True))

    def npz_file(self, rel: str, a: Path, b: Path) -> None:
        def entries(f: Any) -> dict[str, Any]:
            out = {}
            for k in f.files:
                value = f[k]
                if value.dtype.kind == "U" and value.ndim == 0 and str(value)[:1] in "{[":
                    try:  # a JSON record stored as a string (e.g. an episode's meta)
                        value = json.loads(str(value))
                    except json.JSONDecodeError:
                        pass
                out[k] = value
            return out
        with np.load(a, allow_pickle=False) as x, np.load(b, allow_pickle=False) as y:
            self.values(rel, entries(x), entries(y))

    def hdf5_file(self, rel: str, a: Path, b: Path) -> None:
        def walk(f: h5py.File) -> dict[str, Any]:
            out: dict[str, Any] = {}
            def visit(name: str, obj: Any) -> None:
                attrs = {k: (v.decode() if isinstance(v, bytes) else v) for k, v in obj.attrs.items()}
                for k, v in attrs.items():
                    if isinstance(v, str) and v[:1] in "{[":
                        try:
                            attrs[k] = json.loads(v)
                        except json.JSONDecodeError:
                            pass
                out[f"{name}@attrs"] = attrs
                if isinstance(obj, h5py.Dataset):
                    out[name] = obj[()]
            visit("/", f)
            f.visititems(visit)
            return out
        with h5py.File(a, "r") as x, h5py.File(b, "r") as y:
            self.values(rel, walk(x), walk(y))

    def lance_table(self, rel: str, a: Path, b: Path) -> None:
        import lancedb  # only this kind of file needs it

        def rows(p: Path) -> dict[str, Any]:
            table = lancedb.connect(str(p.parent)).open_table(p.name.removesuffix(".lance"))
            frame = table.to_arrow().to_pandas()
            keys = [c for c in ("demo_id", "t", "frame_index") if c in frame.columns]
            frame = frame.sort_values(keys).reset_index(drop=True) if keys else frame
            return {c: [np.asarray(v) if isinstance(v, (list, np.ndarray)) else v for v in frame[c]]
                    for c in frame.columns}
        x, y = rows(a), rows(b)
        for column in sorted(set(x) ^ set(y)):
            print(f"note: {rel}: column {column!r} only in {'before' if column in x else 'after'} (not compared)")
        for column in sorted(set(x) & set(y)):
            if self.ignored(column):
                continue
            where = f"{rel}.{column}"
            if len(x[column]) != len(y[column]):
                self.differ(where, f"{len(x[column])} rows != {len(y[column])}")
                continue
            before = len(self.differences)
            for i, (u, v) in enumerate(zip(x[column], y[column])):
                self.values(f"{where}[{i}]", u, v)
            if len(self.differences) - before > 3:  # one line per column, not one per row
                n = len(self.differences) - before
                first = self.differences[before]
                del self.differences[before:]
                self.differ(where, f"{n} of {len(x[column])} rows differ, first: {first}")

    def text_file(self, rel: str, a: Path, b: Path) -> None:
        self.values(rel, self.norm(a.read_text(), 0).splitlines(), self.norm(b.read_text(), 1).splitlines())

    def bytes_file(self, rel: str, a: Path, b: Path) -> None:
        self.compared += 1
        if a.read_bytes() != b.read_bytes():
            self.differ(rel, "bytes differ")


def output_files(root: Path) -> tuple[set[str], set[str]]:
    """(plain files, LanceDB tables) under ``root``, relative; a table's internal files are one entry."""
    files, tables = set(), set()
    for p in root.rglob("*"):
        rel = p.relative_to(root).as_posix()
        if p.is_dir() and p.suffix == ".lance":
            tables.add(rel)
        elif p.is_file() and ".lance/" not in rel + "/" and not any(part.endswith(".lance") for part in p.relative_to(root).parts):
            files.add(rel)
    return files, tables


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("before", type=Path)
    parser.add_argument("after", type=Path)
    parser.add_argument("--ignore-key", action="append", default=list(DEFAULT_IGNORE), metavar="REGEX",
                        help="skip JSON/attribute keys matching REGEX (added to the defaults)")
    parser.add_argument("--skip", action="append", default=[r"\.log$", r"\.lock$"], metavar="REGEX",
                        help="skip files whose relative path matches REGEX (default: logs, locks)")
    parser.add_argument("--alias", action="append", default=[], metavar="OLD=NEW",
                        help="in BEFORE's strings read OLD as NEW (e.g. two paths of one virtualenv)")
    args = parser.parse_args(argv)
    aliases = [tuple(a.split("=", 1)) for a in args.alias]
    if any(len(a) != 2 for a in aliases):
        parser.error("--alias takes OLD=NEW")
    cmp = Comparer((args.before, args.after), args.ignore_key, aliases)
    (fa, ta), (fb, tb) = output_files(args.before), output_files(args.after)
    skip = [re.compile(p) for p in args.skip]
    for rel in sorted((fa | fb) | (ta | tb)):
        if any(p.search(rel) for p in skip):
            continue
        a, b = args.before / rel, args.after / rel
        if not a.exists() or not b.exists():
            cmp.differ(rel, "only in " + ("after" if not a.exists() else "before"))
            continue
        suffix = a.suffix
        if rel in ta:
            cmp.lance_table(rel, a, b)
        elif suffix in (".json", ".jsonl"):
            cmp.json_file(rel, a, b)
        elif suffix == ".pt":
            cmp.torch_file(rel, a, b)
        elif suffix == ".npz":
            cmp.npz_file(rel, a, b)
        elif suffix in (".hdf5", ".h5"):
            cmp.hdf5_file(rel, a, b)
        elif suffix in (".md", ".txt", ".csv"):
            cmp.text_file(rel, a, b)
        else:
            cmp.bytes_file(rel, a, b)
        print(f"compared {rel}")
    for line in cmp.differences:
        print("DIFF", line)
    print(f"{len(cmp.differences)} differences over {cmp.compared} compared values")
    return 1 if cmp.differences else 0


if __name__ == "__main__":
    sys.exit(main())
