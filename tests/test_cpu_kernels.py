"""Tests of the fused C++ CPU kernels (sureflow_rl/ops/csrc) and their Python wrappers.

The fused selective scan (``backend="fused"``) is checked against the pure-PyTorch scan
(``backend="torch"``) and a plain sequential reference, across the kernel's code paths:
full 16-lane (float32) / 8-lane (float64) channel blocks and the scalar tail, state groups of 4
and the N % 4 tail, B/C groups, arbitrary input strides, the OpenMP multi-thread path and its
per-thread accumulators. Also: the causal conv1d kernel, backend selection
(``SUREFLOW_KERNEL_BACKEND``), the build cache and the portable build. Build failures, the
PyTorch fallback and the compiler flags: ``test_kernel_fallback.py`` (runs without a compiler).
"""
from __future__ import annotations

import os
import shutil
from functools import partial

import pytest
import torch
import torch.nn.functional as F

from _scan_reference import node_names as _node_names  # noqa: E402  (tests/ is on sys.path)
from sureflow_rl.modules.mamba import Mamba, MambaBackbone
from sureflow_rl.ops import _cpu_build, cpu_kernels_available, selective_scan_fn
from sureflow_rl.ops import selective_scan_interface as ss
from sureflow_rl.ops.causal_conv1d_interface import (
    CausalConv1dFused,
    causal_conv1d_fn,
    causal_conv1d_fn_pair,
)
from sureflow_rl.ops.reference import causal_conv1d_ref, selective_scan_ref

# the two CPU implementations, whatever SUREFLOW_KERNEL_BACKEND says
scan_fused = partial(selective_scan_fn, backend="fused")
scan_torch = partial(selective_scan_fn, backend="torch")


def _have_compiler() -> bool:
    cands = [os.environ["CXX"]] if os.environ.get("CXX") else ["c++", "g++", "clang++"]
    return any(shutil.which(c) for c in cands)


# With a C++ compiler present the kernels must build (a broken build fails these tests instead
# of silently falling back); without one they are skipped.
pytestmark = pytest.mark.skipif(not _have_compiler(), reason="needs a C++ compiler")


@pytest.fixture(autouse=True)
def _default_backend(monkeypatch):
    monkeypatch.delenv("SUREFLOW_KERNEL_BACKEND", raising=False)
    yield


@pytest.fixture
def threads():
    """Restores torch's thread count after the test."""
    n = torch.get_num_threads()
    yield
    torch.set_num_threads(n)


# --- helpers -----------------------------------------------------------------------------------

def _inputs(b=2, d=16, seqlen=9, n=4, groups=None, dtype=torch.float32, seed=0,
            b_groups="same"):
    """Random scan inputs (leaf tensors requiring grad). ``b_groups="3d"`` gives B as [B, N, L]
    while C has ``groups`` groups."""
    g = torch.Generator().manual_seed(seed)

    def r(*s, scale=1.0):
        return (torch.randn(*s, generator=g, dtype=dtype) * scale).requires_grad_()

    bc_shape = (b, n, seqlen) if groups is None else (b, groups, n, seqlen)
    b_shape = (b, n, seqlen) if b_groups == "3d" else bc_shape
    A = (-torch.rand(d, n, generator=g, dtype=dtype) * 2 - 0.05).requires_grad_()
    return dict(
        u=r(b, d, seqlen), delta=r(b, d, seqlen, scale=0.5), A=A, B=r(*b_shape),
        C=r(*bc_shape), D=r(d), z=r(b, d, seqlen), delta_bias=r(d, scale=0.3),
    )


def _close(a, b, tol=1e-5):
    """|a - b| <= tol * max(1, max|b|) elementwise."""
    assert a.shape == b.shape, (a.shape, b.shape)
    assert a.dtype == b.dtype, (a.dtype, b.dtype)
    scale = max(1.0, b.abs().max().item())
    torch.testing.assert_close(a, b, rtol=tol, atol=tol * scale)


VARIANTS = {
    "plain": dict(),
    "D_z": dict(D=True, z=True),
    "bias_softplus": dict(delta_bias=True, delta_softplus=True),
    "all": dict(D=True, z=True, delta_bias=True, delta_softplus=True),
}
SCAN_KEYS = ("u", "delta", "A", "B", "C", "D", "z", "delta_bias")


def _split(ins, variant):
    """(positional tensors, kwargs, names of the tensors used) for one variant."""
    v = VARIANTS[variant]
    args = [ins[k] for k in ("u", "delta", "A", "B", "C")]
    kwargs = {k: ins[k] for k in ("D", "z", "delta_bias") if v.get(k)}
    kwargs["delta_softplus"] = v.get("delta_softplus", False)
    names = ["u", "delta", "A", "B", "C"] + [k for k in ("D", "z", "delta_bias") if v.get(k)]
    return args, kwargs, names


def _run(fn, ins, variant, last_state, seed=123):
    """Output(s) and gradients of a random linear loss, through ``fn``."""
    args, kwargs, names = _split(ins, variant)
    res = fn(*args, **kwargs, return_last_state=last_state)
    g = torch.Generator().manual_seed(seed)
    out = res[0] if last_state else res
    loss = (out * torch.randn(out.shape, generator=g, dtype=out.dtype)).sum()
    if last_state:
        last = res[1]
        loss = loss + (last * torch.randn(last.shape, generator=g, dtype=last.dtype)).sum()
    grads = torch.autograd.grad(loss, [ins[k] for k in names])
    outs = (res[0].detach(), res[1].detach()) if last_state else (res.detach(),)
    return outs, dict(zip(names, grads))


def _compare(got, want, tol):
    (o1, g1), (o2, g2) = got, want
    for a, b in zip(o1, o2):
        _close(a, b, tol)
    assert g1.keys() == g2.keys()
    for k in g1:
        assert g1[k].shape == g2[k].shape, k
        try:
            _close(g1[k], g2[k], tol)
        except AssertionError as err:
            raise AssertionError(f"gradient of {k}: {err}") from None


# --- fused scan vs the PyTorch scan (float32) --------------------------------------------------

