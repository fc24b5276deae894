#!/usr/bin/env bash
# README command 1: set up (if needed) and run the main job (recipes/train.py on its defaults).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/bootstrap.sh
export MUJOCO_GL=${MUJOCO_GL:-egl}
# numpy's OpenBLAS threads spin-wait on a loaded machine (docs/measurements.md); one is enough here
export OPENBLAS_NUM_THREADS=${OPENBLAS_NUM_THREADS:-1}
exec .venv/bin/python recipes/train.py "$@"
