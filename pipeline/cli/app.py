"""The ``lifelong`` console script: the flows' actions without a Prefect server.

Each command lives in its own module of this package (``pipeline/cli/<command>.py``), which
exposes ``add_cli(subparsers)``: it adds its parser(s) and sets ``func`` (called with the parsed
namespace; its return value is the exit status, ``None`` meaning 0).  A command module only parses
arguments and calls the plain functions of the science modules, which the flows call too (no second
implementation); this module collects the commands.

========================  ==========================  ==========================================
command                   module                      runs (science module)
========================  ==========================  ==========================================
``generate``              ``pipeline.cli.generate``   scripted-expert demos (``pipeline.demos.generate``)
``ingest``                ``pipeline.cli.ingest``     demo files -> encoders -> memory (``pipeline.lifelong.ingest``)
``train``                 ``pipeline.cli.train``      the lifelong phase (``pipeline.lifelong.loop``)
``review``                ``pipeline.cli.review``     review + tests of scenarios (``pipeline.review.run``)
``report``                ``pipeline.cli.report``     tables and plots (``pipeline.report``)
``memory sql``, ``stats``  ``pipeline.cli.memory``     read-only SQL, counts (``store``)
``protocols``             ``pipeline.cli.app``        a protocol's RunConfig as JSON
``suites``                ``pipeline.cli.app``        the suites or a suite's tasks
========================  ==========================  ==========================================

Shared options for building a run's config (``--protocol``, ``--suite``, ``--config``,
``--set FIELD=JSON``) come from ``pipeline.protocols.add_config_arguments``.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import logging
import sys
from typing import Sequence

from pipeline.core.config import EnvConfig
from pipeline.core.errors import LifelongError, UnknownSuiteError, one_line
from pipeline.core.logs import logs_to
from pipeline.protocols import add_config_arguments, config_from_args
from pipeline.sim.suites import SUITES, known_suites, list_tasks

#: Modules that contribute commands, in the order ``--help`` lists them.
COMMAND_MODULES: tuple[str, ...] = (
    "pipeline.cli.generate",
    "pipeline.cli.ingest",
    "pipeline.cli.train",
    "pipeline.cli.review",
    "pipeline.cli.report",
    "pipeline.cli.memory",
)


def _add_protocols_command(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "protocols",
        help="print the RunConfig a protocol gives (JSON)",
        description="Print the RunConfig of --protocol for --suite with --set overrides applied, as JSON. "
        "The output can be edited and passed back to any command with --config.",
    )
    add_config_arguments(parser)

    def run(args: argparse.Namespace) -> int:
        print(config_from_args(args).to_json())
        return 0

    parser.set_defaults(func=run)


def _add_suites_command(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "suites",
        help="list the suites (the paper's and every LIBERO benchmark installed) or one suite's tasks",
        description="Without SUITE: every suite any command accepts, with its task count and episode step cap. "
        "With SUITE: its tasks (index, LIBERO name, instruction); --tasks and every command take either.",
    )
    parser.add_argument("suite", nargs="?", default=None, help="a suite whose tasks to list")

    def run(args: argparse.Namespace) -> int:
        env = EnvConfig()
        if args.suite is not None:
            for info in list_tasks(args.suite):
                print(f"{info.index:3d}  {info.name}  ({info.language})")
            return 0
        for name in known_suites():
            try:
                count = f"{len(list_tasks(name)):3d} tasks"
            except UnknownSuiteError as err:
                count = f"unavailable: {err}"
            origin = "paper" if name in SUITES else "LIBERO"
            print(f"{name:40s} {origin:6s} {count}, step cap {env.step_cap(name)}")
        return 0

    parser.set_defaults(func=run)


def build_parser(modules: Sequence[str] = COMMAND_MODULES) -> tuple[argparse.ArgumentParser, list[str]]:
    """The parser with every available module's commands, and the modules that are not installed.

    A module that does not exist (yet) is reported, not hidden: ``lifelong --help`` lists it as
    unavailable.  A module that exists but fails to import raises, so a broken import is never
    mistaken for an absent command.
    """
    parser = argparse.ArgumentParser(
        prog="lifelong",
        description="Lifelong robot learning with RWLA on LIBERO: generate demos, ingest them into the "
        "memory, train lifelong, review deployment scenarios, report, inspect the memory.",
    )
    parser.add_argument("--debug", action="store_true",
                        help="on an error, show the full traceback instead of the one-line message")
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND")
    missing: list[str] = []
    for name in modules:
        try:
            module = importlib.import_module(name)
        except ModuleNotFoundError as exc:
            if exc.name == name:
                missing.append(name)
                continue
            raise
        add_cli = getattr(module, "add_cli", None)
        if add_cli is None:
            missing.append(f"{name}.add_cli")
            continue
        add_cli(subparsers)
    _add_protocols_command(subparsers)
    _add_suites_command(subparsers)
    if missing:
        parser.epilog = "not available in this checkout: " + ", ".join(missing)
    return parser, missing


def stderr_log_handler() -> logging.Handler:
    """The handler ``--no-progress`` attaches to the ``pipeline`` loggers: their per-epoch and
    per-phase INFO lines on stderr (a log file, a batch job) instead of progress bars."""
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(logging.Formatter("%(asctime)s %(name)s: %(message)s", "%H:%M:%S"))
    return handler


def main(argv: Sequence[str] | None = None) -> int:
    parser, _ = build_parser()
    args = parser.parse_args(argv)
    func = getattr(args, "func", None)
    if func is None:
        parser.print_help()
        return 2
    logs = logs_to(stderr_log_handler()) if getattr(args, "no_progress", False) else contextlib.nullcontext()
    try:
        with logs:
            status = func(args)
    except KeyboardInterrupt:
        print(f"lifelong {args.command}: interrupted", file=sys.stderr)
        return 130
    except Exception as exc:
        if args.debug:
            raise
        # Our own errors name the offending thing; a traceback adds nothing for the user.  Any
        # other error is still one line, with its type, and --debug shows where it came from.
        if isinstance(exc, LifelongError):
            message = one_line(exc)
        else:
            message = f"{type(exc).__name__}: {one_line(exc)} (lifelong --debug {args.command} ... shows the traceback)"
        print(f"lifelong {args.command}: error: {message}", file=sys.stderr)
        return 1
    return 0 if status is None else int(status)


if __name__ == "__main__":
    sys.exit(main())
