"""Does a per-episode uncertainty score warn of an evaluation episode's eventual failure?

An evaluation episode is summarised by :class:`EpisodeCalls`: its task, its outcome and, per
planning call (the policy plans an action chunk, executes part of it, plans again), one value of
every score (e.g. the predicted log-variance) and the env steps executed after the call. A failed
episode (``success`` false) is the positive class throughout; a higher score is meant to warn of
failure.

- :func:`auroc` / :func:`roc_curve`: how well a score separates failures from successes (the
  Mann-Whitney statistic, ties counted 1/2; the curve's trapezoid area equals it).
- :func:`within_task_auroc`: the mean of the per-task AUROCs. Pooled over tasks, a score that
  only tells the hard tasks from the easy ones looks like a failure warning;
  :func:`task_identity_auroc` is the pooled AUROC that task identity alone achieves (every score
  replaced by its task's mean).
- :func:`auroc_interval`: percentile bootstrap interval of either AUROC, stratified by task (the
  task set is fixed, each task's episodes are resampled within it).
- :func:`score_first_calls` / :func:`score_at_call`: per-episode scores from the first ``k``
  calls, or at call ``j``, over the episodes still running then (a success that ends early would
  otherwise be detected by its shortness, not by its score).
- :func:`warning_at_false_alarm` / :func:`warning_report`: the threshold that flags at most a
  given fraction of the successes, what it detects and at which env step the warning comes.
- :func:`plot_roc`: ROC curves in one PNG.

Why by hand: SciPy has no AUROC and no stratified bootstrap (``scipy.stats.bootstrap`` resamples
whole samples, not strata of one), and scikit-learn is a large dependency for a few lines of
rank arithmetic.

Examples:
    >>> eps = [EpisodeCalls("push", False, {"logvar": [0.9, 1.2]}, [8, 8]),
    ...        EpisodeCalls("push", True, {"logvar": [0.1, 0.3]}, [8, 8]),
    ...        EpisodeCalls("push", True, {"logvar": [0.2]}, [8])]
    >>> scores, failed, tasks, idx = score_first_calls(eps, "logvar", 2)
    >>> [round(s, 2) for s in scores], idx, auroc(scores, failed)
    ([1.05, 0.2], [0, 1], 1.0)
"""
from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

__all__ = [
    "EpisodeCalls",
    "auroc",
    "auroc_interval",
    "auroc_summary",
    "plot_roc",
    "roc_curve",
    "score_at_call",
    "score_first_calls",
    "task_identity_auroc",
    "warning_at_false_alarm",
    "warning_report",
    "within_task_auroc",
]


@dataclass(frozen=True)
class EpisodeCalls:
    """One evaluation episode: its outcome and its scores per planning call.

    Attributes:
        task: the task name.
        success: the episode's outcome (``False``: failed, the positive class).
        scores: ``scores[name][j]`` = score ``name`` at planning call ``j`` (stored as tuples).
        horizons: ``horizons[j]`` = env steps executed after call ``j`` (as many as the calls).

    Raises:
        ValueError: a score list whose length differs from ``horizons`` (the message names the
            task and the score), or a negative horizon.

    Examples:
        >>> ep = EpisodeCalls("reach", True, {"logvar": [0.5, 0.2, 0.1]}, [8, 8, 4])
        >>> ep.calls, ep.call_step(0), ep.call_step(2)
        (3, 0, 16)
    """

    task: str
    success: bool
    scores: Mapping[str, Sequence[float]]
    horizons: Sequence[int]

    def __post_init__(self) -> None:
        horizons = tuple(int(h) for h in self.horizons)
        if any(h < 0 for h in horizons):
            raise ValueError(
                f"EpisodeCalls: task {self.task!r} has negative horizons {list(horizons)}."
            )
        scores = {}
        for name, values in self.scores.items():
            values = tuple(float(v) for v in values)
            if len(values) != len(horizons):
                raise ValueError(
                    f"EpisodeCalls: task {self.task!r}, score {name!r} has {len(values)} "
                    f"values but the episode has {len(horizons)} horizons (one per call)."
                )
            scores[name] = values
        object.__setattr__(self, "horizons", horizons)
        object.__setattr__(self, "scores", scores)

    @property
    def calls(self) -> int:
        """The number of planning calls of the episode."""
        return len(self.horizons)

    def call_step(self, j: int) -> int:
        """The env step at which call ``j`` is made: ``sum(horizons[:j])``.

        Raises:
            ValueError: ``j`` outside ``[0, calls)``.
        """
        if not 0 <= j < self.calls:
            raise ValueError(
                f"EpisodeCalls.call_step: j={j} outside [0, {self.calls}) for task {self.task!r}."
            )
        return int(sum(self.horizons[:j]))


