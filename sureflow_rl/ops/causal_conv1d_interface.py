"""Depthwise causal conv1d (Mamba's short convolution) with ``causal_conv1d``'s interface.

:func:`causal_conv1d_fn` dispatches to the ``causal_conv1d`` CUDA kernel for CUDA tensors when
that package is installed, to :class:`CausalConv1dFused`, a fused C++ kernel with its own backward,
for CPU tensors (``sureflow_rl/ops/csrc/causal_conv1d_cpu.cpp``, built with the fused selective
scan, see :mod:`sureflow_rl.ops._cpu_build`), and to
:func:`~sureflow_rl.ops.reference.causal_conv1d_ref` (a grouped ``F.conv1d``) everywhere else or
with ``SUREFLOW_KERNEL_BACKEND=torch``.
"""
from __future__ import annotations

import importlib.util

import torch
from torch import Tensor

from ._common import custom_op, needs_grad, op
from ._cpu_build import ConvArgs, cpu_kernels_available, load_cpu_kernels
from .reference import _check_conv, causal_conv1d_ref

__all__ = ["causal_conv1d_fn", "causal_conv1d_fn_pair", "CausalConv1dFused"]

_has_causal_conv1d = importlib.util.find_spec("causal_conv1d") is not None


def _channel_contiguous(x: Tensor, dtype: torch.dtype) -> Tensor:
    """``x`` [B, D, L] in ``dtype`` with channel stride 1 (copies only when needed)."""
    x = x.to(dtype)
    if x.stride(1) != 1 or x.stride(2) < x.shape[1]:
        x = x.transpose(1, 2).contiguous().transpose(1, 2)
    return x


@custom_op("sureflow::causal_conv1d_fwd")
def _conv_fwd_op(x: Tensor, weight: Tensor, bias: Tensor | None, silu: bool) -> Tensor:
    """Fused forward on prepared inputs: [B, D, L] output stored as [B, L, D]."""
    batch, dim, seqlen = x.shape
    out = torch.empty(batch, seqlen, dim, dtype=x.dtype)
    args = _conv_args(x, weight, bias, silu)
    args.out = out.data_ptr()
    load_cpu_kernels().sureflow_conv_fwd(args, int(x.dtype == torch.float64))
    return out.transpose(1, 2)


@_conv_fwd_op.register_fake
def _(x, weight, bias, silu):
    batch, dim, seqlen = x.shape
    return x.new_empty(batch, seqlen, dim).transpose(1, 2)


@custom_op("sureflow::causal_conv1d_bwd")
def _conv_bwd_op(
    x: Tensor, weight: Tensor, bias: Tensor | None, dout: Tensor, dout2: Tensor | None, silu: bool
) -> tuple[Tensor, Tensor, Tensor]:
    """Fused backward: ``(dx, dweight, dbias)`` (``dbias`` empty without a bias) for the output
    gradient ``dout`` (``+ dout2``, summed in the kernel, when given)."""
    batch, dim, seqlen = x.shape
    dx = torch.empty(batch, seqlen, dim, dtype=x.dtype)
    dw = torch.empty_like(weight)
    db = x.new_empty(0) if bias is None else torch.empty_like(bias)
    args = _conv_args(x, weight, bias, silu)
    args.dout, args.sdb, args.sdl = dout.data_ptr(), dout.stride(0), dout.stride(2)
    if dout2 is not None:
        args.dout2, args.sd2b, args.sd2l = dout2.data_ptr(), dout2.stride(0), dout2.stride(2)
    args.dx, args.dw = dx.data_ptr(), dw.data_ptr()
    args.dbias = None if bias is None else db.data_ptr()
    load_cpu_kernels().sureflow_conv_bwd(args, int(x.dtype == torch.float64))
    return dx.transpose(1, 2), dw, db


@_conv_bwd_op.register_fake
def _(x, weight, bias, dout, dout2, silu):
    batch, dim, seqlen = x.shape
    db = x.new_empty(0) if bias is None else torch.empty_like(bias)
    return x.new_empty(batch, seqlen, dim).transpose(1, 2), torch.empty_like(weight), db


