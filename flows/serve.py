"""The one serve entry point: publishes every deployment and runs their flow runs.

    python -m flows.serve                       # what scripts/quickstart.sh starts
    python -m flows.serve --review-cron "0 4 * * 0" --schedules-active

Deployments (``prefect deployment run FLOW/DEPLOYMENT``):

- ``lifelong/<suite>`` for the four suites: the full lifelong phase (protocol ``paper`` by default;
  ``--param protocol=cpu`` or ``smoke`` selects another), ER, the protocol's seeds.
- ``lifelong/quickstart``: the embedded default (protocol ``quickstart``: two libero_object tasks,
  10 DART demos each, 10 epochs of ER, then a review of both), ~15 minutes on 2 cores.
- ``review/<suite>``: review + test of the suite's deployment scenarios against the recorded base
  checkpoint, on a cron schedule (default weekly, Sunday 04:00 UTC, *inactive* unless
  ``--schedules-active``: a scheduled review of a suite that was never trained would only fail).
- ``monitor/<suite>``: evaluate the deployed base policy and review the scenarios whose success
  dropped below the threshold, on a cron schedule (default daily 03:00 UTC, inactive by default).

Every deployment takes ``protocol`` (paper / cpu / smoke / quickstart) and ``overrides`` (a nested
dict of RunConfig fields) as parameters.
"""

from __future__ import annotations

import argparse
import os
from typing import Any, Sequence

from prefect import serve
from prefect.schedules import Cron

from flows.lifelong import lifelong_flow
from flows.monitor import monitor_flow
from flows.review import review_flow
from pipeline.sim.suites import SUITES

DEFAULT_REVIEW_CRON = os.environ.get("LIFELONG_REVIEW_CRON", "0 4 * * 0")
DEFAULT_MONITOR_CRON = os.environ.get("LIFELONG_MONITOR_CRON", "0 3 * * *")


def build_deployments(
    *,
    protocol: str = "paper",
    review_cron: str = DEFAULT_REVIEW_CRON,
    monitor_cron: str = DEFAULT_MONITOR_CRON,
    schedules_active: bool = False,
    task_runner: str = "process",
    dask_address: str | None = None,
    suites: Sequence[str] = SUITES,
) -> list[Any]:
    """The RunnerDeployments ``serve`` publishes (also used by tests, without serving)."""

    runner_params: dict[str, Any] = {"task_runner": task_runner, "dask_address": dask_address}
    deployments = []
    for suite in suites:
        deployments.append(lifelong_flow.to_deployment(
            name=suite,
            parameters={"suite": suite, "protocol": protocol, "algorithm": "er", **runner_params},
            tags=["lifelong", suite, protocol],
            description=f"Lifelong phase of {suite}: demos, ingest, training with the chosen algorithm and seeds.",
        ))
    deployments.append(lifelong_flow.to_deployment(
        name="quickstart",
        parameters={"suite": "libero_object", "protocol": "quickstart", "algorithm": "er", "review": True,
                    **runner_params},
        tags=["lifelong", "libero_object", "quickstart"],
        description="The main job end to end in ~15 minutes on 2 cores: 2 libero_object tasks x 10 DART demos, "
                    "10 epochs of ER, a review of both with before/after tests.",
    ))
    for suite in suites:
        deployments.append(review_flow.to_deployment(
            name=suite,
            parameters={"suite": suite, "protocol": protocol, **runner_params},
            schedules=[Cron(review_cron, timezone="UTC", active=schedules_active)],
            tags=["review", suite, protocol],
            description=f"RWLA review + test of {suite}'s deployment scenarios against the recorded base checkpoint.",
        ))
        deployments.append(monitor_flow.to_deployment(
            name=suite,
            parameters={"suite": suite, "protocol": protocol, "review_deployment": f"review/{suite}", **runner_params},
            schedules=[Cron(monitor_cron, timezone="UTC", active=schedules_active)],
            tags=["monitor", suite, protocol],
            description=f"Evaluate the deployed base policy on {suite}; review the scenarios below the threshold.",
        ))
    return deployments


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m flows.serve", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--protocol", default="paper", help="default protocol of the suite deployments")
    parser.add_argument("--review-cron", default=DEFAULT_REVIEW_CRON, help="cron of review/<suite> (UTC)")
    parser.add_argument("--monitor-cron", default=DEFAULT_MONITOR_CRON, help="cron of monitor/<suite> (UTC)")
    parser.add_argument("--schedules-active", action="store_true", help="activate the review/monitor schedules")
    parser.add_argument("--task-runner", default="process", choices=["process", "inline", "dask"])
    parser.add_argument("--dask-address", default=None, help="Dask scheduler (tcp://host:8786) for --task-runner dask")
    parser.add_argument("--limit", type=int, default=1, help="flow runs executed at the same time (default 1: 2 cores)")
    args = parser.parse_args(argv)

    serve(*build_deployments(protocol=args.protocol, review_cron=args.review_cron, monitor_cron=args.monitor_cron,
                             schedules_active=args.schedules_active, task_runner=args.task_runner,
                             dask_address=args.dask_address), limit=args.limit)


if __name__ == "__main__":
    main()
