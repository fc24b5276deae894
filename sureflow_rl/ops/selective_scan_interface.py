"""Mamba-1 selective scan (S6) with mamba_ssm's ``selective_scan_fn`` interface.

:func:`selective_scan_fn` runs one of three implementations:

* CUDA tensors, ``mamba_ssm`` installed: mamba_ssm's fused CUDA kernel;
* CPU tensors: :class:`SelectiveScanFused`, a fused C++ kernel with its own backward
  (``sureflow_rl/ops/csrc/selective_scan_cpu.cpp``, built on first use, see
  :mod:`sureflow_rl.ops._cpu_build`), unless it cannot be built (no C++ compiler) or
  ``SUREFLOW_KERNEL_BACKEND=torch``;
* otherwise :class:`~sureflow_rl.ops.selective_scan_torch.SelectiveScanTorch`, the pure-PyTorch
  scan with a hand-written backward.

``backend="fused"`` / ``backend="torch"`` pick one of the last two for a call. The plain
sequential reference is :func:`sureflow_rl.ops.reference.selective_scan_ref`.
"""
from __future__ import annotations

import importlib.util

import torch
import torch.nn.functional as F
from torch import Tensor

from ._common import custom_op, needs_grad, on_cpu, op, sum_groups, with_groups
from ._cpu_build import ScanArgs, Strides, cpu_kernels_available, load_cpu_kernels
from .selective_scan_torch import SelectiveScanTorch

__all__ = ["selective_scan_fn", "selective_scan_dt_proj_fn", "SelectiveScanFused"]

_BACKENDS = (None, "fused", "torch")

_has_mamba_ssm = importlib.util.find_spec("mamba_ssm") is not None
_MAMBA_SSM_FN = None


def _mamba_ssm_selective_scan_fn():
    """Lazily import mamba_ssm's CUDA ``selective_scan_fn``."""
    global _MAMBA_SSM_FN
    if _MAMBA_SSM_FN is None:
        if not _has_mamba_ssm:
            raise ImportError(
                "mamba_ssm is not installed; install it on a CUDA machine with "
                "`pip install mamba-ssm causal-conv1d`"
            )
        from mamba_ssm.ops.selective_scan_interface import selective_scan_fn as _fn

        _MAMBA_SSM_FN = _fn
    return _MAMBA_SSM_FN


def _check_shapes(u: Tensor, delta: Tensor, A: Tensor, B: Tensor, C: Tensor, D, z, delta_bias):
    if u.dim() != 3:
        raise ValueError(f"u must be [batch, dim, seqlen], got shape {tuple(u.shape)}")
    batch, dim, seqlen = u.shape
    if delta is not None and delta.shape != u.shape:
        raise ValueError(f"delta shape {tuple(delta.shape)} must equal u shape {tuple(u.shape)}")
    if A.dim() != 2 or A.shape[0] != dim:
        raise ValueError(f"A must be [dim={dim}, dstate], got shape {tuple(A.shape)}")
    if A.is_complex():
        raise ValueError("complex A is not supported by the CPU selective scan")
    dstate = A.shape[1]
    for name, t in (("B", B), ("C", C)):
        if t.dim() == 3:
            ok = t.shape == (batch, dstate, seqlen)
        elif t.dim() == 4:
            ok = (
                t.shape[0] == batch
                and t.shape[2:] == (dstate, seqlen)
                and t.shape[1] > 0
                and dim % t.shape[1] == 0
            )
        else:
            ok = False
        if not ok:
            raise ValueError(
                f"{name} must be input-dependent [batch={batch}, dstate={dstate}, seqlen={seqlen}] "
                f"or [batch, groups, dstate, seqlen] with dim % groups == 0, "
                f"got shape {tuple(t.shape)}"
            )
    if D is not None and D.shape != (dim,):
        raise ValueError(f"D must be [dim={dim}], got shape {tuple(D.shape)}")
    if delta_bias is not None and delta_bias.shape != (dim,):
        raise ValueError(f"delta_bias must be [dim={dim}], got shape {tuple(delta_bias.shape)}")
    if z is not None and z.shape != u.shape:
        raise ValueError(f"z shape {tuple(z.shape)} must equal u shape {tuple(u.shape)}")


def _to_bgln(X: Tensor, groups: int, dtype: torch.dtype) -> Tensor:
    """[B, N, L] or [B, G', N, L] -> contiguous [B, G, L, N] (G' broadcast to ``groups``)."""
    return with_groups(X, groups).to(dtype).transpose(2, 3).contiguous()