# (D, N, groups, B layout): full blocks only, a scalar tail (37 = 2 * 16 + 5), N % 4 tails,
# groups with D / G a multiple of 16 and not (40 / 2 = 16 + 4), B shared while C is grouped.
SHAPES = [
    (16, 4, None, "same"),
    (37, 6, None, "same"),
    (64, 16, None, "same"),
    (64, 16, 2, "same"),
    (40, 6, 2, "same"),
    (40, 5, 2, "3d"),
]


@pytest.mark.parametrize("variant", list(VARIANTS))
@pytest.mark.parametrize("shape", SHAPES, ids=lambda s: f"D{s[0]}-N{s[1]}-G{s[2]}-B{s[3]}")
def test_fused_matches_torch_scan(shape, variant):
    d, n, groups, b_groups = shape
    ins = _inputs(b=2, d=d, seqlen=9, n=n, groups=groups, b_groups=b_groups)
    got = _run(scan_fused, ins, variant, last_state=True)
    want = _run(scan_torch, ins, variant, last_state=True)
    _compare(got, want, 1e-5)


@pytest.mark.parametrize("shape", [(37, 6, None, "same"), (40, 6, 2, "same")],
                         ids=["D37-N6", "D40-N6-G2"])
def test_fused_without_last_state_grad(shape):
    """dlast = None path (only ``out`` in the loss), and a loss on last_state only (dout = None)."""
    d, n, groups, _ = shape
    ins = _inputs(b=3, d=d, seqlen=11, n=n, groups=groups, seed=3)
    _compare(_run(scan_fused, ins, "all", last_state=False),
             _run(scan_torch, ins, "all", last_state=False), 1e-5)
    args, kwargs, names = _split(ins, "all")
    tensors = [ins[k] for k in names]
    g_f = torch.autograd.grad(
        scan_fused(*args, **kwargs, return_last_state=True)[1].square().sum(), tensors,
        allow_unused=True)
    g_r = torch.autograd.grad(
        scan_torch(*args, **kwargs, return_last_state=True)[1].square().sum(), tensors,
        allow_unused=True)
    for name, a, b in zip(names, g_f, g_r):
        if b is None or a is None:  # z / D do not reach last_state
            assert a is None or a.abs().max() == 0, name
            assert b is None or b.abs().max() == 0, name
            continue
        _close(a, b)


def test_fused_matches_sequential_reference_and_edge_sizes():
    """Against the plain sequential loop; batch 1 and seqlen 1 (no t > 0 step in the backward)."""
    for b, seqlen in ((1, 13), (2, 1)):
        ins = _inputs(b=b, d=21, seqlen=seqlen, n=7, seed=5)
        _compare(_run(scan_fused, ins, "all", last_state=True),
                 _run(selective_scan_ref, ins, "all", last_state=True), 1e-5)


def test_fused_bfloat16_inputs():
    """Low-precision inputs compute in float32 like the PyTorch scan; grads keep input dtypes."""
    ins = {k: v.detach().to(torch.bfloat16).requires_grad_() for k, v in
           _inputs(b=2, d=24, seqlen=8, n=6, seed=6).items()}
    (o1, l1), g1 = _run(scan_fused, ins, "all", last_state=True)
    (o2, l2), g2 = _run(scan_torch, ins, "all", last_state=True)
    assert o1.dtype == torch.bfloat16 and l1.dtype == l2.dtype
    _close(o1.float(), o2.float(), 1e-2)
    _close(l1, l2, 1e-4)
    for k in g1:
        assert g1[k].dtype == ins[k].dtype, k
        _close(g1[k].float(), g2[k].float(), 2e-2)


def test_fused_non_contiguous_inputs():
    """Mixer-style strided views (no copy), non-dense views (copied) and broadcast inputs."""
    b, d, seqlen, n = 2, 40, 10, 6
    base = {k: v.detach() for k, v in _inputs(b=b, d=d, seqlen=seqlen, n=n, seed=7).items()}

    def bld(t):  # same values, [B, L, D] memory (what in_proj(...).transpose(1, 2) gives)
        return t.transpose(1, 2).contiguous().transpose(1, 2)

    def bnl_from_bln(t):  # B / C as x_proj output [B, L, N] transposed
        return t.transpose(1, 2).contiguous().transpose(1, 2)

    def sliced(t):  # non-dense: every other time step of a 2x longer tensor
        big = torch.zeros(*t.shape[:-1], 2 * t.shape[-1], dtype=t.dtype)
        big[..., ::2] = t
        return big[..., ::2]

    def channel_chunk(t):  # xz.chunk(2, dim=1) of a [B, L, 2D] tensor: channel stride 1, not dense
        xz = torch.zeros(t.shape[0], t.shape[2], 2 * t.shape[1], dtype=t.dtype)
        xz[..., t.shape[1]:] = t.transpose(1, 2)
        return xz.transpose(1, 2).chunk(2, dim=1)[1]

    layouts = {
        "mixer": dict(u=bld, delta=bld, z=bld, B=bnl_from_bln, C=bnl_from_bln),
        "non_dense": dict(u=sliced, delta=channel_chunk, z=channel_chunk, B=sliced,
                          C=lambda t: t.transpose(1, 2).contiguous().transpose(1, 2)),
        "A_transposed": dict(A=lambda t: t.t().contiguous().t(), u=sliced, z=bld),
    }
    for name, tf in layouts.items():
        views = {k: tf.get(k, lambda t: t)(base[k].clone()).requires_grad_() for k in SCAN_KEYS}
        for k in tf:
            assert not views[k].is_contiguous(), (name, k)
        assert torch.equal(views["u"], base["u"])
        ref = {k: v.clone().requires_grad_() for k, v in base.items()}
        try:
            _compare(_run(scan_fused, views, "all", last_state=True),
                     _run(scan_torch, ref, "all", last_state=True), 1e-5)
        except AssertionError as err:
            raise AssertionError(f"layout {name}: {err}") from None

    # broadcast (stride-0) inputs, no bias / softplus so delta reaches the kernel as is;
    # and an expanded dout / dlast (from .sum())
    u1 = base["u"][:1].clone().requires_grad_()
    dt1 = base["delta"][:, :, :1].abs().clone().requires_grad_()
    u_e, dt_e = u1.expand(b, d, seqlen), dt1.expand(b, d, seqlen)
    assert u_e.stride(0) == 0 and dt_e.stride(2) == 0
    A, Bm, Cm = (base[k].clone().requires_grad_() for k in ("A", "B", "C"))
    out, last = scan_fused(u_e, dt_e, A, Bm, Cm, return_last_state=True)
    g = torch.autograd.grad(out.sum() + last.sum(), [u1, dt1, A, Bm, Cm])
    u_c, dt_c = u_e.detach().contiguous(), dt_e.detach().contiguous()
    A2, B2, C2 = (base[k].clone().requires_grad_() for k in ("A", "B", "C"))
    u2, dt2 = u_c.clone().requires_grad_(), dt_c.clone().requires_grad_()
    out_r, last_r = scan_torch(u2, dt2, A2, B2, C2, return_last_state=True)
    g_r = torch.autograd.grad(out_r.sum() + last_r.sum(), [u2, dt2, A2, B2, C2])
    _close(out, out_r)
    _close(last, last_r)
    _close(g[0], g_r[0].sum(0, keepdim=True))
    _close(g[1], g_r[1].sum(2, keepdim=True))
    for a, r in zip(g[2:], g_r[2:]):
        _close(a, r)


