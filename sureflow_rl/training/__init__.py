"""Training utilities shared by the recipes: checkpoints, EMA, learning-rate schedules, the
adaptive thread count."""
from __future__ import annotations

from .checkpoint import CheckpointManager, load_checkpoint, save_checkpoint
from .ema import make_ema
from .schedules import make_lr_scheduler
from .threads import AdaptiveThreadCount

__all__ = [
    "AdaptiveThreadCount",
    "CheckpointManager",
    "load_checkpoint",
    "make_ema",
    "make_lr_scheduler",
    "save_checkpoint",
]
