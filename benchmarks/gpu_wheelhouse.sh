#!/usr/bin/env bash
# Fills a directory with the wheels benchmarks/gpu_check.sh installs on a GPU machine without
# network (SUREFLOW_WHEELS=DIR). Run it where a package index is reachable. torch is left out:
# the GPU machine has its own CUDA build preinstalled.
#   bash benchmarks/gpu_wheelhouse.sh [DIR]   (default shared/wheels)
set -euo pipefail
cd "$(dirname "$0")/.."
dir=${1:-shared/wheels}
mkdir -p "$dir"
# --no-deps with the dependency closure written out: resolving torchrl's dependencies would
# download a torch wheel of several hundred MB that the GPU machine does not use.
.venv/bin/python -m pip download -q --no-deps -c constraints.txt -d "$dir" \
  tensordict torchrl safetensors hydra-core omegaconf antlr4-python3-runtime PyYAML tqdm \
  cloudpickle orjson packaging pyvers importlib_metadata zipp \
  pytest pytest-timeout iniconfig pluggy \
  matplotlib contourpy cycler fonttools kiwisolver pillow pyparsing python-dateutil six
du -sh "$dir"
