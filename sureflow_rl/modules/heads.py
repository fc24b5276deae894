"""Velocity and log-variance heads f_v, f_s (paper Eq. 9)."""
from __future__ import annotations

import torch
from torch import nn

__all__ = ["URFlowHeads"]


class URFlowHeads(nn.Module):
    """Two independent linear heads on the decoded action features.

    ``f_v`` predicts the velocity ``v_hat``; ``f_s`` the per-dimension log-variance ``s_hat``
    of the residual. Unlike the authors' public code (where ``f_s`` is a ``Linear(7, 7)`` on
    the detached velocity and never reaches the optimizer), both heads read the decoded
    features and both are trained, as the paper specifies.

    Args:
        d_model: feature width.
        action_dim: action size.
        log_variance: build ``f_s`` (``False`` for the no-URFlow ablation).

    Examples:
        >>> heads = URFlowHeads(32, 7)
        >>> v, s = heads(torch.randn(2, 10, 32))
        >>> v.shape, s.shape
        (torch.Size([2, 10, 7]), torch.Size([2, 10, 7]))
    """

    def __init__(self, d_model: int, action_dim: int, log_variance: bool = True) -> None:
        super().__init__()
        self.velocity = nn.Linear(d_model, action_dim)
        self.log_variance = nn.Linear(d_model, action_dim) if log_variance else None
        if self.log_variance is not None:
            # s = 0 (unit variance) at initialization.
            nn.init.zeros_(self.log_variance.bias)

    def forward(self, features: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Returns ``(v_hat, s_hat)``, each ``[..., action_dim]`` (``s_hat`` ``None`` if off)."""
        v = self.velocity(features)
        s = self.log_variance(features) if self.log_variance is not None else None
        return v, s