class CausalConv1dFused(torch.autograd.Function):
    """Depthwise causal conv1d + optional SiLU through the fused C++ kernel (CPU tensors).

    Outputs are [B, D, L] views of [B, L, D] memory (what the following ``x_proj`` reads without
    a copy). Computes in float64 for float64 inputs, in float32 otherwise. The kernel calls are
    the custom ops ``torch.ops.sureflow.causal_conv1d_{fwd,bwd}`` (traceable by torch.compile).

    With ``pair=True`` the output is returned twice (the second a view of the first), for two
    consumers: their gradients then reach the backward separately and the kernel sums them while
    reading, instead of autograd adding them in a separate pass (see :func:`causal_conv1d_fn_pair`).
    """

    @staticmethod
    def run(x, weight, bias, silu):
        """The forward on its own: ``(out, saved)`` (called directly when no gradient is
        needed)."""
        cdtype = torch.float64 if x.dtype == torch.float64 else torch.float32
        x_ = _channel_contiguous(x, cdtype)
        w_ = weight.to(cdtype).contiguous()
        b_ = None if bias is None else bias.to(cdtype).contiguous()
        return op(_conv_fwd_op)(x_, w_, b_, bool(silu)).to(x.dtype), (x_, w_, b_)

    @staticmethod
    def forward(ctx, x, weight, bias, silu, pair=False):
        out, (x_, w_, b_) = CausalConv1dFused.run(x, weight, bias, silu)
        ctx.set_materialize_grads(False)
        if any(ctx.needs_input_grad[:3]):
            ctx.save_for_backward(x_, w_, b_)
            ctx.silu = silu
            ctx.dtypes = (x.dtype, weight.dtype, None if bias is None else bias.dtype)
        return (out, out.view(out.shape)) if pair else out

    @staticmethod
    def backward(ctx, dout, dout2=None):
        x_, w_, b_ = ctx.saved_tensors
        if dout is None:
            dout, dout2 = dout2, None
        if dout is None:
            return None, None, None, None, None
        dout = _channel_contiguous(dout, x_.dtype)
        dout2 = None if dout2 is None else _channel_contiguous(dout2, x_.dtype)
        dx, dw, db = op(_conv_bwd_op)(x_, w_, b_, dout, dout2, bool(ctx.silu))
        x_dtype, w_dtype, b_dtype = ctx.dtypes
        return (
            dx.to(x_dtype),
            dw.to(w_dtype),
            None if b_ is None else db.to(b_dtype),
            None,
            None,
        )


def _conv_args(x: Tensor, w: Tensor, b: Tensor | None, silu: bool) -> ConvArgs:
    batch, dim, seqlen = x.shape
    # below ~64K outputs one thread is faster than starting more
    nthreads = torch.get_num_threads() if batch * dim * seqlen >= (1 << 16) else 1
    return ConvArgs(
        batch=batch, dim=dim, seqlen=seqlen, width=w.shape[1], silu=int(silu),
        nthreads=nthreads, x=x.data_ptr(), sxb=x.stride(0), sxl=x.stride(2), w=w.data_ptr(),
        bias=None if b is None else b.data_ptr(),
    )


def causal_conv1d_fn(
    x: Tensor, weight: Tensor, bias: Tensor | None = None, activation: str | None = None
) -> Tensor:
    """Depthwise causal conv1d, ``causal_conv1d.causal_conv1d_fn`` semantics.

    Args:
        x: [B, D, L].
        weight: [D, width] (``conv1d.weight`` of shape [D, 1, width] squeezed).
        bias: [D] or ``None``.
        activation: ``None`` or ``"silu"`` / ``"swish"``.

    Returns:
        [B, D, L], ``x``'s dtype.

    Examples:
        >>> import torch
        >>> x, w = torch.randn(2, 8, 5), torch.randn(8, 4)
        >>> out = causal_conv1d_fn(x, w, torch.zeros(8), activation="silu")
        >>> torch.allclose(out, causal_conv1d_ref(x, w, torch.zeros(8), "silu"), atol=1e-5)
        True
    """
    _check_conv(x, weight, bias, activation)
    if x.is_cuda and _has_causal_conv1d:
        from causal_conv1d import causal_conv1d_fn as _cuda_fn

        return _cuda_fn(x, weight, bias, activation=activation)
    tensors = (x, weight) if bias is None else (x, weight, bias)
    if all(t.device.type == "cpu" for t in tensors) and cpu_kernels_available():
        silu = activation in ("silu", "swish")
        if needs_grad(tensors):
            return CausalConv1dFused.apply(x, weight, bias, silu)
        return CausalConv1dFused.run(x, weight, bias, silu)[0]
    return causal_conv1d_ref(x, weight, bias, activation)


def causal_conv1d_fn_pair(
    x: Tensor, weight: Tensor, bias: Tensor | None = None, activation: str | None = None
) -> tuple[Tensor, Tensor]:
    """:func:`causal_conv1d_fn` for an output with two consumers: returns it twice.

    Inside the Mamba mixer the convolution's output feeds both ``x_proj`` and the scan. On the
    fused CPU path the two returned tensors are aliases whose gradients the backward kernel sums
    while reading them (autograd would otherwise add them in a separate pass over [B, D, L]
    first); elsewhere the same tensor is returned twice.

    Examples:
        >>> import torch
        >>> x, w = torch.randn(2, 8, 5), torch.randn(8, 4)
        >>> a, b = causal_conv1d_fn_pair(x, w, activation="silu")
        >>> torch.equal(a, b)
        True
    """
    _check_conv(x, weight, bias, activation)
    tensors = (x, weight) if bias is None else (x, weight, bias)
    cpu = all(t.device.type == "cpu" for t in tensors)
    if cpu and needs_grad(tensors) and cpu_kernels_available():
        return CausalConv1dFused.apply(x, weight, bias, activation in ("silu", "swish"), True)
    out = causal_conv1d_fn(x, weight, bias, activation)
    return out, out
