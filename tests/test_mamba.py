"""Tests of the Mamba-1 selective scan, mixer and backbone (sureflow_rl.modules.mamba)."""
from __future__ import annotations

import math
from functools import partial

import pytest
import torch
import torch.nn.functional as F

from sureflow_rl.modules.mamba import Mamba, MambaBackbone
from sureflow_rl.ops import selective_scan_fn
from sureflow_rl.ops.reference import selective_scan_ref



def _inputs(b=3, d=8, seqlen=7, n=5, groups=None, dtype=torch.float32, seed=0):
    g = torch.Generator().manual_seed(seed)

    def r(*s, scale=1.0):
        return (torch.randn(*s, generator=g, dtype=dtype) * scale).requires_grad_()

    bc_shape = (b, n, seqlen) if groups is None else (b, groups, n, seqlen)
    A = (-torch.rand(d, n, generator=g, dtype=dtype) * 2).requires_grad_()
    return dict(
        u=r(b, d, seqlen), delta=r(b, d, seqlen, scale=0.5), A=A, B=r(*bc_shape),
        C=r(*bc_shape), D=r(d), z=r(b, d, seqlen), delta_bias=r(d, scale=0.3),
    )


def _close(a, b, tol=1e-5):
    """|a - b| <= tol * max(1, max|b|) elementwise (fp32 sums of O(10) terms)."""
    scale = max(1.0, b.abs().max().item())
    torch.testing.assert_close(a, b, rtol=tol, atol=tol * scale)


VARIANTS = {
    "plain": dict(),
    "D": dict(D=True),
    "D_z": dict(D=True, z=True),
    "bias_softplus": dict(delta_bias=True, delta_softplus=True),
    "all": dict(D=True, z=True, delta_bias=True, delta_softplus=True),
}


@pytest.mark.parametrize("groups", [None, 2])
@pytest.mark.parametrize("last_state", [False, True])
@pytest.mark.parametrize("variant", list(VARIANTS))
def test_scan_matches_sequential_reference(variant, last_state, groups):
    v = VARIANTS[variant]
    ins = _inputs(groups=groups)
    names = ["u", "delta", "A", "B", "C"] + [k for k in ("D", "z", "delta_bias") if v.get(k)]
    kwargs = {k: ins[k] for k in ("D", "z", "delta_bias") if v.get(k)}
    kwargs["delta_softplus"] = v.get("delta_softplus", False)
    args = [ins[k] for k in ("u", "delta", "A", "B", "C")]
    out_ref = selective_scan_ref(*args, **kwargs, return_last_state=last_state)
    out = selective_scan_fn(*args, **kwargs, return_last_state=last_state)
    w = torch.randn(out_ref[0].shape if last_state else out_ref.shape)
    if last_state:
        _close(out[1], out_ref[1])
        w2 = torch.randn(out_ref[1].shape)
        loss_ref = (out_ref[0] * w).sum() + (out_ref[1] * w2).sum()
        loss = (out[0] * w).sum() + (out[1] * w2).sum()
        out, out_ref = out[0], out_ref[0]
    else:
        loss_ref, loss = (out_ref * w).sum(), (out * w).sum()
    assert out.shape == ins["u"].shape
    _close(out, out_ref)
    tensors = [ins[k] for k in names]
    g_ref = torch.autograd.grad(loss_ref, tensors)
    g = torch.autograd.grad(loss, tensors)
    for name, a, b in zip(names, g, g_ref):
        assert a.shape == b.shape, name
        _close(a, b)


def test_scan_gradcheck_float64():
    ins = _inputs(b=2, d=4, seqlen=5, n=3, dtype=torch.float64)
    keys = ["u", "delta", "A", "B", "C", "D", "z", "delta_bias"]

    def f(u, delta, A, B, C, D, z, delta_bias):
        return selective_scan_fn(u, delta, A, B, C, D, z, delta_bias, delta_softplus=True)

    assert torch.autograd.gradcheck(f, [ins[k] for k in keys])


