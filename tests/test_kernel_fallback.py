"""The PyTorch fallback when the fused CPU kernels cannot be built (no compiler, a failing one).

These tests need no C++ compiler: a fake compiler (a shell script that fails, or a path that does
not exist) stands in for the machine without one, so they run everywhere, unlike
``test_cpu_kernels.py``, which needs a real compiler.
"""
from __future__ import annotations

import gc
import logging
import os
import stat
import weakref

import pytest
import torch

from _scan_reference import node_names as _node_names  # noqa: E402
from _scan_reference import ref_scan  # noqa: E402  (tests/ is on sys.path)
from sureflow_rl.modules import _cpu_ext
from sureflow_rl.modules.causal_conv1d import causal_conv1d_fn, causal_conv1d_ref
from sureflow_rl.modules.mamba import Mamba
from sureflow_rl.modules.selective_scan import (
    fused_scan_available,
    selective_scan_fn,
    selective_scan_fused,
)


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
    with caplog.at_level(logging.WARNING, logger=_cpu_ext.__name__):
        assert not fused_scan_available()
        assert not _cpu_ext.fused_kernels_available()  # remembered, warned once
    warnings = [r for r in caplog.records if r.levelno == logging.WARNING]
    assert len(warnings) == 1, [r.getMessage() for r in warnings]
    assert "FAKE_ERROR_42" in warnings[0].getMessage()
    assert "FAKE_ERROR_42" in _cpu_ext._ERROR
    # no half-built file left in the cache
    assert not list(fresh_ext.rglob("*.so")), list(fresh_ext.rglob("*"))
    # scan and conv still work, through torch
    out = selective_scan_fn(*args, **kwargs)
    assert "SelectiveScanCPUBackward" in type(out.grad_fn).__name__
    torch.testing.assert_close(out, ref_scan(*args, **kwargs), rtol=1e-5, atol=1e-5)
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
    monkeypatch.setenv("SUREFLOW_SCAN_BACKEND", "fused")
    match = {"failing": r"failed \(exit 3\)[\s\S]*FAKE_ERROR_42",
             "/bin/false": r"failed \(exit 1\)", "missing": "no C\\+\\+ compiler found"}[cxx]
    with pytest.raises(_cpu_ext.FusedScanUnavailable, match=match):
        fused_scan_available()
    args, kwargs = _scan_args()
    with pytest.raises(_cpu_ext.FusedScanUnavailable, match=match):  # remembered
        selective_scan_fn(*args, **kwargs)
    with pytest.raises(_cpu_ext.FusedScanUnavailable, match=match):
        selective_scan_fused(*args, **kwargs)
    with pytest.raises(_cpu_ext.FusedScanUnavailable, match=match):
        causal_conv1d_fn(*_conv_args())
    assert not list(fresh_ext.rglob("*.so"))


@pytest.mark.parametrize("backend", ["auto", "fused"])
def test_remembered_failure_keeps_no_caller_alive(monkeypatch, tmp_path, fresh_ext, backend):
    """Every availability check after a failed build must leave no reference to its callers'
    frames: the caller's input is freed once the caller drops it (no growing traceback)."""
    monkeypatch.setenv("CXX", str(tmp_path / "no-such-c++"))
    monkeypatch.setenv("SUREFLOW_SCAN_BACKEND", backend)
    mixer = Mamba(16, d_state=4).eval()

    def call(x):
        try:
            with torch.no_grad():
                mixer(x)
        except _cpu_ext.FusedScanUnavailable:
            assert backend == "fused"

    for _ in range(3):  # the first call fails the build; the later ones hit the remembered error
        x = torch.randn(2, 5, 16)
        alive = weakref.ref(x)
        call(x)
        del x
        assert alive() is None  # freed by reference counting alone, before any gc pass
    gc.collect()
    with pytest.raises(_cpu_ext.FusedScanUnavailable):
        _cpu_ext.load_fused_scan()
    # each raise is a fresh exception: its traceback holds only this raise's frames
    try:
        _cpu_ext.load_fused_scan()
    except _cpu_ext.FusedScanUnavailable as err:
        depth, tb = 0, err.__traceback__
        while tb is not None:
            depth, tb = depth + 1, tb.tb_next
        assert depth <= 2, depth
