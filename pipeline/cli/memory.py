"""``lifelong memory sql "<SQL>" [--csv F | --parquet F]`` and ``lifelong memory stats``."""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any, Sequence


def _store_uri(args: argparse.Namespace) -> str:
    if args.store:
        return args.store
    from pipeline.protocols import config_from_args

    return config_from_args(args).store.uri


def _open(args: argparse.Namespace):
    from store.memory import MemoryStore

    return MemoryStore.open(_store_uri(args), create=False)


def run_sql_cli(args: argparse.Namespace) -> int:
    from store.sql import format_result, run_sql_arrow, write_result

    table = run_sql_arrow(_open(args), args.query)
    print(format_result(table, max_rows=args.max_rows))
    if args.csv or args.parquet:
        write_result(table, csv=args.csv, parquet=args.parquet)
        for path in (args.csv, args.parquet):
            if path:
                print(f"wrote {table.num_rows} rows to {path}", file=sys.stderr)
    return 0


def format_stats(stats: dict[str, Any]) -> str:
    lines = [f"memory store {stats['uri']}"]
    lines.append(f"  demos {stats['demos']}, frames {stats['frames']}"
                 + (f" (+{stats['frame_rows'] - stats['frames']} uncommitted frame rows)"
                    if stats.get("frame_rows", stats["frames"]) != stats["frames"] else ""))
    lines.append(f"  memory M: {stats['memory']} demos")
    for stage, n in sorted(stats.get("demos_per_stage", {}).items()):
        lines.append(f"    stage {stage}: {n} demos, {stats['memory_per_stage'].get(stage, 0)} in M")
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


def run_stats_cli(args: argparse.Namespace) -> int:
    stats = _open(args).stats()
    print(json.dumps(stats, indent=2, default=str) if args.json else format_stats(stats))
    return 0


def add_cli(subparsers: Any) -> argparse.ArgumentParser:
    parser = subparsers.add_parser("memory", help="inspect the LanceDB memory (read-only SQL, stats)",
                                   description="Inspect the embedding memory.")
    commands = parser.add_subparsers(dest="memory_command", metavar="SUBCOMMAND", required=True)

    from pipeline.protocols import add_config_arguments, add_store_argument

    def common(p: argparse.ArgumentParser) -> None:
        add_store_argument(p)
        add_config_arguments(p)

    sql = commands.add_parser(
        "sql", help="read-only DuckDB SQL over the tables demos and frames",
        description="Run one read-only SELECT over the tables `demos` and `frames`, e.g. "
        "\"SELECT gt_task, count(*) FROM demos WHERE in_memory GROUP BY 1\". Statements that modify "
        "data or touch files are refused.")
    sql.add_argument("query", help="one SELECT statement")
    sql.add_argument("--csv", default=None, help="also write the result as CSV")
    sql.add_argument("--parquet", default=None, help="also write the result as Parquet")
    sql.add_argument("--max-rows", type=int, default=50, help="rows to print (default: %(default)s)")
    common(sql)
    sql.set_defaults(func=run_sql_cli)

    stats = commands.add_parser("stats", help="rows, demos, memory size per stage, bytes, encoder ids")
    stats.add_argument("--json", action="store_true", help="print the stats as JSON")
    common(stats)
    stats.set_defaults(func=run_stats_cli)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Stand-alone entry (``python -m pipeline.cli.memory memory stats --store DIR``)."""
    from pipeline.core.errors import LifelongError

    parser = argparse.ArgumentParser(prog="store")
    add_cli(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except LifelongError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
