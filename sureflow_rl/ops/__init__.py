"""The kernels of the Mamba mixer, laid out like ``mamba_ssm.ops`` / ``causal_conv1d``.

* :mod:`~sureflow_rl.ops.selective_scan_interface`: :func:`selective_scan_fn` (mamba_ssm's CUDA
  kernel, the fused CPU kernel or the PyTorch scan) and :func:`selective_scan_dt_proj_fn`;
* :mod:`~sureflow_rl.ops.causal_conv1d_interface`: :func:`causal_conv1d_fn` (causal_conv1d's
  CUDA kernel, the fused CPU kernel or ``F.conv1d``) and :func:`causal_conv1d_fn_pair`;
* :mod:`~sureflow_rl.ops.selective_scan_torch`: the pure-PyTorch scan with its own backward;
* :mod:`~sureflow_rl.ops.reference`: the plain references ``selective_scan_ref`` /
  ``causal_conv1d_ref``;
* :mod:`~sureflow_rl.ops._cpu_build` and ``csrc/``: the fused CPU kernels (C++) and their build.

Examples:
    >>> import torch
    >>> from sureflow_rl.ops import selective_scan_fn, selective_scan_ref
    >>> u, dt = torch.randn(2, 8, 5), torch.randn(2, 8, 5)
    >>> A, Bm, Cm = -torch.rand(8, 4), torch.randn(2, 4, 5), torch.randn(2, 4, 5)
    >>> torch.allclose(selective_scan_fn(u, dt, A, Bm, Cm), selective_scan_ref(u, dt, A, Bm, Cm),
    ...                atol=1e-5)
    True
"""
from __future__ import annotations

from ._cpu_build import (
    CPUKernelsUnavailable,
    cpu_kernels_available,
    kernel_backend,
    load_cpu_kernels,
)
from .causal_conv1d_interface import causal_conv1d_fn, causal_conv1d_fn_pair
from .reference import causal_conv1d_ref, selective_scan_ref
from .selective_scan_interface import selective_scan_dt_proj_fn, selective_scan_fn
from .selective_scan_torch import set_scan_workspace_limit

__all__ = [
    "CPUKernelsUnavailable",
    "causal_conv1d_fn",
    "causal_conv1d_fn_pair",
    "causal_conv1d_ref",
    "cpu_kernels_available",
    "kernel_backend",
    "load_cpu_kernels",
    "selective_scan_dt_proj_fn",
    "selective_scan_fn",
    "selective_scan_ref",
    "set_scan_workspace_limit",
]
