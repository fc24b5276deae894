"""Exponential moving average of the policy weights (used for evaluation, saved in checkpoints)."""
from __future__ import annotations

from torch import nn
from torch.optim.swa_utils import AveragedModel, get_ema_multi_avg_fn

__all__ = ["make_ema"]


def make_ema(module: nn.Module, decay: float = 0.995) -> AveragedModel:
    """``torch.optim.swa_utils.AveragedModel`` with an EMA update (buffers averaged too, so
    normalization statistics follow the live model).

    Call ``ema.update_parameters(module)`` after each optimizer step; ``ema.module`` is the
    averaged copy to evaluate.

    Examples:
        >>> net = nn.Linear(2, 2)
        >>> ema = make_ema(net, 0.9)
        >>> ema.update_parameters(net)
    """
    if not 0.0 <= decay < 1.0:
        raise ValueError(f"EMA decay must be in [0, 1), got {decay}.")
    return AveragedModel(module, multi_avg_fn=get_ema_multi_avg_fn(decay), use_buffers=True)
