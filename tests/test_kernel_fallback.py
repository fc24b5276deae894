"""The PyTorch fallback when the fused CPU kernels cannot be built (no compiler, a failing one).

These tests need no C++ compiler: a fake compiler (a shell script that fails, or a path that does
not exist) stands in for the machine without one, so they run everywhere, unlike
``test_cpu_kernels.py``, which needs a real compiler. Also the compiler flags chosen per machine
and compiler (a pure function, checked for every platform on any machine).
"""
from __future__ import annotations

import gc
import logging
import os
import stat
import weakref

import pytest
import torch

from _scan_reference import node_names as _node_names  # noqa: E402  (tests/ is on sys.path)
from sureflow_rl.modules.mamba import Mamba
from sureflow_rl.ops import _cpu_build, cpu_kernels_available, selective_scan_fn
from sureflow_rl.ops.causal_conv1d_interface import causal_conv1d_fn
from sureflow_rl.ops.reference import causal_conv1d_ref, selective_scan_ref


def _failing_compiler(tmp_path):
    path = tmp_path / "bad-cxx"
    path.write_text(
        "#!/bin/sh\necho 'fatal: bad-cxx cannot compile (FAKE_ERROR_42)' >&2\nexit 3\n"
    )
    path.chmod(path.stat().st_mode | stat.S_IXUSR)
    return path


def _scan_args(seed=13):
    """(positional, keyword) arguments of a small scan with D, z, delta_bias and softplus."""
    g = torch.Generator().manual_seed(seed)
    b, d, seqlen, n = 2, 20, 6, 5
    r = lambda *s: torch.randn(*s, generator=g).requires_grad_()  # noqa: E731
    A = (-torch.rand(d, n, generator=g) * 2 - 0.05).requires_grad_()
    args = [r(b, d, seqlen), r(b, d, seqlen), A, r(b, n, seqlen), r(b, n, seqlen)]
    kwargs = dict(D=r(d), z=r(b, d, seqlen), delta_bias=r(d), delta_softplus=True)
    return args, kwargs


def _conv_args(seed=0):
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(2, 20, 6, generator=g).requires_grad_()
    return x, torch.randn(20, 4, generator=g), torch.randn(20, generator=g)


def test_build_failure_auto_falls_back(monkeypatch, tmp_path, fresh_ext, caplog):
    monkeypatch.setenv("CXX", str(_failing_compiler(tmp_path)))
    args, kwargs = _scan_args()
    with caplog.at_level(logging.WARNING, logger=_cpu_build.__name__):
        assert not cpu_kernels_available()
        assert not _cpu_build.cpu_kernels_available()  # remembered, warned once
    warnings = [r for r in caplog.records if r.levelno == logging.WARNING]
    assert len(warnings) == 1, [r.getMessage() for r in warnings]
    assert "FAKE_ERROR_42" in warnings[0].getMessage()
    assert "FAKE_ERROR_42" in _cpu_build._ERROR
    # no half-built file left in the cache
    assert not list(fresh_ext.rglob("*.so")), list(fresh_ext.rglob("*"))
    # scan and conv still work, through torch
    out = selective_scan_fn(*args, **kwargs)
    assert "SelectiveScanTorchBackward" in type(out.grad_fn).__name__
    torch.testing.assert_close(out, selective_scan_ref(*args, **kwargs), rtol=1e-5, atol=1e-5)
    x, w, bb = _conv_args()
    y = causal_conv1d_fn(x, w, bb, "silu")
    assert "CausalConv1dFused" not in " ".join(_node_names(y))
    torch.testing.assert_close(y, causal_conv1d_ref(x, w, bb, "silu"))


@pytest.mark.parametrize("cxx", ["failing", "/bin/false", "missing"])
def test_build_failure_fused_raises(monkeypatch, tmp_path, fresh_ext, cxx):
    path = {"failing": lambda: str(_failing_compiler(tmp_path)), "/bin/false": lambda: "/bin/false",
            "missing": lambda: str(tmp_path / "no-such-c++")}[cxx]()
    if cxx == "/bin/false" and not os.path.exists("/bin/false"):
        pytest.skip("no /bin/false")
    monkeypatch.setenv("CXX", path)
    monkeypatch.setenv("SUREFLOW_KERNEL_BACKEND", "fused")
    match = {"failing": r"failed \(exit 3\)[\s\S]*FAKE_ERROR_42",
             "/bin/false": r"failed \(exit 1\)", "missing": "no C\\+\\+ compiler found"}[cxx]
    with pytest.raises(_cpu_build.CPUKernelsUnavailable, match=match):
        cpu_kernels_available()
    args, kwargs = _scan_args()
    with pytest.raises(_cpu_build.CPUKernelsUnavailable, match=match):  # remembered
        selective_scan_fn(*args, **kwargs)
    with pytest.raises(_cpu_build.CPUKernelsUnavailable, match=match):
        selective_scan_fn(*args, **kwargs, backend="fused")
    with pytest.raises(_cpu_build.CPUKernelsUnavailable, match=match):
        causal_conv1d_fn(*_conv_args())
    assert not list(fresh_ext.rglob("*.so"))


