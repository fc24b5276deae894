"""Confidence intervals and paired tests for success rates (evaluation episodes are Bernoulli).

- :func:`wilson_interval`: the Wilson score interval of one success rate (it stays inside [0, 1]
  and is not degenerate at 0/n or n/n, unlike the normal approximation).
- :func:`paired_comparison` (and :func:`compare_evaluations` for two evaluation results): two
  settings evaluated on the *same* episodes (same env seeds, e.g. refinement on vs off): the
  difference of success rates with the Bonett-Price adjusted Wald interval for paired
  proportions (Bonett & Price 2012, J. Educ. Behav. Stat. 37(4): one pseudo-observation added
  to each discordant cell; good coverage at small n and never of zero width, unlike the plain
  Wald interval when no pair is discordant) and the exact McNemar test (a two-sided binomial
  test on the discordant pairs).

Why by hand: SciPy has neither a paired-proportion interval nor McNemar's test (statsmodels
does, but is a large dependency for a few lines of closed-form arithmetic).

Examples:
    >>> lo, hi = wilson_interval(18, 20)
    >>> round(lo, 3), round(hi, 3)
    (0.699, 0.972)
    >>> r = paired_comparison([True] * 18 + [False] * 2, [True] * 19 + [False])
    >>> r["difference"], r["discordant"], r["mcnemar_p"]
    (-0.05, [0, 1], 1.0)
"""
from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

__all__ = ["compare_evaluations", "paired_comparison", "wilson_interval"]

_Z95 = 1.959963984540054


def wilson_interval(successes: int, n: int, z: float = _Z95) -> tuple[float, float]:
    """Wilson score interval of ``successes / n`` (95% by default).

    Raises:
        ValueError: ``n < 1`` or ``successes`` outside ``[0, n]``.
    """
    if n < 1 or not 0 <= successes <= n:
        raise ValueError(
            f"wilson_interval: need 0 <= successes <= n and n >= 1, got {successes}/{n}."
        )
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return max(0.0, centre - half), min(1.0, centre + half)


def _mcnemar_exact(b: int, c: int) -> float:
    """Two-sided exact McNemar p-value: binomial(b + c, 1/2) test of the discordant pairs."""
    m = b + c
    if m == 0:
        return 1.0
    tail = sum(math.comb(m, i) for i in range(min(b, c) + 1)) / 2**m
    return min(1.0, 2 * tail)


def paired_comparison(a: Sequence[bool], b: Sequence[bool], z: float = _Z95) -> dict[str, Any]:
    """Compares two settings evaluated on the same episodes (``a[i]`` and ``b[i]``: episode ``i``).

    Args:
        a: per-episode successes of the first setting.
        b: per-episode successes of the second setting, same episodes in the same order.
        z: the normal quantile of the interval (95%: 1.96).

    Returns:
        ``{"n", "rate_a", "rate_b", "ci_a", "ci_b" (Wilson), "difference" (rate_a - rate_b),
        "difference_ci" (Bonett-Price), "discordant" ([a only, b only]),
        "mcnemar_p" (exact, two-sided)}``.

    Raises:
        ValueError: empty or unequal lengths.
    """
    if len(a) != len(b) or not a:
        raise ValueError(
            f"paired_comparison: needs two equally long, non-empty outcome lists, got {len(a)} "
            f"and {len(b)} episodes."
        )
    n = len(a)
    only_a = sum(1 for x, y in zip(a, b) if x and not y)
    only_b = sum(1 for x, y in zip(a, b) if y and not x)
    p1, p2 = sum(map(bool, a)) / n, sum(map(bool, b)) / n
    diff = p1 - p2
    # Bonett-Price: discordant proportions with one pseudo-observation each, over n + 2
    q12, q21 = (only_a + 1) / (n + 2), (only_b + 1) / (n + 2)
    centre = q12 - q21
    half = z * math.sqrt((q12 + q21 - centre**2) / (n + 2))
    return {
        "n": n,
        "rate_a": p1,
        "rate_b": p2,
        "ci_a": list(wilson_interval(sum(map(bool, a)), n, z)),
        "ci_b": list(wilson_interval(sum(map(bool, b)), n, z)),
        "difference": round(diff, 12),
        "difference_ci": [max(-1.0, centre - half), min(1.0, centre + half)],
        "discordant": [only_a, only_b],
        "mcnemar_p": _mcnemar_exact(only_a, only_b),
    }


def compare_evaluations(a, b) -> dict[str, Any]:
    """:func:`paired_comparison` of two :class:`~sureflow_rl.collectors.EvaluationResult` s run
    on the same tasks and episode seeds (e.g. refinement on vs off), per task and pooled.

    Returns:
        ``{"overall": ..., "per_task": {task: ...}}`` (each a :func:`paired_comparison` dict,
        ``a`` first); pooled over tasks with equal episode counts, ``overall``'s rates are the
        means of the per-task rates.

    Raises:
        ValueError: the two results have different tasks, or a task's episodes have different
            seeds (then the outcomes are not paired; the message names the task).
    """
    if list(a.per_task) != list(b.per_task):
        raise ValueError(
            f"compare_evaluations: different tasks {list(a.per_task)} and {list(b.per_task)}."
        )
    per_task, pooled_a, pooled_b = {}, [], []
    for task, ra in a.per_task.items():
        rb = b.per_task[task]
        if ra.seeds != rb.seeds:
            raise ValueError(
                f"compare_evaluations: task {task!r} was evaluated on different episode seeds "
                f"({ra.seeds[:3]}... vs {rb.seeds[:3]}...): the outcomes are not paired."
            )
        per_task[task] = paired_comparison(ra.successes, rb.successes)
        pooled_a += ra.successes
        pooled_b += rb.successes
    return {"overall": paired_comparison(pooled_a, pooled_b), "per_task": per_task}
