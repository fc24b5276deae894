#!/usr/bin/env bash
# README command 2: set up (if needed), lint, and run the docstring examples and the fast tier of
# the test suite (-m "not slow"); `--full` runs the slow tier too (the tiers: the pytest section of
# pyproject.toml). The other arguments go to pytest (`bash scripts/test.sh tests/test_modules.py
# -x` runs the fast tests of that file; `bash scripts/test.sh --full tests/test_ddp.py` all of it).
set -euo pipefail
cd "$(dirname "$0")/.."
full=0
args=()
for arg in "$@"; do
  if [[ "$arg" == "--full" ]]; then
    full=1
  else
    args+=("$arg")
  fi
done
bash scripts/bootstrap.sh
export MUJOCO_GL=${MUJOCO_GL:-egl}
# Rules and line length: [tool.ruff] in pyproject.toml. A finding fails the run.
.venv/bin/ruff check sureflow_rl recipes benchmarks tests
# Without path arguments pytest collects testpaths (pyproject.toml): the examples in the
# docstrings of sureflow_rl (--doctest-modules; set-up in sureflow_rl/conftest.py) and tests/.
tier=(-m "not slow")
if [[ $full == 1 ]]; then
  # the slow tier is mostly single-threaded waiting (compilers, subprocess start-up, inductor):
  # one pytest worker per core, each test file on one worker (pytest-xdist), so that a file's
  # module-scoped fixtures (a shared recipe run) are built once
  tier=(-n auto --dist loadfile)
fi
# numpy's OpenBLAS single-threaded (tests/conftest.py says why), set before numpy loads
export OPENBLAS_NUM_THREADS="${OPENBLAS_NUM_THREADS:-1}"
# ${a[@]+"${a[@]}"}: an empty array expands to nothing under `set -u` (bash < 4.4 too)
exec .venv/bin/python -m pytest -q --doctest-modules ${tier[@]+"${tier[@]}"} ${args[@]+"${args[@]}"}
