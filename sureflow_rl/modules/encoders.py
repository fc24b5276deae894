"""Small observation encoders (the SUREFlow proprio token)."""

from __future__ import annotations

import torch
from torch import nn

__all__ = ["StateEncoder"]


class StateEncoder(nn.Module):
    """Affine projection of the proprioceptive state into one token.

    A plain ``nn.Linear(state_dim, out_dim)`` with input validation (TorchRL's ``MLP`` with no
    hidden layer would do the projection, but not the checks): the last dim must equal
    ``state_dim`` and values must be finite. Any number of leading batch dims is accepted:
    ``[..., state_dim] -> [..., out_dim]``.

    Args:
        state_dim (int): size of the proprio vector.
        out_dim (int): token width.
        name (str): the TensorDict key read, used in error messages,
            e.g. ``"('observation', 'state')"``.
        check_finite (bool): raise on NaN/inf (one host sync per call). Default True.

    Examples:
        >>> enc = StateEncoder(9, 256, name="('observation', 'state')")
        >>> enc(torch.zeros(4, 2, 9)).shape
        torch.Size([4, 2, 256])
    """

    def __init__(
        self, state_dim: int, out_dim: int, name: str = "state", check_finite: bool = True
    ) -> None:
        super().__init__()
        if state_dim < 1 or out_dim < 1:
            raise ValueError(
                f"{name}: state_dim and out_dim must be >= 1, got {state_dim}, {out_dim}"
            )
        self.state_dim = int(state_dim)
        self.out_dim = int(out_dim)
        self.name = str(name)
        self.check_finite = bool(check_finite)
        self.linear = nn.Linear(self.state_dim, self.out_dim)

    def forward(self, state: torch.Tensor) -> torch.Tensor:
        """Project ``[..., state_dim]`` to ``[..., out_dim]``."""
        if not isinstance(state, torch.Tensor):
            raise TypeError(f"{self.name}: expected a torch.Tensor, got {type(state).__name__}")
        shape = tuple(state.shape)
        if state.ndim == 0 or state.shape[-1] != self.state_dim:
            raise ValueError(
                f"{self.name}: expected shape [..., {self.state_dim}], got shape {shape}"
            )
        if not state.is_floating_point():
            raise ValueError(
                f"{self.name}: expected a floating-point state, got dtype {state.dtype} "
                f"(shape {shape})"
            )
        if self.check_finite and state.numel() > 0 and not bool(torch.isfinite(state).all()):
            raise ValueError(f"{self.name}: state contains NaN or inf (shape {shape})")
        return self.linear(state.to(self.linear.weight.dtype))

    def extra_repr(self) -> str:
        return f"name={self.name!r}"
