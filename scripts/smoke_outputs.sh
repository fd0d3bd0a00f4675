#!/usr/bin/env bash
# Run the smoke protocol end to end through the CLI into ROOT: demos, ingest, ER training, a review
# with the powered sweep (every review arm), the report.  Used to show a refactor leaves every output unchanged
# (compare two roots with scripts/compare_outputs.py).  Two smoke tasks, so ER replays a stage.
#   bash scripts/smoke_outputs.sh ROOT [SUITE]
set -euo pipefail
ROOT=${1:?usage: smoke_outputs.sh ROOT [SUITE]}
SUITE=${2:-libero_object}
cd "$(dirname "$0")/.."
export MUJOCO_GL=${MUJOCO_GL:-egl} PYOPENGL_PLATFORM=${PYOPENGL_PLATFORM:-${MUJOCO_GL:-egl}}
export HF_HUB_OFFLINE=1 TRANSFORMERS_OFFLINE=1 TOKENIZERS_PARALLELISM=false
LL=(.venv/bin/python -m pipeline.cli)
P=(--protocol smoke --suite "$SUITE" --root "$ROOT" --set "tasks=[0,1]")
mkdir -p "$ROOT"
"${LL[@]}" generate "${P[@]}" --workers 1 --no-progress
mapfile -t files < <(find "$ROOT/data" -name '*_demo.hdf5' | sort)
"${LL[@]}" ingest "${P[@]}" "${files[@]}"
"${LL[@]}" train "${P[@]}" --algorithm er --seed 1 --no-progress
ckpt=$(find "$ROOT/runs" -name 'stage_*.pt' | sort | tail -1)
"${LL[@]}" review "${P[@]}" --checkpoint "$ckpt" --sweep powered --no-progress --set review.n_workers=1
"${LL[@]}" report "${P[@]}"
echo "smoke outputs in $ROOT"
