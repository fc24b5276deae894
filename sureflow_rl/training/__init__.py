"""Training utilities: the saved-policy format, training checkpoints, EMA, learning-rate
schedules, the adaptive thread count (DDP helpers: :mod:`sureflow_rl.training.distributed`)."""
from __future__ import annotations

from .checkpoint import (
    CheckpointManager,
    load_checkpoint,
    restore_training_state,
    save_checkpoint,
    training_state,
)
from .ema import make_ema
from .saved_policy import (
    PolicyFormatError,
    PolicySpec,
    export_policy,
    load_policy,
    policy_from_checkpoint,
    read_policy_config,
    save_policy,
)
from .schedules import make_lr_scheduler
from .threads import AdaptiveThreadCount

__all__ = [
    "AdaptiveThreadCount",
    "CheckpointManager",
    "PolicyFormatError",
    "PolicySpec",
    "export_policy",
    "load_checkpoint",
    "load_policy",
    "make_ema",
    "make_lr_scheduler",
    "policy_from_checkpoint",
    "read_policy_config",
    "restore_training_state",
    "save_checkpoint",
    "save_policy",
    "training_state",
]
