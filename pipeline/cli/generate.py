"""``lifelong generate``: record scripted demos for a suite's tasks (parallel, resumable).

The command builds the run config (``--protocol`` / ``--config`` / ``--set``, then its own
options), runs ``pipeline.demos.generate.generate_demos`` and prints the per-task report; exit
status 1 if a task ended with fewer demos than asked.
"""

from __future__ import annotations

import argparse

from pipeline.core.config import RunConfig
from pipeline.demos.generate import generate_demos
from pipeline.protocols import add_config_arguments, config_from_args
from pipeline.sim.suites import parse_task_spec


def add_cli(subparsers) -> argparse.ArgumentParser:
    """``lifelong generate``: record scripted demos for a suite's tasks (parallel, resumable)."""
    parser = subparsers.add_parser(
        "generate",
        help="record scripted demonstrations in LIBERO's HDF5 layout (parallel, resumable)",
        description="Record cfg.demos.n_demos_per_task scripted-expert demos per task into "
        "<out-dir>/<suite>/<task>_demo.hdf5, from the train init states only. Re-running resumes: demos "
        "already written are skipped. Exit status 1 if a task ended with fewer demos than asked.",
    )
    parser.add_argument("--tasks", type=str, default=None,
                        help="task indices or names, comma-separated (default: the config's tasks, else all)")
    parser.add_argument("--n-demos", type=int, default=None, help="demos per task (default: the config's)")
    parser.add_argument("--out-dir", type=str, default=None, help="output directory (default: the config's)")
    parser.add_argument("--workers", type=int, default=None, help="worker processes; 0 = one per core")
    parser.add_argument("--dart-noise", type=float, default=None,
                        help="std of DART noise on executed actions (default: DemoConfig.dart_noise_std, 0.1; "
                        "0 records the clean expert)")
    parser.add_argument("--seed", type=int, default=None, help="generation seed (default: the config's)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_config_arguments(parser)
    parser.set_defaults(func=run_generate_cli)
    return parser


def parse_task_list(text: str | None) -> list[int | str] | None:
    """``"0,2,pick_up_the_ketchup_and_place_it_in_the_basket"`` -> ``[0, 2, "pick_up_..."]``."""
    if text is None or not text.strip():
        return None
    return [parse_task_spec(t) for t in text.split(",") if t.strip()]


def generate_config_from_args(args: argparse.Namespace) -> RunConfig:
    """The run config (protocol / --config / --set) with the command's own options applied."""
    cfg = config_from_args(args)
    if args.n_demos is not None:
        cfg.demos.n_demos_per_task = args.n_demos
    if args.out_dir is not None:
        cfg.demos.out_dir = args.out_dir
    if args.workers is not None:
        cfg.demos.n_workers = args.workers
    if args.dart_noise is not None:
        cfg.demos.dart_noise_std = args.dart_noise
    if args.seed is not None:
        cfg.seed = args.seed
    return cfg


def run_generate_cli(args: argparse.Namespace) -> int:
    cfg = generate_config_from_args(args)
    tasks = parse_task_list(args.tasks)
    if tasks is None and cfg.tasks is not None:
        tasks = list(cfg.tasks)
    report = generate_demos(cfg.suite, tasks, cfg, progress=not args.no_progress)
    print(report.summary())
    return 0 if report.complete else 1