# --- float64 -----------------------------------------------------------------------------------

@pytest.mark.parametrize("d,n,groups", [(10, 5, None), (18, 6, 2)])
def test_fused_gradcheck_float64(d, n, groups):
    """D not a multiple of 8 (one 8-lane block + scalar tail per group), N % 4 != 0."""
    ins = _inputs(b=2, d=d, seqlen=4, n=n, groups=groups, dtype=torch.float64, seed=8)

    def f(u, delta, A, B, C, D, z, delta_bias):
        return scan_fused(u, delta, A, B, C, D, z, delta_bias, delta_softplus=True,
                          return_last_state=True)

    assert torch.autograd.gradcheck(f, [ins[k] for k in SCAN_KEYS])


@pytest.mark.parametrize("variant", ["plain", "all"])
def test_fused_float64_matches_reference(variant):
    ins = _inputs(b=2, d=37, seqlen=12, n=6, groups=None, dtype=torch.float64, seed=9)
    got = _run(scan_fused, ins, variant, last_state=True)
    assert got[0][0].dtype == torch.float64 and got[0][1].dtype == torch.float64
    _compare(got, _run(selective_scan_ref, ins, variant, last_state=True), 1e-10)
    _compare(got, _run(scan_torch, ins, variant, last_state=True), 1e-10)


# --- multi-thread path -------------------------------------------------------------------------

# B * D * L * N = 3 * 88 * 64 * 16 = 270336 >= 2**18: the parallel path. 88 = 5 * 16 + 8 gives
# 6 items per batch row (18 in all), so the 2-thread split (9 + 9) cuts batch row 1 in the
# middle: its dB / dC sums come from two per-thread accumulators.
MT = dict(b=3, d=88, seqlen=64, n=16)


def _mt_run(nthreads, seed=10):
    torch.set_num_threads(nthreads)
    ins = _inputs(**MT, seed=seed)
    u = ins["u"]
    args = ss._scan_args(u.detach(), u.detach(), None, True, ins["A"].detach().t().contiguous(),
                         None, None, None, None, 1)
    assert args.nthreads == nthreads  # the size is above the parallel threshold
    return _run(scan_fused, ins, "all", last_state=True), ins


def test_fused_multithread_matches_single_thread(threads):
    assert MT["b"] * MT["d"] * MT["seqlen"] * MT["n"] >= ss._FUSED_PARALLEL_MIN_WORK
    (o1, g1), _ = _mt_run(1)
    (o2, g2), ins = _mt_run(2)
    for a, b in zip(o2, o1):  # forward: every item is computed the same way by either thread
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    for k in g1:
        try:
            _close(g2[k], g1[k], 1e-5)
        except AssertionError as err:
            raise AssertionError(f"gradient of {k}: {err}") from None
    # and the 2-thread result is right (not just self-consistent)
    torch.set_num_threads(2)
    _compare((o2, g2), _run(scan_torch, ins, "all", last_state=True), 1e-5)


def test_fused_multithread_deterministic(threads):
    (o1, g1), _ = _mt_run(2)
    (o2, g2), _ = _mt_run(2)
    for a, b in zip(o1, o2):
        assert torch.equal(a, b)
    for k in g1:
        assert torch.equal(g1[k], g2[k]), k


# --- dt_proj inside the kernel (selective_scan_dt_proj_fn) ----------------------------------------

def _dt_proj_case(b, d, seqlen, n, rank, dtype=torch.float32, seed=0, groups=None):
    """Scan inputs with dt, B, C as slices of one x_proj-like [B, L, R + 2N] tensor (as in the
    mixer) and a dt_proj weight [D, R]."""
    ins = _inputs(b=b, d=d, seqlen=seqlen, n=n, dtype=dtype, seed=seed, groups=groups)
    g = torch.Generator().manual_seed(seed + 1)
    x_dbl = torch.randn(b, seqlen, rank + 2 * n, generator=g, dtype=dtype).requires_grad_()
    weight = (torch.randn(d, rank, generator=g, dtype=dtype) * rank**-0.5).requires_grad_()
    dt, Bl, Cl = torch.split(x_dbl, [rank, n, n], dim=-1)
    if groups is None:
        ins["B"], ins["C"] = Bl.transpose(1, 2), Cl.transpose(1, 2)
    return ins, x_dbl, dt, weight


def _dt_proj_run(fn, ins, dt, weight, leaves, seed=5):
    out = fn(ins["u"], dt, weight, ins["A"], ins["B"], ins["C"], ins["D"], ins["z"],
             ins["delta_bias"], delta_softplus=True)
    g = torch.Generator().manual_seed(seed)
    loss = (out * torch.randn(out.shape, generator=g, dtype=out.dtype)).sum()
    return out, torch.autograd.grad(loss, leaves)


def _dt_proj_reference(u, dt, weight, A, B, C, D, z, delta_bias, delta_softplus):
    delta = F.linear(dt, weight).transpose(1, 2)
    return scan_torch(u, delta, A, B, C, D, z, delta_bias, delta_softplus)


@pytest.mark.parametrize("dtype,d", [(torch.float32, 48), (torch.float32, 20),
                                     (torch.float64, 20)])
