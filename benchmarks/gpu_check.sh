#!/usr/bin/env bash
# The checks that need a GPU, as one script for a machine with CUDA and no network (PyTorch
# preinstalled there, possibly another version than constraints.txt; the rest carried as wheels).
# Within 8 minutes:
#   1. the GPU tests (pytest -m gpu),
#   2. benchmarks/bench_gpu.py: our PyTorch scan on CUDA against the CPU reference (and
#      mamba_ssm's kernel where it imports), bf16 training steps, the compiled update against
#      eager, the captured (CUDA-graph) flow loop against eager at batch 1,
#   3. benchmarks/run.py --quick.
# Figures go to $OUT (or benchmarks/results/gpu/), with the GPU's name in every JSON.
#
#   SUREFLOW_WHEELS=DIR   install the dependencies from the wheels in DIR first (--no-index;
#                         benchmarks/gpu_wheelhouse.sh fills such a directory on a networked box)
#   SUREFLOW_BUILD_MAMBA=1  also build mamba_ssm from the sdist/wheel in SUREFLOW_WHEELS (a
#                         separate, timed step; the scan comparison uses it when it imports)
#   GPU_CHECK_DEVICE=cpu  run the same steps on the CPU (checks this script where no GPU is lent;
#                         compiling on 2 cores takes ~6 min: GPU_CHECK_BENCH_TIMEOUT=900)
set -euo pipefail
cd "$(dirname "$0")/.."
out=${OUT:-benchmarks/results/gpu}
mkdir -p "$out"
PY=${PYTHON:-python3}
[ -x .venv/bin/python ] && [ -z "${PYTHON:-}" ] && PY=.venv/bin/python
device=${GPU_CHECK_DEVICE:-cuda}
export PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}" MUJOCO_GL=${MUJOCO_GL:-egl}
log() { echo "[gpu_check $(date +%T)] $*" | tee -a "$out/gpu_check.log"; }

if [ -n "${SUREFLOW_WHEELS:-}" ]; then
  log "installing dependencies from $SUREFLOW_WHEELS"
  "$PY" -m pip install -q --no-index --find-links "$SUREFLOW_WHEELS" \
    tensordict torchrl safetensors hydra-core omegaconf tqdm pytest pytest-timeout matplotlib
fi
if [ "${SUREFLOW_BUILD_MAMBA:-0}" = "1" ]; then
  t0=$(date +%s)
  log "building mamba_ssm (timed, separate step)"
  MAMBA_FORCE_BUILD=TRUE "$PY" -m pip install -q --no-index --no-build-isolation \
    --find-links "$SUREFLOW_WHEELS" mamba_ssm causal_conv1d || log "mamba_ssm build FAILED"
  log "mamba_ssm build took $(( $(date +%s) - t0 )) s"
fi
"$PY" - <<EOF | tee -a "$out/gpu_check.log"
import torch
dev = "$device"
if dev == "cuda" and not torch.cuda.is_available():
    raise SystemExit("gpu_check: CUDA is not available on this machine")
name = torch.cuda.get_device_name(0) if dev == "cuda" else "cpu"
print(f"device: {name}; torch {torch.__version__}; CUDA {torch.version.cuda}")
EOF

status=0
if [ "$device" = "cuda" ]; then
  log "1/3 GPU tests"
  timeout 150 "$PY" -m pytest -q -m gpu tests -p no:cacheprovider \
    --junitxml="$out/gpu_tests.xml" 2>&1 | tail -15 | tee -a "$out/gpu_check.log" || status=1
fi
log "2/3 bench_gpu.py"
timeout "${GPU_CHECK_BENCH_TIMEOUT:-240}" "$PY" benchmarks/bench_gpu.py --device "$device" --json "$out/bench_gpu.json" \
  ${GPU_CHECK_QUICK:+--quick} > "$out/bench_gpu.txt" 2>&1 || { status=1; tail -20 "$out/bench_gpu.txt"; }
log "3/3 benchmarks/run.py --quick"
if [ "$device" = "cuda" ]; then
  timeout 180 "$PY" benchmarks/run.py --quick --json "$out/run_quick.json" \
    --sections scan inference train > "$out/run_quick.txt" 2>&1 || { status=1; tail -20 "$out/run_quick.txt"; }
fi
log "done (status $status); figures in $out"
exit $status
