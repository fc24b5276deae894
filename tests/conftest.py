from __future__ import annotations

import importlib
import os
import sys
from pathlib import Path
from types import ModuleType

os.environ.setdefault("MUJOCO_GL", "egl")
# numpy's OpenBLAS threads, in these processes and the recipe / benchmark processes the tests start
# (they inherit the variable): beside the other pytest worker and a benchmark's busy process on
# 2 cores, their spin-waiting made each small BLAS call take a scheduler slice, and one
# matplotlib tight_layout of a 3-step run took 14 minutes. Torch's threads are set per test.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import pytest
import torch

RECIPES = Path(__file__).resolve().parents[1] / "recipes"


def pytest_collection_modifyitems(config, items):
    if torch.cuda.is_available():
        return
    skip_gpu = pytest.mark.skip(reason="needs CUDA")
    for item in items:
        if "gpu" in item.keywords:
            item.add_marker(skip_gpu)


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(0)
    yield


@pytest.fixture
def fresh_ext(monkeypatch, tmp_path):
    """``sureflow_rl.ops._cpu_build`` with no loaded library, no remembered build failure, the
    default backend and an empty kernel cache (all restored after the test); returns the cache."""
    from sureflow_rl.ops import _cpu_build

    monkeypatch.delenv("SUREFLOW_KERNEL_BACKEND", raising=False)
    monkeypatch.setattr(_cpu_build, "_LIB", None)
    monkeypatch.setattr(_cpu_build, "_ERROR", None)
    monkeypatch.setattr(_cpu_build, "_WARNED_FALLBACK", False)
    cache = tmp_path / "cache"
    monkeypatch.setenv("SUREFLOW_CACHE_DIR", str(cache))
    return cache


# ------------------------------------------------------------------ recipes, in-process
# Config and argument errors of the recipes are checked in this process: a subprocess per check
# would import torch, torchrl and hydra again (seconds each). Whole recipe runs stay subprocesses
# (the `slow` tier), as a user runs them.


def import_recipe(name: str) -> ModuleType:
    """``recipes/<name>.py`` as a module, with ``recipes/`` on ``sys.path`` as for a script (the
    recipes import ``utils`` and each other's helpers by file name); imported once per session."""
    if str(RECIPES) not in sys.path:
        sys.path.insert(0, str(RECIPES))
    return importlib.import_module(name)


def compose_recipe(name: str, overrides=()):
    """The hydra config ``recipes/<name>.yaml`` with ``overrides``, as ``python
    recipes/<name>.py <overrides>`` composes it."""
    from hydra import compose, initialize_config_dir

    with initialize_config_dir(config_dir=str(RECIPES), version_base="1.3"):
        return compose(name, overrides=list(overrides))


# the config a recipe's hydra.main names, where it is not the recipe's own name
_RECIPE_CONFIG = {"train": "config"}


def run_recipe(name: str, overrides=()):
    """Calls the undecorated ``main`` of ``recipes/<name>.py`` with its config composed with
    ``overrides``; torch's thread count, which a recipe sets, is restored afterwards."""
    main = import_recipe(name).main
    cfg = compose_recipe(_RECIPE_CONFIG.get(name, name), overrides)
    threads = torch.get_num_threads()
    try:
        return getattr(main, "__wrapped__", main)(cfg)
    finally:
        torch.set_num_threads(threads)
