"""Action / proprio normalization whose statistics travel with the policy.

The authors' code recomputes min/max statistics from the dataset at evaluation time; here
they are fitted once and stored as buffers, so a saved policy (state_dict / checkpoint)
carries them and evaluation never touches the training data.

The affine map is the one of TorchRL's ``ActionScaling`` (``loc``, ``scale``; minmax:
``loc = (high + low) / 2``, ``scale = (high - low) / 2``), and :meth:`Normalizer.to_action_scaling`
gives that transform with the fitted statistics (for an env or a replay buffer). The module
itself is kept because ``ActionScaling.from_stats`` does not give the same numbers: it floors
a constant dimension's scale at ``eps`` (un-normalizing then multiplies by ``eps``; here such a
dimension gets ``scale = 1``), it has no ``"identity"`` mode and no state that tells whether it
was fitted, its ``denormalize`` rounds ``y * scale`` before adding ``loc`` where
:meth:`Normalizer.unnormalize` uses one fused ``addcmul`` (results differ in the last bits, and
the published figures were produced with the latter), and the ``loc`` / ``scale`` / ``fitted``
buffers are the saved-policy format.
"""
from __future__ import annotations

from collections.abc import Mapping

import torch
from torch import nn
from torchrl.envs.transforms import ActionScaling

__all__ = ["Normalizer"]

_MODES = ("minmax", "meanstd", "identity")


class Normalizer(nn.Module):
    """Per-dimension affine normalization ``y = (x - loc) / scale``.

    - ``"minmax"``: maps ``[min, max]`` to ``[-1, 1]`` (``loc = (max + min) / 2``,
      ``scale = (max - min) / 2``).
    - ``"meanstd"``: ``loc = mean``, ``scale = std``.
    - ``"identity"``: no-op (also the state before :meth:`fit`; :attr:`fitted` tells).

    Dimensions with a (near-)constant value get ``scale = 1`` so they map to 0 instead of
    dividing by zero.

    Args:
        dim: size of the last dimension.
        mode: one of ``"minmax"``, ``"meanstd"``, ``"identity"``.
        eps: scales below this are replaced by 1.
        name: used in error messages (the TensorDict key).

    Examples:
        >>> norm = Normalizer(2, mode="minmax")
        >>> norm.fit({"min": torch.tensor([0.0, -2.0]), "max": torch.tensor([1.0, 2.0])})
        >>> norm.normalize(torch.tensor([[1.0, 0.0]]))
        tensor([[1., 0.]])
    """

    def __init__(self, dim: int, mode: str = "minmax", eps: float = 1e-6, name: str = "x") -> None:
        super().__init__()
        if mode not in _MODES:
            raise ValueError(f"Unknown normalization mode {mode!r} for {name}; valid: {_MODES}.")
        self.dim = dim
        self.mode = mode
        self.eps = eps
        self.name = name
        self.register_buffer("loc", torch.zeros(dim))
        self.register_buffer("scale", torch.ones(dim))
        self.register_buffer("fitted", torch.tensor(False))

    def fit(self, stats: Mapping[str, torch.Tensor] | torch.Tensor) -> None:
        """Sets the statistics.

        Args:
            stats: either data ``[..., dim]`` to compute them from, or a mapping with
                ``min``/``max`` (minmax) or ``mean``/``std`` (meanstd), as returned by
                :func:`sureflow_rl.data.compute_normalization_stats`.
        """
        if isinstance(stats, torch.Tensor):
            data = stats.detach().reshape(-1, stats.shape[-1]).double()
            stats = {
                "min": data.min(0).values,
                "max": data.max(0).values,
                "mean": data.mean(0),
                "std": data.std(0, unbiased=False),
            }
        if self.mode == "identity":
            loc, scale = torch.zeros(self.dim), torch.ones(self.dim)
        elif self.mode == "minmax":
            lo, hi = self._get(stats, "min"), self._get(stats, "max")
            loc, scale = (hi + lo) / 2, (hi - lo) / 2
        else:
            loc, scale = self._get(stats, "mean"), self._get(stats, "std")
        scale = torch.where(scale.abs() < self.eps, torch.ones_like(scale), scale)
        if not (torch.isfinite(loc).all() and torch.isfinite(scale).all()):
            raise ValueError(f"Non-finite normalization statistics for {self.name}.")
        self.loc.copy_(loc.to(self.loc))
        self.scale.copy_(scale.to(self.scale))
        self.fitted.fill_(True)

    def _get(self, stats: Mapping[str, torch.Tensor], key: str) -> torch.Tensor:
        if key not in stats:
            raise KeyError(
                f"Normalization statistics for {self.name} ({self.mode}) need {key!r}; "
                f"got {sorted(stats)}."
            )
        value = torch.as_tensor(stats[key]).reshape(-1)
        if value.numel() != self.dim:
            raise ValueError(
                f"Normalization statistic {key!r} for {self.name} has {value.numel()} entries, "
                f"expected {self.dim}."
            )
        return value.double()

    def _check(self, x: torch.Tensor) -> None:
        if x.shape[-1] != self.dim:
            raise ValueError(
                f"{self.name}: expected last dimension {self.dim}, got shape {tuple(x.shape)}."
            )

    def normalize(self, x: torch.Tensor) -> torch.Tensor:
        """``(x - loc) / scale``."""
        self._check(x)
        return (x - self.loc.to(x.dtype)) / self.scale.to(x.dtype)

    def unnormalize(self, y: torch.Tensor) -> torch.Tensor:
        """``y * scale + loc``."""
        self._check(y)
        return torch.addcmul(self.loc.to(y.dtype), y, self.scale.to(y.dtype))

    forward = normalize

    def to_action_scaling(self, **kwargs) -> ActionScaling:
        """TorchRL's ``ActionScaling`` with these statistics (copies of ``loc`` / ``scale``).

        Its ``normalize`` gives bitwise the numbers of :meth:`normalize`; its ``denormalize``
        those of :meth:`unnormalize` up to float rounding (an unfused multiply-add).

        Args:
            **kwargs: passed to ``ActionScaling`` (``in_keys_inv``, ``in_keys``, ...).

        Examples:
            >>> norm = Normalizer(2, mode="minmax")
            >>> norm.fit({"min": torch.tensor([0.0, -2.0]), "max": torch.tensor([1.0, 2.0])})
            >>> norm.to_action_scaling(in_keys_inv=[]).normalize(torch.tensor([[1.0, 0.0]]))
            tensor([[1., 0.]])
        """
        return ActionScaling(loc=self.loc.clone(), scale=self.scale.clone(), **kwargs)

    def extra_repr(self) -> str:
        return f"dim={self.dim}, mode={self.mode!r}, name={self.name!r}, fitted={bool(self.fitted)}"
