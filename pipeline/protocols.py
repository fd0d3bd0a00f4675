"""Named run protocols: functions ``(suite, root) -> RunConfig`` that set counts and paths only.

``get_protocol(name, suite, root=...)`` builds a protocol's config; ``resolve_config`` is the one
way the CLI and the flows build a run's config (a protocol or a config file, then ``--set``
overrides, task names resolved to indices).  Contract of every protocol: it sets only *counts*
(tasks, demos, epochs, episodes, seeds, workers, a smaller policy for the tiny ones, the render
settings of the ones that must be quick: smoke's 64 px cameras, quickstart's ``lowpoly`` profile)
and where a run writes (``data/<protocol>/...`` and ``runs/<protocol>/<suite>``, so protocols never share demo
files or a memory); every other field keeps its default in ``pipeline.core.config``.

``paper``
    The paper's counts on every task of the suite (plus ``PAPER_N_AUG`` augmented embeddings per
    frame); runs as-is on a GPU machine.
``cpu``
    A reduced protocol for a 2-core machine: 3 tasks, 10 demos each, 25 epochs, no evaluation
    during training, 5 review rollouts and 10 + 10 paired test episodes, seeds 1 and 21.
``cpu_powered``
    The powered review experiment: 5 tasks, 20 demos each, 3 epochs, 3 seeds, 5 review rollouts
    and 20 paired test episodes per arm.
``smoke``
    Every code path in minutes (CI, flow tests): 1 task, 2 demos, 1 epoch of a 1-layer policy,
    1 episode each, 64x64 cameras.  Its numbers mean nothing.
``quickstart``
    The README's main job, ~15 minutes on 2 cores: 2 tasks x 10 demos, 10 epochs of ER at the
    paper's policy size, a review of both with before/after tests (``lowpoly`` rendering).

Budgets, measured costs and what each protocol's counts can resolve statistically are in
docs/orchestration.md ("Protocols").
"""

from __future__ import annotations

import argparse
import copy
import json
from pathlib import Path
from typing import Any, Callable

from pipeline.core.algorithm_config import upgrade_layout
from pipeline.core.config import RunConfig
from pipeline.core.errors import UnknownNameError
from pipeline.core.modes import RenderProfile
from pipeline.core.registry import Registry
from pipeline.sim.suites import SUITES, check_suite, resolve_tasks

PROTOCOLS: Registry[Callable[[str], RunConfig]] = Registry("protocol")


def _base(name: str, suite: str, root: str | Path) -> RunConfig:
    """The paper's config for ``suite`` with paths of protocol ``name`` under ``root``."""
    check_suite(suite)
    root = Path(root)
    cfg = RunConfig(suite=suite, protocol=name)
    cfg.run_dir = str(root / "runs" / name / suite)
    cfg.demos.out_dir = str(root / "data" / name / "demos")
    cfg.store.uri = str(root / "data" / name / "memory")
    return cfg


#: Augmented embedding variants per frame under the paper protocol: the paper trains with LIBERO's
#: translation + colour-jitter augmentation, which precomputed embeddings can only hold as variants
#: (``pipeline.demos.augment``; one is drawn per sample).  Costs (1 + n) encoder passes at ingest.
PAPER_N_AUG = 4


@PROTOCOLS.register("paper")
def paper(suite: str, root: str | Path = ".") -> RunConfig:
    cfg = _base("paper", suite, root)
    cfg.store.n_aug = PAPER_N_AUG
    return cfg


@PROTOCOLS.register("cpu")
def cpu(suite: str, root: str | Path = ".") -> RunConfig:
    cfg = _base("cpu", suite, root)
    cfg.tasks = [0, 1, 2]
    cfg.seeds = [1, 21]
    cfg.seed = cfg.seeds[0]
    cfg.demos.n_demos_per_task = 10
    cfg.demos.n_workers = 2
    cfg.train.n_epochs = 25
    cfg.train.eval_every = 0  # evaluation episodes are the expensive part; the review tests instead
    cfg.review.n_review_rollouts = 5
    cfg.review.max_failed_rollouts = 5
    cfg.review.n_test_episodes = 10
    cfg.review.test_base = True
    return cfg


