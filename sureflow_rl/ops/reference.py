"""Plain PyTorch references of the ops, with mamba_ssm's / causal_conv1d's ``*_ref`` semantics.

Written for clarity, not speed (the scan is a Python loop over time with autograd recording every
step): what the fast implementations are tested against.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

__all__ = ["selective_scan_ref", "causal_conv1d_ref"]

_ACTIVATIONS = (None, "silu", "swish")


def selective_scan_ref(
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
    """Sequential selective scan (mamba_ssm's ``selective_scan_ref``, real ``A``).

    Same arguments and results as :func:`sureflow_rl.ops.selective_scan_fn`.

    Examples:
        >>> u, dt = torch.randn(2, 8, 5), torch.randn(2, 8, 5)
        >>> A, Bm, Cm = -torch.rand(8, 4), torch.randn(2, 4, 5), torch.randn(2, 4, 5)
        >>> out, last = selective_scan_ref(u, dt, A, Bm, Cm, return_last_state=True)
        >>> out.shape, last.shape
        (torch.Size([2, 8, 5]), torch.Size([2, 8, 4]))
    """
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


def _check_conv(x: Tensor, weight: Tensor, bias: Tensor | None, activation: str | None) -> None:
    if activation not in _ACTIVATIONS:
        raise ValueError(f"activation must be one of {_ACTIVATIONS}, got {activation!r}")
    if x.dim() != 3:
        raise ValueError(f"x must be [batch, dim, seqlen], got shape {tuple(x.shape)}")
    if weight.dim() != 2 or weight.shape[0] != x.shape[1]:
        raise ValueError(
            f"weight must be [dim={x.shape[1]}, width], got shape {tuple(weight.shape)}"
        )
    if bias is not None and bias.shape != (x.shape[1],):
        raise ValueError(f"bias must be [dim={x.shape[1]}], got shape {tuple(bias.shape)}")


def causal_conv1d_ref(
    x: Tensor, weight: Tensor, bias: Tensor | None = None, activation: str | None = None
) -> Tensor:
    """Depthwise causal conv1d: ``conv1d(x, weight, bias, padding=width - 1, groups=dim)`` cut to
    ``seqlen`` steps, then SiLU when ``activation`` is ``"silu"`` / ``"swish"``.

    Examples:
        >>> x, w = torch.randn(2, 8, 5), torch.randn(8, 4)
        >>> causal_conv1d_ref(x, w, activation="silu").shape
        torch.Size([2, 8, 5])
    """
    _check_conv(x, weight, bias, activation)
    seqlen, width = x.shape[-1], weight.shape[1]
    out = F.conv1d(x, weight.unsqueeze(1), bias, padding=width - 1, groups=x.shape[1])
    out = out[..., :seqlen]
    return F.silu(out) if activation in ("silu", "swish") else out
