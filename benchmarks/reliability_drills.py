"""Run the reliability drills (tests/reliability) at full counts and print the figures table.

    .venv/bin/python benchmarks/reliability_drills.py            # full counts (~30 min on 2 loaded cores)
    .venv/bin/python benchmarks/reliability_drills.py --ci       # the default-suite counts
    .venv/bin/python benchmarks/reliability_drills.py --no-sim   # without the real-sim generation drill

Each drill prints a counted line and records its figures (``RELIABILITY_FIGURES``); this script
runs them through pytest (so the assertions still decide pass/fail) and tabulates: crash kills
survived, rows lost (must be 0), duplicate rows (0), bad inputs tried and refused, seconds per drill.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]

#: pytest -k expressions: the full-count variants, and drills that have one count only.
FULL = "full or sql_inspection or unknown_names or generation_survives"
CI = "not full"


def run_drills(select: str, sim: bool, figures: Path) -> int:
    marks = "slow or not slow" if sim else "not sim"
    cmd = [sys.executable, "-m", "pytest", str(REPO / "tests" / "reliability"), "-q", "-s", "-p", "no:cacheprovider",
           "-m", marks, "-k", select]
    env = dict(os.environ, RELIABILITY_FIGURES=str(figures), MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"))
    print("$", " ".join(cmd[1:]), flush=True)
    return subprocess.call(cmd, cwd=REPO, env=env)


def table(records: list[dict]) -> str:
    """Markdown table: one row per drill run, then the totals the issue asks for."""
    rows = ["| drill | counts | kills survived / kills | rows lost | duplicates | tried / refused | seconds |",
            "|---|---|---|---|---|---|---|"]
    kills = survived = lost = dups = tried = refused = 0
    for r in records:
        k, s = r.get("kills"), r.get("survived")
        lost_r = r.get("rows_lost", 0)
        dup_r = r.get("duplicates", 0)
        t, f = r.get("tried"), r.get("refused")
        kills += k or 0
        survived += s or 0
        lost += lost_r
        dups += dup_r
        tried += t or 0
        refused += f or 0
        skip = {"drill", "kills", "survived", "rows_lost", "duplicates", "tried", "refused", "seconds"}
        counts = ", ".join(f"{key}={_fmt(v)}" for key, v in r.items() if key not in skip)
        rows.append(f"| {r['drill']} | {counts} | {f'{s} / {k}' if k is not None else '-'} | "
                    f"{lost_r if 'rows_lost' in r else '-'} | {dup_r if 'duplicates' in r else '-'} | "
                    f"{f'{t} / {f}' if t is not None else '-'} | {r.get('seconds', 0):.1f} |")
    rows.append(f"| **total** | | **{survived} / {kills}** | **{lost}** | **{dups}** | **{tried} / {refused}** | "
                f"{sum(r.get('seconds', 0) for r in records):.1f} |")
    return "\n".join(rows)


def _fmt(value) -> str:
    return f"{value:.2f}" if isinstance(value, float) else str(value)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--ci", action="store_true", help="the default-suite counts instead of the full ones")
    parser.add_argument("--no-sim", action="store_true", help="skip the real-simulator generation drill")
    parser.add_argument("--json", default=None, help="also write the figures (one JSON object per drill) here")
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="reliability-") as scratch:
        figures = Path(scratch) / "figures.jsonl"
        start = time.perf_counter()
        status = run_drills(CI if args.ci else FULL, not args.no_sim, figures)
        records = [json.loads(line) for line in figures.read_text().splitlines()] if figures.exists() else []
    print()
    print(table(records))
    print(f"\npytest exit status {status}; wall {time.perf_counter() - start:.0f} s")
    if args.json:
        Path(args.json).write_text("\n".join(json.dumps(r) for r in records) + "\n")
    return status


if __name__ == "__main__":
    raise SystemExit(main())