@pytest.mark.parametrize("backend", ["auto", "fused"])
def test_remembered_failure_keeps_no_caller_alive(monkeypatch, tmp_path, fresh_ext, backend):
    """Every availability check after a failed build must leave no reference to its callers'
    frames: the caller's input is freed once the caller drops it (no growing traceback)."""
    monkeypatch.setenv("CXX", str(tmp_path / "no-such-c++"))
    monkeypatch.setenv("SUREFLOW_KERNEL_BACKEND", backend)
    mixer = Mamba(16, d_state=4).eval()

    def call(x):
        try:
            with torch.no_grad():
                mixer(x)
        except _cpu_build.CPUKernelsUnavailable:
            assert backend == "fused"

    for _ in range(3):  # the first call fails the build; the later ones hit the remembered error
        x = torch.randn(2, 5, 16)
        alive = weakref.ref(x)
        call(x)
        del x
        assert alive() is None  # freed by reference counting alone, before any gc pass
    gc.collect()
    with pytest.raises(_cpu_build.CPUKernelsUnavailable):
        _cpu_build.load_cpu_kernels()
    # each raise is a fresh exception: its traceback holds only this raise's frames
    try:
        _cpu_build.load_cpu_kernels()
    except _cpu_build.CPUKernelsUnavailable as err:
        depth, tb = 0, err.__traceback__
        while tb is not None:
            depth, tb = depth + 1, tb.tb_next
        assert depth <= 2, depth


def test_build_failure_message_names_compiler_flags_and_error(monkeypatch, tmp_path, fresh_ext):
    """The remembered reason of a failed build: the compiler, the full flags, the first error."""
    cxx = _failing_compiler(tmp_path)
    monkeypatch.setenv("CXX", str(cxx))
    monkeypatch.setenv("SUREFLOW_CXXFLAGS", "-DEXTRA_FLAG_7")
    with pytest.raises(_cpu_build.CPUKernelsUnavailable) as info:
        _cpu_build.load_cpu_kernels()
    message = str(info.value)
    assert f"compiler: {cxx}" in message
    flags_line = next(line for line in message.splitlines() if line.startswith("flags: "))
    assert flags_line.split()[1:] == _cpu_build._flags("")
    assert "-DEXTRA_FLAG_7" in flags_line
    assert message.endswith("first error lines:\nfatal: bad-cxx cannot compile (FAKE_ERROR_42)")


# --- compiler flags per machine and compiler ----------------------------------------------------

_X86 = ["-O3", "-march=native", "-mprefer-vector-width=512", "-funroll-loops", "-std=c++17",
        "-shared", "-fPIC", "-fopenmp", "-fno-math-errno"]
_ARM = ["-O3", "-mcpu=native", "-funroll-loops", "-std=c++17", "-shared", "-fPIC", "-fopenmp",
        "-fno-math-errno"]
_BASE = ["-O3", "-funroll-loops", "-std=c++17", "-shared", "-fPIC"]


@pytest.mark.parametrize("machine,compiler,libomp,want", [
    ("x86_64", "gcc", None, _X86),
    ("x86_64", "clang", None, _X86),
    ("AMD64", "unknown", None, _X86),
    ("aarch64", "gcc", None, _ARM),
    ("aarch64", "clang", None, _ARM),
    ("arm64", "apple-clang", None, [*_BASE, "-fno-math-errno"]),
    ("arm64", "apple-clang", "/opt/homebrew/opt/libomp",
     [*_BASE, "-Xpreprocessor", "-fopenmp", "-I/opt/homebrew/opt/libomp/include",
      "-fno-math-errno", "-L/opt/homebrew/opt/libomp/lib", "-lomp"]),
    ("x86_64", "apple-clang", None,
     ["-O3", "-march=native", "-mprefer-vector-width=512", *_BASE[1:], "-fno-math-errno"]),
    ("ppc64le", "gcc", None, [*_BASE, "-fopenmp", "-fno-math-errno"]),
])
def test_compile_flags(machine, compiler, libomp, want):
    assert _cpu_build.compile_flags(machine, compiler, libomp) == want


@pytest.mark.parametrize("version,want", [
    ("g++ (Debian 12.2.0-14+deb12u1) 12.2.0\nCopyright (C) 2022 Free Software Foundation", "gcc"),
    ("c++ (GCC) 13.2.1 20231011 (Red Hat 13.2.1-4)", "gcc"),
    ("Debian clang version 14.0.6\nTarget: aarch64-unknown-linux-gnu", "clang"),
    ("Apple clang version 15.0.0 (clang-1500.3.9.4)\nTarget: arm64-apple-darwin23.4.0",
     "apple-clang"),
    ("", "unknown"),
])
def test_compiler_id(version, want):
    assert _cpu_build.compiler_id(version) == want