def test_scan_no_grad_path_and_long_sequence():
    ins = _inputs(b=2, d=6, seqlen=40, n=4)
    args = [ins[k].detach() for k in ("u", "delta", "A", "B", "C", "D", "z", "delta_bias")]
    with torch.no_grad():
        out, last = selective_scan_fn(*args, delta_softplus=True, return_last_state=True)
        ref, ref_last = selective_scan_ref(*args, delta_softplus=True, return_last_state=True)
    _close(out, ref)
    _close(last, ref_last)


def test_scan_workspace_reuse_safe_with_retain_graph():
    # buffers here are > 1 MB, so they go through the reuse pool
    ins = _inputs(b=16, d=64, seqlen=20, n=16, seed=1)
    other = _inputs(b=16, d=64, seqlen=20, n=16, seed=2)
    keys = ("u", "delta", "A", "B", "C", "D", "z", "delta_bias")
    out = selective_scan_fn(*[ins[k] for k in keys], delta_softplus=True)
    (g1,) = torch.autograd.grad(out.square().sum(), [ins["u"]], retain_graph=True)
    for _ in range(2):  # same-shape calls in between reuse the free buffers
        selective_scan_fn(*[other[k] for k in keys], delta_softplus=True).sum().backward()
    (g2,) = torch.autograd.grad(out.square().sum(), [ins["u"]])
    torch.testing.assert_close(g1, g2, rtol=0, atol=0)
    ref = selective_scan_ref(*[ins[k] for k in keys], delta_softplus=True)
    (g_ref,) = torch.autograd.grad(ref.square().sum(), [ins["u"]])
    _close(g1, g_ref)


def test_scan_non_contiguous_inputs_and_batch_one():
    ins = {k: v.detach() for k, v in _inputs(b=1, d=6, seqlen=15, n=4).items()}
    A_nc = ins["A"].t().contiguous().t()  # same values, transposed strides
    u_nc = ins["u"].transpose(1, 2).contiguous().transpose(1, 2)
    args = dict(D=ins["D"], z=ins["z"], delta_bias=ins["delta_bias"], delta_softplus=True)
    out = selective_scan_fn(u_nc, ins["delta"], A_nc, ins["B"], ins["C"], **args)
    _close(out, selective_scan_ref(ins["u"], ins["delta"], ins["A"], ins["B"], ins["C"], **args))


def test_scan_bad_shapes_raise():
    ins = {k: v.detach() for k, v in _inputs().items()}
    scan = partial(selective_scan_fn, backend="torch")
    with pytest.raises(ValueError, match="delta shape"):
        scan(ins["u"], ins["delta"][:, :, :-1], ins["A"], ins["B"], ins["C"])
    with pytest.raises(ValueError, match="B must be"):
        scan(ins["u"], ins["delta"], ins["A"], ins["B"][:, :-1], ins["C"])
    with pytest.raises(ValueError, match="A must be"):
        scan(ins["u"], ins["delta"], ins["A"][:-1], ins["B"], ins["C"])


def test_scan_backend_argument_checked():
    """An unknown ``backend``, and the fused CPU kernel on non-CPU tensors, raise ValueError."""
    ins = {k: v.detach() for k, v in _inputs().items()}
    args = [ins[k] for k in ("u", "delta", "A", "B", "C")]
    with pytest.raises(ValueError, match="backend must be one of.*'cuda'"):
        selective_scan_fn(*args, backend="cuda")
    meta = [t.to("meta") for t in args]
    with pytest.raises(ValueError, match=r"needs CPU tensors, got tensors on \['meta'\]"):
        selective_scan_fn(*meta, backend="fused")


# --- Mamba mixer -------------------------------------------------------------------------------

