#!/usr/bin/env bash
# Set up (idempotent) and run the test suite.  Extra arguments go to pytest.
#   bash scripts/test.sh            # the default suite: fast tests + real-sim smoke tests
#   bash scripts/test.sh -m slow    # the long real-simulation and end-to-end tests
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
export MUJOCO_GL=${MUJOCO_GL:-egl}
export PYOPENGL_PLATFORM=${PYOPENGL_PLATFORM:-$MUJOCO_GL}
if [ "$#" -eq 0 ]; then set -- -m "not slow"; fi
exec .venv/bin/python -m pytest -q "$@"