def _ptr(t: Tensor | None) -> int | None:
    return None if t is None else t.data_ptr()


def _strides(t: Tensor | None) -> Strides:
    return Strides(0, 0, 0) if t is None else Strides(*t.stride())


def _empty_bld(batch: int, dim: int, seqlen: int, dtype: torch.dtype) -> Tensor:
    """A [B, D, L] tensor stored as [B, L, D] (the layout ``out_proj`` reads without a copy)."""
    return torch.empty(batch, seqlen, dim, dtype=dtype).transpose(1, 2)


# below this many state updates (B * D * L * N) one thread is faster than starting more
_FUSED_PARALLEL_MIN_WORK = 1 << 18


def _scan_args(u, delta, bias, softplus, A_t, Bm, Cm, D, z, groups, dt_low=None,
               dt_wt=None) -> ScanArgs:
    batch, dim, seqlen = u.shape
    dstate = A_t.shape[0]
    work = batch * dim * seqlen * dstate
    nthreads = torch.get_num_threads() if work >= _FUSED_PARALLEL_MIN_WORK else 1
    args = ScanArgs(
        batch=batch, dim=dim, seqlen=seqlen, dstate=dstate, groups=groups, nthreads=nthreads,
        softplus=int(softplus), u=_ptr(u), su=_strides(u), delta=_ptr(delta),
        sdt=_strides(delta), delta_bias=_ptr(bias), z=_ptr(z), sz=_strides(z), A_t=_ptr(A_t),
        Bm=_ptr(Bm), Cm=_ptr(Cm), Dv=_ptr(D),
    )
    if dt_low is not None:
        args.dt_low, args.sdlb, args.sdll = dt_low.data_ptr(), dt_low.stride(0), dt_low.stride(1)
        args.dt_rank, args.dt_wt = dt_wt.shape[0], dt_wt.data_ptr()
    return args


@custom_op("sureflow::selective_scan_fwd")
def _scan_fwd_op(
    u: Tensor, delta: Tensor | None, delta_bias: Tensor | None, A_t: Tensor, B: Tensor, C: Tensor,
    D: Tensor | None, z: Tensor | None, softplus: bool, groups: int, save_y: bool,
    save_last: bool, dt_low: Tensor | None, dt_wt: Tensor | None,
) -> tuple[Tensor, Tensor, Tensor]:
    """Fused forward on prepared inputs: ``(out, last_state, y_pre)`` (``last_state`` empty unless
    ``save_last``, ``y_pre`` unless ``save_y``). ``delta`` is ``None`` when it is computed in the
    kernel from ``dt_low`` [B, L, R] and ``dt_wt`` [R, D]."""
    batch, dim, seqlen = u.shape
    out = _empty_bld(batch, dim, seqlen, u.dtype)
    # the last state is written only when asked for: its [B, D, N] scatter (stride N per lane)
    # cost ~30 % of the forward at [64, 512, 15] x 64 (one thread)
    last = torch.empty(batch, dim, A_t.shape[0], dtype=u.dtype) if save_last else u.new_empty(0)
    y_pre = _empty_bld(batch, dim, seqlen, u.dtype) if save_y else u.new_empty(0)
    args = _scan_args(u, delta, delta_bias, softplus, A_t, B, C, D, z, groups, dt_low, dt_wt)
    args.out, args.so = out.data_ptr(), _strides(out)
    args.last_state = last.data_ptr() if save_last else None
    if save_y:
        args.y_pre, args.syp = y_pre.data_ptr(), _strides(y_pre)
    load_cpu_kernels().sureflow_scan_fwd(args, int(u.dtype == torch.float64))
    return out, last, y_pre


@_scan_fwd_op.register_fake
def _(u, delta, delta_bias, A_t, B, C, D, z, softplus, groups, save_y, save_last, dt_low, dt_wt):
    batch, dim, seqlen = u.shape
    y_pre = u.new_empty(batch, seqlen, dim).transpose(1, 2) if save_y else u.new_empty(0)
    last = u.new_empty(batch, dim, A_t.shape[0]) if save_last else u.new_empty(0)
    return u.new_empty(batch, seqlen, dim).transpose(1, 2), last, y_pre


