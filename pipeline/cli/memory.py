"""``lifelong memory sql "<SQL>" [--csv F | --parquet F]``, ``lifelong memory stats`` and
``lifelong memory convert --dtype FORMAT --out DST``."""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any, Sequence

from models.encoders import get_image_encoder
from pipeline.core.errors import EncoderMismatchError, LifelongError
from pipeline.core.modes import VectorDtype
from pipeline.protocols import add_config_arguments, add_store_argument, config_from_args
from pipeline.sim.render_profile import split_embedding_source_id
from store.codec import get_vector_format
from store.convert import convert_store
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


def _encoder_range(args: argparse.Namespace, src: MemoryStore) -> tuple[float, float] | None:
    """The output range of the configured image encoder, which must be the one the store holds."""
    cfg = config_from_args(args)
    encoder = get_image_encoder(cfg.encoder.image_encoder, checkpoint=cfg.encoder.image_checkpoint, num_threads=1)
    stored = src.image_encoder_id
    if stored is not None and split_embedding_source_id(stored)[0] != encoder.encoder_id:
        raise EncoderMismatchError(f"store {src.uri!r} holds embeddings of {stored!r}, the config's image "
                                   f"encoder is {encoder.encoder_id!r}: pass --value-range LO HI")
    return encoder.output_range


def run_convert_cli(args: argparse.Namespace) -> int:
    src = _open(args)
    dst = MemoryStore.open(args.out, dtype=args.dtype, n_aug=src.n_aug)
    value_range = tuple(args.value_range) if args.value_range else None
    if value_range is None and get_vector_format(args.dtype).quantised and src.tables.value_range() is None:
        value_range = _encoder_range(args, src)

    def progress(done: int, total: int) -> None:
        print(f"\rconverted {done}/{total} demos", end="" if done < total else "\n", file=sys.stderr, flush=True)

    written = convert_store(src, dst, value_range=value_range, progress=progress)
    print(f"wrote {written} demos to {args.out} ({args.dtype}; {len(dst) - written} were there already)")
    print(format_stats(dst.stats()))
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

    convert = commands.add_parser(
        "convert", help="copy the store into another embedding format (e.g. u5-sqrt), same demo ids",
        description="Copy every committed demo of the store into a new store that keeps frame embeddings "
        "in another format (docs/memory.md), without re-encoding images. Demo ids stay the same, so a "
        "lifelong run's memory M is valid in both. Rerun to resume a killed conversion.")
    convert.add_argument("--out", required=True, help="destination store URI (new, or a partial conversion)")
    convert.add_argument("--dtype", required=True, choices=VectorDtype.values(), help="embedding format")
    convert.add_argument("--value-range", type=float, nargs=2, metavar=("LO", "HI"), default=None,
                         help="the image encoder's output range for a quantised format (default: the "
                         "configured encoder's declared range)")
    common(convert)
    convert.set_defaults(func=run_convert_cli)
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
