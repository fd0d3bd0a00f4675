"""``lifelong train``: the lifelong phase for one suite / algorithm / seed (resumable).

The command builds the run config (``--protocol`` / ``--config`` / ``--set``, then its own
options), opens the existing memory, runs ``pipeline.lifelong.loop.run_lifelong`` (with a rollout
evaluator when ``--evaluate`` or ``--evaluate-stages`` asks for one) and prints the final
checkpoint, the success matrix and the last epoch's loss.
"""

from __future__ import annotations

import argparse

import numpy as np

from pipeline.core.config import RunConfig
from pipeline.lifelong.algos import ALGORITHMS
from pipeline.lifelong.episode_cache import EpisodeCache
from pipeline.lifelong.loop import evaluate_stage_checkpoints, run_lifelong, success_matrix_array
from pipeline.lifelong.rollout import make_evaluator
from pipeline.protocols import add_config_arguments, add_store_argument, config_from_args
from store.memory import MemoryStore


def add_cli(subparsers) -> argparse.ArgumentParser:
    """``lifelong train``: the lifelong phase for one suite / algorithm / seed."""
    parser = subparsers.add_parser(
        "train",
        help="lifelong training over the memory's arrival stages (resumable)",
        description=run_lifelong.__doc__,
    )
    add_config_arguments(parser)
    parser.add_argument("--algorithm", choices=ALGORITHMS.names(), default=None, help="default: the config's")
    parser.add_argument("--seed", type=int, default=None)
    parser.add_argument("--run-dir", default=None, help="default: the config's run_dir")
    add_store_argument(parser)
    parser.add_argument("--evaluate", action="store_true", help="evaluate success with real rollouts during training")
    parser.add_argument("--workers", type=int, default=0, help="rollout worker processes (0 = one per core)")
    parser.add_argument("--episode-cache", default=None, metavar="DIR",
                        help="keep evaluation episodes in DIR (a review's <run_dir>/review/episodes reuses them)")
    parser.add_argument("--evaluate-stages", action="store_true",
                        help="after training, evaluate every saved stage checkpoint on the tasks seen by then "
                             "(the success matrix, without pausing training for rollouts)")
    parser.add_argument("--no-resume", action="store_true", help="start fresh even if run_dir has a checkpoint")
    parser.add_argument("--no-progress", action="store_true")
    parser.set_defaults(func=run_train_cli)
    return parser


def train_config_from_args(args: argparse.Namespace) -> RunConfig:
    """The run config (protocol / --config / --set) with the command's own options applied."""
    cfg = config_from_args(args)
    if args.algorithm is not None:
        cfg.train.algorithm = args.algorithm
    if args.seed is not None:
        cfg.seed = args.seed
    if args.run_dir is not None:
        cfg.run_dir = args.run_dir
    if args.store is not None:
        cfg.store.uri = args.store
    return cfg


def run_train_cli(args: argparse.Namespace) -> int:
    cfg = train_config_from_args(args)
    store = MemoryStore.open(cfg.store.uri, dtype=cfg.store.dtype, index_threshold=cfg.store.index_threshold,
                             create=False)
    evaluator = None
    if args.evaluate or args.evaluate_stages:
        cache = EpisodeCache(args.episode_cache) if args.episode_cache else None
        evaluator = make_evaluator(cfg, n_workers=args.workers, image_encoder_id=store.image_encoder_id,
                                   progress=not args.no_progress, cache=cache)
    try:
        result = run_lifelong(cfg, store, evaluator=evaluator if args.evaluate else None,
                              progress=not args.no_progress, resume=not args.no_resume)
        if args.evaluate_stages:
            assert evaluator is not None
            result.success_matrix = success_matrix_array(evaluate_stage_checkpoints(result.run_dir, evaluator))
    finally:
        if evaluator is not None:
            evaluator.close()
    print(f"final checkpoint: {result.final_checkpoint}")
    if result.success_matrix is not None:
        print("success matrix (rows: after stage, cols: stage tasks " + str(result.stage_tasks) + "):")
        for row in result.success_matrix:
            print("  " + " ".join("  -  " if np.isnan(v) else f"{v:5.2f}" for v in row))
    last = result.loss_curve[-1] if result.loss_curve else None
    if last:
        print(f"last epoch loss: {last['loss']:.4f} (stage {last['stage']}, epoch {last['epoch']})")
    return 0
