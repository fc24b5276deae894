#!/usr/bin/env bash
# Creates .venv in the checkout (if missing) and installs sureflow_rl with the tested pins
# (constraints.txt). Re-running is cheap: the install is skipped while pyproject.toml and
# constraints.txt are unchanged.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3.11}
command -v "$PY" >/dev/null 2>&1 || PY=python3
if [ ! -x .venv/bin/python ]; then
  "$PY" -m venv .venv
fi
stamp=.venv/.sureflow_install_stamp
want=$(cat pyproject.toml constraints.txt | sha256sum | cut -d' ' -f1)
if [ "$(cat "$stamp" 2>/dev/null)" != "$want" ]; then
  .venv/bin/python -m pip install -q --upgrade pip
  # torch first, pinned: a CPU wheel of 2.13.0 is on local disk; an unpinned torch would pull a
  # multi-GB CUDA build.
  .venv/bin/python -m pip install -q -c constraints.txt torch==2.13.0
  .venv/bin/python -m pip install -q -c constraints.txt -e ".[sim,language,bench,ray,serve,lerobot,test]"
  echo "$want" > "$stamp"
fi
# Build the fused CPU kernels now (about 3 s, cached per machine under ~/.cache/sureflow_rl) so
# the first training step does not; a failure here is reported but not fatal (the PyTorch
# implementations are used then, see sureflow_rl/ops/_cpu_build.py).
.venv/bin/python -c "import torch; from sureflow_rl.ops import load_cpu_kernels; load_cpu_kernels()" \
  || echo "warning: building the fused CPU kernels failed; falling back to the PyTorch scan" >&2
