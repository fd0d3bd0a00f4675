#!/usr/bin/env bash
# Set up this project on a fresh Debian machine: offscreen GL (Mesa EGL + OSMesa) and a venv in .venv.
# Idempotent: re-running only installs what is missing.
set -euo pipefail
cd "$(dirname "$0")/.."

if ! ldconfig -p | grep -q libEGL_mesa; then
    SUDO=""; [ "$(id -u)" = 0 ] || SUDO="sudo"
    $SUDO apt-get update -qq
    DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq \
        libegl-mesa0 libegl1 libgl1-mesa-dri libgbm1 libosmesa6 libglu1-mesa >/dev/null
fi

PY=${PYTHON:-python3.11}
command -v "$PY" >/dev/null || PY=python3
[ -x .venv/bin/python ] || "$PY" -m venv .venv
.venv/bin/python -m pip install -q --upgrade pip
# One cv2 only: the stand-in satisfies libero's `opencv-python` requirement with the headless build.
.venv/bin/python -m pip install -q -c constraints.txt ./shims/opencv-python
.venv/bin/python -m pip install -q -c constraints.txt -e ".[test]"
.venv/bin/python -m pip check
.venv/bin/python - <<'PY'
import cv2, torch
assert torch.__version__.startswith("2.13.0"), torch.__version__
print(f"setup ok: torch {torch.__version__}, cv2 {cv2.__version__}")
PY
