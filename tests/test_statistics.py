"""Success-rate intervals and paired tests (sureflow_rl.collectors.statistics)."""
from __future__ import annotations

import math

import pytest

from sureflow_rl.collectors import EvaluationResult, TaskEvaluation
from sureflow_rl.collectors.statistics import (
    compare_evaluations,
    paired_comparison,
    wilson_interval,
)


def test_wilson_interval_known_values_and_bounds():
    lo, hi = wilson_interval(18, 20)
    assert (round(lo, 4), round(hi, 4)) == (0.6990, 0.9721)
    lo, hi = wilson_interval(0, 20)
    assert lo == 0.0 and round(hi, 4) == 0.1611  # not degenerate at 0/n
    lo, hi = wilson_interval(5, 10)
    assert math.isclose(lo + hi, 1.0)  # symmetric around 1/2
    with pytest.raises(ValueError, match="3/2"):
        wilson_interval(3, 2)


def test_mcnemar_exact_p_values():
    # 6 discordant pairs all one way: p = 2 / 2**6; 5 vs 1: p = 2 * (1 + 6) / 2**6
    a, b = [True] * 6 + [True] * 4, [False] * 6 + [True] * 4
    assert paired_comparison(a, b)["mcnemar_p"] == pytest.approx(2 / 64)
    a, b = [True] * 5 + [False] + [True] * 4, [False] * 5 + [True] + [True] * 4
    r = paired_comparison(a, b)
    assert r["discordant"] == [5, 1] and r["mcnemar_p"] == pytest.approx(14 / 64)


def test_paired_interval_contains_difference_and_is_antisymmetric():
    a = [True] * 10 + [False] * 10
    b = [True] * 4 + [False] * 16
    r, s = paired_comparison(a, b), paired_comparison(b, a)
    assert r["difference"] == pytest.approx(0.3) and s["difference"] == pytest.approx(-0.3)
    lo, hi = r["difference_ci"]
    # Bonett-Price by hand: (7 / 22 - 1 / 22) +- 1.96 sqrt((8 / 22 - (6 / 22)^2) / 22)
    half = 1.959963984540054 * math.sqrt((8 / 22 - (6 / 22) ** 2) / 22)
    assert (lo, hi) == pytest.approx((6 / 22 - half, 6 / 22 + half))
    assert lo < 0.3 < hi and lo > 0  # 6 discordant pairs, all one way: excludes 0
    assert s["difference_ci"] == pytest.approx([-hi, -lo])
    # identical outcomes: difference 0, an interval of positive width around it
    same = paired_comparison(a, a)
    assert same["difference"] == 0 and same["difference_ci"][0] < 0 < same["difference_ci"][1]
    assert same["mcnemar_p"] == 1.0
    with pytest.raises(ValueError, match="20 and 19"):
        paired_comparison(a, b[:-1])


def _result(outcomes, seeds):
    res = EvaluationResult("toy")
    for task, succ in outcomes.items():
        res.per_task[task] = TaskEvaluation(task, seeds=list(seeds[task]), successes=list(succ),
                                            lengths=[1] * len(succ))
    return res


def test_compare_evaluations_pools_tasks_and_checks_seeds():
    seeds = {"a": [1, 2, 3, 4], "b": [5, 6, 7, 8]}
    on = _result({"a": [True, True, False, True], "b": [False, True, True, True]}, seeds)
    off = _result({"a": [True, False, False, True], "b": [False, True, True, False]}, seeds)
    cmp = compare_evaluations(on, off)
    assert cmp["overall"]["n"] == 8 and cmp["overall"]["discordant"] == [2, 0]
    assert cmp["overall"]["rate_a"] == pytest.approx(on.success_rate)
    assert cmp["per_task"]["b"]["discordant"] == [1, 0]
    other = _result({"a": [True] * 4, "b": [True] * 4}, {"a": [1, 2, 3, 9], "b": seeds["b"]})
    with pytest.raises(ValueError, match="'a'.*not paired"):
        compare_evaluations(on, other)
