"""Failure-warning statistics (sureflow_rl.evaluation.failure_warning)."""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from sureflow_rl.evaluation.failure_warning import (
    EpisodeCalls,
    auroc,
    auroc_interval,
    plot_roc,
    roc_curve,
    score_at_call,
    score_first_calls,
    task_identity_auroc,
    warning_at_false_alarm,
    warning_report,
    within_task_auroc,
)


def _pairs_auroc(scores, failed):
    """AUROC by counting every (failure, success) pair, ties 1/2."""
    s, f = np.asarray(scores, float), np.asarray(failed, bool)
    pos, neg = s[f][:, None], s[~f][None, :]
    return float(((pos > neg) + 0.5 * (pos == neg)).mean())


def _random_data(n, seed, shift=1.0, tasks=4):
    rng = np.random.default_rng(seed)
    failed = rng.random(n) < 0.4
    scores = rng.normal(size=n) + shift * failed
    return scores, failed, [f"t{i % tasks}" for i in range(n)]


def test_auroc_perfect_reversed_tied_and_one_class():
    failed = [False, False, True, True]
    assert auroc([1, 2, 3, 4], failed) == 1.0
    assert auroc([4, 3, 2, 1], failed) == 0.0
    assert auroc([5, 5, 5, 5], failed) == 0.5
    assert auroc([1, 5, 5, 9], failed) == 0.875  # the tie (5, 5) counts 1/2: 3.5 of 4 pairs
    assert math.isnan(auroc([1, 2], [True, True]))
    assert math.isnan(auroc([1, 2], [False, False]))


def test_auroc_equals_pair_count_and_roc_area_with_ties():
    rng = np.random.default_rng(7)
    for _ in range(20):
        n = int(rng.integers(5, 60))
        scores = rng.integers(0, 6, size=n).astype(float)  # many ties
        failed = rng.random(n) < 0.5
        if failed.all() or not failed.any():
            continue
        value = auroc(scores, failed)
        assert value == pytest.approx(_pairs_auroc(scores, failed), abs=1e-12)
        fpr, tpr, _ = roc_curve(scores, failed)
        area = float((np.diff(fpr) * (tpr[1:] + tpr[:-1]) / 2).sum())
        assert area == pytest.approx(value, abs=1e-12)


def test_roc_curve_runs_from_origin_to_one_with_strict_threshold_rule():
    scores, failed, _ = _random_data(50, seed=3)
    scores = np.round(scores, 1)  # ties
    fpr, tpr, thr = roc_curve(scores, failed)
    assert (fpr[0], tpr[0], fpr[-1], tpr[-1]) == (0.0, 0.0, 1.0, 1.0)
    assert (np.diff(fpr) >= 0).all() and (np.diff(tpr) >= 0).all()
    for x, y, t in zip(fpr, tpr, thr):  # flagged means score > threshold
        assert x == pytest.approx((scores[~failed] > t).mean())
        assert y == pytest.approx((scores[failed] > t).mean())
    with pytest.raises(ValueError, match="0 failed"):
        roc_curve([1.0, 2.0], [False, False])


def test_non_finite_scores_and_length_mismatch_are_rejected():
    with pytest.raises(ValueError, match="2 non-finite"):
        auroc([1.0, math.nan, math.inf], [True, False, True])
    with pytest.raises(ValueError, match=r"\(3,\) and \(2,\)"):
        auroc([1.0, 2.0, 3.0], [True, False])
    with pytest.raises(ValueError, match="tasks has 2 entries for 3"):
        within_task_auroc([1.0, 2.0, 3.0], [True, False, True], ["a", "b"])


def test_pooled_auroc_from_task_identity_alone():
    """Failing tasks score high, but within each task failures and successes have the same
    scores: the pooled AUROC is all task identity, the within-task AUROC is chance."""
    hard, easy = [10.0, 11.0, 12.0], [0.0, 1.0, 2.0]
    scores = hard * 3 + hard + easy + easy * 3
    failed = [True] * 9 + [False] * 3 + [True] * 3 + [False] * 9
    tasks = ["hard"] * 12 + ["easy"] * 12
    pooled = auroc(scores, failed)
    assert pooled == pytest.approx(0.75)  # (81 cross pairs won + 54 within pairs at 1/2) / 144
    assert task_identity_auroc(scores, failed, tasks) == pytest.approx(pooled)
    within = within_task_auroc(scores, failed, tasks)
    assert within["auroc"] == 0.5 and within["per_task"] == {"hard": 0.5, "easy": 0.5}


