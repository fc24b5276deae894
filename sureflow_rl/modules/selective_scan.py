"""Mamba-1 selective scan (S6) with mamba_ssm's ``selective_scan_fn`` interface.

On CUDA, when ``mamba_ssm`` is installed, :func:`selective_scan_fn` dispatches to its fused kernel.
On the CPU it runs :class:`SelectiveScanFused`, a fused C++ kernel with its own backward
(``sureflow_rl/csrc/selective_scan_cpu.cpp``, built on first use, see
:mod:`sureflow_rl.modules._cpu_ext`). Where that cannot be built (no C++ compiler), or on other
devices, or with ``SUREFLOW_SCAN_BACKEND=torch``, it runs :class:`SelectiveScanCPU`, a
pure-PyTorch ``torch.autograd.Function`` (the reference the fused kernel is tested against).

Why hand-written: no well-kept CPU library provides a fused Mamba-1 scan with a backward.
``mamba_ssm`` / ``causal_conv1d`` are CUDA-only; ``mambapy.pscan`` materializes several
``[B, L, D, N]`` tensors and a Blelloch tree (padded to a power of two), and a per-step loop under
autograd records ~10 autograd nodes (and as many fresh ``[B, D, N]`` tensors) per time step.

The fused kernel never stores anything of size ``[B, L, D, N]`` (see the design notes at the top of
the C++ file and ``docs/benchmarks.md``). The PyTorch scan (memory-bound, so it minimizes full
passes over ``[L, B, D, N]`` data and the number of Python-level ops):

* forward: ``exp(dt A)`` for all steps in two kernels, then the recurrence with two kernels per
  step writing into preallocated, reused buffers; ``y_t = <h_t, C_t>`` for all steps as one
  batched matmul after the loop (from ``w_t = dA_t h_{t-1}``, the only state that is stored);
* backward: the adjoint recurrence ``g_t = exp(dt_{t+1} A) g_{t+1} + dy_t C_t`` in reverse time
  with one in-place kernel per step, then ``dB, dC, d(dt u)`` and ``d(dt), dA`` (through
  ``X_t = g_t * w_t``) as batched matmuls (BLAS-strided views, no copies).
"""
from __future__ import annotations

import importlib.util
import logging
import math
import os
import threading

import torch
import torch.nn.functional as F
from torch import Tensor

from . import _cpu_ext

__all__ = [
    "selective_scan_fn",
    "selective_scan_dt_proj_fn",
    "selective_scan_cpu",
    "selective_scan_fused",
    "fused_scan_available",
    "SelectiveScanCPU",
    "SelectiveScanFused",
    "set_scan_workspace_limit",
]

logger = logging.getLogger(__name__)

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


class _Workspace:
    """Pool of large flat buffers reused across calls (for the [L, B, D, N] scan buffers).

    Why: first-touch page faults of a freshly ``mmap``-ed buffer (glibc serves every allocation
    above 32 MB that way) cost several times one pass over it on the CPUs this was measured on, and
    the scan allocates three such buffers per call. A buffer is handed out again only when no
    tensor other than the pool references its storage (so tensors saved for a ``retain_graph``
    backward are never overwritten). At most ``max_bytes`` are kept; beyond that buffers are plain
    allocations freed as usual.
    """

    def __init__(self, max_bytes: int):
        self.max_bytes = max_bytes
        self._bufs: list[Tensor] = []
        self._lock = threading.Lock()

    _can_pool = hasattr(torch._C, "_storage_Use_Count")

    @staticmethod
    def _is_free(buf: Tensor) -> bool:
        # the pool's own reference + the temporary storage object created by this call
        return torch._C._storage_Use_Count(buf.untyped_storage()._cdata) <= 2

    def empty(self, shape, dtype: torch.dtype, device: torch.device) -> Tensor:
        numel = math.prod(shape)
        if not self._can_pool or self.max_bytes <= 0 or numel * dtype.itemsize < (1 << 20):
            return torch.empty(shape, dtype=dtype, device=device)
        with self._lock:
            for i, buf in enumerate(self._bufs):
                if (
                    buf.dtype == dtype
                    and buf.device == device
                    and numel <= buf.numel() <= 2 * numel
                    and self._is_free(buf)
                ):
                    self._bufs.append(self._bufs.pop(i))  # most recently used last
                    return buf[:numel].view(shape)
            buf = torch.empty(numel, dtype=dtype, device=device)
            self._bufs.append(buf)
            total = sum(b.numel() * b.dtype.itemsize for b in self._bufs)
            while total > self.max_bytes and len(self._bufs) > 1:
                # drop the least recently used (if still in use, its users keep it alive)
                old = self._bufs.pop(0)
                total -= old.numel() * old.dtype.itemsize
            return buf.view(shape)

    def clear(self) -> None:
        with self._lock:
            self._bufs.clear()


