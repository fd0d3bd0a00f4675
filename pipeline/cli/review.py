"""``lifelong review``: review (adapt and test) deployment scenarios with a base checkpoint.

The command builds the run config (``--protocol`` / ``--config`` / ``--set``), opens the memory
store, runs ``pipeline.review.run.review_run`` over the chosen tasks and sweep (each result is
written under ``<run_dir>/review``) and prints one line per result.
"""

from __future__ import annotations

import argparse

import torch

from pipeline.core.errors import StoreError
from pipeline.protocols import add_config_arguments, add_store_argument, config_from_args
from pipeline.review.memory import memory_ids_of_run
from pipeline.review.run import review_run
from pipeline.review.variants import SWEEPS
from pipeline.sim.suites import resolve_tasks
from store.memory import MemoryStore


def add_cli(subparsers) -> argparse.ArgumentParser:
    """``lifelong review``: review (adapt and test) deployment scenarios with a base checkpoint."""
    parser = subparsers.add_parser("review", help="RWLA review: retrieval, selective weighting, local adaptation, tests")
    add_config_arguments(parser)
    parser.add_argument("--checkpoint", required=True, help="base policy checkpoint (theta) of the lifelong phase")
    add_store_argument(parser)
    parser.add_argument("--tasks", nargs="*", default=None,
                        help="task indices or LIBERO task names (default: the config's tasks)")
    parser.add_argument("--sweep", default="none", choices=list(SWEEPS))
    parser.add_argument("--no-progress", action="store_true")
    parser.add_argument("--no-episode-cache", action="store_true",
                        help="run every episode even if <run_dir>/review/episodes has it (default: reuse finished episodes)")
    parser.add_argument("--memory-of", default=None, metavar="RUN_DIR",
                        help="take the memory M from the lifelong run in RUN_DIR (its checkpoints/resume.pt), for a "
                             "checkpoint copied away from its run (default: the run beside --checkpoint)")
    parser.add_argument("--skip-done", action="store_true",
                        help="skip a scenario whose every variant already has its result from these weights and "
                             "settings (a resumed sweep does not adapt again)")
    parser.set_defaults(func=_cli_review)
    return parser


def _cli_review(args: argparse.Namespace) -> int:
    cfg = config_from_args(args)
    torch.set_num_threads(cfg.train.num_threads)
    store = MemoryStore.reader(cfg.store, args.store)
    tasks = resolve_tasks(cfg.suite, args.tasks) if args.tasks is not None else None
    memory_ids = None
    if args.memory_of is not None:
        memory_ids = memory_ids_of_run(args.memory_of)
        if memory_ids is None:
            raise StoreError(f"--memory-of {args.memory_of}: no lifelong run there (no checkpoints/resume.pt with "
                             "memory_ids)")
    results = review_run(args.checkpoint, store, cfg, tasks=tasks, sweep=args.sweep, progress=not args.no_progress,
                         episode_cache=not args.no_episode_cache, skip_done=args.skip_done,
                         memory_ids=memory_ids)  # fmt: skip
    for r in results:
        base = "n/a" if r.base_asr is None else f"{r.base_asr:.2f}"
        print(
            f"{r.task_name}: {r.method} (epochs {r.adapt_epochs}, lo {r.low_frac:.3f}, hi {r.high_frac:.3f}, pad {r.pad}) "
            f"ASR {r.adapted_asr:.2f} vs base {base}; retrieval accuracy {r.retrieval_accuracy:.2f}"
        )
    return 0
