"""Helpers shared by the ops: custom-op registration of the kernel calls, autograd checks and the
B / C group layouts."""
from __future__ import annotations

import torch
from torch import Tensor

# The kernel calls are torch custom ops: opaque to torch.compile (no graph break around the
# ctypes call; fake implementations give the output shapes and strides).
_IMPLS: dict = {}


def custom_op(name: str):
    """``torch.library.custom_op(name)``, remembering the plain function for eager calls."""

    def wrap(fn):
        op = torch.library.custom_op(name, mutates_args=())(fn)
        _IMPLS[op] = fn
        return op

    return wrap


def op(custom):
    """The custom op while torch.compile traces, its plain function otherwise (eager calls skip
    the dispatcher: ~10 us per call, 10 calls per network forward)."""
    return custom if torch.compiler.is_compiling() else _IMPLS[custom]


def needs_grad(args) -> bool:
    """Whether a call on ``args`` can be asked for a gradient (grad mode on and a tensor among
    them requiring one): the fused Functions skip autograd otherwise."""
    return torch.is_grad_enabled() and any(isinstance(a, Tensor) and a.requires_grad for a in args)


def on_cpu(tensors) -> bool:
    """Whether every tensor among ``tensors`` (``None`` entries skipped) is on the CPU."""
    return all(t is None or t.device.type == "cpu" for t in tensors)


def with_groups(X: Tensor, groups: int) -> Tensor:
    """B or C, [B, N, L] or [B, G', N, L] -> [B, groups, N, L] (G' broadcast to ``groups``)."""
    if X.dim() == 3:
        X = X.unsqueeze(1)
    if X.shape[1] != groups:
        X = X.repeat_interleave(groups // X.shape[1], dim=1)
    return X


def sum_groups(dX: Tensor, X: Tensor) -> Tensor:
    """Gradient [B, G, N, L] of ``with_groups(X, G)`` -> gradient of ``X`` (layout and dtype)."""
    batch, G, dstate, seqlen = dX.shape
    if X.dim() == 3:
        dX = dX.sum(1)
    elif X.shape[1] != G:
        dX = dX.reshape(batch, X.shape[1], G // X.shape[1], dstate, seqlen).sum(2)
    return dX.to(X.dtype)
