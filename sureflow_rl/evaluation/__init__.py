"""Policy evaluation in the simulators, its records, statistics and tables.

See ``docs/evaluation.md``. The harness, :func:`evaluate` (:mod:`~sureflow_rl.evaluation.runner`;
on a Ray cluster :func:`~sureflow_rl.evaluation.ray.evaluate_on_ray`), runs seeded, reproducible
episodes with any TorchRL policy, the scripted expert or a saved policy; both harnesses share the
seeded episode of :mod:`~sureflow_rl.evaluation.episodes`. Around it:

- :mod:`~sureflow_rl.evaluation.video`: evaluation episodes as mp4 files;
- :mod:`~sureflow_rl.evaluation.refinement_trace`: which planning calls URFlow refined;
- :mod:`~sureflow_rl.evaluation.records`: :class:`EvaluationRecord`, one evaluation with its
  per-episode outcomes, and success within a horizon;
- :mod:`~sureflow_rl.evaluation.statistics`: intervals, bootstraps and paired tests;
- :mod:`~sureflow_rl.evaluation.calibration`: calibration of the predicted uncertainty;
- :mod:`~sureflow_rl.evaluation.tables`: the paper's Table I from records, and its formatting;
- :mod:`~sureflow_rl.evaluation.published`: the paper's published numbers.

The named policies ``"expert"`` / ``"random"`` are resolved by
:mod:`sureflow_rl.collectors.policies` (beside the scripted experts); evaluation uses nothing
else of collection.

Examples:
    >>> from torchrl.envs.custom import ToyVLAEnv
    >>> make = lambda task, seed: ToyVLAEnv(action_dim=2, state_dim=4, success_steps=1)
    >>> result = evaluate("random", "toy", ["a"], 2, env_factory=make, max_steps=3,
    ...                   noise="deterministic")
    >>> len(result.per_task["a"].successes)
    2
"""
from __future__ import annotations

from sureflow_rl.evaluation.calibration import calibration_metrics, evaluate_calibration
from sureflow_rl.evaluation.episodes import EnvSpec, SavedPolicy, observation_interval
from sureflow_rl.evaluation import published
from sureflow_rl.evaluation.published import *  # noqa: F403  (the paper's numbers, re-exported)
from sureflow_rl.evaluation.ray import evaluate_on_ray
from sureflow_rl.evaluation.records import (
    EvaluationRecord,
    horizon_success,
    pooled_success_within,
    record_key,
)
from sureflow_rl.evaluation.refinement_trace import RefinementTrace
from sureflow_rl.evaluation.runner import (
    EvaluationError,
    EvaluationResult,
    EvaluationRun,
    TaskEvaluation,
    episode_seed,
    evaluate,
    evaluate_task,
    noise_seed,
)
from sureflow_rl.evaluation.statistics import (
    compare_evaluations,
    compare_task_outcomes,
    paired_comparison,
    wilson_interval,
)
from sureflow_rl.evaluation.tables import format_table1, summarize_table1

__all__ = [
    *published.__all__,
    "EnvSpec",
    "EvaluationError",
    "EvaluationRecord",
    "EvaluationResult",
    "EvaluationRun",
    "RefinementTrace",
    "SavedPolicy",
    "TaskEvaluation",
    "calibration_metrics",
    "compare_evaluations",
    "compare_task_outcomes",
    "episode_seed",
    "evaluate",
    "evaluate_calibration",
    "evaluate_on_ray",
    "evaluate_task",
    "format_table1",
    "horizon_success",
    "noise_seed",
    "observation_interval",
    "paired_comparison",
    "pooled_success_within",
    "record_key",
    "summarize_table1",
    "wilson_interval",
]