def _mamba_ssm_mixer_keys(d_model, d_state=16, d_conv=4, expand=2, dt_rank="auto"):
    """Key -> shape of ``mamba_ssm.modules.mamba_simple.Mamba(...).state_dict()``.

    Taken from the mamba_ssm source.
    """
    d_inner = expand * d_model
    r = math.ceil(d_model / 16) if dt_rank == "auto" else dt_rank
    return {
        "A_log": (d_inner, d_state),
        "D": (d_inner,),
        "in_proj.weight": (2 * d_inner, d_model),
        "conv1d.weight": (d_inner, 1, d_conv),
        "conv1d.bias": (d_inner,),
        "x_proj.weight": (r + 2 * d_state, d_inner),
        "dt_proj.weight": (d_inner, r),
        "dt_proj.bias": (d_inner,),
        "out_proj.weight": (d_model, d_inner),
    }


@pytest.mark.parametrize("kw", [dict(), dict(d_state=64, d_conv=3, expand=3, dt_rank=5)])
def test_mixer_state_dict_matches_mamba_ssm(kw):
    d_model = 40
    m = Mamba(d_model, **kw)
    sd = {k: tuple(v.shape) for k, v in m.state_dict().items()}
    assert sd == _mamba_ssm_mixer_keys(d_model, **kw)
    # round trip into a freshly initialized mixer
    m2 = Mamba(d_model, **kw)
    m2.load_state_dict(m.state_dict(), strict=True)
    x = torch.randn(2, 6, d_model)
    torch.testing.assert_close(m2(x), m(x), rtol=0, atol=0)


def test_mixer_init_as_mamba_ssm():
    m = Mamba(32, d_state=8, dt_min=0.001, dt_max=0.1)
    torch.testing.assert_close(m.A_log, torch.log(torch.arange(1, 9.0)).repeat(64, 1))
    torch.testing.assert_close(m.D, torch.ones(64))
    assert m.A_log._no_weight_decay and m.D._no_weight_decay
    assert m.dt_proj.bias._no_reinit
    dt = F.softplus(m.dt_proj.bias)
    assert (dt >= 0.001 - 1e-6).all() and (dt <= 0.1 + 1e-6).all()
    bound = m.dt_rank**-0.5
    assert m.dt_proj.weight.abs().max() <= bound
    with pytest.raises(ValueError, match="dt_init"):
        Mamba(32, dt_init="bogus")


def _ref_mixer(m: Mamba, h):
    """mamba_ssm's non-fused Mamba.forward, written out, with the reference scan."""
    seqlen = h.shape[1]
    xz = (m.in_proj.weight @ h.reshape(-1, h.shape[-1]).t()).reshape(-1, h.shape[0], seqlen)
    xz = xz.permute(1, 0, 2)  # b d l
    A = -torch.exp(m.A_log.float())
    x, z = xz.chunk(2, dim=1)
    x = F.silu(m.conv1d(x)[..., :seqlen])
    x_dbl = m.x_proj(x.permute(0, 2, 1).reshape(-1, x.shape[1]))
    dt, B, C = torch.split(x_dbl, [m.dt_rank, m.d_state, m.d_state], dim=-1)
    dt = (m.dt_proj.weight @ dt.t()).reshape(-1, h.shape[0], seqlen).permute(1, 0, 2)
    B = B.reshape(h.shape[0], seqlen, -1).permute(0, 2, 1)
    C = C.reshape(h.shape[0], seqlen, -1).permute(0, 2, 1)
    y = selective_scan_ref(x, dt, A, B, C, m.D.float(), z=z, delta_bias=m.dt_proj.bias.float(),
                           delta_softplus=True)
    return m.out_proj(y.permute(0, 2, 1))


def test_mixer_matches_reference_forward_and_backward():
    torch.manual_seed(0)
    m = Mamba(32, d_state=8)
    x = torch.randn(3, 9, 32)
    out = m(x)
    ref = _ref_mixer(m, x)
    assert out.shape == (3, 9, 32)
    _close(out, ref)
    g = torch.autograd.grad(out.square().sum(), list(m.parameters()))
    g_ref = torch.autograd.grad(ref.square().sum(), list(m.parameters()))
    for (name, _), a, b in zip(m.named_parameters(), g, g_ref):
        assert a.abs().sum() > 0, name
        _close(a, b)


