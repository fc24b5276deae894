"""The paper's published numbers (and the published baselines it compares against).

What the evaluation tables set this project's measurements beside
(:func:`~sureflow_rl.evaluation.tables.format_table1`,
:func:`~sureflow_rl.evaluation.tables.like_with_like`, ``recipes/libero_suite.py``). Constants
only: nothing here is computed.

Examples:
    >>> PUBLISHED_TABLE1["SUREFlow (paper)"]["hard"], PUBLISHED_LIBERO_TABLE1["average"]
    (86.1, 92.5)
"""
from __future__ import annotations

from typing import Any

__all__ = [
    "GROUP_LABELS",
    "PUBLISHED_LIBERO_PRO",
    "PUBLISHED_LIBERO_PRO_AVERAGE",
    "PUBLISHED_LIBERO_TABLE1",
    "PUBLISHED_TABLE1",
]

#: Column labels of Table I, in its order.
GROUP_LABELS: dict[str, str] = {
    "easy": "Easy", "medium": "Medium", "hard": "Hard", "very_hard": "Very hard",
}


def _table1_row(easy: float, medium: float, hard: float, very_hard: float, source: str,
                kind: str, **extra: float) -> dict[str, Any]:
    return {"easy": easy, "medium": medium, "hard": hard, "very_hard": very_hard,
            **extra, "source": source, "kind": kind}


#: Published per-group success rates (percent) under the DP3 protocol (top-5 of periodic
#: evaluations, 3 seeds); ``kind`` says how their policies were trained. The paper's "Average"
#: is the mean of the four group means.
PUBLISHED_TABLE1: dict[str, dict[str, Any]] = {
    "SUREFlow (paper)": _table1_row(97.8, 93.5, 86.1, 75.9, "SUREFlow paper, Table I",
                                    "not stated", average=88.32),
    "Mamba Policy": _table1_row(95.4, 92.2, 48.3, 71.2, "SUREFlow paper, Table I", "single_task"),
    "DP3": _table1_row(90.9, 61.6, 31.7, 49.0, "SUREFlow paper, Table I (DP3 paper)",
                       "single_task"),
    "Diffusion Policy": _table1_row(83.6, 31.1, 9.0, 26.6, "DP3 paper, Table I", "single_task"),
    "FlowPolicy": _table1_row(89.6, 66.5, 43.8, 75.8, "FreqPolicy paper, Table 2 (re-run)",
                              "single_task"),
    "FreqPolicy": _table1_row(90.6, 65.8, 46.8, 79.4, "FreqPolicy paper, Table 2 (re-run)",
                              "single_task"),
}

#: The paper's LIBERO columns of Table I (success rate, percent, 50 episodes per task).
PUBLISHED_LIBERO_TABLE1: dict[str, float] = {
    "libero_spatial": 94.8, "libero_object": 91.0, "libero_goal": 93.8, "libero_10": 90.2,
    "average": 92.5,
}

#: The paper's Table II (LIBERO-PRO, SUREFlow's row): success rate (0-1) per suite and
#: perturbation; its average (0.49) is over all 20 cells, ``environment`` included.
PUBLISHED_LIBERO_PRO: dict[str, dict[str, float]] = {
    "libero_goal": {"object": 0.93, "position": 0.00, "semantic": 0.89, "task": 0.00,
                    "environment": 0.93},
    "libero_spatial": {"object": 0.92, "position": 0.00, "semantic": 0.90, "task": 0.00,
                       "environment": 0.93},
    "libero_10": {"object": 0.21, "position": 0.00, "semantic": 0.78, "task": 0.00,
                  "environment": 0.74},
    "libero_object": {"object": 0.68, "position": 0.00, "semantic": 0.94, "task": 0.00,
                      "environment": 0.91},
}
PUBLISHED_LIBERO_PRO_AVERAGE = 0.49
