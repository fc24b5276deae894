"""Velocity and log-variance heads f_v, f_s (paper Eq. 9)."""
from __future__ import annotations

import torch
from torch import nn

from .config import LOGVAR_HEADS

__all__ = ["URFlowHeads"]


class URFlowHeads(nn.Module):
    """The velocity head ``f_v`` and the log-variance head ``f_s`` on the decoded features.

    ``f_v`` predicts the velocity ``v_hat``; ``f_s`` the per-dimension log-variance ``s_hat``
    of the residual. ``logvar_head`` says what ``f_s`` is:

    - ``"features"`` (the paper): a linear head on the decoded action features, trained by the
      uncertainty loss like every other parameter.
    - ``"authors"`` (the authors' public code, kept as an ablation): a ``Linear(action_dim,
      action_dim)`` applied to the *detached* velocity, whose parameters are frozen
      (``requires_grad=False``, so no optimizer built from the trainable parameters updates
      them): it keeps its random initialization, and its mask is a fixed random function of the
      velocity. :meth:`reset_log_variance` re-draws that initialization from a seed.

    Args:
        d_model: feature width.
        action_dim: action size.
        log_variance: build ``f_s`` (``False`` for the no-URFlow ablation).
        logvar_head: ``"features"`` or ``"authors"`` (see above).

    Examples:
        >>> heads = URFlowHeads(32, 7)
        >>> v, s = heads(torch.randn(2, 10, 32))
        >>> v.shape, s.shape
        (torch.Size([2, 10, 7]), torch.Size([2, 10, 7]))
        >>> authors = URFlowHeads(32, 7, logvar_head="authors")
        >>> [n for n, p in authors.named_parameters() if p.requires_grad]
        ['velocity.weight', 'velocity.bias']
    """

    def __init__(self, d_model: int, action_dim: int, log_variance: bool = True,
                 logvar_head: str = "features") -> None:
        super().__init__()
        if logvar_head not in LOGVAR_HEADS:
            raise ValueError(f"logvar_head={logvar_head!r}; valid: {list(LOGVAR_HEADS)}.")
        self.logvar_head = logvar_head
        self.velocity = nn.Linear(d_model, action_dim)
        self.log_variance: nn.Linear | None = None
        if log_variance and logvar_head == "authors":
            self._set_authors_head()
        elif log_variance:
            self.log_variance = nn.Linear(d_model, action_dim)
            # s = 0 (unit variance) at initialization.
            nn.init.zeros_(self.log_variance.bias)

    def _set_authors_head(self) -> None:
        """``f_s`` becomes the authors' frozen ``Linear(action_dim, action_dim)``."""
        dim = self.velocity.out_features
        self.logvar_head = "authors"
        self.log_variance = nn.Linear(dim, dim, device=self.velocity.weight.device,
                                      dtype=self.velocity.weight.dtype).requires_grad_(False)

    def use_authors_head(self, seed: int) -> URFlowHeads:
        """Replaces ``f_s`` (whatever it is) by the authors' frozen head drawn from ``seed``
        (:meth:`reset_log_variance`); ``f_v`` is kept. Returns ``self``.

        Examples:
            >>> heads = URFlowHeads(8, 3).use_authors_head(0)
            >>> heads.logvar_head, heads.log_variance.in_features
            ('authors', 3)
        """
        self._set_authors_head()
        return self.reset_log_variance(seed)

    def reset_log_variance(self, seed: int) -> URFlowHeads:
        """Re-draws the authors' frozen ``f_s`` with PyTorch's default ``nn.Linear``
        initialization from ``seed`` (the seeds of the ablation); returns ``self``.

        Raises:
            ValueError: the head is not the authors' (a trained head is not re-drawn).

        Examples:
            >>> a = URFlowHeads(8, 3, logvar_head="authors").reset_log_variance(1)
            >>> b = URFlowHeads(8, 3, logvar_head="authors").reset_log_variance(1)
            >>> torch.equal(a.log_variance.weight, b.log_variance.weight)
            True
        """
        if self.logvar_head != "authors" or self.log_variance is None:
            raise ValueError(
                "reset_log_variance re-draws the authors' head (logvar_head='authors')."
            )
        head = self.log_variance
        gen = torch.Generator().manual_seed(int(seed))
        # nn.Linear's default initialization (kaiming-uniform with a = sqrt(5) gives this bound
        # for the weight, the bias uses the same), drawn from the seeded generator
        bound = 1.0 / head.in_features ** 0.5
        with torch.no_grad():
            head.weight.uniform_(-bound, bound, generator=gen)
            head.bias.uniform_(-bound, bound, generator=gen)
        return self

    def forward(self, features: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Returns ``(v_hat, s_hat)``, each ``[..., action_dim]`` (``s_hat`` ``None`` if off)."""
        v = self.velocity(features)
        if self.log_variance is None:
            return v, None
        if self.logvar_head == "authors":
            return v, self.log_variance(v.detach())
        return v, self.log_variance(features)
