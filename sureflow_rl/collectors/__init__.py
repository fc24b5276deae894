"""Data collection (scripted-expert demonstrations) and policy evaluation harnesses.

See ``docs/data.md`` and ``docs/evaluation.md``. The scripted experts live in
:mod:`sureflow_rl.collectors.experts`; the seeded episode both evaluation harnesses run in
:mod:`sureflow_rl.collectors.episodes`; the evaluation videos in
:mod:`sureflow_rl.collectors.video`; the statistics in :mod:`sureflow_rl.collectors.statistics`;
the paper's Table I from evaluation records in :mod:`sureflow_rl.collectors.table1`.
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
from sureflow_rl.collectors.episodes import EnvSpec, SavedPolicy, observation_interval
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
from sureflow_rl.collectors.refinement_trace import RefinementTrace
from sureflow_rl.collectors.table1 import EvaluationRecord, format_table1, summarize_table1

__all__ = [
    "CollectionOptions",
    "CollectionRequest",
    "CollectionSummary",
    "EnvSpec",
    "EvaluationError",
    "EvaluationRecord",
    "EvaluationResult",
    "EvaluationRun",
    "RefinementTrace",
    "SavedPolicy",
    "StopAfterSuccess",
    "TaskCollectionStats",
    "TaskEvaluation",
    "collect_demonstrations",
    "collect_request",
    "episode_seed",
    "evaluate",
    "evaluate_task",
    "format_table1",
    "make_collection_policy",
    "noise_seed",
    "observation_interval",
    "summarize_table1",
    "task_seed",
]