@PROTOCOLS.register("cpu_powered")
def cpu_powered(suite: str, root: str | Path = ".") -> RunConfig:
    """The powered review experiment sized for 2 cores (issue 17; plan and power in docs/review.md)."""
    cfg = _base("cpu_powered", suite, root)
    cfg.tasks = [0, 1, 2, 3, 4]
    cfg.seeds = [1, 21, 42]
    cfg.seed = cfg.seeds[0]
    cfg.demos.n_demos_per_task = 20
    cfg.demos.n_workers = 2
    cfg.train.n_epochs = 3
    cfg.train.eval_every = 0
    cfg.train.eval_episodes = 10
    cfg.review.n_review_rollouts = 5
    cfg.review.max_failed_rollouts = 5
    cfg.review.n_test_episodes = 20
    cfg.review.test_base = True
    return cfg


def _tiny(cfg: RunConfig) -> RunConfig:
    """The smoke test's counts: a small policy, no evaluation during training."""
    cfg.seeds = [1]
    cfg.seed = 1
    cfg.demos.n_workers = 1
    cfg.train.eval_every = 0
    cfg.train.batch_size = 16
    cfg.train.replay_batch_size = 16
    cfg.train.num_threads = 1
    cfg.encoder.num_threads = 1
    cfg.policy.n_layers = 1
    cfg.policy.n_heads = 2
    cfg.policy.head_dim = 32
    cfg.policy.mlp_dim = 64
    cfg.policy.gmm_hidden = 64
    cfg.policy.gmm_layers = 1
    cfg.store.n_memory_per_stage = 2
    cfg.review.k = 2
    cfg.review.max_failed_rollouts = 2
    cfg.review.n_workers = 1
    return cfg


@PROTOCOLS.register("smoke")
def smoke(suite: str, root: str | Path = ".") -> RunConfig:
    cfg = _tiny(_base("smoke", suite, root))
    cfg.env.camera_size = 64
    cfg.tasks = [0]
    cfg.demos.n_demos_per_task = 2
    cfg.train.n_epochs = 1
    cfg.review.n_review_rollouts = 1
    cfg.review.n_test_episodes = 1
    cfg.review.adapt_epochs = 1
    return cfg


@PROTOCOLS.register("quickstart")
def quickstart(suite: str = "libero_object", root: str | Path = ".") -> RunConfig:
    """The README's main job: the whole system working in about 15 minutes on 2 cores.

    Two tasks learnt one after the other with ER at the paper's policy size (10 DART demos each,
    10 epochs per stage), then a review of both with 3 review rollouts and 5 + 5 paired test
    episodes each.  Rendered with the ``lowpoly`` profile (its demos too), which doubles the
    rendered steps per second; its parity with ``full`` is in docs/experts.md.  The counts are
    what fits the budget (docs/orchestration.md, "Protocols"): enough for the base policy to
    solve episodes, far too few to measure the review's effect (``cpu_powered`` does that).
    """
    cfg = _base("quickstart", suite, root)
    cfg.tasks = [0, 1]
    cfg.seeds = [1]
    cfg.seed = 1
    cfg.env.render_profile = RenderProfile.LOWPOLY
    cfg.demos.n_demos_per_task = 10
    cfg.demos.n_workers = 2
    cfg.train.n_epochs = 10
    cfg.train.eval_every = 0
    cfg.review.n_review_rollouts = 3
    cfg.review.max_failed_rollouts = 3
    cfg.review.n_test_episodes = 5
    cfg.review.test_base = True
    return cfg


def get_protocol(name: str, suite: str, *, root: str | Path = ".") -> RunConfig:
    """The ``RunConfig`` of protocol ``name`` for ``suite``; paths are relative to ``root``.

    Raises ``UnknownNameError`` for an unknown protocol and ``UnknownSuiteError`` for an unknown
    suite, each listing what exists.
    """
    factory = PROTOCOLS.get(name)
    return factory(suite, root=root)


def protocol_names() -> list[str]:
    return PROTOCOLS.names()


def apply_overrides(cfg: RunConfig, overrides: dict[str, Any] | None) -> RunConfig:
    """A copy of ``cfg`` with a nested dict of field values merged in (unknown keys raise).

    ``{"train": {"n_epochs": 3}, "tasks": [0, 1]}`` changes exactly those two fields.  Overrides
    may use the flat layout's names too (``train.ewc_lambda``: ``RunConfig.from_dict``).
    """
    if not overrides:
        return copy.deepcopy(cfg)
    merged = _deep_merge(cfg.to_dict(), upgrade_layout(overrides), path="")
    return RunConfig.from_dict(merged)