@pytest.mark.parametrize("bias", [False, True])
def test_linear_chunk2_matches_linear_then_chunk(bias):
    """in_proj's fused linear + chunk: same values and gradients as ``linear(x).chunk(2, -1)``
    (float64 gradcheck, and only the gradients asked for)."""
    from sureflow_rl.modules.mamba import _linear_chunk2, _LinearChunk2

    torch.manual_seed(0)
    lin = torch.nn.Linear(6, 10, bias=bias).double()
    x = torch.randn(2, 3, 6, dtype=torch.float64, requires_grad=True)
    a, b = _linear_chunk2(x, lin)
    ra, rb = lin(x).chunk(2, dim=-1)
    assert torch.equal(a, ra) and torch.equal(b, rb)
    params = [x, lin.weight] + ([lin.bias] if bias else [])
    loss = (a * torch.arange(5.0, dtype=x.dtype)).sum() + b.square().sum()
    ref_loss = (ra * torch.arange(5.0, dtype=x.dtype)).sum() + rb.square().sum()
    for g, r in zip(torch.autograd.grad(loss, params), torch.autograd.grad(ref_loss, params)):
        _close(g, r, 1e-12)
    assert torch.autograd.gradcheck(
        lambda x, w, *bb: torch.cat(_LinearChunk2.apply(x, w, bb[0] if bb else None), dim=-1),
        (x, lin.weight) + ((lin.bias,) if bias else ()),
    )
    # one output unused, the input frozen: only the weight gradient
    x2 = x.detach()
    a2, _ = _linear_chunk2(x2, lin)
    (gw,) = torch.autograd.grad(a2.sum(), [lin.weight])
    (rw,) = torch.autograd.grad(lin(x2).chunk(2, dim=-1)[0].sum(), [lin.weight])
    _close(gw, rw, 1e-12)
    assert gw[5:].abs().max() == 0


def test_mixer_bad_input_raises():
    m = Mamba(16)
    with pytest.raises(ValueError, match="d_model=16"):
        m(torch.randn(2, 5, 8))
    with pytest.raises(ValueError, match="seqlen"):
        m(torch.randn(5, 16))


# --- backbone ----------------------------------------------------------------------------------

def _mixer_model_keys(d_model, n_layer, d_intermediate, rms_norm=False, **ssm):
    """Keys of mamba_ssm ``MixerModel(...).state_dict()`` minus ``embedding.weight``."""
    keys = {}
    norm = {"weight": (d_model,)} if rms_norm else {"weight": (d_model,), "bias": (d_model,)}
    hidden = (d_intermediate + 127) // 128 * 128
    for i in range(n_layer):
        for k, s in norm.items():
            keys[f"layers.{i}.norm.{k}"] = s
        for k, s in _mamba_ssm_mixer_keys(d_model, **ssm).items():
            keys[f"layers.{i}.mixer.{k}"] = s
        if d_intermediate > 0:
            for k, s in norm.items():
                keys[f"layers.{i}.norm2.{k}"] = s
            keys[f"layers.{i}.mlp.fc1.weight"] = (2 * hidden, d_model)
            keys[f"layers.{i}.mlp.fc2.weight"] = (d_model, hidden)
    for k, s in norm.items():
        keys[f"norm_f.{k}"] = s
    return keys


@pytest.mark.parametrize("d_intermediate,rms_norm", [(0, False), (200, False), (256, True)])
def test_backbone_state_dict_matches_mixer_model(d_intermediate, rms_norm):
    net = MambaBackbone(32, 2, d_intermediate=d_intermediate, ssm_cfg={"d_state": 8},
                        rms_norm=rms_norm)
    sd = {k: tuple(v.shape) for k, v in net.state_dict().items()}
    assert sd == _mixer_model_keys(32, 2, d_intermediate, rms_norm=rms_norm, d_state=8)
    net2 = MambaBackbone(32, 2, d_intermediate=d_intermediate, ssm_cfg={"d_state": 8},
                         rms_norm=rms_norm)
    net2.load_state_dict(net.state_dict(), strict=True)
    x = torch.randn(2, 5, 32)
    torch.testing.assert_close(net2(x), net(x), rtol=0, atol=0)


