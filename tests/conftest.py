from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import pytest
import torch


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

