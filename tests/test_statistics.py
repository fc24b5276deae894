"""Success-rate intervals and paired tests (sureflow_rl.evaluation.statistics)."""
from __future__ import annotations

import math

import pytest

from sureflow_rl.evaluation import EvaluationResult, TaskEvaluation
from sureflow_rl.evaluation.statistics import (
    bootstrap_group_mean,
    bootstrap_top_k,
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


def test_bootstrap_group_mean_interval_covers_and_narrows_with_tasks():
    few = bootstrap_group_mean([[1.0], [0.6], [0.9], [0.5]], seed=1)
    many = bootstrap_group_mean([[1.0], [0.6], [0.9], [0.5]] * 8, seed=1)
    assert few["mean"] == pytest.approx(0.75) == many["mean"]
    for r in (few, many):
        assert r["ci"][0] < r["mean"] < r["ci"][1]
    assert many["ci"][1] - many["ci"][0] < (few["ci"][1] - few["ci"][0]) * 0.7
    assert bootstrap_group_mean([[0.5], [0.5]])["ci"] == [0.5, 0.5]  # nothing varies


def test_bootstrap_group_mean_resamples_seeds_within_tasks():
    """Equal task means, seeds that disagree: the seed stage alone gives the interval width."""
    agree = bootstrap_group_mean([[0.5, 0.5]] * 3, seed=0)
    disagree = bootstrap_group_mean([[0.0, 1.0]] * 3, seed=0)
    assert agree["ci"] == [0.5, 0.5] and agree["n_seeds"] == 2
    assert disagree["mean"] == 0.5 and disagree["ci"][0] < 0.3 and disagree["ci"][1] > 0.7
    assert bootstrap_group_mean([[0.0, 1.0]] * 3, seed=0) == disagree  # seeded
    with pytest.raises(ValueError, match="task 1"):
        bootstrap_group_mean([[0.5], [1.5]])


def test_bootstrap_top_k_is_a_selected_maximum():
    """Five evaluations of one 0.5-rate policy: the top-2 figure sits above the mean of all,
    and its interval is that of the re-selected maximum, not of one evaluation."""
    import numpy as np

    rng = np.random.default_rng(0)
    evals = [[list(rng.random(20) < 0.5) for _ in range(5)] for _ in range(6)]
    all_mean = float(np.mean([[np.mean(e) for e in t] for t in evals]))
    r = bootstrap_top_k(evals, k=2, seed=3)
    assert r["mean"] > all_mean
    assert r["ci"][0] < r["mean"] < r["ci"][1] and r["n_evaluations"] == 5 and r["k"] == 2
    one = bootstrap_top_k(evals, k=5, seed=3)  # k = every evaluation: the plain mean
    assert one["mean"] == pytest.approx(all_mean)
    with pytest.raises(ValueError, match="task 0"):
        bootstrap_top_k([[[True] * 20, [True] * 10]])


def test_holm_correction_hand_example_monotone_and_capped():
    from sureflow_rl.evaluation.statistics import holm_correction

    # sorted 0.01, 0.03, 0.04 -> 3 * 0.01, 2 * 0.03, max(0.06, 1 * 0.04); back in input order
    assert holm_correction([0.01, 0.04, 0.03]) == pytest.approx([0.03, 0.06, 0.06])
    p = [0.2, 0.001, 0.5, 0.04, 0.03, 0.9]
    adjusted = holm_correction(p)
    order = sorted(range(len(p)), key=p.__getitem__)
    assert all(adjusted[i] <= adjusted[j] for i, j in zip(order, order[1:]))  # monotone
    assert all(q >= x for q, x in zip(adjusted, p)) and max(adjusted) == 1.0  # capped at 1
    assert holm_correction([]) == []
    with pytest.raises(ValueError, match=r"pvalues\[1\] = nan"):
        holm_correction([0.1, math.nan])
