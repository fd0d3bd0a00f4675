"""``lifelong report``: tables (markdown + CSV) and plots (PNG) of a run's review results.

Three modes: the review report (``pipeline.report.write.write_report`` over ``<run_dir>/review``,
labelled against the config's ``review`` settings for result files written without a label), the
lifelong report (``--lifelong``: ``pipeline.report.lifelong.write_lifelong_report`` with reference
rows) and an encoder's band statistics (``--band-stats STORE``: ``pipeline.report.bands``, JSON on
stdout).
"""

from __future__ import annotations

import argparse
import json

from pipeline.core.errors import ValidationError
from pipeline.protocols import add_config_arguments, config_from_args
from pipeline.report.bands import store_band_statistics
from pipeline.report.lifelong import expert_task_success, final_task_success, write_lifelong_report
from pipeline.report.write import write_report
from store.memory import MemoryStore

#: The DART noise of the expert episodes the "scripted expert" row counts: none, the expert as it
#: is (the reference a policy is compared with; not ``DemoConfig.dart_noise_std``, the noise demos
#: are recorded under).
EXPERT_REFERENCE_DART_NOISE = 0.0


def add_cli(subparsers) -> argparse.ArgumentParser:
    """``lifelong report``: tables (markdown + CSV) and plots (PNG) of a run's review results."""
    parser = subparsers.add_parser("report", help="write the run's result tables and plots")
    add_config_arguments(parser)
    parser.add_argument("--run-dir", default=None, help="run directory (default: the config's run_dir)")
    parser.add_argument("--lifelong", action="store_true",
                        help="instead: the run's success matrix with FWT/NBT/AUC and the reference rows")
    parser.add_argument("--reference", action="append", default=[], metavar="NAME=SUCCESS_MATRIX_JSON",
                        help="with --lifelong: a reference row from another run's last success row (repeatable)")
    parser.add_argument("--expert-records", default=None, metavar="JSONL",
                        help="with --lifelong: a 'scripted expert' row from benchmarks/expert_success.py --records, "
                        "over the deployment init states")
    parser.add_argument("--band-stats", metavar="STORE", default=None,
                        help="instead: how often the separation band exists between same-task demos of a store")  # fmt: skip
    parser.set_defaults(func=_cli_report)
    return parser


def _cli_report(args: argparse.Namespace) -> int:
    cfg = config_from_args(args)
    if args.band_stats:
        stats = store_band_statistics(MemoryStore.open(args.band_stats, create=False), cfg.review)
        print(json.dumps(stats, indent=2))
        return 0
    if args.lifelong:
        references: dict[str, dict[int, float]] = {}
        for item in args.reference:
            name, sep, ref_path = item.partition("=")
            if not sep:
                raise ValidationError(f"--reference wants NAME=PATH, got {item!r}")
            references[name] = final_task_success(ref_path)
        if args.expert_records:
            references["scripted expert"] = expert_task_success(args.expert_records, cfg.suite, cfg.env.deploy_init_states,
                                                                dart_noise_std=EXPERT_REFERENCE_DART_NOISE)  # fmt: skip
        path = write_lifelong_report(args.run_dir or cfg.run_dir, references, n_episodes=cfg.train.eval_episodes)
        print(path.read_text())
        return 0
    path = write_report(args.run_dir or cfg.run_dir, cfg.review)
    print(path.read_text())
    print(f"written: {path.parent}")
    return 0
