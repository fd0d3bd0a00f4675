"""Run a deployment and print its logs while it runs: ``python -m flows.watch lifelong/quickstart``.

``prefect deployment run --watch`` only prints state changes, so a long run shows nothing but
heartbeats while its phases log to the server.  This follows one flow run and every subflow run
under it (the lifelong flow's ``generate-demos``, ``ingest`` and ``review`` subflows, the review's
``review-scenarios`` map) and prints each new log line with the time since the run started::

    [+02:13] generate-demos/gentle-fox: libero_object/pick_up_the_alphabet_soup...: demo 3/10 recorded (...)
    [+09:41] lifelong/brisk-owl: er stage 2/2 epoch 3/8: loss -12.3456

It exits 0 when the run completes and 1 otherwise (the final state is printed last).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from datetime import timedelta
from typing import IO, Any, Sequence
from uuid import UUID

from prefect.client.orchestration import get_client
from prefect.client.schemas.filters import (
    FlowRunFilter,
    FlowRunFilterParentFlowRunId,
    LogFilter,
    LogFilterFlowRunId,
    LogFilterTimestamp,
)
from prefect.client.schemas.sorting import LogSort
from prefect.deployments import run_deployment

#: Logs that arrive later than this after their timestamp may be missed (Prefect ships run logs in
#: batches every few seconds, so a minute is a wide margin).
LATE_LOG_MARGIN_S = 60.0


def subflow_run_ids(client: Any, root: UUID) -> set[UUID]:
    """``root`` and every flow run below it (subflows of subflows included)."""
    found, frontier = {root}, [root]
    while frontier:
        children = client.read_flow_runs(
            flow_run_filter=FlowRunFilter(parent_flow_run_id=FlowRunFilterParentFlowRunId(any_=frontier)))
        frontier = [run.id for run in children if run.id not in found]
        found.update(frontier)
    return found


def follow_flow_run(flow_run_id: UUID | str, *, poll_s: float = 2.0, out: IO[str] = sys.stdout,
                    timeout_s: float | None = None, final_grace_s: float = 5.0) -> Any:  # fmt: skip
    """Print the logs of a flow run and its subflow runs as they arrive; the run's final state.

    Returns when the run has reached a final state and one more poll ``final_grace_s`` later has
    printed the logs still on their way (a run's last lines can reach the server after its final
    state), or, with ``timeout_s``, when that has passed.
    """
    root = UUID(str(flow_run_id))
    seen: set[UUID] = set()
    names: dict[UUID, str] = {}
    started = None
    newest = None
    deadline = None if timeout_s is None else time.monotonic() + timeout_s
    final_seen = False
    with get_client(sync_client=True) as client:
        while True:
            run = client.read_flow_run(root)
            final = run.state is not None and run.state.is_final()
            if final and not final_seen:
                final_seen = True
                time.sleep(final_grace_s)
            ids = subflow_run_ids(client, root)
            for run_id in ids - set(names):
                sub = client.read_flow_run(run_id)
                flow_name = client.read_flow(sub.flow_id).name
                names[run_id] = f"{flow_name}/{sub.name}"
            after = None if newest is None else newest - timedelta(seconds=LATE_LOG_MARGIN_S)
            offset = 0
            while True:  # page through everything new since the last poll
                logs = client.read_logs(
                    log_filter=LogFilter(flow_run_id=LogFilterFlowRunId(any_=sorted(ids)),
                                         timestamp=LogFilterTimestamp(after_=after)),
                    sort=LogSort.TIMESTAMP_ASC, limit=200, offset=offset)
                for log in logs:
                    if log.id in seen:
                        continue
                    seen.add(log.id)
                    started = started or log.timestamp
                    newest = max(newest or log.timestamp, log.timestamp)
                    elapsed = int((log.timestamp - started).total_seconds())
                    out.write(f"[+{elapsed // 60:02d}:{elapsed % 60:02d}] {names.get(log.flow_run_id, '?')}: {log.message}\n")
                out.flush()
                if len(logs) < 200:
                    break
                offset += len(logs)
            if final:
                return run.state
            if deadline is not None and time.monotonic() > deadline:
                return run.state
            time.sleep(poll_s)


def parse_params(pairs: Sequence[str], params_json: str | None) -> dict[str, Any]:
    """``--params JSON`` merged with ``--param KEY=VALUE`` (VALUE as JSON, else as a string)."""
    params: dict[str, Any] = json.loads(params_json) if params_json else {}
    for pair in pairs:
        key, sep, value = pair.partition("=")
        if not sep or not key:
            raise SystemExit(f"flows.watch: --param takes KEY=VALUE; got {pair!r}")
        try:
            params[key] = json.loads(value)
        except json.JSONDecodeError:
            params[key] = value
    return params


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m flows.watch", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("deployment", help="FLOW/DEPLOYMENT, e.g. lifelong/quickstart")
    parser.add_argument("--param", action="append", default=[], metavar="KEY=VALUE",
                        help="a flow parameter (VALUE parsed as JSON if it can be; repeatable)")
    parser.add_argument("--params", default=None, help="flow parameters as one JSON object")
    parser.add_argument("--poll", type=float, default=2.0, help="seconds between polls (default: %(default)s)")
    args = parser.parse_args(argv)
    run = run_deployment(args.deployment, parameters=parse_params(args.param, args.params), timeout=0)
    print(f"flows.watch: flow run {run.name} ({run.id}) of {args.deployment} created; following its logs", flush=True)
    state = follow_flow_run(run.id, poll_s=args.poll)
    print(f"flows.watch: {args.deployment} run {run.name} ended {state.name}", flush=True)
    return 0 if state.is_completed() else 1


if __name__ == "__main__":
    sys.exit(main())