@custom_op("sureflow::selective_scan_bwd")
def _scan_bwd_op(
    u: Tensor, delta: Tensor | None, delta_bias: Tensor | None, A_t: Tensor, B: Tensor, C: Tensor,
    D: Tensor | None, z: Tensor | None, y_pre: Tensor | None, dout: Tensor, dlast: Tensor | None,
    softplus: bool, groups: int, dt_low: Tensor | None, dt_wt: Tensor | None,
) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor, Tensor, Tensor, Tensor, Tensor, Tensor]:
    """Fused backward: ``(du, ddelta, dA_t, dB, dC, dD, dz, ddelta_bias, d_dt_low, d_dt_wt)``;
    ``dD`` / ``dz`` / ``ddelta_bias`` are empty when ``D`` / ``z`` / ``delta_bias`` are ``None``,
    ``ddelta`` with a low-rank delta (``dt_low``), the last two without one."""
    batch, dim, seqlen = u.shape
    du = _empty_bld(batch, dim, seqlen, u.dtype)
    lowrank = dt_low is not None
    ddelta = u.new_empty(0) if lowrank else _empty_bld(batch, dim, seqlen, u.dtype)
    d_dt_low = torch.empty(dt_low.shape, dtype=u.dtype) if lowrank else u.new_empty(0)
    d_dt_wt = torch.empty_like(dt_wt) if lowrank else u.new_empty(0)
    dz = u.new_empty(0) if z is None else _empty_bld(batch, dim, seqlen, u.dtype)
    dA_t, dB, dC = torch.empty_like(A_t), torch.empty_like(B), torch.empty_like(C)
    dD = u.new_empty(0) if D is None else torch.empty_like(D)
    dbias = u.new_empty(0) if delta_bias is None else torch.empty_like(delta_bias)
    args = _scan_args(u, delta, delta_bias, softplus, A_t, B, C, D, z, groups, dt_low, dt_wt)
    args.dout, args.sdo, args.dlast = dout.data_ptr(), _strides(dout), _ptr(dlast)
    args.du, args.sdu = du.data_ptr(), _strides(du)
    if lowrank:
        args.d_dt_low, args.d_dt_wt = d_dt_low.data_ptr(), d_dt_wt.data_ptr()
    else:
        args.ddelta, args.sddt = ddelta.data_ptr(), _strides(ddelta)
    if z is not None:
        args.dz, args.sdz = dz.data_ptr(), _strides(dz)
        args.y_pre, args.syp = y_pre.data_ptr(), _strides(y_pre)
    args.dA_t, args.dB, args.dC = dA_t.data_ptr(), dB.data_ptr(), dC.data_ptr()
    args.dD = None if D is None else dD.data_ptr()
    args.ddelta_bias = None if delta_bias is None else dbias.data_ptr()
    load_cpu_kernels().sureflow_scan_bwd(args, int(u.dtype == torch.float64))
    return du, ddelta, dA_t, dB, dC, dD, dz, dbias, d_dt_low, d_dt_wt


@_scan_bwd_op.register_fake
def _(u, delta, delta_bias, A_t, B, C, D, z, y_pre, dout, dlast, softplus, groups, dt_low, dt_wt):
    batch, dim, seqlen = u.shape
    lowrank = dt_low is not None

    def bld():
        return u.new_empty(batch, seqlen, dim).transpose(1, 2)

    return (bld(), u.new_empty(0) if lowrank else bld(), torch.empty_like(A_t),
            torch.empty_like(B), torch.empty_like(C),
            u.new_empty(0) if D is None else torch.empty_like(D),
            u.new_empty(0) if z is None else bld(),
            u.new_empty(0) if delta_bias is None else torch.empty_like(delta_bias),
            u.new_empty(dt_low.shape) if lowrank else u.new_empty(0),
            torch.empty_like(dt_wt) if lowrank else u.new_empty(0))


