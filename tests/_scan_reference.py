"""Plain sequential selective scan (mamba_ssm's ``selective_scan_ref``): the tests' reference."""
from __future__ import annotations

import torch
import torch.nn.functional as F


def ref_scan(u, delta, A, B, C, D=None, z=None, delta_bias=None, delta_softplus=False,
             return_last_state=False):
    """Plain sequential scan with mamba_ssm's ``selective_scan_ref`` semantics."""
    dtype_in = u.dtype
    cdtype = torch.float64 if u.dtype == torch.float64 else torch.float32
    u, delta = u.to(cdtype), delta.to(cdtype)
    if delta_bias is not None:
        delta = delta + delta_bias[..., None].to(cdtype)
    if delta_softplus:
        delta = F.softplus(delta)
    batch, dim, seqlen = u.shape
    if B.dim() == 4:
        B = B.repeat_interleave(dim // B.shape[1], dim=1)  # (b, d, n, l)
    if C.dim() == 4:
        C = C.repeat_interleave(dim // C.shape[1], dim=1)
    x = u.new_zeros(batch, dim, A.shape[1])
    ys = []
    for i in range(seqlen):
        Bi = B[:, None, :, i] if B.dim() == 3 else B[:, :, :, i]
        Ci = C[:, None, :, i] if C.dim() == 3 else C[:, :, :, i]
        x = torch.exp(delta[:, :, i, None] * A) * x + (delta[:, :, i] * u[:, :, i])[..., None] * Bi
        ys.append((x * Ci).sum(-1))
    y = torch.stack(ys, dim=2)
    out = y if D is None else y + u * D[:, None]
    if z is not None:
        out = out * F.silu(z)
    out = out.to(dtype_in)
    return (out, x) if return_last_state else out


def node_names(t):
    """Names of all autograd nodes reachable from ``t.grad_fn`` (which implementation ran)."""
    seen, stack, names = set(), [t.grad_fn], []
    while stack:
        fn = stack.pop()
        if fn is None or fn in seen:
            continue
        seen.add(fn)
        names.append(type(fn).__name__)
        stack.extend(f for f, _ in fn.next_functions)
    return names

