"""Memory-Guided Action Decoder (MGAD, paper Sec. IV-B.1)."""
from __future__ import annotations

import torch
from torch import nn

__all__ = ["MGAD"]


class MGAD(nn.Module):
    """Learnable action queries that re-attend to the multimodal memory.

    Following the authors' code (docs/design.md, "Where the authors' public code differs from
    the paper"): the queries are
    ``learned_queries + h_a + phi(t)``, where ``h_a`` are the backbone outputs at the action
    positions; the memory is the backbone output at the remaining (context) positions. One
    post-LN decoder layer (self-attention over the queries, cross-attention to the memory,
    2-layer FFN), 4 heads of 64 at the paper's width. ``torch.nn.TransformerDecoderLayer``
    is exactly that layer, so it is reused rather than rewritten.

    Args:
        d_model: token width ``d``.
        num_queries: number of action queries (the chunk length ``H``).
        num_heads: attention heads.
        ffn_dim: hidden width of the FFN.
        num_layers: decoder layers (1 in the paper).
        dropout: dropout inside the decoder layer.

    Examples:
        >>> mgad = MGAD(32, num_queries=10, num_heads=2, ffn_dim=64)
        >>> h_a, memory, phi = torch.randn(3, 10, 32), torch.randn(3, 5, 32), torch.randn(3, 32)
        >>> mgad(h_a, memory, phi).shape
        torch.Size([3, 10, 32])
    """

    def __init__(
        self,
        d_model: int,
        num_queries: int,
        num_heads: int = 4,
        ffn_dim: int = 512,
        num_layers: int = 1,
        dropout: float = 0.0,
    ) -> None:
        super().__init__()
        self.num_queries = num_queries
        self.queries = nn.Parameter(torch.randn(1, num_queries, d_model) * 0.02)
        layer = nn.TransformerDecoderLayer(
            d_model,
            num_heads,
            dim_feedforward=ffn_dim,
            dropout=dropout,
            batch_first=True,
            norm_first=False,
        )
        self.decoder = nn.TransformerDecoder(layer, num_layers=num_layers)

    def forward(
        self, h_a: torch.Tensor, memory: torch.Tensor, time_embedding: torch.Tensor
    ) -> torch.Tensor:
        """Decodes the action features.

        Args:
            h_a: ``[B, H, d]`` backbone outputs at the action positions.
            memory: ``[B, M, d]`` backbone outputs at the context positions.
            time_embedding: ``[B, d]`` flow-time embedding ``phi(t)``.

        Returns:
            ``[B, H, d]`` decoded action features.
        """
        if h_a.shape[1] != self.num_queries:
            raise ValueError(
                f"MGAD was built for {self.num_queries} action queries, got h_a of shape "
                f"{tuple(h_a.shape)}."
            )
        queries = self.queries + h_a + time_embedding.unsqueeze(1)
        return self.decoder(queries, memory)