class SelectiveScanFused(torch.autograd.Function):
    """Selective scan through the fused C++ kernel (forward and backward), CPU tensors only.

    Everything runs in the kernel: ``dt = softplus(delta + delta_bias)`` (torch's threshold-20
    softplus), the recurrence, ``D`` and the ``silu(z)`` gate, and their gradients. Nothing of
    size [B, L, D, N] is stored: the backward recomputes the states of a tile of channels at a
    time, so saved memory is that of the inputs (plus the pre-gate output when ``z`` is given).
    Computes in float64 for float64 inputs, in float32 otherwise (like the PyTorch scan).
    The kernel calls are the custom ops ``torch.ops.sureflow.selective_scan_{fwd,bwd}``, so the
    function traces under ``torch.compile(fullgraph=True)``.

    With ``dt_low`` [B, L, R] and ``dt_weight`` [D, R] (``delta`` then ``None``) the kernel also
    computes ``delta = (dt_low @ dt_weight.T).transpose(1, 2)`` (Mamba's ``dt_proj``) per block
    and returns the gradients of ``dt_low`` and ``dt_weight``: ``delta`` and its gradient, two
    [B, D, L] tensors, are never materialized (``groups`` must be 1 then).
    """

    @staticmethod
    def run(u, delta, A, B, C, D, z, delta_bias, delta_softplus, groups, return_last_state=True,
            dt_low=None, dt_weight=None, save_for_backward=False):
        """The forward on its own: ``(out, last_state, saved)``, ``saved`` the tensors the
        backward needs (``None`` unless ``save_for_backward``). Called directly when no
        gradient is needed (no autograd bookkeeping)."""
        cdtype = torch.float64 if u.dtype == torch.float64 else torch.float32
        # the kernel reads any strides (sliced, chunked and broadcast views): no copies
        u_ = u.to(cdtype)
        delta_ = None if delta is None else delta.to(cdtype)
        if dt_low is not None:
            if groups != 1:
                raise ValueError(f"a low-rank delta (dt_low) needs groups == 1, got {groups}")
            dt_low_ = dt_low.to(cdtype)
            if dt_low_.stride(2) != 1:
                dt_low_ = dt_low_.contiguous()
            dt_wt = dt_weight.to(cdtype).t().contiguous()  # [R, D]: lane loads over channels
        else:
            dt_low_ = dt_wt = None
        bias_ = None if delta_bias is None else delta_bias.to(cdtype).contiguous()
        A_t = A.to(cdtype).t().contiguous()  # [N, D]: lane loads over channels
        B_ = _to_bgln(B, groups, cdtype)  # [B, G, L, N]
        C_ = _to_bgln(C, groups, cdtype)
        D_ = None if D is None else D.to(cdtype).contiguous()
        z_ = None if z is None else z.to(cdtype)
        # y before the z gate is kept for dz in the backward
        out, last, y_pre = op(_scan_fwd_op)(
            u_, delta_, bias_, A_t, B_, C_, D_, z_, bool(delta_softplus), int(groups),
            save_for_backward and z is not None, bool(return_last_state), dt_low_, dt_wt,
        )
        saved = None
        if save_for_backward:
            saved = (u_, delta_, bias_, A_t, B_, C_, D_, z_, y_pre if z is not None else None,
                     dt_low_, dt_wt)
        return out.to(u.dtype), last, saved

    @staticmethod
    def forward(ctx, u, delta, A, B, C, D, z, delta_bias, delta_softplus, groups,
                return_last_state=True, dt_low=None, dt_weight=None):
        needs_grad = any(ctx.needs_input_grad[:8]) or any(ctx.needs_input_grad[11:13])
        out, last, saved = SelectiveScanFused.run(
            u, delta, A, B, C, D, z, delta_bias, delta_softplus, groups, return_last_state,
            dt_low, dt_weight, save_for_backward=needs_grad,
        )
        ctx.set_materialize_grads(False)
        if not return_last_state:
            ctx.mark_non_differentiable(last)  # an empty placeholder
        if needs_grad:
            ctx.save_for_backward(*saved, A, B, C, D, z)
            ctx.groups = groups
            ctx.delta_softplus = delta_softplus
            ctx.dtypes = (
                u.dtype,
                None if delta is None else delta.dtype,
                None if delta_bias is None else delta_bias.dtype,
                None if dt_low is None else (dt_low.dtype, dt_weight.dtype),
            )
        return out, last

    @staticmethod
    def backward(ctx, dout, dlast):
        (u_, delta_, bias_, A_t, B_, C_, D_, z_, y_pre, dt_low_, dt_wt, A, B, C, D,
         z) = ctx.saved_tensors
        cdtype = u_.dtype
        dout = torch.zeros_like(u_) if dout is None else dout.to(cdtype)
        dlast = None if dlast is None else dlast.to(cdtype).contiguous()
        du, ddelta, dA_t, dB, dC, dD, dz, dbias, d_dt_low, d_dt_wt = op(_scan_bwd_op)(
            u_, delta_, bias_, A_t, B_, C_, D_, z_, y_pre, dout, dlast,
            bool(ctx.delta_softplus), int(ctx.groups), dt_low_, dt_wt,
        )
        u_dtype, delta_dtype, bias_dtype, lowrank_dtypes = ctx.dtypes
        return (
            du.to(u_dtype),
            None if delta_ is None else ddelta.to(delta_dtype),
            dA_t.t().to(A.dtype),
            sum_groups(dB.transpose(2, 3), B),
            sum_groups(dC.transpose(2, 3), C),
            None if D is None else dD.to(D.dtype),
            None if z is None else dz.to(z.dtype),
            None if bias_ is None else dbias.to(bias_dtype),
            None,
            None,
            None,
            None if dt_low_ is None else d_dt_low.to(lowrank_dtypes[0]),
            None if dt_low_ is None else d_dt_wt.t().to(lowrank_dtypes[1]),
        )