def test_dt_proj_fused_matches_explicit_delta(dtype, d):
    """delta = dt_proj(dt) computed in the kernel: output and every gradient (dt through the
    x_proj-like tensor, the dt_proj weight) equal the PyTorch scan on F.linear(dt, W). d = 20
    covers the scalar tail, float64 the 8-lane blocks."""
    ins, x_dbl, dt, weight = _dt_proj_case(3, d, 9, 6, 5, dtype=dtype)
    leaves = [ins["u"], x_dbl, weight, ins["A"], ins["D"], ins["z"], ins["delta_bias"]]
    out, grads = _dt_proj_run(ss.selective_scan_dt_proj_fn, ins, dt, weight, leaves)
    assert "SelectiveScanFusedBackward" in type(out.grad_fn).__name__
    ref, ref_grads = _dt_proj_run(_dt_proj_reference, ins, dt, weight, leaves)
    tol = 1e-5 if dtype == torch.float32 else 1e-10
    _close(out.detach(), ref.detach(), tol)
    for name, a, r in zip(["u", "x_dbl", "dt_proj.weight", "A", "D", "z", "delta_bias"], grads,
                          ref_grads):
        assert a.abs().sum() > 0, name
        try:
            _close(a, r, tol)
        except AssertionError as err:
            raise AssertionError(f"gradient of {name}: {err}") from None


def test_dt_proj_fused_gradcheck_float64():
    ins, x_dbl, dt, weight = _dt_proj_case(2, 10, 5, 3, 2, dtype=torch.float64, seed=4)

    def f(u, x_dbl, weight, A, z, bias):
        dt, Bl, Cl = torch.split(x_dbl, [2, 3, 3], dim=-1)
        return ss.selective_scan_dt_proj_fn(u, dt, weight, A, Bl.transpose(1, 2),
                                            Cl.transpose(1, 2), None, z, bias, True)

    assert torch.autograd.gradcheck(
        f, (ins["u"], x_dbl, weight, ins["A"], ins["z"], ins["delta_bias"])
    )


def test_dt_proj_fused_multithread(threads):
    """Above the parallel threshold: 2 threads equal 1 thread (the per-thread d_dt_proj
    accumulators) and repeat bitwise."""
    results = []
    for nthreads in (1, 2, 2):
        torch.set_num_threads(nthreads)
        ins, x_dbl, dt, weight = _dt_proj_case(MT["b"], MT["d"], MT["seqlen"], MT["n"], 4,
                                               seed=21)
        u = ins["u"]
        assert ss._scan_args(u, u, None, True, ins["A"].t(), None, None, None, None,
                             1).nthreads == nthreads
        results.append(_dt_proj_run(ss.selective_scan_dt_proj_fn, ins, dt, weight,
                                    [x_dbl, weight, u]))
    (o1, g1), (o2, g2), (o3, g3) = results
    _close(o2.detach(), o1.detach())
    for a, b in zip(g2, g1):
        _close(a, b)
    assert torch.equal(o2, o3) and all(torch.equal(a, b) for a, b in zip(g2, g3))


def test_dt_proj_groups_and_other_backends_take_the_explicit_path(monkeypatch):
    """B / C with groups, or SUREFLOW_KERNEL_BACKEND=torch: delta through F.linear, same values."""
    ins, x_dbl, dt, weight = _dt_proj_case(2, 16, 6, 4, 3, groups=2)
    leaves = [x_dbl, weight]
    out, grads = _dt_proj_run(ss.selective_scan_dt_proj_fn, ins, dt, weight, leaves)
    ref, ref_grads = _dt_proj_run(_dt_proj_reference, ins, dt, weight, leaves)
    _close(out.detach(), ref.detach())
    for a, r in zip(grads, ref_grads):
        _close(a, r)
    monkeypatch.setenv("SUREFLOW_KERNEL_BACKEND", "torch")
    ins, x_dbl, dt, weight = _dt_proj_case(2, 16, 6, 4, 3)
    out = ss.selective_scan_dt_proj_fn(ins["u"], dt, weight, ins["A"], ins["B"], ins["C"])
    assert "SelectiveScanTorchBackward" in type(out.grad_fn).__name__


def test_dt_proj_bad_shapes_raise():
    ins, x_dbl, dt, weight = _dt_proj_case(2, 16, 6, 4, 3)
    args = (ins["A"], ins["B"], ins["C"])
    with pytest.raises(ValueError, match="dt must be"):
        ss.selective_scan_dt_proj_fn(ins["u"], dt[:, :-1], weight, *args)
    with pytest.raises(ValueError, match="dt_proj_weight must be"):
        ss.selective_scan_dt_proj_fn(ins["u"], dt, weight[:-1], *args)
    with pytest.raises(ValueError, match="dt must be"):
        ss.selective_scan_dt_proj_fn(ins["u"], dt[..., :2], weight, *args)


# --- numerical robustness ----------------------------------------------------------------------

@pytest.mark.parametrize("magnitude", [1e4, 1e30])
def test_fused_exp_saturation(magnitude):
    """Very negative dt * A: exp underflows to 0, the state forgets (no NaN / inf).

    D = 20 covers the 16-lane vector exp and the scalar tail; 1e4 is a plausible trained
    |dt * A| (softplus(delta) ~ 10, A ~ -1e3), 1e30 an extreme one.
    """
    ins = _inputs(b=2, d=20, seqlen=7, n=6, seed=11)
    with torch.no_grad():
        ins["A"].fill_(-magnitude)
        ins["delta"].abs_().add_(1.0)  # dt >= 1, no softplus below
    out, last = scan_fused(ins["u"], ins["delta"], ins["A"], ins["B"], ins["C"],
                           ins["D"], return_last_state=True)
    assert torch.isfinite(out).all(), f"{(~torch.isfinite(out)).sum()} non-finite outputs"
    assert torch.isfinite(last).all()
    # exp(dt A) = 0: h_t = dt_t u_t B_t, so y_t = dt_t u_t <B_t, C_t> + D u_t
    dtu = (ins["delta"] * ins["u"]).detach()
    BC = (ins["B"] * ins["C"]).sum(1).detach()  # [B, L]
    expected = dtu * BC[:, None, :] + ins["u"].detach() * ins["D"].detach()[:, None]
    _close(out.detach(), expected)
    _close(last.detach(), dtu[:, :, -1:] * ins["B"].detach()[:, None, :, -1])
    loss = out.square().sum() + last.square().sum()
    names = ["u", "delta", "A", "B", "C", "D"]
    grads = torch.autograd.grad(loss, [ins[k] for k in names])
    for k, g in zip(names, grads):
        assert torch.isfinite(g).all(), f"gradient of {k} is not finite"
    out_r, last_r = scan_torch(ins["u"], ins["delta"], ins["A"], ins["B"], ins["C"],
                               ins["D"], return_last_state=True)
    grads_r = torch.autograd.grad(out_r.square().sum() + last_r.square().sum(),
                                  [ins[k] for k in names])
    for k, g, gr in zip(names, grads, grads_r):
        if k == "A":
            continue  # dL/dA = sum dt X with X ~ exp(-1e4): both ~0, compared loosely
        _close(g, gr)
    assert grads[2].abs().max() <= 1e-6


