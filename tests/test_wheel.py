"""The built wheel ships the kernel sources, and an installed copy builds its kernels from them.

Builds a wheel of the project (``pip wheel --no-build-isolation``, no index), installs it into a
fresh virtual environment (``venv --without-pip``; the running interpreter's site-packages are
reached through a ``.pth`` file, so torch is not reinstalled) and, from a directory outside the
checkout, imports :mod:`sureflow_rl.ops`, builds the fused CPU kernels from the installed
package's ``csrc/`` into an empty cache and compares one scan with the reference.
"""
from __future__ import annotations

import json
import os
import shutil
import site
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

pytestmark = pytest.mark.slow  # builds a wheel and a venv, and the kernels afresh

_ROOT = Path(__file__).resolve().parents[1]
_KERNEL_FILES = ("selective_scan_cpu.cpp", "causal_conv1d_cpu.cpp", "cpu_simd.h")

# run by the installed interpreter: where the package and the kernel sources came from, and
# whether the fused scan (built now, from those sources) matches the reference
_CHECK = r"""
import json, sys, torch
import sureflow_rl.ops as ops
from sureflow_rl.ops import _cpu_build
lib = ops.load_cpu_kernels()
g = torch.Generator().manual_seed(0)
u, delta = torch.randn(2, 24, 9, generator=g), torch.randn(2, 24, 9, generator=g)
A = -torch.rand(24, 4, generator=g) - 0.1
B, C = torch.randn(2, 4, 9, generator=g), torch.randn(2, 4, 9, generator=g)
out = ops.selective_scan_fn(u, delta, A, B, C, delta_softplus=True, backend="fused")
ref = ops.selective_scan_ref(u, delta, A, B, C, delta_softplus=True)
print(json.dumps({
    "ops": ops.__file__, "csrc": str(_cpu_build.CSRC), "lib": lib._name,
    "max_err": (out - ref).abs().max().item(),
}))
"""


def _have_compiler() -> bool:
    cands = [os.environ["CXX"]] if os.environ.get("CXX") else ["c++", "g++", "clang++"]
    return any(shutil.which(c) for c in cands)


def _run(cmd, **kwargs) -> subprocess.CompletedProcess:
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300, **kwargs)
    assert proc.returncode == 0, f"{cmd} failed:\n{proc.stdout[-2000:]}\n{proc.stderr[-4000:]}"
    return proc


@pytest.mark.skipif(not _have_compiler(), reason="needs a C++ compiler")
def test_installed_wheel_builds_kernels_from_its_own_sources(tmp_path):
    # build from a copy: setuptools writes build/ and *.egg-info next to the sources
    src = tmp_path / "src"
    shutil.copytree(_ROOT / "sureflow_rl", src / "sureflow_rl",
                    ignore=shutil.ignore_patterns("__pycache__", "*.pyc", "*.so"))
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(_ROOT / name, src / name)
    wheels = tmp_path / "wheels"
    _run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation",
          "--no-index", "-q", "-w", str(wheels), str(src)])
    (wheel,) = wheels.glob("sureflow_rl-*.whl")
    with zipfile.ZipFile(wheel) as zf:
        names = set(zf.namelist())
    assert {f"sureflow_rl/ops/csrc/{f}" for f in _KERNEL_FILES} <= names

    venv = tmp_path / "venv"
    _run([sys.executable, "-m", "venv", "--without-pip", str(venv)])
    python = venv / "bin" / "python"
    venv_site = Path(_run([str(python), "-c", "import sysconfig; print(sysconfig.get_path("
                           "'purelib'))"]).stdout.strip())
    # torch and the other dependencies from the running environment, after the venv's own
    (venv_site / "_outer_site.pth").write_text("\n".join(site.getsitepackages()) + "\n")
    _run([sys.executable, "-m", "pip", "install", "--no-deps", "--no-index", "-q",
          "--target", str(venv_site), str(wheel)])

    workdir = tmp_path / "elsewhere"
    workdir.mkdir()
    cache = tmp_path / "cache"
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "SUREFLOW_CXXFLAGS")}
    env.update(SUREFLOW_CACHE_DIR=str(cache), SUREFLOW_KERNEL_BACKEND="fused")
    res = json.loads(_run([str(python), "-c", _CHECK], cwd=workdir, env=env).stdout)

    installed = venv_site / "sureflow_rl"
    assert Path(res["ops"]).is_relative_to(installed), res
    assert Path(res["csrc"]) == installed / "ops" / "csrc", res
    assert Path(res["lib"]).parent == cache / "cpu_kernels", res
    assert res["max_err"] < 1e-4, res