_WORKSPACE = _Workspace(int(os.environ.get("SUREFLOW_SCAN_WORKSPACE_BYTES", 4 << 30)))


def set_scan_workspace_limit(max_bytes: int) -> None:
    """Set how many bytes of scan buffers are kept for reuse (0 disables the pool).

    Examples:
        >>> set_scan_workspace_limit(4 << 30)  # the default
    """
    _WORKSPACE.max_bytes = int(max_bytes)
    if max_bytes <= 0:
        _WORKSPACE.clear()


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


def _with_groups(X: Tensor, groups: int) -> Tensor:
    """B or C, [B, N, L] or [B, G', N, L] -> [B, groups, N, L] (G' broadcast to ``groups``)."""
    if X.dim() == 3:
        X = X.unsqueeze(1)
    if X.shape[1] != groups:
        X = X.repeat_interleave(groups // X.shape[1], dim=1)
    return X


def _sum_groups(dX: Tensor, X: Tensor) -> Tensor:
    """Gradient [B, G, N, L] of ``_with_groups(X, G)`` -> gradient of ``X`` (layout and dtype)."""
    batch, G, dstate, seqlen = dX.shape
    if X.dim() == 3:
        dX = dX.sum(1)
    elif X.shape[1] != G:
        dX = dX.reshape(batch, X.shape[1], G // X.shape[1], dstate, seqlen).sum(2)
    return dX.to(X.dtype)


def _to_lbgn(X: Tensor, groups: int) -> Tensor:
    """[B, N, L] or [B, G, N, L] -> contiguous [L, B, G, N] (G broadcast to ``groups``)."""
    return _with_groups(X, groups).permute(3, 0, 1, 2).contiguous()


class SelectiveScanCPU(torch.autograd.Function):
    """Selective scan with a hand-written backward (see module docstring for the why).

    Shapes inside: K = L * B "time-batch" rows, channels D viewed as [G, H] for B/C groups.
    Saved for backward (when any input needs a gradient): ``dA = exp(dt A)`` and
    ``w_t = dA_t * h_{t-1}`` as [L, B, D, N] (``h_t = w_t + dt_t u_t B_t`` is never stored).
    """

    @staticmethod
    def forward(ctx, u, delta, A, B, C, D, z, delta_bias, delta_softplus, groups):
        batch, dim, seqlen = u.shape
        dstate = A.shape[1]
        G = groups
        H = dim // G
        cdtype = torch.float64 if u.dtype == torch.float64 else torch.float32
        u_ = u.to(cdtype)
        dt_raw = delta.to(cdtype)
        if delta_bias is not None:
            dt_raw = dt_raw + delta_bias.to(cdtype)[:, None]
        dt = F.softplus(dt_raw) if delta_softplus else dt_raw
        A_ = A.to(cdtype)
        # time-major layouts so each step reads contiguous memory
        dtL = dt.permute(2, 0, 1).contiguous()  # [L, B, D]
        uL = u_.permute(2, 0, 1)
        dtuL = (dtL * uL).contiguous()  # [L, B, D]
        BL = _to_lbgn(B.to(cdtype), G)  # [L, B, G, N]
        CL = _to_lbgn(C.to(cdtype), G)
        needs_grad = any(ctx.needs_input_grad[:8])
        ctx.set_materialize_grads(False)

        dtL4 = dtL.view(seqlen, batch, G, H, 1)
        dtuL4 = dtuL.view(seqlen, batch, G, H, 1)
        BL5 = BL.view(seqlen, batch, G, 1, dstate)
        A4 = A_.reshape(G, H, dstate)
        h = u_.new_zeros(batch, G, H, dstate)
        # dA for all steps in two big kernels (fewer Python ops than per step)
        dA = _WORKSPACE.empty((seqlen, batch, G, H, dstate), cdtype, u.device)
        torch.mul(dtL4, A4, out=dA)  # [L, B, G, H, N]
        dA.exp_()
        # recurrence, two in-place kernels per step: w_t = dA_t h_{t-1}; h_t = w_t + dtu_t B_t
        W = _WORKSPACE.empty(dA.shape, cdtype, u.device)
        for t in range(seqlen):
            torch.mul(dA[t], h, out=W[t])
            torch.addcmul(W[t], dtuL4[t], BL5[t], out=h)
        # y_t = <h_t, C_t> = <w_t, C_t> + dtu_t <B_t, C_t>, one batched matmul for all steps
        K = seqlen * batch * G
        Wk = W.view(K, H, dstate)
        y = torch.bmm(CL.view(K, 1, dstate), Wk.transpose(1, 2)).view(seqlen, batch, G, H)
        BC = (BL * CL).sum(-1, keepdim=True)  # [L, B, G, 1]
        y.addcmul_(dtuL.view(seqlen, batch, G, H), BC)
        y = y.view(seqlen, batch, dim).permute(1, 2, 0)  # [B, D, L]
        out = y if D is None else torch.addcmul(y, u_, D.to(cdtype)[:, None])
        out_z = out * F.silu(z.to(cdtype)) if z is not None else out
        last_state = h.view(batch, dim, dstate)
        if needs_grad:
            ctx.save_for_backward(u, delta, A, B, C, D, z, delta_bias, dt_raw, dA, W, out)
            ctx.delta_softplus = delta_softplus
            ctx.groups = G
        return out_z.to(u.dtype), last_state

    @staticmethod
    def backward(ctx, dout, dlast):
        u, delta, A, B, C, D, z, delta_bias, dt_raw, dA, W, out = ctx.saved_tensors
        batch, dim, seqlen = u.shape
        dstate = A.shape[1]
        G = ctx.groups
        H = dim // G
        K = seqlen * batch * G
        cdtype = dA.dtype
        dout = torch.zeros_like(out) if dout is None else dout.to(cdtype)
        u_ = u.to(cdtype)
        dt = F.softplus(dt_raw) if ctx.delta_softplus else dt_raw

        dz = None
        if z is not None:
            z_ = z.to(cdtype)
            sz = torch.sigmoid(z_)
            silu_z = z_ * sz
            # d silu(z)/dz = sigmoid(z) * (1 + z * (1 - sigmoid(z)))
            dz = dout * out * sz * (1 + z_ * (1 - sz))
            dout = dout * silu_z  # grad of (y + D u)
        dD = (dout * u_).sum((0, 2)) if D is not None else None
        du = dout * D.to(cdtype)[:, None] if D is not None else torch.zeros_like(u_)

        dtL = dt.permute(2, 0, 1).contiguous()  # [L, B, D]
        uL = u_.permute(2, 0, 1)
        dtuL = (dtL * uL).contiguous()
        BL = _to_lbgn(B.to(cdtype), G)  # [L, B, G, N]
        CL = _to_lbgn(C.to(cdtype), G)
        dyL = dout.permute(2, 0, 1).contiguous()  # [L, B, D]
        dyL4 = dyL.view(seqlen, batch, G, H, 1)
        CL5 = CL.view(seqlen, batch, G, 1, dstate)

        # adjoint recurrence in reverse time: g_t = dA_{t+1} g_{t+1} + dy_t C_t
        # (all dy_t C_t in one kernel, then one in-place kernel per step)
        Gs = _WORKSPACE.empty(dA.shape, cdtype, dA.device)
        torch.mul(dyL4, CL5, out=Gs)
        if dlast is not None:  # last_state = h_{L-1}: its gradient enters the recurrence there
            Gs[-1].add_(dlast.to(cdtype).view(batch, G, H, dstate))
        for t in range(seqlen - 2, -1, -1):
            Gs[t].addcmul_(dA[t + 1], Gs[t + 1])

        Gk = Gs.view(K, H, dstate)
        Wk = W.view(K, H, dstate)
        dtuK = dtuL.view(K, 1, H)
        # dB_t = sum_d g_t dtu_t ; d(dtu)_t = sum_n g_t B_t ; dC_t = sum_d h_t dy_t
        dB = torch.bmm(dtuK, Gk).view(seqlen, batch, G, dstate)
        # row-vector x transposed matrix (measured faster here than matrix x column-vector)
        ddtu = torch.bmm(BL.view(K, 1, dstate), Gk.transpose(1, 2)).view(seqlen, batch, dim)
        dyK = dyL.view(K, 1, H)
        dC = torch.bmm(dyK, Wk).view(seqlen, batch, G, dstate)
        dydtu = (dyL * dtuL).view(seqlen, batch, G, H).sum(-1, keepdim=True)
        dC.addcmul_(BL, dydtu)
        # X = dL/d(dt A) = g_t * dA_t * h_{t-1} = g_t * w_t   (in place in Gs)
        X = Gs.mul_(W).view(seqlen * batch, dim, dstate)
        A_ = A.to(cdtype)
        Xd = X.transpose(0, 1)  # [D, K', N] strided view (BLAS-compatible, no copy)
        # d(dt)_k,d = sum_n X A ; dA_d,n = sum_k X dt  (both batched over d)
        ddt = torch.bmm(A_.unsqueeze(1), Xd.transpose(1, 2)).squeeze(1).t()  # [K', D]
        dtT = dtL.view(seqlen * batch, dim).t().contiguous().unsqueeze(1)  # [D, 1, K']
        dA_param = torch.bmm(dtT, Xd).squeeze(1)  # [D, N]
        ddt = ddt.view(seqlen, batch, dim).addcmul_(ddtu, uL)  # + d(dtu) * u
        du = du + (ddtu * dtL).permute(1, 2, 0)
        ddelta = ddt.permute(1, 2, 0)  # [B, D, L]
        if ctx.delta_softplus:  # F.softplus's own backward (gradient 1 above its threshold 20)
            ddelta = torch.ops.aten.softplus_backward(ddelta, dt_raw, 1.0, 20.0)
        ddelta_bias = ddelta.sum((0, 2)) if delta_bias is not None else None

        return (
            du.to(u.dtype),
            ddelta.to(delta.dtype),
            dA_param.to(A.dtype),
            _sum_groups(dB.permute(1, 2, 3, 0), B),
            _sum_groups(dC.permute(1, 2, 3, 0), C),
            dD.to(D.dtype) if dD is not None else None,
            dz.to(z.dtype) if dz is not None else None,
            ddelta_bias.to(delta_bias.dtype) if ddelta_bias is not None else None,
            None,
            None,
        )


def _to_bgln(X: Tensor, groups: int, dtype: torch.dtype) -> Tensor:
    """[B, N, L] or [B, G', N, L] -> contiguous [B, G, L, N] (G' broadcast to ``groups``)."""
    return _with_groups(X, groups).to(dtype).transpose(2, 3).contiguous()


def _ptr(t: Tensor | None) -> int | None:
    return None if t is None else t.data_ptr()


def _strides(t: Tensor | None) -> _cpu_ext.Strides:
    return _cpu_ext.Strides(0, 0, 0) if t is None else _cpu_ext.Strides(*t.stride())


def _empty_bld(batch: int, dim: int, seqlen: int, dtype: torch.dtype) -> Tensor:
    """A [B, D, L] tensor stored as [B, L, D] (the layout ``out_proj`` reads without a copy)."""
    return torch.empty(batch, seqlen, dim, dtype=dtype).transpose(1, 2)


# below this many state updates (B * D * L * N) one thread is faster than starting more
_FUSED_PARALLEL_MIN_WORK = 1 << 18


def _scan_args(u, delta, bias, softplus, A_t, Bm, Cm, D, z, groups, dt_low=None,
               dt_wt=None) -> _cpu_ext.ScanArgs:
    batch, dim, seqlen = u.shape
    dstate = A_t.shape[0]
    work = batch * dim * seqlen * dstate
    nthreads = torch.get_num_threads() if work >= _FUSED_PARALLEL_MIN_WORK else 1
    args = _cpu_ext.ScanArgs(
        batch=batch, dim=dim, seqlen=seqlen, dstate=dstate, groups=groups, nthreads=nthreads,
        softplus=int(softplus), u=_ptr(u), su=_strides(u), delta=_ptr(delta),
        sdt=_strides(delta), delta_bias=_ptr(bias), z=_ptr(z), sz=_strides(z), A_t=_ptr(A_t),
        Bm=_ptr(Bm), Cm=_ptr(Cm), Dv=_ptr(D),
    )
    if dt_low is not None:
        args.dt_low, args.sdlb, args.sdll = dt_low.data_ptr(), dt_low.stride(0), dt_low.stride(1)
        args.dt_rank, args.dt_wt = dt_wt.shape[0], dt_wt.data_ptr()
    return args


# The kernel calls are torch custom ops: opaque to torch.compile (no graph break around the
# ctypes call; fake implementations give the output shapes and strides).
_IMPLS: dict = {}


def _custom_op(name: str):
    """``torch.library.custom_op(name)``, remembering the plain function for eager calls."""

    def wrap(fn):
        op = torch.library.custom_op(name, mutates_args=())(fn)
        _IMPLS[op] = fn
        return op

    return wrap


def _op(op):
    """The custom op while torch.compile traces, its plain function otherwise (eager calls skip
    the dispatcher: ~10 us per call, 10 calls per network forward)."""
    return op if torch.compiler.is_compiling() else _IMPLS[op]


@_custom_op("sureflow::selective_scan_fwd")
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
    _cpu_ext.load_fused_scan().sureflow_scan_fwd(args, int(u.dtype == torch.float64))
    return out, last, y_pre


@_scan_fwd_op.register_fake
def _(u, delta, delta_bias, A_t, B, C, D, z, softplus, groups, save_y, save_last, dt_low, dt_wt):
    batch, dim, seqlen = u.shape
    y_pre = u.new_empty(batch, seqlen, dim).transpose(1, 2) if save_y else u.new_empty(0)
    last = u.new_empty(batch, dim, A_t.shape[0]) if save_last else u.new_empty(0)
    return u.new_empty(batch, seqlen, dim).transpose(1, 2), last, y_pre


@_custom_op("sureflow::selective_scan_bwd")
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
    _cpu_ext.load_fused_scan().sureflow_scan_bwd(args, int(u.dtype == torch.float64))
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
        out, last, y_pre = _op(_scan_fwd_op)(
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
        du, ddelta, dA_t, dB, dC, dD, dz, dbias, d_dt_low, d_dt_wt = _op(_scan_bwd_op)(
            u_, delta_, bias_, A_t, B_, C_, D_, z_, y_pre, dout, dlast,
            bool(ctx.delta_softplus), int(ctx.groups), dt_low_, dt_wt,
        )
        u_dtype, delta_dtype, bias_dtype, lowrank_dtypes = ctx.dtypes
        return (
            du.to(u_dtype),
            None if delta_ is None else ddelta.to(delta_dtype),
            dA_t.t().to(A.dtype),
            _sum_groups(dB.transpose(2, 3), B),
            _sum_groups(dC.transpose(2, 3), C),
            None if D is None else dD.to(D.dtype),
            None if z is None else dz.to(z.dtype),
            None if bias_ is None else dbias.to(bias_dtype),
            None,
            None,
            None,
            None if dt_low_ is None else d_dt_low.to(lowrank_dtypes[0]),
            None if dt_low_ is None else d_dt_wt.t().to(lowrank_dtypes[1]),
        )


def _needs_grad(args) -> bool:
    """Whether a call on ``args`` can be asked for a gradient (grad mode on and a tensor among
    them requiring one): the fused Functions skip autograd otherwise."""
    return torch.is_grad_enabled() and any(isinstance(a, Tensor) and a.requires_grad for a in args)


def _apply_fused(*args):
    """``SelectiveScanFused.apply(*args)``, or its forward alone when no gradient can be asked
    for: no autograd node (batch-1 sampling calls it ten times per velocity step)."""
    if _needs_grad(args):
        return SelectiveScanFused.apply(*args)
    out, last, _ = SelectiveScanFused.run(*args)
    return out, last


def _groups(B: Tensor, C: Tensor) -> int:
    return max(B.shape[1] if B.dim() == 4 else 1, C.shape[1] if C.dim() == 4 else 1)


def selective_scan_fused(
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
):
    """Fused C++ selective scan (CPU tensors), same semantics as :func:`selective_scan_fn`.

    Raises:
        ValueError: tensors not on the CPU, or bad shapes.
        sureflow_rl.modules._cpu_ext.FusedScanUnavailable: the kernel cannot be built here.
    """
    _check_shapes(u, delta, A, B, C, D, z, delta_bias)
    tensors = {"u": u, "delta": delta, "A": A, "B": B, "C": C, "D": D, "z": z,
               "delta_bias": delta_bias}
    not_cpu = [k for k, t in tensors.items() if t is not None and t.device.type != "cpu"]
    if not_cpu:
        raise ValueError(f"the fused CPU scan needs CPU tensors; {not_cpu} are not on the CPU")
    out, last_state = _apply_fused(
        u, delta, A, B, C, D, z, delta_bias, bool(delta_softplus), _groups(B, C),
        bool(return_last_state),
    )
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
        A, B, C, D, z, delta_bias, delta_softplus, return_last_state: as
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
    on_cpu = all(t is None or t.device.type == "cpu" for t in tensors)
    if on_cpu and _groups(B, C) == 1 and fused_scan_available():
        _check_shapes(u, None, A, B, C, D, z, delta_bias)
        out, last_state = _apply_fused(
            u, None, A, B, C, D, z, delta_bias, bool(delta_softplus), 1,
            bool(return_last_state), dt, dt_proj_weight,
        )
        return (out, last_state) if return_last_state else out
    delta = F.linear(dt, dt_proj_weight).transpose(1, 2)
    return selective_scan_fn(
        u, delta, A, B, C, D, z, delta_bias, delta_softplus, return_last_state
    )


def fused_scan_available() -> bool:
    """Whether CPU scans run the fused kernel (builds it on the first call).

    ``False`` when ``SUREFLOW_SCAN_BACKEND=torch``, or (with ``auto``) when the kernel cannot be
    built; the reason is logged once as a warning. With ``fused`` a failed build raises.
    """
    return _cpu_ext.fused_kernels_available()


def selective_scan_cpu(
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
):
    """Pure-PyTorch selective scan (any device), same semantics as :func:`selective_scan_fn`.

    The reference the fused kernel is tested against, and the path on devices without one.
    """
    _check_shapes(u, delta, A, B, C, D, z, delta_bias)
    out, last_state = SelectiveScanCPU.apply(
        u, delta, A, B, C, D, z, delta_bias, bool(delta_softplus), _groups(B, C)
    )
    return (out, last_state) if return_last_state else out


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

    Returns:
        ``out`` [B, D, L] (in ``u``'s dtype), or ``(out, last_state)``.

    Examples:
        >>> import torch
        >>> u, dt = torch.randn(2, 8, 5), torch.randn(2, 8, 5)
        >>> A = -torch.rand(8, 4)
        >>> Bm, Cm = torch.randn(2, 4, 5), torch.randn(2, 4, 5)
        >>> selective_scan_fn(u, dt, A, Bm, Cm, delta_softplus=True).shape
        torch.Size([2, 8, 5])
    """
    if u.is_cuda and _has_mamba_ssm:
        return _mamba_ssm_selective_scan_fn()(
            u, delta, A, B, C, D, z, delta_bias, delta_softplus, return_last_state
        )
    if u.device.type == "cpu" and fused_scan_available():
        return selective_scan_fused(
            u, delta, A, B, C, D, z, delta_bias, delta_softplus, return_last_state
        )
    return selective_scan_cpu(
        u, delta, A, B, C, D, z, delta_bias, delta_softplus, return_last_state
    )
