"""Named run protocols: the paper's counts, a reduced CPU protocol, a smoke protocol, a quickstart.

``get_protocol(name, suite) -> RunConfig``.  A protocol only sets *counts* (tasks, demos, epochs,
episodes, seeds) and where a run writes; every hyperparameter stays at the paper's default in
``pipeline.core.config``.  Each protocol writes under its own ``data/<protocol>/<suite>`` and
``runs/<protocol>/<suite>`` so that protocols never share demo files or a memory (a resumable
generator would otherwise mix a 2-demo smoke file into a 30-demo paper run).

``paper``
    ``RunConfig()`` with ``PAPER_N_AUG`` augmented embedding variants per frame: every task of the suite, 30 scripted demos per task (recorded with
    DART noise 0.1 on the executed actions and the expert's clean action as the label, as every
    protocol records them: ``DemoConfig.dart_noise_std``), 50 epochs per
    stage with a success evaluation every 10 epochs (20 episodes), 8 demos per stage kept in M,
    10 review rollouts, k = 8, 20 adaptation epochs, 20 test episodes, seeds 1, 21, 42.  Runs as-is
    on a GPU machine (``MUJOCO_GL=egl`` renders on the GPU there).

``cpu``  (this 2-core box, about 90 minutes for one suite, ER then its RWLA review)
    Rendering is ~90 % of a rendered step (80-190 ms per step with both 128x128 cameras; a failed
    280-step episode costs 31-34 s, see /work/shared/notes/libero-on-this-machine.md), so the budget
    is counted in *episodes*, not epochs.  Training on frozen embeddings is cheap by comparison
    (a few seconds per epoch), so epochs are only halved.  Counts and the arithmetic behind them
    (libero_object, 2 rollout processes at ~1.7x the throughput of one):

    ===================================  =============================  ======================
    step                                 count                          estimate
    ===================================  =============================  ======================
    demos (expert + rendering)           3 tasks x 10 demos             30 x ~13 s / 1.7 = 4 min
    encoding                             ~3,600 frames x 2 cameras      ~50 s
    lifelong ER, per seed                3 stages x 25 epochs, no eval  ~5 min
    review per scenario (task), per seed 5 review rollouts              } 25 episodes x ~30 s
                                         10 base + 10 adapted tests     } / 1.7 = ~7.5 min
    two seeds (1, 21), 3 scenarios                                      2 x (5 + 22) = ~55 min
    ===================================  =============================  ======================

    Total ~60-75 minutes, which leaves room for a RULA review of the same scenarios in the
    90-minute budget (RULA reuses RWLA's adaptation and tests when no demo/rollout pair has a
    band, ``pipeline.review.review.adaptation_key``; with pooled EfficientNet-Lite0 features none has).
    Measured 2026-12-16 the estimate was optimistic: failed 280-step episodes took 60-100 s each
    with three or four simulations sharing the 2 cores, and one scenario's review (5 rollouts,
    10 base tests, a 20-epoch adaptation, 10 adapted tests) took 25-35 minutes that way; 5 of the
    6 (task, seed) scenarios ran as three processes in ~85 minutes of wall time, after ~60 minutes
    of demos, ingestion and training, and the sixth alone (2 workers) in ~11.5 minutes
    (docs/review.md).  Budget ~2.5 hours on 2 cores.  Why this still measures ER vs ER-RWLA: the base (ER) and the adapted
    (ER-RWLA) policy are tested on the *same* init states (``review.test_base``), so the
    comparison is paired (per episode), 3 scenarios x 10 episodes x 2 seeds = 60 paired episodes
    per arm.  With 60 paired Bernoulli outcomes the 95 % interval of a success-rate difference is
    about +-0.12 to +-0.18 (depends on the discordant pairs), so a difference of the paper's size
    (56.5 -> 62.3 on libero_object, +5.8 points) is *not* resolvable, but a difference of
    +15 points or more is; say so when reporting.  Fewer tasks (3 of 10) keeps the per-scenario
    episode count up, which is what narrows the interval.  Step caps stay at the paper's values:
    shorter caps would turn late successes into failures and bias both arms.

``cpu_powered``  (the powered review experiment of issue 17, several hours on 2 cores)
    libero_object tasks 0-4 (five stages), 20 DART demos per task (init states 0-19), ER with 8
    demos per stage in M, 3 epochs per stage (15 left ER at ~90-96 % and 5 at 60-92 % by seed:
    little room for a review; docs/review.md), seeds 1, 21, 42; reviews with 5 review rollouts and
    20 test episodes per arm on the deployment init states 30-49 (paired).  5 tasks x 3 seeds x 20
    = 300 paired test episodes per arm, which bounds the 95 % half-width of the pooled paired
    difference at <= 7 points for up to ~38 % discordant pairs (the power calculation and the
    measured costs are in docs/review.md).  ``bash scripts/powered_experiment.sh`` runs every phase,
    each resumable.

``smoke``  (seconds to a few minutes, for CI and the flow tests)
    One task, 2 demos, 1 epoch of a 1-layer policy, 1 review rollout, 1 test episode, 1 seed, and
    64x64 cameras (rendering cost scales with pixels; the encoders resize).  Step caps stay at the
    paper's values because the scripted experts need them (demo generation stops an expert at the
    cap); tests that only roll out pass a shorter ``env.step_caps`` override.  Numbers from it mean
    nothing; it exercises every code path.

``quickstart``  (the ``lifelong/quickstart`` deployment: minutes on a laptop CPU)
    Two libero_object tasks, 3 demos each, 3 epochs per stage, then a review of both scenarios with
    2 review rollouts and 2 + 2 test episodes each (12 episodes of up to 280 steps, two at a time:
    ~3-4 minutes on an idle 2-core box).  Shows the whole pipeline end to end.
"""

from __future__ import annotations

import argparse
import copy
from pathlib import Path
from typing import Any, Callable

from pipeline.core.config import RunConfig
from pipeline.core.errors import UnknownNameError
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
    """Counts shared by smoke and quickstart: a small policy, no evaluation during training."""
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
    cfg = _tiny(_base("quickstart", suite, root))
    cfg.tasks = [0, 1]
    cfg.demos.n_demos_per_task = 3
    cfg.train.n_epochs = 3
    cfg.review.n_review_rollouts = 2
    cfg.review.n_test_episodes = 2
    cfg.review.adapt_epochs = 3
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

    ``{"train": {"n_epochs": 3}, "tasks": [0, 1]}`` changes exactly those two fields.
    """
    if not overrides:
        return copy.deepcopy(cfg)
    merged = _deep_merge(cfg.to_dict(), overrides, path="")
    return RunConfig.from_dict(merged)


def _deep_merge(base: dict[str, Any], extra: dict[str, Any], path: str) -> dict[str, Any]:
    out = dict(base)
    for key, value in extra.items():
        where = f"{path}{key}"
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
    import json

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