def test_within_task_interval_covers_chance_where_pooled_excludes_it():
    rng = np.random.default_rng(0)
    n = 400
    hard = rng.random(n) < 0.5
    failed = rng.random(n) < np.where(hard, 0.8, 0.2)
    scores = rng.normal(size=n) + 3.0 * hard  # independent of the outcome within a task
    tasks = ["hard" if h else "easy" for h in hard]
    pooled = auroc_interval(scores, failed, tasks, within=False, n_boot=300)
    within = auroc_interval(scores, failed, tasks, within=True, n_boot=300)
    assert pooled[0] > 0.7
    assert within[0] < 0.5 < within[1]


def test_within_task_auroc_excludes_single_outcome_tasks():
    scores = [0.9, 0.1, 0.7, 0.6, 0.3, 100.0, 200.0]
    failed = [True, False, True, False, True, False, False]
    tasks = ["a", "a", "b", "b", "b", "c", "c"]  # c: successes only
    r = within_task_auroc(scores, failed, tasks)
    assert r["n_tasks"] == 2 and r["per_task"]["c"] is None
    assert r["per_task"]["b"] == 0.5 and r["auroc"] == pytest.approx((1.0 + 0.5) / 2)
    none = within_task_auroc([1.0, 2.0], [True, False], ["a", "b"])
    assert none["n_tasks"] == 0 and math.isnan(none["auroc"])


def test_auroc_interval_contains_estimate_narrows_and_is_seeded():
    small = _random_data(40, seed=1)
    large = _random_data(800, seed=1)
    for within in (False, True):
        point = {False: lambda d: auroc(*d[:2]),
                 True: lambda d: within_task_auroc(*d)["auroc"]}[within]
        lo_s, hi_s = auroc_interval(*small, within=within, n_boot=500)
        lo_l, hi_l = auroc_interval(*large, within=within, n_boot=500)
        assert lo_s <= point(small) <= hi_s and lo_l <= point(large) <= hi_l
        assert hi_l - lo_l < 0.5 * (hi_s - lo_s)
    assert auroc_interval(*small, within=True, seed=4) == auroc_interval(*small, within=True,
                                                                         seed=4)
    assert auroc_interval(*small, within=True, seed=4) != auroc_interval(*small, within=True,
                                                                         seed=5)


def test_auroc_interval_equals_a_loop_over_stratified_draws():
    """The vectorised counts against the per-draw statistic of the same stratified draws (each
    task resampled within itself, tasks in order of first appearance)."""
    scores, failed, tasks = _random_data(30, seed=2, tasks=3)
    scores = np.round(scores, 1)
    n_boot = 60
    rng = np.random.default_rng(11)
    groups = {t: np.flatnonzero(np.asarray(tasks) == t) for t in dict.fromkeys(tasks)}
    local = {t: rng.integers(0, ix.size, size=(n_boot, ix.size)) for t, ix in groups.items()}
    pooled, within = [], []
    for b in range(n_boot):
        idx = np.concatenate([groups[t][local[t][b]] for t in groups])
        pooled.append(auroc(scores[idx], failed[idx]))
        within.append(within_task_auroc(scores[idx], failed[idx], [tasks[i] for i in idx])["auroc"])
    for want, flag in ((pooled, False), (within, True)):
        want = np.asarray(want)
        want = np.quantile(want[np.isfinite(want)], [0.025, 0.975]).tolist()
        got = auroc_interval(scores, failed, tasks, within=flag, n_boot=n_boot, seed=11)
        assert got == pytest.approx(want, abs=1e-12)


def test_auroc_interval_undefined_without_both_outcomes_in_a_task():
    r = auroc_interval([1.0, 2.0, 3.0], [True, True, False], ["a", "a", "b"], within=True,
                       n_boot=20)
    assert all(math.isnan(x) for x in r)
    with pytest.raises(ValueError, match="level=1.5"):
        auroc_interval([1.0, 2.0], [True, False], ["a", "a"], within=False, level=1.5)


def _episodes():
    return [
        EpisodeCalls("a", True, {"u": [0.1]}, [8]),  # succeeded after one call
        EpisodeCalls("a", False, {"u": [0.5, 0.9, 0.7]}, [8, 4, 8]),
        EpisodeCalls("b", True, {"u": [0.2, 0.4]}, [6, 6]),
        EpisodeCalls("b", False, {"u": [0.3, 0.6, 0.8]}, [5, 5, 5]),
    ]


