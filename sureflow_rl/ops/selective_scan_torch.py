"""Pure-PyTorch Mamba-1 selective scan (S6) with a hand-written backward.

The scan on devices without a fused kernel, on the CPU where the fused C++ kernel cannot be built
(no C++ compiler) or with ``SUREFLOW_KERNEL_BACKEND=torch``; the fused kernel is tested against it.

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

import math
import os
import threading

import torch
import torch.nn.functional as F
from torch import Tensor

from ._common import sum_groups, with_groups

__all__ = ["SelectiveScanTorch", "set_scan_workspace_limit"]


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

    # Why a private torch API: whether a buffer is still in use is the reference count of its
    # storage (every view, and every tensor autograd saved, holds one), and torch has no public
    # call that reads it. ``sys.getrefcount`` counts Python wrappers, not views or saved tensors;
    # weak references (``torch.multiprocessing.reductions.StorageWeakRef``) only say whether the
    # storage was freed, which a pool that keeps its buffers alive never sees. Without the call
    # (a torch that removed it) the pool is off and every buffer is a plain allocation.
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


def _to_lbgn(X: Tensor, groups: int) -> Tensor:
    """[B, N, L] or [B, G, N, L] -> contiguous [L, B, G, N] (G broadcast to ``groups``)."""
    return with_groups(X, groups).permute(3, 0, 1, 2).contiguous()


class SelectiveScanTorch(torch.autograd.Function):
    """Pure-PyTorch selective scan with a hand-written backward (any device; see the module
    docstring for the why).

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
            sum_groups(dB.permute(1, 2, 3, 0), B),
            sum_groups(dC.permute(1, 2, 3, 0), C),
            dD.to(D.dtype) if dD is not None else None,
            dz.to(z.dtype) if dz is not None else None,
            ddelta_bias.to(delta_bias.dtype) if ddelta_bias is not None else None,
            None,
            None,
        )
