"""Training: the :class:`Trainer` loop, the saved-policy format (:func:`save_policy`,
:func:`load_policy`, :func:`load_trained_policy`), training checkpoints, EMA, learning-rate
schedules, the adaptive thread count, and the run records of the resumable benchmark commands
(:mod:`sureflow_rl.training.run_records`; DDP helpers: :mod:`sureflow_rl.training.distributed`)."""
from __future__ import annotations

from .checkpoint import (
    CheckpointManager,
    load_checkpoint,
    restore_training_state,
    save_checkpoint,
    training_state,
)
from .ema import make_ema
from .run_records import ConfigError, Invocations, RecordStore, SeedLogs
from .saved_policy import (
    PolicyFormatError,
    PolicySpec,
    export_policy,
    load_policy,
    load_trained_policy,
    policy_from_checkpoint,
    read_policy_config,
    save_policy,
)
from .schedules import make_lr_scheduler
from .threads import AdaptiveThreadCount
from .trainer import Trainer

__all__ = [
    "AdaptiveThreadCount",
    "CheckpointManager",
    "ConfigError",
    "Invocations",
    "PolicyFormatError",
    "PolicySpec",
    "RecordStore",
    "SeedLogs",
    "Trainer",
    "export_policy",
    "load_checkpoint",
    "load_policy",
    "load_trained_policy",
    "make_ema",
    "make_lr_scheduler",
    "policy_from_checkpoint",
    "read_policy_config",
    "restore_training_state",
    "save_checkpoint",
    "save_policy",
    "training_state",
]