def _apply_fused(*args):
    """``SelectiveScanFused.apply(*args)``, or its forward alone when no gradient can be asked
    for: no autograd node (batch-1 sampling calls it ten times per velocity step)."""
    if needs_grad(args):
        return SelectiveScanFused.apply(*args)
    out, last, _ = SelectiveScanFused.run(*args)
    return out, last


def _groups(B: Tensor, C: Tensor) -> int:
    return max(B.shape[1] if B.dim() == 4 else 1, C.shape[1] if C.dim() == 4 else 1)


def _use_fused(backend: str | None, tensors) -> bool:
    """Whether a call with ``backend`` on ``tensors`` runs the fused CPU kernel."""
    if backend not in _BACKENDS:
        raise ValueError(f"backend must be one of {_BACKENDS}, got {backend!r}")
    if backend == "torch":
        return False
    cpu = on_cpu(tensors)
    if backend == "fused":
        if not cpu:
            devices = sorted({str(t.device) for t in tensors if t is not None})
            raise ValueError(f"the fused CPU scan needs CPU tensors, got tensors on {devices}")
        return True
    return cpu and cpu_kernels_available()


def selective_scan_fn(
    u: Tensor,
    delta: Tensor,
    A: Tensor,
    B: Tensor,
    C: Tensor,
    D: Tensor | None = None,
    z: Tensor | None = None,
    delta_bias: Tensor | None = None,
    delta_softplus: bool = False,
    return_last_state: bool = False,
    *,
    backend: str | None = None,
):
    """Selective scan with mamba_ssm's ``selective_scan_ref`` semantics.

    ``h_t = exp(dt_t A) h_{t-1} + dt_t u_t B_t``, ``y_t = <h_t, C_t> + D u_t``,
    ``out = y * silu(z)`` with ``dt = softplus(delta + delta_bias)`` (softplus only if
    ``delta_softplus``).

    Args:
        u: input, [B, D, L].
        delta: time step (before bias / softplus), [B, D, L].
        A: state matrix (diagonal per channel), [D, N], real.
        B: input-dependent input matrix, [B, N, L] or [B, G, N, L] (D % G == 0).
        C: input-dependent output matrix, [B, N, L] or [B, G, N, L].
        D: skip connection, [D].
        z: gate, [B, D, L].
        delta_bias: added to ``delta``, [D].
        delta_softplus: apply softplus to ``delta + delta_bias``.
        return_last_state: also return the final state [B, D, N] (as in mamba_ssm, its
            gradient is propagated on CPU but not by the mamba_ssm CUDA kernel).
        backend: ``None`` (mamba_ssm for CUDA tensors when installed, the fused kernel for CPU
            tensors when available, else the PyTorch scan), ``"fused"`` (the fused CPU kernel,
            whatever ``SUREFLOW_KERNEL_BACKEND`` says; raises
            :class:`~sureflow_rl.ops.CPUKernelsUnavailable` when it cannot be built) or
            ``"torch"`` (the PyTorch scan, any device).

    Returns:
        ``out`` [B, D, L] (in ``u``'s dtype), or ``(out, last_state)``.

    Raises:
        ValueError: bad shapes, an unknown ``backend``, or ``"fused"`` with non-CPU tensors.

    Examples:
        >>> import torch
        >>> u, dt = torch.randn(2, 8, 5), torch.randn(2, 8, 5)
        >>> A = -torch.rand(8, 4)
        >>> Bm, Cm = torch.randn(2, 4, 5), torch.randn(2, 4, 5)
        >>> selective_scan_fn(u, dt, A, Bm, Cm, delta_softplus=True).shape
        torch.Size([2, 8, 5])
        >>> ref = selective_scan_fn(u, dt, A, Bm, Cm, delta_softplus=True, backend="torch")
        >>> torch.allclose(selective_scan_fn(u, dt, A, Bm, Cm, delta_softplus=True), ref,
        ...                atol=1e-5)
        True
    """
    if backend is None and u.is_cuda and _has_mamba_ssm:
        return _mamba_ssm_selective_scan_fn()(
            u, delta, A, B, C, D, z, delta_bias, delta_softplus, return_last_state
        )
    tensors = (u, delta, A, B, C, D, z, delta_bias)
    fused = _use_fused(backend, tensors)
    _check_shapes(*tensors)
    args = (*tensors, bool(delta_softplus), _groups(B, C))
    if fused:
        out, last_state = _apply_fused(*args, bool(return_last_state))
    else:
        out, last_state = SelectiveScanTorch.apply(*args)
    return (out, last_state) if return_last_state else out