def test_no_grad_calls_skip_autograd_and_match():
    """Without gradients the fused scan, dt_proj scan and conv run their forwards directly (no
    autograd node) and give bit-identical outputs."""
    ins, x_dbl, dt, weight = _dt_proj_case(2, 20, 6, 4, 3)
    x, w, bb = _conv_case(2, 20, 6, 4, "channel_last", True)
    calls = {
        "scan": lambda: scan_fused(ins["u"], ins["delta"], ins["A"], ins["B"],
                                   ins["C"], ins["D"], ins["z"], ins["delta_bias"],
                                   True),
        "dt_proj": lambda: ss.selective_scan_dt_proj_fn(ins["u"], dt, weight, ins["A"],
                                                        ins["B"], ins["C"], ins["D"], ins["z"],
                                                        ins["delta_bias"], True),
        "conv": lambda: causal_conv1d_fn(x, w, bb, "silu"),
    }
    for name, call in calls.items():
        with_grad = call()
        assert with_grad.grad_fn is not None, name
        with torch.no_grad():
            without = call()
        assert without.grad_fn is None and torch.equal(without, with_grad), name


def test_fused_exp_accuracy():
    """exp(dt A) inside the kernel against float64 exp, over the range a state decays through.

    With u = B_0 = C = 1, B_1 = 0, dt = 1: h_1 = exp(A) h_0 = exp(A), read from the last state.
    D = 4100 grid points cover the 16-lane path (its 2^x with the rounding of a log2(e)) and the
    scalar tail (D % 16 = 4). Allowed: 3e-7 relative plus 1.3e-7 |A| (the rounding of a log2(e),
    next to 6e-8 |A| from the rounding of dt A that any float32 exp(dt A) has). Below exp(-87)
    results may be flushed (the kernels run with denormals flushed to zero), or held at ~exp(-87)
    by the portable exp's clamp: only that they are in [0, 1.7e-38] is checked there.
    """
    grid = torch.cat([torch.linspace(-104.0, 12.0, 4000), -torch.logspace(-9, 0, 100)])
    d = grid.numel()
    u = torch.ones(1, d, 2)
    delta = torch.ones(1, d, 2)
    Bm = torch.tensor([1.0, 0.0]).expand(1, 1, 2).contiguous()
    Cm = torch.ones(1, 1, 2)
    _, last = scan_fused(u, delta, grid[:, None], Bm, Cm, return_last_state=True)
    got = last[0, :, 0].double()
    ref = grid.double().exp()
    normal = grid > -87.0
    rel = ((got - ref).abs() / ref)[normal]
    allowed = 3e-7 + 1.3e-7 * grid.double().abs()[normal]
    worst = (rel / allowed).argmax()
    assert (rel <= allowed).all(), (
        f"exp({grid[normal][worst].item()}) relative error {rel[worst].item():.3g}"
    )
    assert (got[~normal] <= 1.7e-38).all() and (got[~normal] >= 0).all()


def test_fused_kernels_restore_the_fp_environment(threads):
    """The kernels flush denormals only while they run: afterwards torch's own arithmetic (main
    thread and its OpenMP workers, which the kernels share) still produces denormals."""
    torch.set_num_threads(2)
    ins = _inputs(b=4, d=64, seqlen=16, n=16)
    out = scan_fused(ins["u"], ins["delta"], ins["A"], ins["B"], ins["C"], ins["D"],
                     ins["z"], ins["delta_bias"], delta_softplus=True)
    out.square().sum().backward()
    causal_conv1d_fn(torch.randn(4, 64, 300), torch.randn(64, 4), None, "silu")
    tiny = torch.full((1 << 21,), 1e-39)  # a denormal; large enough for torch to use its threads
    assert (tiny * 0.5).min().item() > 0
    assert torch.tensor([1e-39]).mul(0.5).item() > 0


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_fused_softplus_over_its_whole_range(dtype):
    """dt = softplus(delta + bias) in the kernel: very negative, around 0, both sides of torch's
    threshold 20 and far above it, in vector lanes and the scalar tail (D = 20)."""
    ins = _inputs(b=2, d=20, seqlen=12, n=4, dtype=dtype)
    grid = torch.tensor([-40.0, -17.0, -3.0, -1e-4, 0.0, 1e-4, 0.7, 5.0, 19.99, 20.0, 20.01, 35.0],
                        dtype=dtype)
    with torch.no_grad():
        ins["delta"].copy_(grid.expand(2, 20, 12))
        ins["delta_bias"].zero_()
        ins["A"].mul_(0.05)  # keep exp(dt A) away from 0 at dt ~ 35 so every path is exercised
    _compare(_run(scan_fused, ins, "all", last_state=True),
             _run(scan_torch, ins, "all", last_state=True),
             1e-5 if dtype == torch.float32 else 1e-10)


