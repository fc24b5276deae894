"""Flow-time embedding phi(t) (paper Sec. IV-A: sinusoidal features + two-layer MLP)."""
from __future__ import annotations

import math

import torch
from torch import nn

__all__ = ["TimeEmbedding", "sinusoidal_features"]


def sinusoidal_features(t: torch.Tensor, dim: int, max_period: float = 10000.0) -> torch.Tensor:
    """Sinusoidal features of a scalar per sample.

    Args:
        t: ``[B]`` (already scaled) times.
        dim: output width (``dim // 2`` frequencies, cos then sin; odd dims zero-padded).
        max_period: the lowest frequency is ``1 / max_period``.

    Returns:
        ``[B, dim]`` features.
    """
    half = dim // 2
    freqs = torch.exp(
        -math.log(max_period) * torch.arange(half, device=t.device, dtype=torch.float32) / half
    )
    args = t.float()[:, None] * freqs[None]
    emb = torch.cat([torch.cos(args), torch.sin(args)], dim=-1)
    if dim % 2:
        emb = torch.cat([emb, torch.zeros_like(emb[:, :1])], dim=-1)
    return emb


class TimeEmbedding(nn.Module):
    """phi(t): sinusoidal features of ``scale * t`` followed by Linear-SiLU-Linear.

    As in the authors' code: 256 sin/cos features, ``t`` scaled by 1000.

    Args:
        d_model: output width ``d``.
        frequencies: number of sinusoidal features.
        scale: multiplier applied to ``t`` in ``[0, 1]`` before the features.

    Examples:
        >>> emb = TimeEmbedding(32, frequencies=16)
        >>> emb(torch.rand(4)).shape
        torch.Size([4, 32])
    """

    def __init__(self, d_model: int, frequencies: int = 256, scale: float = 1000.0) -> None:
        super().__init__()
        self.frequencies = frequencies
        self.scale = scale
        self.mlp = nn.Sequential(
            nn.Linear(frequencies, d_model), nn.SiLU(), nn.Linear(d_model, d_model)
        )

    def forward(self, t: torch.Tensor) -> torch.Tensor:
        """Embeds flow times.

        Args:
            t: ``[B]`` or ``[B, 1]`` flow times in ``[0, 1]``.

        Returns:
            ``[B, d_model]``.
        """
        if t.ndim == 2 and t.shape[-1] == 1:
            t = t.squeeze(-1)
        if t.ndim != 1:
            raise ValueError(
                f"TimeEmbedding expects t of shape [B] or [B, 1], got {tuple(t.shape)}."
            )
        feats = sinusoidal_features(t * self.scale, self.frequencies)
        return self.mlp(feats.to(self.mlp[0].weight.dtype))
