#!/usr/bin/env bash
# README command 2: set up (if needed), lint, and run the docstring examples and the test suite.
# Arguments go to pytest (`bash scripts/test.sh tests/test_modules.py -x` runs just that file).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/bootstrap.sh
export MUJOCO_GL=${MUJOCO_GL:-egl}
# Rules and line length: [tool.ruff] in pyproject.toml. A finding fails the run.
.venv/bin/ruff check sureflow_rl recipes benchmarks tests
# Without path arguments pytest collects testpaths (pyproject.toml): the examples in the
# docstrings of sureflow_rl (--doctest-modules; set-up in sureflow_rl/conftest.py) and tests/.
exec .venv/bin/python -m pytest -q --doctest-modules "$@"