def test_backbone_init_weights():
    n_layer = 3
    net = MambaBackbone(32, n_layer, d_intermediate=64, ssm_cfg={"d_state": 8})
    for layer in net.layers:
        # kaiming_uniform(a=sqrt(5)) bound = 1/sqrt(fan_in), then / sqrt(2 * n_layer)
        for w in (layer.mixer.out_proj.weight, layer.mlp.fc2.weight):
            bound = 1 / math.sqrt(w.shape[1]) / math.sqrt(2 * n_layer)
            assert w.abs().max() <= bound + 1e-7
            assert w.abs().max() > 0.5 * bound
        assert layer.mixer.conv1d.bias is not None
        dt = F.softplus(layer.mixer.dt_proj.bias)  # kept (_no_reinit), not zeroed
        assert (dt > 5e-4).all()


def test_backbone_pre_norm_residual_semantics():
    torch.manual_seed(0)
    net = MambaBackbone(32, 2, d_intermediate=64, ssm_cfg={"d_state": 8})
    x = torch.randn(2, 6, 32)
    hidden, residual = x, None
    for blk in net.layers:
        residual = hidden if residual is None else hidden + residual
        hidden = blk.mixer(blk.norm(residual))
        residual = hidden + residual
        hidden = blk.mlp(blk.norm2(residual))
    expected = net.norm_f(hidden + residual)
    torch.testing.assert_close(net(x), expected, rtol=0, atol=0)


def test_backbone_grads_reach_all_parameters_and_deterministic():
    torch.manual_seed(0)
    net = MambaBackbone(32, 2, d_intermediate=64, ssm_cfg={"d_state": 8})
    x = torch.randn(3, 15, 32)
    out = net(x)
    assert out.shape == (3, 15, 32)
    out.square().mean().backward()
    for name, p in net.named_parameters():
        assert p.grad is not None and p.grad.abs().sum() > 0, name
    torch.testing.assert_close(net(x), out.detach(), rtol=0, atol=0)
    torch.manual_seed(1)
    a = MambaBackbone(16, 1, ssm_cfg={"d_state": 4})
    torch.manual_seed(1)
    b = MambaBackbone(16, 1, ssm_cfg={"d_state": 4})
    for pa, pb in zip(a.parameters(), b.parameters()):
        torch.testing.assert_close(pa, pb, rtol=0, atol=0)


def test_backbone_bad_input_raises():
    net = MambaBackbone(16, 1, ssm_cfg={"d_state": 4})
    with pytest.raises(ValueError, match="d_model=16"):
        net(torch.randn(2, 5, 12))
    with pytest.raises(ValueError, match="layer"):
        MambaBackbone(16, 1, ssm_cfg={"layer": "Mamba2"})


@pytest.mark.gpu
def test_cuda_kernel_matches_cpu_scan():
    if not torch.cuda.is_available():
        pytest.skip("needs CUDA")
    pytest.importorskip("mamba_ssm")
    ins = {k: v.detach() for k, v in _inputs(b=2, d=16, seqlen=33, n=8).items()}
    keys = ["u", "delta", "A", "B", "C", "D", "z", "delta_bias"]
    cpu = [ins[k].clone().requires_grad_() for k in keys]
    gpu = [ins[k].cuda().requires_grad_() for k in keys]
    out_c = selective_scan_fn(*cpu, delta_softplus=True, backend="torch")
    out_g = selective_scan_fn(*gpu, delta_softplus=True)
    _close(out_g.cpu(), out_c)
    w = torch.randn(out_c.shape)
    g_c = torch.autograd.grad((out_c * w).sum(), cpu)
    g_g = torch.autograd.grad((out_g * w.cuda()).sum(), gpu)
    for a, b in zip(g_g, g_c):
        _close(a.cpu(), b)