def selective_scan_dt_proj_fn(
    u: Tensor,
    dt: Tensor,
    dt_proj_weight: Tensor,
    A: Tensor,
    B: Tensor,
    C: Tensor,
    D: Tensor | None = None,
    z: Tensor | None = None,
    delta_bias: Tensor | None = None,
    delta_softplus: bool = False,
    return_last_state: bool = False,
    *,
    backend: str | None = None,
):
    """:func:`selective_scan_fn` with ``delta = (dt @ dt_proj_weight.T).transpose(1, 2)``.

    Mamba's ``dt_proj`` (without its bias, which is ``delta_bias``) in front of the scan. On the
    fused CPU path (and ``B`` / ``C`` without groups) the kernel computes ``delta`` per channel
    block and the gradients of ``dt`` and ``dt_proj_weight`` itself, so neither ``delta`` nor its
    gradient (two [B, D, L] tensors) is materialized and the two skinny GEMMs of ``dt_proj``'s
    backward disappear. Elsewhere ``delta`` is computed with ``F.linear`` and passed on.

    Args:
        u: [B, D, L].
        dt: low-rank time step, [B, L, R] (the ``dt_rank`` columns of ``x_proj``'s output).
        dt_proj_weight: [D, R].
        A, B, C, D, z, delta_bias, delta_softplus, return_last_state, backend: as
            :func:`selective_scan_fn`.

    Examples:
        >>> import torch
        >>> u, dt, W = torch.randn(2, 8, 5), torch.randn(2, 5, 3), torch.randn(8, 3)
        >>> A, Bm, Cm = -torch.rand(8, 4), torch.randn(2, 4, 5), torch.randn(2, 4, 5)
        >>> ref = selective_scan_fn(u, (dt @ W.T).transpose(1, 2), A, Bm, Cm, delta_softplus=True)
        >>> out = selective_scan_dt_proj_fn(u, dt, W, A, Bm, Cm, delta_softplus=True)
        >>> torch.allclose(out, ref, atol=1e-5)
        True
    """
    if u.dim() != 3:
        raise ValueError(f"u must be [batch, dim, seqlen], got shape {tuple(u.shape)}")
    batch, dim, seqlen = u.shape
    if dt_proj_weight.dim() != 2 or dt_proj_weight.shape[0] != dim:
        raise ValueError(
            f"dt_proj_weight must be [dim={dim}, dt_rank], got shape {tuple(dt_proj_weight.shape)}"
        )
    rank = dt_proj_weight.shape[1]
    if dt.shape != (batch, seqlen, rank):
        raise ValueError(
            f"dt must be [batch={batch}, seqlen={seqlen}, dt_rank={rank}], "
            f"got shape {tuple(dt.shape)}"
        )
    tensors = (u, dt, dt_proj_weight, A, B, C, D, z, delta_bias)
    if _groups(B, C) == 1 and _use_fused(backend, tensors):
        _check_shapes(u, None, A, B, C, D, z, delta_bias)
        out, last_state = _apply_fused(
            u, None, A, B, C, D, z, delta_bias, bool(delta_softplus), 1,
            bool(return_last_state), dt, dt_proj_weight,
        )
        return (out, last_state) if return_last_state else out
    delta = F.linear(dt, dt_proj_weight).transpose(1, 2)
    return selective_scan_fn(
        u, delta, A, B, C, D, z, delta_bias, delta_softplus, return_last_state, backend=backend
    )
