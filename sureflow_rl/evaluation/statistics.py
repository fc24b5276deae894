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

- :func:`bootstrap_group_mean`: the interval of a group's mean success rate (the mean over its
  tasks of each task's mean over training seeds), by a two-stage percentile bootstrap: tasks
  resampled with replacement, then each drawn task's seeds. The tasks of a group are the
  population the figure speaks for, so they are resampled, not only the episodes.
- :func:`bootstrap_top_k`: the DP3-style figure (per task, the mean of the ``k`` best of the
  periodic evaluations, averaged over the group's tasks) with its bootstrap interval: tasks
  resampled, and the episodes of every evaluation resampled, with the top ``k`` re-selected in
  every draw. The figure is a selected maximum, so no closed-form interval applies; its point
  value is biased upwards compared with the final-checkpoint figure.
- :func:`holm_correction`: Holm-Bonferroni step-down adjusted p-values of several tests read
  together (e.g. one McNemar test per task): they control the family-wise error rate without
  assumptions on the tests' dependence, and reject at least what Bonferroni rejects.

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
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

__all__ = [
    "bootstrap_group_mean",
    "bootstrap_mean_of_groups",
    "bootstrap_top_k",
    "compare_evaluations",
    "compare_task_outcomes",
    "holm_correction",
    "paired_comparison",
    "wilson_interval",
]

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


def compare_task_outcomes(
    a: Mapping[str, tuple[Sequence[int], Sequence[bool]]],
    b: Mapping[str, tuple[Sequence[int], Sequence[bool]]],
) -> dict[str, Any]:
    """:func:`paired_comparison` of two settings given per task as ``(episode seeds,
    successes)``, per task and pooled over tasks (``a`` first).

    Returns:
        ``{"overall": ..., "per_task": {task: ...}}``; with equal episode counts per task,
        ``overall``'s rates are the means of the per-task rates.

    Raises:
        ValueError: the two have different tasks, or a task's episodes have different seeds
            (then the outcomes are not paired; the message names the task).

    Examples:
        >>> c = compare_task_outcomes({"t": ([1, 2], [True, True])}, {"t": ([1, 2], [True, False])})
        >>> c["overall"]["difference"], c["per_task"]["t"]["discordant"]
        (0.5, [1, 0])
    """
    if list(a) != list(b):
        raise ValueError(f"compare_task_outcomes: different tasks {list(a)} and {list(b)}.")
    per_task, pooled_a, pooled_b = {}, [], []
    for task, (seeds, successes) in a.items():
        other_seeds, other = b[task]
        if list(seeds) != list(other_seeds):
            raise ValueError(
                f"compare_task_outcomes: task {task!r} was evaluated on different episode seeds "
                f"({list(seeds)[:3]}... vs {list(other_seeds)[:3]}...): the outcomes are not "
                "paired."
            )
        per_task[task] = paired_comparison(successes, other)
        pooled_a += list(successes)
        pooled_b += list(other)
    return {"overall": paired_comparison(pooled_a, pooled_b), "per_task": per_task}


def compare_evaluations(a, b) -> dict[str, Any]:
    """:func:`compare_task_outcomes` of two :class:`~sureflow_rl.evaluation.EvaluationResult` s
    run on the same tasks and episode seeds (e.g. refinement on vs off), per task and pooled.

    Returns:
        ``{"overall": ..., "per_task": {task: ...}}`` (each a :func:`paired_comparison` dict,
        ``a`` first); pooled over tasks with equal episode counts, ``overall``'s rates are the
        means of the per-task rates.

    Raises:
        ValueError: the two results have different tasks, or a task's episodes have different
            seeds (then the outcomes are not paired; the message names the task).
    """
    return compare_task_outcomes(
        {task: (r.seeds, r.successes) for task, r in a.per_task.items()},
        {task: (r.seeds, r.successes) for task, r in b.per_task.items()},
    )


def _percentile_interval(draws: np.ndarray, level: float) -> list[float]:
    alpha = (1.0 - level) / 2.0
    lo, hi = np.quantile(draws, [alpha, 1.0 - alpha])
    return [float(lo), float(hi)]


def _task_rates(per_task: Sequence[Sequence[float]], name: str) -> list[np.ndarray]:
    if not per_task:
        raise ValueError(f"{name}: no tasks.")
    rates = [np.asarray(list(t), dtype=float) for t in per_task]
    for i, r in enumerate(rates):
        if r.size == 0 or ((r < 0) | (r > 1)).any():
            raise ValueError(
                f"{name}: task {i} has {r.tolist()}; want one or more rates in "
                "[0, 1] (one per seed)."
            )
    return rates


def _group_mean_draws(rates: list[np.ndarray], rng: np.random.Generator, n_boot: int) -> np.ndarray:
    """``[n_boot]`` bootstrap draws of the mean over tasks of each task's mean over seeds."""
    n = len(rates)
    tasks = rng.integers(0, n, size=(n_boot, n))  # [n_boot, n] drawn task indices
    draws = np.zeros(n_boot)
    for i, r in enumerate(rates):  # each draw of task i resamples its seeds
        hits = tasks == i  # [n_boot, n]
        count = int(hits.sum())
        if count:
            seeds = rng.integers(0, r.size, size=(count, r.size))
            np.add.at(draws, np.nonzero(hits)[0], r[seeds].mean(axis=1))
    return draws / n


def bootstrap_group_mean(
    per_task: Sequence[Sequence[float]],
    *,
    n_boot: int = 10_000,
    level: float = 0.95,
    seed: int = 0,
) -> dict[str, Any]:
    """Mean over tasks of each task's mean over seeds, with a two-stage percentile bootstrap.

    Args:
        per_task: ``per_task[i]`` = task ``i``'s success rates, one per training seed (one
            entry with a single seed).

    Keyword Args:
        n_boot: bootstrap draws.
        level: interval coverage.
        seed: of the bootstrap's generator (the interval is reproducible).

    Returns:
        ``{"mean", "ci", "n_tasks", "n_seeds", "method"}``; ``n_seeds`` is the smallest seed
        count of a task.

    Raises:
        ValueError: no task, a task without values, or a rate outside ``[0, 1]``.

    Examples:
        >>> r = bootstrap_group_mean([[1.0], [0.9], [0.5], [0.8]])
        >>> r["mean"], [round(x, 3) for x in r["ci"]]
        (0.8, [0.6, 0.95])
    """
    rates = _task_rates(per_task, "bootstrap_group_mean")
    draws = _group_mean_draws(rates, np.random.default_rng(seed), n_boot)
    return {
        "mean": float(np.mean([r.mean() for r in rates])),
        "ci": _percentile_interval(draws, level),
        "n_tasks": len(rates),
        "n_seeds": int(min(r.size for r in rates)),
        "method": f"percentile bootstrap over tasks and seeds ({n_boot} draws)",
    }


def _evaluation_arrays(
    per_task: Sequence[Sequence[Sequence[bool]]], k: int, name: str
) -> list[np.ndarray]:
    if not per_task:
        raise ValueError(f"{name}: no tasks.")
    if k < 1:
        raise ValueError(f"{name}: k must be >= 1, got {k}.")
    arrays = []
    for i, evals in enumerate(per_task):
        sizes = {len(e) for e in evals}
        if not evals or len(sizes) != 1 or 0 in sizes:
            raise ValueError(
                f"{name}: task {i} has evaluations of sizes {sorted(sizes)}; want one "
                "or more evaluations with the same number (> 0) of episodes."
            )
        arrays.append(np.asarray([list(e) for e in evals], dtype=float))  # [E, episodes]
    return arrays


def _top_k(rates: np.ndarray, k: int) -> np.ndarray:
    """``[..., E]`` evaluation success rates -> ``[...]`` mean of the ``k`` best."""
    kk = min(k, rates.shape[-1])
    return np.sort(rates, axis=-1)[..., -kk:].mean(axis=-1)


def _top_k_draws(
    arrays: list[np.ndarray], k: int, rng: np.random.Generator, n_boot: int
) -> np.ndarray:
    """``[n_boot]`` draws of the mean over tasks of the top-``k`` figure (tasks and episodes
    resampled, the ``k`` best re-selected in every draw)."""
    n = len(arrays)
    tasks = rng.integers(0, n, size=(n_boot, n))
    draws = np.zeros(n_boot)
    for i, a in enumerate(arrays):
        hits = tasks == i
        count = int(hits.sum())
        if count:
            # [count, E, episodes] resampled episode indices per evaluation
            idx = rng.integers(0, a.shape[1], size=(count, *a.shape))
            rates = np.take_along_axis(np.broadcast_to(a, idx.shape), idx, axis=-1).mean(-1)
            np.add.at(draws, np.nonzero(hits)[0], _top_k(rates, k))
    return draws / n


def bootstrap_top_k(
    per_task: Sequence[Sequence[Sequence[bool]]],
    k: int = 5,
    *,
    n_boot: int = 2_000,
    level: float = 0.95,
    seed: int = 0,
) -> dict[str, Any]:
    """Top-``k`` figure of periodic evaluations (DP3's protocol) with its bootstrap interval.

    Per task: the success rate of each evaluation, the mean of the ``k`` best; the figure is the
    mean over tasks. Each bootstrap draw resamples the tasks and, in every evaluation, its
    episodes, and selects the ``k`` best again.

    Args:
        per_task: ``per_task[i][e]`` = the episode outcomes of task ``i``'s evaluation ``e``
            (every evaluation of a task with the same episode count).
        k: how many of the best evaluations are averaged (fewer evaluations: all of them).

    Keyword Args:
        n_boot, level, seed: as :func:`bootstrap_group_mean`.

    Returns:
        ``{"mean", "ci", "n_tasks", "n_evaluations", "k", "method"}`` (``n_evaluations``: the
        smallest count of a task).

    Raises:
        ValueError: no task, a task without evaluations, or evaluations of unequal size.

    Examples:
        >>> evals = [[[True] * 18 + [False] * 2, [True] * 20], [[True] * 10 + [False] * 10] * 2]
        >>> r = bootstrap_top_k(evals, k=1)
        >>> r["mean"], r["method"].startswith("bootstrap of a selected maximum")
        (0.75, True)
    """
    arrays = _evaluation_arrays(per_task, k, "bootstrap_top_k")
    draws = _top_k_draws(arrays, k, np.random.default_rng(seed), n_boot)
    return {
        "mean": float(np.mean([_top_k(a.mean(axis=-1), k) for a in arrays])),
        "ci": _percentile_interval(draws, level),
        "n_tasks": len(arrays),
        "n_evaluations": int(min(a.shape[0] for a in arrays)),
        "k": int(k),
        "method": (f"bootstrap of a selected maximum (top-{k} of the periodic evaluations "
                   f"re-selected in each of {n_boot} draws; tasks and episodes resampled)"),
    }


def bootstrap_mean_of_groups(
    groups: Mapping[str, Sequence[Any]],
    *,
    k: int | None = None,
    n_boot: int = 10_000,
    level: float = 0.95,
    seed: int = 0,
) -> dict[str, Any]:
    """The mean of group means (the paper's "average" of Table I) with its bootstrap interval.

    Every group is resampled on its own (its tasks, and their seeds or episodes), in the same
    draw for all groups, and the draw's figure is the mean of the groups' figures: the groups
    are fixed strata, each weighted equally whatever its task count.

    Args:
        groups: ``{group: per_task}``; ``per_task`` as :func:`bootstrap_group_mean`'s (success
            rates per seed) when ``k`` is ``None``, else as :func:`bootstrap_top_k`'s (the
            episode outcomes of every periodic evaluation).

    Keyword Args:
        k: ``None``: final-checkpoint rates; an int: the top-``k`` figure of every group.
        n_boot, level, seed: as :func:`bootstrap_group_mean`.

    Returns:
        ``{"mean", "ci", "n_groups", "n_tasks", "method"}``.

    Raises:
        ValueError: no group, or a group :func:`bootstrap_group_mean` /
            :func:`bootstrap_top_k` rejects (the message names it).

    Examples:
        >>> r = bootstrap_mean_of_groups({"easy": [[1.0], [1.0]], "hard": [[0.5], [0.0]]})
        >>> r["mean"], r["n_tasks"]
        (0.625, 4)
    """
    if not groups:
        raise ValueError("bootstrap_mean_of_groups: no groups.")
    rng = np.random.default_rng(seed)
    means, draws, n_tasks = [], np.zeros(n_boot), 0
    for name, per_task in groups.items():
        label = f"bootstrap_mean_of_groups (group {name!r})"
        if k is None:
            rates = _task_rates(per_task, label)
            means.append(float(np.mean([r.mean() for r in rates])))
            draws += _group_mean_draws(rates, rng, n_boot)
        else:
            arrays = _evaluation_arrays(per_task, k, label)
            means.append(float(np.mean([_top_k(a.mean(axis=-1), k) for a in arrays])))
            draws += _top_k_draws(arrays, k, rng, n_boot)
        n_tasks += len(per_task)
    figure = "final-checkpoint rates" if k is None else f"top-{k} of the periodic evaluations"
    return {
        "mean": float(np.mean(means)),
        "ci": _percentile_interval(draws / len(groups), level),
        "n_groups": len(groups),
        "n_tasks": n_tasks,
        "method": (f"stratified percentile bootstrap of the mean of group means ({figure}; "
                   f"each group's tasks resampled, {n_boot} draws)"),
    }


def holm_correction(pvalues: Sequence[float]) -> list[float]:
    """Holm-Bonferroni step-down adjusted p-values, in the input order.

    With the ``m`` p-values sorted ascending, ``p_(1) <= ... <= p_(m)``, the ``i``-th adjusted
    value is ``max_{j <= i} min(1, (m - j + 1) p_(j))``: monotone in the p-values and capped at
    1. Rejecting where the adjusted value is at most ``alpha`` controls the family-wise error
    rate at ``alpha``.

    Args:
        pvalues: the p-values of the family of tests.

    Returns:
        The adjusted p-values, ``result[i]`` for ``pvalues[i]`` (empty for no p-values).

    Raises:
        ValueError: a p-value that is nan or outside ``[0, 1]`` (the message names its index).

    Examples:
        >>> [round(p, 6) for p in holm_correction([0.01, 0.04, 0.03])]
        [0.03, 0.06, 0.06]
    """
    p = np.asarray(list(pvalues), dtype=float)
    bad = np.flatnonzero(~((p >= 0) & (p <= 1)))  # nan fails both comparisons
    if bad.size:
        raise ValueError(
            f"holm_correction: pvalues[{int(bad[0])}] = {p[bad[0]]} is not a p-value in [0, 1] "
            f"({bad.size} such)."
        )
    m = p.size
    order = np.argsort(p, kind="stable")
    scaled = np.minimum(1.0, (m - np.arange(m)) * p[order])  # (m - j + 1) p_(j), j from 1
    adjusted = np.empty(m)
    adjusted[order] = np.maximum.accumulate(scaled)
    return adjusted.tolist()
