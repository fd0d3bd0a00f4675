#!/usr/bin/env bash
# One command on a fresh machine: install, start a local Prefect server, serve the deployments,
# run `lifelong/quickstart` to completion and say where the results and the UI are.
#
#   bash scripts/quickstart.sh                  # the embedded default (~15 minutes on 2 cores, setup aside)
#   bash scripts/quickstart.sh --param protocol=smoke   # extra args go to `python -m flows.watch` (--param K=V, --params JSON)
#
# Environment: LIFELONG_PREFECT_HOME (default .prefect inside the project), LIFELONG_PREFECT_PORT
# (4200), LIFELONG_SKIP_SETUP=1 (skip scripts/setup.sh), LIFELONG_KEEP_SERVING=1 (after the run,
# keep the server and the deployments up until Ctrl-C).  On exit, the serve process is stopped
# first, then the server: nothing is left running.
set -euo pipefail
cd "$(dirname "$0")/.."
ROOT=$PWD

if [ "${LIFELONG_SKIP_SETUP:-0}" != 1 ]; then
    bash scripts/setup.sh
fi

export PREFECT_HOME=${LIFELONG_PREFECT_HOME:-$ROOT/.prefect}
export PREFECT_SERVER_ANALYTICS_ENABLED=false
PORT=${LIFELONG_PREFECT_PORT:-4200}
export PREFECT_API_URL="http://127.0.0.1:$PORT/api"
export MUJOCO_GL=${MUJOCO_GL:-egl}
export PYOPENGL_PLATFORM=${PYOPENGL_PLATFORM:-$MUJOCO_GL}
export HF_HUB_OFFLINE=1 TRANSFORMERS_OFFLINE=1 TOKENIZERS_PARALLELISM=false
LOGS=$PREFECT_HOME/logs
mkdir -p "$LOGS"
PY=$ROOT/.venv/bin/python
PREFECT=$ROOT/.venv/bin/prefect

SERVER_PID=""
SERVE_PID=""
RUN_PID=""
stop_group() {  # stop a process group we started (setsid made the leader's pid its group id)
    local pid=$1 name=$2
    [ -n "$pid" ] && kill -0 "$pid" 2>/dev/null || return 0
    kill -TERM -- "-$pid" 2>/dev/null || true
    for _ in $(seq 1 30); do kill -0 "$pid" 2>/dev/null || { echo "quickstart: stopped $name"; return 0; }; sleep 1; done
    kill -KILL -- "-$pid" 2>/dev/null || true
    echo "quickstart: killed $name"
}
cleanup() {
    [ -n "$RUN_PID" ] && kill -TERM "$RUN_PID" 2>/dev/null
    stop_group "$SERVE_PID" "serve (pid $SERVE_PID)"
    stop_group "$SERVER_PID" "Prefect server (pid $SERVER_PID)"
}
trap cleanup EXIT
trap 'exit 130' INT TERM

echo "quickstart: starting the Prefect server on $PREFECT_API_URL (PREFECT_HOME=$PREFECT_HOME, log $LOGS/server.log)"
setsid "$PREFECT" server start --host 127.0.0.1 --port "$PORT" >"$LOGS/server.log" 2>&1 &
SERVER_PID=$!
"$PY" - "$PREFECT_API_URL/health" <<'PY'
import sys, time, urllib.request
url, deadline = sys.argv[1], time.time() + 180
while True:
    try:
        with urllib.request.urlopen(url, timeout=5) as r:
            if r.status == 200:
                break
    except OSError:
        pass
    if time.time() > deadline:
        sys.exit(f"quickstart: the Prefect server did not answer {url} within 180 s")
    time.sleep(1)
PY

echo "quickstart: serving the deployments (log $LOGS/serve.log)"
setsid "$PY" -m flows.serve >"$LOGS/serve.log" 2>&1 &
SERVE_PID=$!
for i in $(seq 1 180); do
    "$PREFECT" deployment inspect lifelong/quickstart >/dev/null 2>&1 && break
    kill -0 "$SERVE_PID" 2>/dev/null || { cat "$LOGS/serve.log"; echo "quickstart: serve exited"; exit 1; }
    [ "$i" = 180 ] && { echo "quickstart: lifelong/quickstart was not published within 180 s"; exit 1; }
    sleep 1
done

echo "quickstart: running lifelong/quickstart $* (python -m flows.watch prints its phases as they log)"
# flows.watch instead of `prefect deployment run --watch`, which prints only state changes: it
# follows the run's and its subflows' logs (demos, ingest, epochs, review phases, with counts and
# the elapsed time).  In the background + wait, so that a TERM/INT reaches the trap at once (bash
# runs traps only between foreground commands).
set +e
"$PY" -m flows.watch lifelong/quickstart "$@" &
RUN_PID=$!
wait "$RUN_PID"
STATUS=$?
RUN_PID=""
set -e

echo
if [ "$STATUS" = 0 ]; then
    echo "quickstart: lifelong/quickstart Completed."
else
    echo "quickstart: lifelong/quickstart did not complete (exit $STATUS); see $LOGS/serve.log"
fi
echo "quickstart: results (default parameters) under $ROOT/runs/quickstart/libero_object/er/seed1:"
echo "  base checkpoint  runs/quickstart/libero_object/er/seed1/base.json"
echo "  review report    runs/quickstart/libero_object/er/seed1/report/report.md"
echo "  demos / memory   data/quickstart/demos, data/quickstart/memory"
if [ "$STATUS" = 0 ] && [ -d "$ROOT/data/quickstart/memory" ]; then
    echo "quickstart: the memory (lifelong memory stats --protocol quickstart):"
    "$ROOT/.venv/bin/lifelong" memory stats --protocol quickstart --root "$ROOT" || STATUS=$?
fi
echo "quickstart: the report is the artifact 'review-libero-object-quickstart-seed1-report' in the UI:"
echo "  http://127.0.0.1:$PORT  (Runs -> the lifelong run -> Artifacts); the server stops when this script ends:"
echo "  run with LIFELONG_KEEP_SERVING=1 to keep it up, or later: PREFECT_HOME=$PREFECT_HOME .venv/bin/prefect server start"
if [ "${LIFELONG_KEEP_SERVING:-0}" = 1 ]; then
    echo "quickstart: serving until Ctrl-C (UI http://127.0.0.1:$PORT)"
    wait "$SERVE_PID" || true
fi
exit "$STATUS"
