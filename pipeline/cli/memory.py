"""``lifelong memory sql "<SQL>" [--csv F | --parquet F]`` and ``lifelong memory stats``."""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any, Sequence

from pipeline.core.errors import LifelongError
from pipeline.protocols import add_config_arguments, add_store_argument, config_from_args
from store.memory import MemoryStore
from store.sql import format_result, run_sql_arrow, write_result
from store.stats import format_stats


def _open(args: argparse.Namespace) -> MemoryStore:
    """The store ``--store`` names, else the run config's (it must exist; inspection only, so the
    config's layout options are not imposed on it)."""
    return MemoryStore.open(args.store or config_from_args(args).store.uri, create=False)


def run_sql_cli(args: argparse.Namespace) -> int:
    table = run_sql_arrow(_open(args).tables, args.query)
    print(format_result(table, max_rows=args.max_rows))
    if args.csv or args.parquet:
        write_result(table, csv=args.csv, parquet=args.parquet)
        for path in (args.csv, args.parquet):
            if path:
                print(f"wrote {table.num_rows} rows to {path}", file=sys.stderr)
    return 0


def run_stats_cli(args: argparse.Namespace) -> int:
    stats = _open(args).stats()
    print(json.dumps(stats, indent=2, default=str) if args.json else format_stats(stats))
    return 0


def add_cli(subparsers: Any) -> argparse.ArgumentParser:
    parser = subparsers.add_parser("memory", help="inspect the LanceDB memory (read-only SQL, stats)",
                                   description="Inspect the embedding memory.")
    commands = parser.add_subparsers(dest="memory_command", metavar="SUBCOMMAND", required=True)

    def common(p: argparse.ArgumentParser) -> None:
        add_store_argument(p)
        add_config_arguments(p)

    sql = commands.add_parser(
        "sql", help="read-only DuckDB SQL over the tables demos and frames",
        description="Run one read-only SELECT over the tables `demos` and `frames`, e.g. "
        "\"SELECT stage, gt_task, count(*) FROM demos GROUP BY 1, 2 ORDER BY 1\". Statements that modify "
        "data or touch files are refused.")
    sql.add_argument("query", help="one SELECT statement")
    sql.add_argument("--csv", default=None, help="also write the result as CSV")
    sql.add_argument("--parquet", default=None, help="also write the result as Parquet")
    sql.add_argument("--max-rows", type=int, default=50, help="rows to print (default: %(default)s)")
    common(sql)
    sql.set_defaults(func=run_sql_cli)

    stats = commands.add_parser("stats", help="rows, demos per stage, bytes, encoder ids")
    stats.add_argument("--json", action="store_true", help="print the stats as JSON")
    common(stats)
    stats.set_defaults(func=run_stats_cli)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Stand-alone entry (``python -m pipeline.cli.memory memory stats --store DIR``)."""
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
