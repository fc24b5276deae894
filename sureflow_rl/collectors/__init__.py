"""Data collection (scripted-expert demonstrations) and policy evaluation harnesses.

See ``docs/data.md``. The scripted experts live in :mod:`sureflow_rl.collectors.experts`.
"""
from __future__ import annotations

from sureflow_rl.collectors.demonstrations import (
    CollectionSummary,
    StopAfterSuccess,
    TaskCollectionStats,
    collect_demonstrations,
    make_collection_policy,
    task_seed,
)
from sureflow_rl.collectors.evaluation import (
    EvaluationError,
    EvaluationResult,
    TaskEvaluation,
    episode_seed,
    evaluate,
    noise_seed,
)

__all__ = [
    "CollectionSummary",
    "EvaluationError",
    "EvaluationResult",
    "StopAfterSuccess",
    "TaskCollectionStats",
    "TaskEvaluation",
    "collect_demonstrations",
    "episode_seed",
    "evaluate",
    "make_collection_policy",
    "noise_seed",
    "task_seed",
]