def test_fused_nan_propagates():
    """A NaN in u at (b, d, t) poisons out[b, d, t:] only: not swallowed, not spread to other
    lanes of the same 16-channel block, nor to other batch rows or earlier steps."""
    ins = {k: v.detach() for k, v in _inputs(b=2, d=20, seqlen=8, n=6, seed=12).items()}
    for d in (3, 18):  # a vector lane and a scalar-tail channel
        u = ins["u"].clone()
        u[1, d, 4] = float("nan")
        out = scan_fused(u, ins["delta"], ins["A"], ins["B"], ins["C"], ins["D"],
                         ins["z"], ins["delta_bias"], delta_softplus=True)
        nan = torch.isnan(out)
        assert nan[1, d, 4:].all(), f"NaN at channel {d} swallowed: {out[1, d]}"
        expected = torch.zeros_like(nan)
        expected[1, d, 4:] = True
        assert torch.equal(nan, expected), f"NaN spread: {nan.nonzero().tolist()}"
    # a NaN in B reaches every channel of that batch row from that step on
    Bm = ins["B"].clone()
    Bm[0, 2, 5] = float("nan")
    out = scan_fused(ins["u"], ins["delta"], ins["A"], Bm, ins["C"])
    assert torch.isnan(out[0, :, 5:]).all()
    assert torch.isfinite(out[0, :, :5]).all() and torch.isfinite(out[1]).all()


# --- causal conv1d -----------------------------------------------------------------------------

def _conv_case(b, d, seqlen, width, layout, bias, dtype=torch.float32, seed=0):
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(b, d, seqlen, generator=g, dtype=dtype)
    if layout == "channel_last":  # [B, L, D] memory, as in_proj(...).transpose(1, 2)
        x = x.transpose(1, 2).contiguous().transpose(1, 2)
        assert x.stride(1) == 1
    elif layout == "xz_chunk":  # the mixer's x: channel stride 1, time stride 2 D
        xz = torch.randn(b, seqlen, 2 * d, generator=g, dtype=dtype)
        xz[..., :d] = x.transpose(1, 2)
        x = xz.transpose(1, 2).chunk(2, dim=1)[0]
    x.requires_grad_()
    w = torch.randn(d, width, generator=g, dtype=dtype).requires_grad_()
    bb = torch.randn(d, generator=g, dtype=dtype).requires_grad_() if bias else None
    return x, w, bb


@pytest.mark.parametrize("bias", [True, False], ids=["bias", "nobias"])
@pytest.mark.parametrize("activation", [None, "silu"])
@pytest.mark.parametrize("dims", [(2, 16, 9, 4), (3, 37, 7, 3), (2, 21, 2, 4)],
                         ids=["D16", "D37-K3", "D21-L<K"])
def test_conv_fused_matches_ref(dims, activation, bias):
    b, d, seqlen, width = dims
    for layout in ("contiguous", "channel_last", "xz_chunk"):
        x, w, bb = _conv_case(b, d, seqlen, width, layout, bias)
        out = causal_conv1d_fn(x, w, bb, activation)
        assert "CausalConv1dFusedBackward" in type(out.grad_fn).__name__
        ref = causal_conv1d_ref(x, w, bb, activation)
        _close(out, ref)
        wt = torch.randn(out.shape)
        tensors = [t for t in (x, w, bb) if t is not None]
        g = torch.autograd.grad((out * wt).sum(), tensors)
        g_r = torch.autograd.grad((ref * wt).sum(), tensors)
        for name, a, r in zip(("x", "weight", "bias"), g, g_r):
            try:
                _close(a, r)
            except AssertionError as err:
                raise AssertionError(f"{layout}: gradient of {name}: {err}") from None


def test_conv_fused_gradcheck_float64():
    for activation, bias in (("silu", True), (None, False)):
        x, w, bb = _conv_case(2, 10, 6, 4, "channel_last", bias, dtype=torch.float64, seed=1)
        silu = activation == "silu"
        assert torch.autograd.gradcheck(lambda *a: CausalConv1dFused.apply(*a, silu),
                                        [x, w, bb])
        _close(CausalConv1dFused.apply(x, w, bb, silu), causal_conv1d_ref(x, w, bb, activation),
               1e-12)


@pytest.mark.parametrize("activation,bias", [("silu", True), (None, False)])
def test_conv_pair_sums_both_gradients(activation, bias):
    """causal_conv1d_fn_pair: two aliases of one output whose gradients the kernel sums; the
    same as one output used twice, also with either consumer unused (float64 gradcheck)."""

    x, w, bb = _conv_case(2, 20, 7, 4, "channel_last", bias, dtype=torch.float64, seed=3)
    a, b = causal_conv1d_fn_pair(x, w, bb, activation)
    assert a.data_ptr() == b.data_ptr() and "CausalConv1dFused" in type(a.grad_fn).__name__
    params = [x, w] + ([bb] if bias else [])
    ref = causal_conv1d_ref(x, w, bb, activation)
    weights = torch.randn_like(ref)
    for f in (lambda p, q: (p * weights).sum() + q.square().sum(),
              lambda p, q: (p * weights).sum(), lambda p, q: q.square().sum()):
        got = torch.autograd.grad(f(a, b), params, retain_graph=True)
        exp = torch.autograd.grad(f(ref, ref), params, retain_graph=True)
        for g, e in zip(got, exp):
            _close(g, e, 1e-12)
    silu = activation == "silu"
    assert torch.autograd.gradcheck(
        lambda *t: (lambda p, q: p * 2 + q.square())(*CausalConv1dFused.apply(*t, silu, True)),
        params if bias else params + [None],
    )


def test_conv_fused_multithread(threads):
    """B * D * L >= 2**16: the parallel path (rows in forward, batch rows in backward)."""
    res = {}
    for nt in (1, 2, 2):
        torch.set_num_threads(nt)
        x, w, bb = _conv_case(4, 72, 256, 4, "xz_chunk", True, seed=2)
        out = causal_conv1d_fn(x, w, bb, "silu")
        g = torch.autograd.grad(out.square().sum(), [x, w, bb])
        res.setdefault(nt, []).append((out.detach(), g))
    (o1, g1), (o2, g2), (o3, g3) = res[1][0], res[2][0], res[2][1]
    torch.testing.assert_close(o2, o1, rtol=0, atol=0)
    for a, b in zip(g2, g1):
        _close(a, b, 1e-5)
    assert torch.equal(o2, o3) and all(torch.equal(a, b) for a, b in zip(g2, g3))
    ref = causal_conv1d_ref(*_conv_case(4, 72, 256, 4, "xz_chunk", True, seed=2), "silu")
    _close(o2, ref.detach())