def test_score_first_calls_running_only_drops_short_episodes():
    eps = _episodes()
    scores, failed, tasks, idx = score_first_calls(eps, "u", 2)
    assert idx == [1, 2, 3] and tasks == ["a", "b", "b"]
    assert scores == pytest.approx([0.7, 0.3, 0.45]) and failed.tolist() == [True, False, True]
    scores, _, _, idx = score_first_calls(eps, "u", 2, running_only=False)
    assert idx == [0, 1, 2, 3] and scores[0] == pytest.approx(0.1)  # its one call
    assert score_first_calls(eps, "u", 3)[3] == [1, 3]
    with pytest.raises(ValueError, match="k must be >= 1"):
        score_first_calls(eps, "u", 0)


def test_score_at_call_keeps_episodes_with_more_calls():
    scores, failed, tasks, idx = score_at_call(_episodes(), "u", 2)
    assert idx == [1, 3] and scores.tolist() == [0.7, 0.8] and tasks == ["a", "b"]
    assert score_at_call(_episodes(), "u", 0)[3] == [0, 1, 2, 3]


def test_missing_score_names_the_task():
    with pytest.raises(ValueError, match="'logvar' missing .* task 'a'"):
        score_first_calls(_episodes(), "logvar", 1)


def test_warning_threshold_is_the_smallest_within_the_false_alarm_budget():
    scores, failed, _ = _random_data(300, seed=5)
    succ = scores[~failed]
    for fa in (0.0, 0.05, 0.1, 0.3):
        r = warning_at_false_alarm(scores, failed, false_alarm=fa)
        allowed = math.floor(fa * succ.size + 1e-9)
        assert (succ > r["threshold"]).sum() <= allowed
        assert r["false_alarm_rate"] <= fa
        assert (succ >= r["threshold"]).sum() > allowed  # any lower threshold flags more
        assert r["flagged_failures"] == (scores[failed] > r["threshold"]).sum()
        assert r["detection_rate"] == r["flagged_failures"] / r["failures"]
    r = warning_at_false_alarm([0.1, 0.2, 0.3, 0.4, 0.9], [False] * 4 + [True], false_alarm=1.0)
    assert r["threshold"] == -math.inf and r["false_alarm_rate"] == 1.0
    none = warning_at_false_alarm([0.5], [True])
    assert math.isnan(none["threshold"]) and none["flagged_failures"] == 0
    with pytest.raises(ValueError, match="false_alarm=1.5"):
        warning_at_false_alarm([0.5], [True], false_alarm=1.5)


def test_warning_report_warning_step_is_the_sum_of_horizons():
    eps = _episodes() + [EpisodeCalls("b", True, {"u": [0.1, 0.2, 0.1]}, [6, 6, 6])]
    r = warning_report(eps, "u", 3, false_alarm=0.0)
    # running at call 3: episodes 1, 3 (failures) and 4 (success, mean 0.133): both flagged
    assert r["episodes"] == 3 and r["flagged_failures"] == 2 and r["false_alarm_rate"] == 0.0
    assert r["warning_step_mean"] == pytest.approx(((8 + 4) + (5 + 5)) / 2)
    assert r["warning_step_median"] == pytest.approx(11.0)
    assert r["pooled_auroc"] == 1.0 and r["within_task_auroc"] == 1.0 and r["n_tasks"] == 1
    first = warning_report(eps, "u", 1, false_alarm=0.0)  # every episode; threshold 0.2
    assert first["episodes"] == 5 and first["threshold"] == 0.2
    assert first["flagged_failures"] == 2 and first["warning_step_mean"] == 0.0  # at call 0


def test_episode_calls_validation_names_task_and_score():
    with pytest.raises(ValueError, match="task 'push'.*score 'logvar' has 1 values.*2 horizons"):
        EpisodeCalls("push", True, {"entropy": [0.1, 0.2], "logvar": [0.1]}, [8, 8])
    with pytest.raises(ValueError, match="task 'push' has negative"):
        EpisodeCalls("push", True, {}, [8, -1])
    ep = EpisodeCalls("push", True, {"u": [1, 2, 3]}, [8, 4, 8])
    assert ep.calls == 3 and [ep.call_step(j) for j in range(3)] == [0, 8, 12]
    with pytest.raises(ValueError, match="j=3 outside"):
        ep.call_step(3)
    with pytest.raises(dataclasses.FrozenInstanceError):
        ep.success = False


def test_plot_roc_writes_a_png(tmp_path):
    scores, failed, _ = _random_data(60, seed=9)
    fpr, tpr, _ = roc_curve(scores, failed)
    path = plot_roc({"u": (fpr, tpr), "chance-like": ([0, 1], [0, 1])}, tmp_path / "roc.png",
                    title="first 2 calls")
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
