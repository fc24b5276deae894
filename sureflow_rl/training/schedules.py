"""Learning-rate schedules.

Linear warm-up + cosine, and the tri-stage schedule of the authors' code.
"""
from __future__ import annotations

import math

import torch
from torch.optim.lr_scheduler import LambdaLR

__all__ = ["make_lr_scheduler", "lr_factor"]

_KINDS = ("constant", "cosine", "tri_stage")


def lr_factor(
    step: int,
    total_steps: int,
    kind: str = "cosine",
    warmup_steps: int = 0,
    hold_fraction: float = 0.4,
    final_factor: float = 0.01,
) -> float:
    """Multiplier of the base learning rate at ``step``.

    - ``"constant"``: warm-up then 1.
    - ``"cosine"``: linear warm-up over ``warmup_steps``, then cosine decay to
      ``final_factor`` at ``total_steps``.
    - ``"tri_stage"``: warm-up, hold at 1 for ``hold_fraction`` of the steps, then exponential
      decay to ``final_factor`` (the schedule of the authors' code).
    """
    if kind not in _KINDS:
        raise ValueError(f"Unknown lr schedule {kind!r}; valid: {_KINDS}.")
    if warmup_steps > 0 and step < warmup_steps:
        return (step + 1) / warmup_steps
    if kind == "constant":
        return 1.0
    rest = max(total_steps - warmup_steps, 1)
    progress = min(max(step - warmup_steps, 0) / rest, 1.0)
    if kind == "cosine":
        return final_factor + (1 - final_factor) * 0.5 * (1 + math.cos(math.pi * progress))
    if progress < hold_fraction:
        return 1.0
    decay = (progress - hold_fraction) / max(1 - hold_fraction, 1e-8)
    return math.exp(math.log(final_factor) * decay)


def make_lr_scheduler(
    optimizer: torch.optim.Optimizer,
    total_steps: int,
    kind: str = "cosine",
    warmup_steps: int = 0,
    hold_fraction: float = 0.4,
    final_factor: float = 0.01,
) -> LambdaLR:
    """A ``LambdaLR`` following :func:`lr_factor` (its state_dict resumes exactly).

    Examples:
        >>> opt = torch.optim.SGD([torch.nn.Parameter(torch.zeros(1))], lr=1.0)
        >>> sched = make_lr_scheduler(opt, total_steps=10, warmup_steps=2)
        >>> opt.param_groups[0]["lr"]
        0.5
    """
    if total_steps <= 0:
        raise ValueError(f"total_steps must be positive, got {total_steps}.")
    lr_factor(0, total_steps, kind)  # validates kind

    def fn(step: int) -> float:
        return lr_factor(step, total_steps, kind, warmup_steps, hold_fraction, final_factor)

    return LambdaLR(optimizer, fn)
