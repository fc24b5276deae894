#!/usr/bin/env bash
# Build the lerobot virtual environment (.venv-lerobot) and run the test of our LeRobot export
# against the real package (tests/test_lerobot_package.py: LeRobotDataset opens the export).
#
# lerobot 0.4.4 pins torch < 2.11 and torchvision < 0.26, which conflict with the main venv's
# torch 2.13, so it lives in its own venv. PyPI's torch 2.10 wheel brings its CUDA libraries
# (about 3.5 GB to download, 8.5 GB once installed, a few minutes); only the CPU is used. The
# build stops before it starts when the disk has less than LEROBOT_MIN_FREE_GB (12) free, rather
# than half-way through pip with "No space left on device"; the downloads are not cached.
# TorchRL stays at 0.14.1 here (0.15 needs torch >= 2.11). Frames are decoded through lerobot's
# `pyav` backend: its default, torchcodec, needs system FFmpeg libraries.
#
# Usage:   bash scripts/lerobot_env.sh              # build (if missing) + run the tests
#          LEROBOT_SKIP_TESTS=1 bash scripts/lerobot_env.sh
#          LEROBOT_VENV=/path/to/venv bash scripts/lerobot_env.sh
set -euo pipefail

ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
VENV="${LEROBOT_VENV:-$ROOT/.venv-lerobot}"
PYTHON="${LEROBOT_PYTHON:-python3.11}"
cd "$ROOT"
t0=$(date +%s)
CHECK="import lerobot.datasets.lerobot_dataset, sureflow_rl.data.lerobot, pyarrow, av, pytest"
if [[ ! -x "$VENV/bin/python" ]] || ! "$VENV/bin/python" -c "$CHECK" 2>/dev/null; then
    need_gb="${LEROBOT_MIN_FREE_GB:-12}"
    parent="$(dirname "$VENV")"
    mkdir -p "$parent"
    free_gb=$(( $(df --output=avail -k "$parent" | tail -1) / 1048576 ))
    if (( free_gb < need_gb )); then
        echo "[lerobot_env] $parent has ${free_gb} GB free; building $VENV needs about" \
             "${need_gb} GB (lerobot's torch 2.10 is PyPI's CUDA build)" >&2
        exit 1
    fi
    echo "[lerobot_env] building $VENV with $PYTHON (${free_gb} GB free)"
    "$PYTHON" -m venv "$VENV"
    # One resolve: lerobot with its own pins (torch 2.10, torchvision, av 15, datasets 4), the
    # format libraries at the main venv's versions (constraints.txt) and TorchRL 0.14.1: the
    # main venv's torchrl 0.15 needs torch >= 2.11, and what these tests import of this repo
    # (sureflow_rl.data.lerobot) runs on both. So this repo goes in without its dependencies,
    # which are listed here instead.
    pins=$(grep -E '^(pyarrow|av)==' constraints.txt | tr '\n' ' ')
    "$VENV/bin/python" -m pip install -q --progress-bar off --no-cache-dir "lerobot==0.4.4" $pins \
        "torchrl==0.14.1" "tensordict==0.14.3" "hydra-core>=1.3" "omegaconf>=2.3" "tqdm>=4.60" \
        "matplotlib>=3.7" "safetensors>=0.4" "pytest>=7" "pytest-timeout>=2"
    "$VENV/bin/python" -m pip install -q --progress-bar off --no-deps -e .
    "$VENV/bin/python" -c "$CHECK"
    echo "[lerobot_env] install took $(( $(date +%s) - t0 )) s"
else
    echo "[lerobot_env] $VENV already built"
fi

if [[ -z "${LEROBOT_SKIP_TESTS:-}" ]]; then
    t1=$(date +%s)
    "$VENV/bin/python" -m pytest tests/test_lerobot_package.py -m lerobot -q "$@"
    echo "[lerobot_env] tests took $(( $(date +%s) - t1 )) s"
fi
