"""Flow Conditioned Modulation (FCM, paper Eq. 4-5): zero-initialized FiLM from phi(t)."""
from __future__ import annotations

import torch
from torch import nn

__all__ = ["FCM"]


class FCM(nn.Module):
    """``FCM(U, phi(t)) = U * (1 + gamma) + beta`` with ``gamma, beta`` linear in ``phi(t)``.

    Both projections are zero-initialized, so FCM is the identity at initialization (paper
    Sec. IV-A). ``gamma`` and ``beta`` are broadcast over the token dimension.

    Args:
        d_model: token width ``d`` (and width of ``phi(t)``).
        cond_dim: width of the conditioning vector (defaults to ``d_model``).

    Examples:
        >>> fcm = FCM(8)
        >>> u, c = torch.randn(2, 5, 8), torch.randn(2, 8)
        >>> torch.equal(fcm(u, c), u)
        True
    """

    def __init__(self, d_model: int, cond_dim: int | None = None) -> None:
        super().__init__()
        cond_dim = d_model if cond_dim is None else cond_dim
        self.gamma = nn.Linear(cond_dim, d_model)
        self.beta = nn.Linear(cond_dim, d_model)
        for layer in (self.gamma, self.beta):
            nn.init.zeros_(layer.weight)
            nn.init.zeros_(layer.bias)

    def forward(self, u: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        """Modulates token features.

        Args:
            u: ``[B, N, d]`` token features (or ``[B, d]`` for a single token).
            cond: ``[B, d]`` conditioning vector ``c`` (``[B, N', d]`` sequences use token 0,
                as the paper's "selecting the first token").

        Returns:
            Tensor of the shape of ``u``.
        """
        if cond.ndim == 3:
            cond = cond[:, 0]
        gamma = self.gamma(cond)
        beta = self.beta(cond)
        if u.ndim == 3:
            gamma, beta = gamma.unsqueeze(1), beta.unsqueeze(1)
        return torch.addcmul(beta, u, 1 + gamma)
