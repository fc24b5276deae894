"""Data collection (scripted-expert demonstrations) and policy evaluation harnesses.

See ``docs/data.md`` and ``docs/evaluation.md``. The scripted experts live in
:mod:`sureflow_rl.collectors.experts`; the seeded episode both evaluation harnesses run in
:mod:`sureflow_rl.collectors.episodes`; the evaluation videos in
:mod:`sureflow_rl.collectors.video`.
"""
from __future__ import annotations

from sureflow_rl.collectors.demonstrations import (
    CollectionOptions,
    CollectionRequest,
    CollectionSummary,
    StopAfterSuccess,
    TaskCollectionStats,
    collect_demonstrations,
    collect_request,
    make_collection_policy,
    task_seed,
)
from sureflow_rl.collectors.episodes import EnvSpec, SavedPolicy
from sureflow_rl.collectors.evaluation import (
    EvaluationError,
    EvaluationResult,
    EvaluationRun,
    TaskEvaluation,
    episode_seed,
    evaluate,
    evaluate_task,
    noise_seed,
)

__all__ = [
    "CollectionOptions",
    "CollectionRequest",
    "CollectionSummary",
    "EnvSpec",
    "EvaluationError",
    "EvaluationResult",
    "EvaluationRun",
    "SavedPolicy",
    "StopAfterSuccess",
    "TaskCollectionStats",
    "TaskEvaluation",
    "collect_demonstrations",
    "collect_request",
    "episode_seed",
    "evaluate",
    "evaluate_task",
    "make_collection_policy",
    "noise_seed",
    "task_seed",
]
