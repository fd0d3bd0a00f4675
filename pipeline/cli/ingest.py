"""``lifelong ingest``: encode demo HDF5 files into the LanceDB memory, one arrival stage per file.

The command builds the run config (``--protocol`` / ``--config`` / ``--set``, ``--store``), runs
``pipeline.lifelong.ingest.ingest_files_as_stages`` (file i is stage ``--first-stage + i``, or every
file is ``--stage``) and prints each stage's report and the memory's statistics.
"""

from __future__ import annotations

import argparse
from typing import Any

from pipeline.lifelong.ingest import ingest_files_as_stages
from pipeline.protocols import add_config_arguments, add_store_argument, config_from_args
from store.memory import MemoryStore
from store.stats import format_stats


def add_cli(subparsers: Any) -> argparse.ArgumentParser:
    """``lifelong ingest``: encode demo HDF5 files into the memory (idempotent)."""
    parser = subparsers.add_parser(
        "ingest",
        help="encode demo HDF5 files into the LanceDB memory",
        description="Encode demo HDF5 files (ours or official LIBERO ones) into the memory. Each file "
        "is one arrival stage in the order given (or use --stage for all of them). Idempotent: demos "
        "already stored (same content hash) are skipped.",
    )
    parser.add_argument("files", nargs="+", help="demo HDF5 files")
    parser.add_argument("--stage", type=int, default=None,
                        help="arrival stage of every file (default: file i is stage first_stage + i)")
    parser.add_argument("--first-stage", type=int, default=0)
    add_store_argument(parser)
    add_config_arguments(parser)
    parser.set_defaults(func=run_ingest_cli)
    return parser


def run_ingest_cli(args: argparse.Namespace) -> int:
    cfg = config_from_args(args)
    if args.store:
        cfg.store.uri = args.store
    stages = [args.stage if args.stage is not None else args.first_stage + i for i in range(len(args.files))]
    for report in ingest_files_as_stages(args.files, stages, cfg):
        print(report.summary())
    print(format_stats(MemoryStore.from_config(cfg.store, create=False).stats()))
    return 0