def _check(scores: Sequence[float], failed: Sequence[bool], name: str) -> tuple[np.ndarray, ...]:
    """``[n]`` float scores and ``[n]`` bool outcomes, validated."""
    s = np.asarray(scores, dtype=float)
    f = np.asarray(failed, dtype=bool)
    if s.ndim != 1 or f.shape != s.shape:
        raise ValueError(
            f"{name}: scores and failed must be 1-D of equal length, got shapes {s.shape} and "
            f"{f.shape}."
        )
    bad = int((~np.isfinite(s)).sum())
    if bad:
        raise ValueError(f"{name}: scores has {bad} non-finite values (nan or inf).")
    return s, f


def _check_tasks(tasks: Sequence[str], n: int, name: str) -> list[str]:
    tasks = list(tasks)
    if len(tasks) != n:
        raise ValueError(f"{name}: tasks has {len(tasks)} entries for {n} scores.")
    return tasks


def _auroc_from_counts(pos: np.ndarray, neg: np.ndarray) -> np.ndarray:
    """``[..., m]`` counts of failures / successes at each distinct score (ascending) ->
    ``[...]`` Mann-Whitney AUROC, ties 1/2; ``nan`` where a class is empty."""
    below = np.cumsum(neg, axis=-1) - 0.5 * neg  # successes below a value + half those at it
    u = (pos * below).sum(axis=-1)
    denom = pos.sum(axis=-1) * neg.sum(axis=-1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(denom > 0, u / np.where(denom > 0, denom, 1), np.nan)


def _codes(s: np.ndarray, f: np.ndarray) -> tuple[np.ndarray, int]:
    """Per episode ``rank of its distinct score + m * failed`` and ``m`` distinct scores."""
    values, inverse = np.unique(s, return_inverse=True)
    return inverse + values.size * f.astype(np.int64), values.size


def auroc(scores: Sequence[float], failed: Sequence[bool]) -> float:
    """Area under the ROC curve of predicting ``failed`` from a higher score.

    The Mann-Whitney statistic: the fraction of (failure, success) pairs in which the failure
    has the higher score, a tie counting 1/2. 1: every failure scores above every success; 0.5:
    chance.

    Args:
        scores: ``[n]`` per-episode scores.
        failed: ``[n]`` outcomes, ``True`` = failed.

    Returns:
        The AUROC; ``nan`` when there is no failure or no success.

    Raises:
        ValueError: shapes differ or a score is not finite (the message says how many).

    Examples:
        >>> auroc([0.1, 0.4, 0.35, 0.8], [False, False, True, True])
        0.75
    """
    s, f = _check(scores, failed, "auroc")
    codes, m = _codes(s, f)
    counts = np.bincount(codes, minlength=2 * m)
    return float(_auroc_from_counts(counts[m:], counts[:m]))


def roc_curve(
    scores: Sequence[float], failed: Sequence[bool]
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """ROC curve of the warning "score > threshold" (the rule of :func:`warning_at_false_alarm`).

    The thresholds are the distinct scores, descending, then ``-inf``: the first flags nothing
    (the point (0, 0)), the last flags every episode (the point (1, 1)). Tied scores move the
    curve diagonally, so its trapezoid area equals :func:`auroc`.

    Args:
        scores: ``[n]`` per-episode scores.
        failed: ``[n]`` outcomes, ``True`` = failed.

    Returns:
        ``(false_alarm_rate, detection_rate, thresholds)``, each ``[m + 1]`` for ``m`` distinct
        scores: the fraction of successes / failures with ``score > thresholds[i]``.

    Raises:
        ValueError: as :func:`auroc`, or no failure or no success (the curve is undefined).

    Examples:
        >>> fpr, tpr, thr = roc_curve([0.1, 0.4, 0.35, 0.8], [False, False, True, True])
        >>> fpr.tolist(), tpr.tolist(), thr.tolist()
        ([0.0, 0.0, 0.5, 0.5, 1.0], [0.0, 0.5, 0.5, 1.0, 1.0], [0.8, 0.4, 0.35, 0.1, -inf])
    """
    s, f = _check(scores, failed, "roc_curve")
    if f.all() or not f.any():
        raise ValueError(
            f"roc_curve: needs failures and successes, got {int(f.sum())} failed of {f.size}."
        )
    codes, m = _codes(s, f)
    counts = np.bincount(codes, minlength=2 * m)
    # flagged above the i-th largest distinct value: the counts of the i larger values
    pos = np.concatenate([[0], np.cumsum(counts[m:][::-1])])
    neg = np.concatenate([[0], np.cumsum(counts[:m][::-1])])
    thresholds = np.concatenate([np.unique(s)[::-1], [-np.inf]])
    return neg / neg[-1], pos / pos[-1], thresholds


def _by_task(tasks: Sequence[str]) -> dict[str, np.ndarray]:
    """``{task: indices of its episodes}`` in order of first appearance."""
    groups: dict[str, list[int]] = {}
    for i, t in enumerate(tasks):
        groups.setdefault(t, []).append(i)
    return {t: np.asarray(ix) for t, ix in groups.items()}


def _mean_finite(values: np.ndarray, axis: int = 0) -> np.ndarray:
    """Mean over ``axis`` of the finite entries; ``nan`` where none is."""
    ok = np.isfinite(values)
    n = ok.sum(axis=axis)
    total = np.where(ok, values, 0.0).sum(axis=axis)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(n > 0, total / np.maximum(n, 1), np.nan)


def within_task_auroc(
    scores: Sequence[float], failed: Sequence[bool], tasks: Sequence[str]
) -> dict[str, Any]:
    """The mean of the per-task AUROCs, so that telling tasks apart is not what is measured.

    Args:
        scores: ``[n]`` per-episode scores.
        failed: ``[n]`` outcomes, ``True`` = failed.
        tasks: ``[n]`` the task of every episode.

    Returns:
        ``{"auroc": mean over the tasks with both outcomes (nan if none), "n_tasks": how many
        such tasks, "per_task": {task: its AUROC, or None with a single outcome}}``.

    Raises:
        ValueError: as :func:`auroc`, or ``tasks`` of another length.

    Examples:
        >>> r = within_task_auroc([0.9, 0.1, 0.5, 0.6, 0.2], [True, False, True, False, False],
        ...                       ["a", "a", "b", "b", "c"])
        >>> r["auroc"], r["n_tasks"], r["per_task"]
        (0.5, 2, {'a': 1.0, 'b': 0.0, 'c': None})
    """
    s, f = _check(scores, failed, "within_task_auroc")
    tasks = _check_tasks(tasks, s.size, "within_task_auroc")
    per_task = {}
    for task, ix in _by_task(tasks).items():
        value = auroc(s[ix], f[ix])
        per_task[task] = None if math.isnan(value) else value
    defined = [v for v in per_task.values() if v is not None]
    return {
        "auroc": float(np.mean(defined)) if defined else math.nan,
        "n_tasks": len(defined),
        "per_task": per_task,
    }


def task_identity_auroc(
    scores: Sequence[float], failed: Sequence[bool], tasks: Sequence[str]
) -> float:
    """The pooled AUROC of task identity alone: every score replaced by its task's mean score.

    Close to the pooled :func:`auroc` of the score itself: the pooled figure is mostly the
    score telling the tasks that fail from those that succeed.

    Args:
        scores, failed, tasks: as :func:`within_task_auroc`.

    Examples:
        >>> scores, failed = [0.9, 0.8, 0.1, 0.2], [True, False, False, False]
        >>> tasks = ["hard", "hard", "easy", "easy"]
        >>> auroc(scores, failed), round(task_identity_auroc(scores, failed, tasks), 3)
        (1.0, 0.833)
    """
    s, f = _check(scores, failed, "task_identity_auroc")
    tasks = _check_tasks(tasks, s.size, "task_identity_auroc")
    means = np.empty_like(s)
    for ix in _by_task(tasks).values():
        means[ix] = s[ix].mean()
    return auroc(means, f)


def _draw_counts(codes: np.ndarray, m: int, draws: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``[n]`` episode codes (:func:`_codes`) and ``[B, n']`` drawn episode indices -> ``[B, m]``
    drawn failures and ``[B, m]`` drawn successes at each distinct score."""
    b = draws.shape[0]
    flat = codes[draws] + (2 * m) * np.arange(b)[:, None]
    counts = np.bincount(flat.ravel(), minlength=b * 2 * m).reshape(b, 2, m)
    return counts[:, 1], counts[:, 0]


def auroc_interval(
    scores: Sequence[float],
    failed: Sequence[bool],
    tasks: Sequence[str],
    *,
    within: bool,
    n_boot: int = 2000,
    seed: int = 0,
    level: float = 0.95,
) -> list[float]:
    """Percentile bootstrap interval of the pooled or the within-task AUROC, stratified by task.

    Every draw keeps the task set and resamples each task's episodes with replacement within
    the task (as many as it has); its statistic is :func:`auroc` of the drawn episodes
    (``within=False``) or ``within_task_auroc(...)["auroc"]`` (``within=True``; a task drawn with
    a single outcome drops out of that draw's mean). Draws whose statistic is ``nan`` are
    dropped.

    Args:
        scores, failed, tasks: as :func:`within_task_auroc`.

    Keyword Args:
        within: the within-task AUROC (``True``) or the pooled one.
        n_boot: bootstrap draws.
        seed: of ``np.random.default_rng`` (the interval is reproducible).
        level: interval coverage.

    Returns:
        ``[lo, hi]``; ``[nan, nan]`` when no draw gives a finite statistic.

    Raises:
        ValueError: as :func:`within_task_auroc`, ``n_boot < 1`` or ``level`` outside (0, 1).

    Examples:
        >>> rng = np.random.default_rng(0)
        >>> failed = rng.random(200) < 0.3
        >>> scores = rng.normal(size=200) + failed  # failures score one unit higher
        >>> tasks = ["a", "b"] * 100
        >>> lo, hi = auroc_interval(scores, failed, tasks, within=True)
        >>> lo < within_task_auroc(scores, failed, tasks)["auroc"] < hi, 0.5 < lo
        (True, True)
    """
    s, f = _check(scores, failed, "auroc_interval")
    tasks = _check_tasks(tasks, s.size, "auroc_interval")
    if n_boot < 1 or not 0 < level < 1:
        raise ValueError(
            f"auroc_interval: need n_boot >= 1 and 0 < level < 1, got n_boot={n_boot}, "
            f"level={level}."
        )
    rng = np.random.default_rng(seed)
    groups = _by_task(tasks)
    # [n_boot, n_t] drawn positions within each task, every task drawn in every draw
    local = {t: rng.integers(0, ix.size, size=(n_boot, ix.size)) for t, ix in groups.items()}
    if within:
        per_task = []
        for t, ix in groups.items():
            if f[ix].all() or not f[ix].any():
                continue  # a single outcome in every draw: never defined
            codes, m = _codes(s[ix], f[ix])
            per_task.append(_auroc_from_counts(*_draw_counts(codes, m, local[t])))
        stats = _mean_finite(np.asarray(per_task)) if per_task else np.full(n_boot, np.nan)
    else:
        codes, m = _codes(s, f)
        draws = np.concatenate([groups[t][local[t]] for t in groups], axis=1)  # [n_boot, n]
        stats = _auroc_from_counts(*_draw_counts(codes, m, draws))
    stats = stats[np.isfinite(stats)]
    if stats.size == 0:
        return [math.nan, math.nan]
    alpha = (1.0 - level) / 2.0
    lo, hi = np.quantile(stats, [alpha, 1.0 - alpha])
    return [float(lo), float(hi)]


def auroc_summary(
    scores: Sequence[float], failed: Sequence[bool], tasks: Sequence[str], *,
    n_boot: int = 2000, seed: int = 0,
) -> dict[str, Any]:
    """Pooled and within-task AUROC with their stratified bootstrap intervals
    (:func:`auroc_interval`), and the AUROC of task identity alone.

    Returns:
        ``{"pooled_auroc", "pooled_auroc_ci", "within_task_auroc", "n_tasks",
        "within_task_auroc_ci", "task_identity_auroc"}``.

    Examples:
        >>> out = auroc_summary([0.1, 0.9, 0.2, 0.8], [False, True, False, True], ["a"] * 4,
        ...                     n_boot=50)
        >>> out["pooled_auroc"], out["within_task_auroc"], out["n_tasks"]
        (1.0, 1.0, 1)
    """
    within = within_task_auroc(scores, failed, tasks)
    return {
        "pooled_auroc": auroc(scores, failed),
        "pooled_auroc_ci": auroc_interval(scores, failed, tasks, within=False, n_boot=n_boot,
                                          seed=seed),
        "within_task_auroc": within["auroc"], "n_tasks": within["n_tasks"],
        "within_task_auroc_ci": auroc_interval(scores, failed, tasks, within=True,
                                               n_boot=n_boot, seed=seed),
        "task_identity_auroc": task_identity_auroc(scores, failed, tasks),
    }


def _episode_scores(ep: EpisodeCalls, name: str) -> Sequence[float]:
    if name not in ep.scores:
        raise ValueError(
            f"score {name!r} missing from an episode of task {ep.task!r} "
            f"(it has {sorted(ep.scores)})."
        )
    return ep.scores[name]


def _selection(values: list[float], rows: list[tuple[EpisodeCalls, int]]):
    scores = np.asarray(values, dtype=float)
    failed = np.asarray([not ep.success for ep, _ in rows], dtype=bool)
    return scores, failed, [ep.task for ep, _ in rows], [i for _, i in rows]


def score_first_calls(
    episodes: Sequence[EpisodeCalls], name: str, k: int, *, running_only: bool = True
) -> tuple[np.ndarray, np.ndarray, list[str], list[int]]:
    """Per episode, the mean of score ``name`` over its first ``k`` planning calls.

    Args:
        episodes: the evaluation episodes.
        name: the score.
        k: how many of the first calls are averaged (``k >= 1``).

    Keyword Args:
        running_only: keep only the episodes that made at least ``k`` calls (still running at
            call ``k``): an episode that succeeds early would otherwise be told apart by its
            shortness. ``False``: every episode with a call, averaged over the calls it has
            (up to ``k``).

    Returns:
        ``(scores [n], failed [n], tasks [n], indices [n])`` of the kept episodes, ``indices``
        into ``episodes``.

    Raises:
        ValueError: ``k < 1``, or an episode without score ``name`` (the message names its task).

    Examples:
        >>> eps = [EpisodeCalls("a", True, {"u": [1.0]}, [8]),
        ...        EpisodeCalls("a", False, {"u": [2.0, 4.0]}, [8, 8])]
        >>> score_first_calls(eps, "u", 2)[0].tolist()
        [3.0]
        >>> score_first_calls(eps, "u", 2, running_only=False)[0].tolist()
        [1.0, 3.0]
    """
    if k < 1:
        raise ValueError(f"score_first_calls: k must be >= 1, got {k}.")
    values, rows = [], []
    for i, ep in enumerate(episodes):
        calls = _episode_scores(ep, name)
        if len(calls) >= (k if running_only else 1):
            values.append(float(np.mean(calls[:k])))
            rows.append((ep, i))
    return _selection(values, rows)


def score_at_call(
    episodes: Sequence[EpisodeCalls], name: str, j: int
) -> tuple[np.ndarray, np.ndarray, list[str], list[int]]:
    """Score ``name`` at call index ``j`` of the episodes that made more than ``j`` calls.

    Returns:
        As :func:`score_first_calls`.

    Raises:
        ValueError: ``j < 0``, or an episode without score ``name``.

    Examples:
        >>> eps = [EpisodeCalls("a", True, {"u": [1.0]}, [8]),
        ...        EpisodeCalls("a", False, {"u": [2.0, 4.0]}, [8, 8])]
        >>> scores, failed, tasks, idx = score_at_call(eps, "u", 1)
        >>> scores.tolist(), failed.tolist(), idx
        ([4.0], [True], [1])
    """
    if j < 0:
        raise ValueError(f"score_at_call: j must be >= 0, got {j}.")
    values, rows = [], []
    for i, ep in enumerate(episodes):
        calls = _episode_scores(ep, name)
        if len(calls) > j:
            values.append(calls[j])
            rows.append((ep, i))
    return _selection(values, rows)


def warning_at_false_alarm(
    scores: Sequence[float], failed: Sequence[bool], *, false_alarm: float = 0.1
) -> dict[str, Any]:
    """The warning "score > threshold" that flags at most ``false_alarm`` of the successes.

    Rule: with ``n0`` successes, ``a = floor(false_alarm * n0)`` of them may be flagged; the
    threshold is the smallest value with at most ``a`` success scores above it, i.e. the
    ``(n0 - a)``-th smallest success score (``-inf`` when ``a = n0``: every episode is flagged).
    Ties at the threshold are not flagged, so the achieved false-alarm rate can be below
    ``false_alarm``.

    Args:
        scores: ``[n]`` per-episode scores.
        failed: ``[n]`` outcomes, ``True`` = failed.

    Keyword Args:
        false_alarm: the largest fraction of successes that may be flagged, in ``[0, 1]``.

    Returns:
        ``{"threshold", "false_alarm_rate" (achieved), "flagged_failures", "failures",
        "detection_rate" (flagged_failures / failures)}``; without successes the threshold and
        both rates are ``nan`` and nothing is flagged; without failures ``detection_rate`` is
        ``nan``.

    Raises:
        ValueError: as :func:`auroc`, or ``false_alarm`` outside ``[0, 1]``.

    Examples:
        >>> r = warning_at_false_alarm([0.1, 0.2, 0.3, 0.4, 0.9, 0.35], [False] * 4 + [True] * 2,
        ...                            false_alarm=0.25)
        >>> r["threshold"], r["false_alarm_rate"], r["flagged_failures"], r["detection_rate"]
        (0.3, 0.25, 2, 1.0)
    """
    s, f = _check(scores, failed, "warning_at_false_alarm")
    if not 0 <= false_alarm <= 1:
        raise ValueError(f"warning_at_false_alarm: false_alarm={false_alarm} not in [0, 1].")
    succ = np.sort(s[~f])
    failures = int(f.sum())
    if succ.size == 0:
        return {"threshold": math.nan, "false_alarm_rate": math.nan, "flagged_failures": 0,
                "failures": failures, "detection_rate": math.nan}
    allowed = int(math.floor(false_alarm * succ.size + 1e-9))  # 0.1 * 30 is 3, not 2.9999
    threshold = -math.inf if allowed >= succ.size else float(succ[succ.size - allowed - 1])
    flagged = int((s[f] > threshold).sum())
    return {
        "threshold": threshold,
        "false_alarm_rate": float((succ > threshold).mean()),
        "flagged_failures": flagged,
        "failures": failures,
        "detection_rate": flagged / failures if failures else math.nan,
    }


def warning_report(
    episodes: Sequence[EpisodeCalls], name: str, k: int, *, false_alarm: float = 0.1
) -> dict[str, Any]:
    """A failure warning from the mean of score ``name`` over the first ``k`` calls.

    The episodes still running at call ``k`` (:func:`score_first_calls`, ``running_only``) are
    thresholded by :func:`warning_at_false_alarm`; a flagged failure's warning is available at
    the env step of its ``k``-th call, ``call_step(k - 1)``.

    Args:
        episodes: the evaluation episodes.
        name: the score.
        k: the calls averaged (``k >= 1``).

    Keyword Args:
        false_alarm: as :func:`warning_at_false_alarm`.

    Returns:
        :func:`warning_at_false_alarm`'s fields and ``"warning_step_mean"``,
        ``"warning_step_median"`` (over the flagged failures; ``nan`` if none), ``"episodes"``
        (the count kept), ``"pooled_auroc"``, ``"within_task_auroc"`` and ``"n_tasks"`` (tasks
        with both outcomes).

    Raises:
        ValueError: as :func:`score_first_calls` and :func:`warning_at_false_alarm`.

    Examples:
        >>> eps = [EpisodeCalls("a", False, {"u": [2.0, 3.0]}, [8, 8]),
        ...        EpisodeCalls("a", True, {"u": [0.0, 1.0]}, [8, 8])]
        >>> r = warning_report(eps, "u", 2, false_alarm=0.0)
        >>> r["flagged_failures"], r["warning_step_mean"], r["pooled_auroc"]
        (1, 8.0, 1.0)
    """
    scores, failed, tasks, idx = score_first_calls(episodes, name, k, running_only=True)
    report = warning_at_false_alarm(scores, failed, false_alarm=false_alarm)
    flagged = failed & (scores > report["threshold"])
    steps = [episodes[i].call_step(k - 1) for i, hit in zip(idx, flagged) if hit]
    within = within_task_auroc(scores, failed, tasks)
    report.update(
        warning_step_mean=float(np.mean(steps)) if steps else math.nan,
        warning_step_median=float(np.median(steps)) if steps else math.nan,
        episodes=len(idx),
        pooled_auroc=auroc(scores, failed),
        within_task_auroc=within["auroc"],
        n_tasks=within["n_tasks"],
    )
    return report


def _area(fpr: Sequence[float], tpr: Sequence[float]) -> float:
    """Trapezoid area under a curve given by its points (in the order given)."""
    x, y = np.asarray(fpr, dtype=float), np.asarray(tpr, dtype=float)
    return float((np.diff(x) * (y[1:] + y[:-1]) / 2).sum())


def plot_roc(
    curves: Mapping[str, tuple[Sequence[float], Sequence[float]]],
    path: str | Path,
    title: str = "",
) -> Path:
    """One PNG of ROC curves: a line per named curve (its AUROC in the legend) and chance.

    Drawn with Matplotlib's object-oriented API (a ``Figure`` saved by the Agg canvas, as in
    :mod:`sureflow_rl.plots`): no backend is selected and no pyplot state is touched; Matplotlib
    is imported only here.

    Args:
        curves: ``{label: (false_alarm_rate, detection_rate)}``, e.g. :func:`roc_curve`'s first
            two arrays.
        path: the PNG to write.
        title: the axes' title.

    Returns:
        ``path``.

    Examples:
        >>> import tempfile
        >>> fpr, tpr, _ = roc_curve([0.1, 0.4, 0.35, 0.8], [False, False, True, True])
        >>> plot_roc({"logvar": (fpr, tpr)}, Path(tempfile.mkdtemp()) / "roc.png").suffix
        '.png'
    """
    from matplotlib.figure import Figure

    path = Path(path)
    fig = Figure(figsize=(4.2, 4.0))
    ax = fig.subplots()
    for label, (fpr, tpr) in curves.items():
        ax.plot(fpr, tpr, label=f"{label} (AUROC {_area(fpr, tpr):.3f})")
    ax.plot([0, 1], [0, 1], linestyle="--", color="0.6", linewidth=1, label="chance (0.5)")
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1.01)
    ax.set_xlabel("false-alarm rate (successes flagged)")
    ax.set_ylabel("detection rate (failures flagged)")
    if title:
        ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(loc="lower right", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    return path