def test_conv_bad_arguments_raise():
    x, w, bb = torch.randn(2, 8, 5), torch.randn(8, 4), torch.randn(8)
    with pytest.raises(ValueError, match="x must"):
        causal_conv1d_fn(x[0], w, bb)
    with pytest.raises(ValueError, match="weight must"):
        causal_conv1d_fn(x, w[:7], bb)
    with pytest.raises(ValueError, match="weight must"):
        causal_conv1d_fn(x, w[:, None], bb)
    with pytest.raises(ValueError, match="bias must"):
        causal_conv1d_fn(x, w, bb[:5])
    with pytest.raises(ValueError, match="activation"):
        causal_conv1d_fn(x, w, bb, activation="relu")


def test_fused_scan_bad_arguments_raise():
    ins = {k: v.detach() for k, v in _inputs(d=16, n=4).items()}
    with pytest.raises(ValueError, match="delta shape"):
        scan_fused(ins["u"], ins["delta"][..., :-1], ins["A"], ins["B"], ins["C"])
    with pytest.raises(ValueError, match="B must"):
        scan_fused(ins["u"], ins["delta"], ins["A"], ins["B"][:, :-1], ins["C"])
    with pytest.raises(ValueError, match="C must"):  # 16 channels in 3 groups
        scan_fused(ins["u"], ins["delta"], ins["A"], ins["B"],
                   ins["C"][:, None].expand(-1, 3, -1, -1))
    with pytest.raises(ValueError, match="z shape"):
        scan_fused(ins["u"], ins["delta"], ins["A"], ins["B"], ins["C"],
                   z=ins["z"][:1])


# --- backend selection and build failures ------------------------------------------------------

def _scan_args_small():
    ins = _inputs(b=2, d=20, seqlen=6, n=5, seed=13)
    args, kwargs, names = _split(ins, "all")
    return ins, args, kwargs, names


def test_backend_torch(monkeypatch):
    ins, args, kwargs, names = _scan_args_small()
    fused_out = scan_fused(*args, **kwargs)
    monkeypatch.setenv("SUREFLOW_KERNEL_BACKEND", "torch")
    assert _cpu_build.kernel_backend() == "torch"
    assert not cpu_kernels_available()
    out = selective_scan_fn(*args, **kwargs)
    assert "SelectiveScanTorchBackward" in type(out.grad_fn).__name__
    _close(out, fused_out)
    x, w, bb = _conv_case(2, 20, 6, 4, "contiguous", True)
    y = causal_conv1d_fn(x, w, bb, "silu")
    assert "CausalConv1dFused" not in " ".join(_node_names(y))
    _close(y, causal_conv1d_ref(x, w, bb, "silu"))
    monkeypatch.setenv("SUREFLOW_KERNEL_BACKEND", " Torch ")  # stripped, case-insensitive
    assert not cpu_kernels_available()


def test_backend_invalid_raises(monkeypatch):
    ins, args, kwargs, _ = _scan_args_small()
    monkeypatch.setenv("SUREFLOW_KERNEL_BACKEND", "cuda")
    with pytest.raises(ValueError, match="SUREFLOW_KERNEL_BACKEND"):
        cpu_kernels_available()
    with pytest.raises(ValueError, match="SUREFLOW_KERNEL_BACKEND.*'cuda'"):
        selective_scan_fn(*args, **kwargs)


def test_dispatch_takes_fused_path(monkeypatch):
    ins, args, kwargs, _ = _scan_args_small()
    for backend in (None, "auto", "fused"):
        if backend is None:
            monkeypatch.delenv("SUREFLOW_KERNEL_BACKEND", raising=False)
        else:
            monkeypatch.setenv("SUREFLOW_KERNEL_BACKEND", backend)
        assert cpu_kernels_available()
        out = selective_scan_fn(*args, **kwargs)
        assert "SelectiveScanFusedBackward" in type(out.grad_fn).__name__, backend
        x, w, bb = _conv_case(2, 20, 6, 4, "contiguous", True)
        assert "CausalConv1dFusedBackward" in type(causal_conv1d_fn(x, w, bb).grad_fn).__name__


@pytest.mark.slow  # builds the kernels afresh
def test_build_cache(fresh_ext):
    """A fresh cache gets exactly one library; a second build finds it and compiles nothing."""
    lib = _cpu_build.load_cpu_kernels()
    assert lib.sureflow_scan_abi_version() == _cpu_build._ABI_VERSION
    out_dir = fresh_ext / "cpu_kernels"
    files = sorted(out_dir.iterdir())
    assert len(files) == 1 and files[0].suffix == ".so", files
    mtime = files[0].stat().st_mtime_ns
    assert _cpu_build.load_cpu_kernels() is lib
    path = _cpu_build._build(_cpu_build._compiler())
    assert path == files[0]
    assert path.stat().st_mtime_ns == mtime
    assert sorted(out_dir.iterdir()) == files
    # the new copy of the library computes the same as the reference
    ins, args, kwargs, names = _scan_args_small()
    out = scan_fused(*args, **kwargs)
    _close(out, selective_scan_ref(*args, **kwargs))


# --- every ISA variant (avx512, avx2, portable) -----------------------------------------------

def _expected_vec_bytes(variant: str) -> int:
    """One hardware register: 64 bytes with AVX-512, 32 with AVX2; the portable build follows
    the compiler's target (-march=native), 16 bytes on machines without AVX."""
    flags = _cpu_build._cpu_flags().split()
    if variant == "avx512" or (variant == "portable" and "avx512f" in flags):
        return 64
    if variant == "avx2" or (variant == "portable" and "avx" in flags):
        return 32
    return 16


# The numerical checks every variant passes, as the default build does above: the vector lanes,
# the scalar tail and state-group tails (SHAPES), float64, the exp over its range and its
# saturation, softplus across torch's threshold, NaN propagation, the 2-thread accumulators,
# dt_proj inside the kernel and the causal conv.
VARIANT_CHECKS = {
    **{f"scan-D{sh[0]}-N{sh[1]}-G{sh[2]}-B{sh[3]}": partial(
        lambda shape: test_fused_matches_torch_scan(shape, "all"), sh) for sh in SHAPES},
    "float64": lambda: test_fused_float64_matches_reference("all"),
    "exp_accuracy": lambda: test_fused_exp_accuracy(),
    "exp_saturation": lambda: test_fused_exp_saturation(1e30),
    "softplus_f32": lambda: test_fused_softplus_over_its_whole_range(torch.float32),
    "softplus_f64": lambda: test_fused_softplus_over_its_whole_range(torch.float64),
    "nan": lambda: test_fused_nan_propagates(),
    "two_threads": lambda: test_fused_multithread_matches_single_thread(None),
    "dt_proj": lambda: test_dt_proj_fused_matches_explicit_delta(torch.float32, 20),
    "conv": lambda: test_conv_fused_matches_ref((3, 37, 7, 3), "silu", True),
}