def _deep_merge(base: dict[str, Any], extra: dict[str, Any], path: str) -> dict[str, Any]:
    out = dict(base)
    for key, value in extra.items():
        where = f"{path}{key}"
        if key not in base and path == "algorithms.":
            # A section of an algorithm not registered in this process: checked when it is built.
            out[key] = value
            continue
        if key not in base:
            known = ", ".join(sorted(base))
            raise ValueError(f"unknown config field {where!r}; known at this level: {known}")
        if isinstance(base[key], dict) and isinstance(value, dict) and key not in _LEAF_DICTS:
            out[key] = _deep_merge(base[key], value, path=f"{where}.")
        else:
            out[key] = value
    return out


#: Dict-valued fields that are values, not sections: an override replaces them whole.
_LEAF_DICTS = frozenset({"step_caps", "retrieval_weights"})


def resolve_config(
    protocol: str,
    suite: str,
    overrides: dict[str, Any] | None = None,
    *,
    config_file: str | Path | None = None,
    root: str | Path = ".",
) -> RunConfig:
    """The one way flows and the CLI build a run's config.

    ``config_file`` (a ``RunConfig`` JSON, e.g. a run's recorded config) replaces the protocol's
    config; ``overrides`` are applied last.  Tasks given by LIBERO name (``tasks=["KITCHEN_..."]``)
    become their indices in the suite, so every run records indices.
    """
    cfg = RunConfig.from_json(config_file) if config_file else get_protocol(protocol, suite, root=root)
    if config_file and suite != cfg.suite:
        cfg.suite = check_suite(suite)
    cfg = apply_overrides(cfg, overrides)
    if cfg.tasks is not None and not all(isinstance(t, int) for t in cfg.tasks):
        cfg.tasks = resolve_tasks(cfg.suite, cfg.tasks)
    return cfg


def add_config_arguments(parser: argparse.ArgumentParser, *, default_suite: str = "libero_object") -> None:
    """The options every ``lifelong`` subcommand that builds a ``RunConfig`` shares.

    Use ``config_from_args(args)`` on the parsed namespace.
    """
    group = parser.add_argument_group("run configuration")
    group.add_argument("--suite", default=default_suite, metavar="SUITE",
                       help=f"benchmark suite: one of the paper's ({', '.join(SUITES)}) or any benchmark of the "
                       "installed LIBERO, e.g. libero_90 (`lifelong suites` lists them; default: %(default)s)")
    group.add_argument(
        "--protocol",
        default="smoke",
        choices=protocol_names(),
        help="counts of tasks/demos/epochs/episodes: paper (the paper's), cpu (~90 min on 2 cores), "
        "smoke (minutes, CI), quickstart (default: %(default)s)",
    )
    group.add_argument("--config", dest="config_file", default=None, help="a RunConfig JSON file instead of the protocol")
    group.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="FIELD=JSON",
        help="override one field, e.g. --set train.n_epochs=3 --set tasks=[0,1] (repeatable)",
    )
    group.add_argument("--root", default=".", help="directory the protocol's data/ and runs/ live in (default: .)")


def add_store_argument(parser: argparse.ArgumentParser) -> None:
    """``--store URI``: the memory a command reads or writes (every command spells it the same)."""
    parser.add_argument("--store", default=None, help="memory store URI (default: the config's store.uri)")


def parse_overrides(items: list[str]) -> dict[str, Any]:
    """``["train.n_epochs=3", "tasks=[0,1]"]`` -> ``{"train": {"n_epochs": 3}, "tasks": [0, 1]}``.

    Values are JSON; a value that is not JSON is taken as a string (``--set run_dir=runs/x``).
    """
    out: dict[str, Any] = {}
    for item in items:
        if "=" not in item:
            raise ValueError(f"--set expects FIELD=VALUE, got {item!r}")
        key, raw = item.split("=", 1)
        try:
            value = json.loads(raw)
        except json.JSONDecodeError:
            value = raw
        node = out
        parts = key.strip().split(".")
        for part in parts[:-1]:
            node = node.setdefault(part, {})
        node[parts[-1]] = value
    return out


def config_from_args(args: argparse.Namespace) -> RunConfig:
    return resolve_config(
        args.protocol,
        args.suite,
        parse_overrides(args.overrides),
        config_file=args.config_file,
        root=args.root,
    )


__all__ = [
    "PROTOCOLS",
    "UnknownNameError",
    "add_config_arguments",
    "apply_overrides",
    "config_from_args",
    "get_protocol",
    "parse_overrides",
    "protocol_names",
    "resolve_config",
]