@pytest.fixture(scope="module")
def _variant_libs():
    """The variant libraries, built once per test session (in the kernel cache, so a second
    session reuses them)."""
    return {}


@pytest.mark.slow  # builds a kernel variant (one compilation per variant and machine)
@pytest.mark.parametrize("check", list(VARIANT_CHECKS))
@pytest.mark.parametrize("variant", _cpu_build.KERNEL_VARIANTS)
def test_every_kernel_variant_matches_the_reference(variant, check, threads, _variant_libs):
    """Each ISA variant the machine can build reports its ISA class and vector width and
    computes what the references do."""
    if variant not in _cpu_build.buildable_variants():
        pytest.skip(f"this CPU cannot run the {variant} kernels")
    if variant not in _variant_libs:
        _variant_libs[variant] = _cpu_build.load_kernel_variant(variant)
    lib = _variant_libs[variant]
    info = _cpu_build.kernel_info(lib)
    assert info["isa"] == variant and info["vec_bytes"] == _expected_vec_bytes(variant), info
    with _cpu_build.use_kernels(lib):
        assert _cpu_build.load_cpu_kernels() is lib
        VARIANT_CHECKS[check]()
    assert _cpu_build.load_cpu_kernels() is not lib  # the default build is back


def test_unknown_or_unbuildable_variant_raises():
    with pytest.raises(ValueError, match="unknown kernel variant 'avx3'"):
        _cpu_build.load_kernel_variant("avx3")
    missing = [v for v in _cpu_build.KERNEL_VARIANTS if v not in _cpu_build.buildable_variants()]
    for variant in missing:
        with pytest.raises(ValueError, match=f"{variant}.*lacks"):
            _cpu_build.load_kernel_variant(variant)


def test_default_build_is_the_best_variant_of_the_machine():
    info = _cpu_build.kernel_info()
    assert info["isa"] == _cpu_build.buildable_variants()[0], info
    assert info["vec_bytes"] == _expected_vec_bytes(info["isa"]), info


@pytest.mark.slow  # builds the kernels afresh
def test_portable_build_without_x86_intrinsics_or_openmp(monkeypatch, fresh_ext, threads):
    """The build of machines without x86 intrinsics or OpenMP (SUREFLOW_PORTABLE: no
    <immintrin.h>, no MXCSR flush; -fno-openmp: the thread ranges run one after the other), at
    the 16-byte lanes of NEON (SUREFLOW_VEC_BYTES), computes the same as the PyTorch scan, with
    the per-thread accumulators of 2 threads."""
    monkeypatch.setenv("SUREFLOW_CXXFLAGS",
                       "-DSUREFLOW_PORTABLE -mno-avx512f -fno-openmp -DSUREFLOW_VEC_BYTES=16")
    lib = _cpu_build.load_cpu_kernels()
    assert lib.sureflow_scan_abi_version() == _cpu_build._ABI_VERSION
    assert _cpu_build.kernel_info(lib) == {"isa": "portable", "vec_bytes": 16, "state_block": 4}
    torch.set_num_threads(2)
    ins = _inputs(b=MT["b"], d=MT["d"], seqlen=MT["seqlen"], n=MT["n"])
    _compare(_run(scan_fused, ins, "all", last_state=True),
             _run(scan_torch, ins, "all", last_state=True), 1e-5)
    x, wgt = torch.randn(4, 64, 300), torch.randn(64, 4)
    _close(causal_conv1d_fn(x, wgt, None, "silu"), causal_conv1d_ref(x, wgt, None, "silu"))


# --- Mamba mixer ---------------------------------------------------------------------------------

@pytest.mark.parametrize("d_model,d_state", [(32, 8), (20, 6)], ids=["Di64-N8", "Di40-N6"])
def test_mixer_fused_equals_torch(monkeypatch, d_model, d_state):
    torch.manual_seed(0)
    m = Mamba(d_model, d_state=d_state)
    h = torch.randn(3, 11, d_model, requires_grad=True)
    params = [h, *m.parameters()]
    results = {}
    for backend in ("fused", "torch"):
        monkeypatch.setenv("SUREFLOW_KERNEL_BACKEND", backend)
        out = m(h)
        names = " ".join(_node_names(out))
        if backend == "fused":
            assert "SelectiveScanFusedBackward" in names and "CausalConv1dFusedBackward" in names
        else:
            assert "SelectiveScanTorchBackward" in names and "CausalConv1dFused" not in names
        results[backend] = (out.detach(), torch.autograd.grad(out.square().sum(), params))
    (o_f, g_f), (o_t, g_t) = results["fused"], results["torch"]
    _close(o_f, o_t)
    for (name, _), a, b in zip([("input", h), *m.named_parameters()], g_f, g_t):
        assert a.abs().sum() > 0, name
        try:
            _close(a, b)
        except AssertionError as err:
            raise AssertionError(f"gradient of {name}: {err}") from None


@pytest.mark.slow  # compiles with inductor
def test_backbone_compiles_fullgraph_forward_and_backward():
    """The fused kernels are custom ops: torch.compile(fullgraph=True) traces a Mamba backbone
    (forward and backward, no graph break) and matches eager."""
    torch.manual_seed(0)
    model = MambaBackbone(32, 2, d_intermediate=64, ssm_cfg={"d_state": 8})
    x = torch.randn(2, 7, 32, requires_grad=True)
    y_c = torch.compile(model, fullgraph=True)(x)
    y_c.square().sum().backward()
    grads_c = [p.grad.clone() for p in model.parameters()] + [x.grad.clone()]
    model.zero_grad()
    x.grad = None
    y = model(x)
    y.square().sum().backward()
    _close(y_c, y)
    for a, b in zip(grads_c, [p.grad for p in model.parameters()] + [x.grad]):
        _close(a, b, 1e-4)  # inductor reorders the reductions around the kernels
