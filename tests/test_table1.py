"""Table I from evaluation records (sureflow_rl.evaluation: records, tables, published) and its
statistics."""
from __future__ import annotations

import numpy as np
import pytest

from sureflow_rl.evaluation.statistics import (
    bootstrap_group_mean,
    bootstrap_mean_of_groups,
    paired_comparison,
)
from sureflow_rl.evaluation.published import PUBLISHED_TABLE1
from sureflow_rl.evaluation.records import (
    EvaluationRecord,
    horizon_success,
    pooled_success_within,
)
from sureflow_rl.evaluation.tables import (
    format_like_with_like,
    format_paired,
    format_table1,
    like_with_like,
    summarize_table1,
)

GROUPS = {"easy": ["a", "b"], "hard": ["c"]}


def rec(task, successes, *, setting="refine", kind="multi_task", step=100, final=True,
        model="sureflow", seeds=None, lengths=None):
    group = next(g for g, ts in GROUPS.items() if task in ts)
    n = len(successes)
    return EvaluationRecord(
        model=model, kind=kind, group=group, task=task, seed=0, setting=setting,
        train_step=step, final=final, episode_seeds=list(seeds or range(n)),
        successes=list(successes), lengths=list(lengths or [50] * n),
    )


def test_group_figure_is_the_mean_of_task_rates():
    records = [rec("a", [1, 1, 1, 0]), rec("b", [1, 0, 0, 0]), rec("c", [0, 0, 0, 0])]
    s = summarize_table1(records, GROUPS, n_boot=200)
    table = s["table"]["multi_task"]["sureflow"]
    assert table["easy"]["final"]["refine"]["success_rate"] == pytest.approx(0.5)
    # the paper's average weights groups equally, the task average weights tasks
    assert table["mean_of_groups"]["final"]["refine"]["success_rate"] == pytest.approx(0.25)
    assert table["all_tasks"]["final"]["refine"]["success_rate"] == pytest.approx(1 / 3)


def test_missing_tasks_flag_the_figure_incomplete():
    s = summarize_table1([rec("a", [1, 0]), rec("c", [1, 1])], GROUPS, n_boot=100)
    table = s["table"]["multi_task"]["sureflow"]
    assert table["easy"]["final"]["refine"]["complete"] is False
    assert table["hard"]["final"]["refine"]["complete"] is True
    assert table["mean_of_groups"]["final"]["refine"]["complete"] is False
    assert "*" in format_table1(s)


def test_only_final_checkpoints_enter_the_final_figure():
    records = [rec("c", [1, 1], step=50, final=False), rec("c", [0, 0], step=100)]
    s = summarize_table1(records, GROUPS, n_boot=100)
    assert s["table"]["multi_task"]["sureflow"]["hard"]["final"]["refine"]["success_rate"] == 0.0


def test_top_k_averages_the_k_best_periodic_evaluations():
    rates = [0.0, 0.5, 1.0, 0.25, 0.75, 1.0, 0.0]
    records = [rec("c", [1] * int(4 * r) + [0] * (4 - int(4 * r)), kind="single_task",
                   step=10 * (i + 1), final=i == len(rates) - 1) for i, r in enumerate(rates)]
    s = summarize_table1(records, GROUPS, k=3, n_boot=100)
    fig = s["table"]["single_task"]["sureflow"]["hard"]["top3"]["refine"]
    assert fig["success_rate"] == pytest.approx((1.0 + 1.0 + 0.75) / 3)
    assert fig["n_evaluations"] == len(rates)
    assert s["table"]["single_task"]["sureflow"]["hard"]["final"]["refine"]["success_rate"] == 0.0


def test_top_k_leaves_out_a_policy_still_in_training():
    done = _single_task("c", [0.5, 0.5])
    running = [rec("a", [1] * 10, kind="single_task", step=10 * (i + 1), final=False)
               for i in range(2)]  # two periodic evaluations, no final one yet
    table = summarize_table1(done + running, GROUPS, k=2, n_boot=100)["table"]["single_task"]
    assert "easy" not in table["sureflow"]
    assert table["sureflow"]["hard"]["top2"]["refine"]["success_rate"] == pytest.approx(0.5)


def test_paired_test_pools_the_same_episodes_of_both_settings():
    on = [rec("a", [1, 1, 0, 1]), rec("c", [1, 0, 1, 1])]
    off = [rec("a", [0, 1, 0, 0], setting="no_refine"), rec("c", [1, 0, 0, 1],
                                                            setting="no_refine")]
    s = summarize_table1(on + off, GROUPS, n_boot=100)
    test = s["paired"]["multi_task"]["sureflow"]["refine_vs_no_refine"]["all_tasks"]
    expected = paired_comparison([1, 1, 0, 1, 1, 0, 1, 1], [0, 1, 0, 0, 1, 0, 0, 1])
    assert test["mcnemar_p"] == pytest.approx(expected["mcnemar_p"])
    assert test["discordant"] == [3, 0]
    assert test["n_tasks"] == 2
    assert "refine vs no_refine" in format_paired(s)


def test_unpaired_episode_seeds_raise():
    records = [rec("a", [1, 0]), rec("a", [1, 0], setting="no_refine", seeds=[7, 8])]
    with pytest.raises(ValueError, match="different episode seeds"):
        summarize_table1(records, GROUPS, n_boot=10)


def test_model_pairs_compare_two_models_on_the_same_seeds():
    records = [rec("c", [1, 1, 1]), rec("c", [0, 0, 1], model="no_urflow", setting="no_refine")]
    s = summarize_table1(records, GROUPS, n_boot=10,
                         model_pairs=[(("sureflow", "refine"), ("no_urflow", "no_refine"))])
    (cmp,) = s["model_comparisons"]
    assert cmp["tests"]["hard"]["difference"] == pytest.approx(2 / 3)


def test_record_rejects_unequal_episode_lists():
    with pytest.raises(ValueError, match="equally long"):
        EvaluationRecord(model="m", kind="multi_task", group="g", task="t", seed=0,
                         setting="refine", train_step=1, final=True, episode_seeds=[1, 2],
                         successes=[True], lengths=[3, 4])


def test_record_from_dict_names_the_source_and_missing_keys():
    with pytest.raises(ValueError, match=r"hard\.json record 3.*'successes'"):
        EvaluationRecord.from_dict({"model": "m", "kind": "multi_task", "group": "g",
                                    "task": "t", "seed": 0, "setting": "refine",
                                    "train_step": 1, "final": True, "episode_seeds": [1],
                                    "lengths": [2]}, source="hard.json record 3")


def test_record_round_trips_through_a_dict():
    r = rec("a", [True, False], lengths=[10, 200])
    assert EvaluationRecord.from_dict(r.to_dict()) == r


def test_horizon_success_counts_first_successes_within_the_horizon():
    assert horizon_success([True, True, False, True], [10, 60, 200, 200], [10, 59, 200]) == [
        0.25, 0.25, 0.75]


def test_pooled_success_within_pools_every_records_episodes():
    records = [rec("a", [True, False], lengths=[10, 200]),
               rec("b", [True, True], lengths=[60, 150])]
    assert pooled_success_within(records, [10, 100, 200]) == {
        "n_tasks": 2, "episodes": 4, "success_within": [0.25, 0.5, 0.75]}


def test_mean_of_groups_weights_groups_equally_and_covers_its_mean():
    groups = {"big": [[1.0]] * 9 + [[0.0]], "small": [[0.2], [0.4]]}
    r = bootstrap_mean_of_groups(groups, n_boot=2000)
    assert r["mean"] == pytest.approx((0.9 + 0.3) / 2)
    assert r["ci"][0] < r["mean"] < r["ci"][1]
    pooled = bootstrap_group_mean(groups["big"] + groups["small"], n_boot=10)["mean"]
    assert pooled == pytest.approx(9.6 / 12)


def test_mean_of_groups_top_k_matches_per_group_top_k():
    evals = {"g": [[[True, False], [True, True], [False, False]]],
             "h": [[[False, False], [True, False], [True, False]]]}
    r = bootstrap_mean_of_groups(evals, k=2, n_boot=500)
    assert r["mean"] == pytest.approx(((1.0 + 0.5) / 2 + 0.5) / 2)
    assert np.isfinite(r["ci"]).all()


def test_mean_of_groups_names_the_bad_group():
    with pytest.raises(ValueError, match="group 'bad'"):
        bootstrap_mean_of_groups({"ok": [[0.5]], "bad": [[1.5]]}, n_boot=10)


def _single_task(task, rates, setting="refine"):
    """Periodic single-task evaluations of 10 episodes each, the last one final."""
    return [rec(task, [1] * int(10 * r) + [0] * (10 - int(10 * r)), setting=setting,
                kind="single_task", step=10 * (i + 1), final=i == len(rates) - 1)
            for i, r in enumerate(rates)]


def test_like_with_like_compares_only_single_task_policies():
    records = [rec("c", [1] * 10)] + _single_task("c", [0.1, 0.1])  # multi-task 100%, single 10%
    entries = like_with_like(summarize_table1(records, GROUPS, k=2, n_boot=200),
                             figures=["top2"])
    assert [(e["figure"], e["setting"]) for e in entries] == [("top2", "refine")]
    ours = entries[0]["groups"]["hard"]["ours"]
    assert ours["success_rate"] == pytest.approx(0.1)
    dp = entries[0]["groups"]["hard"]["baselines"]["Diffusion Policy"]
    assert dp["difference"] == pytest.approx(10.0 - PUBLISHED_TABLE1["Diffusion Policy"]["hard"])


def test_like_with_like_verdict_is_where_the_published_value_falls():
    high = like_with_like(summarize_table1(_single_task("c", [1.0, 1.0]), GROUPS, k=2,
                                           n_boot=200), figures=["top2"])
    low = like_with_like(summarize_table1(_single_task("c", [0.0, 0.0]), GROUPS, k=2,
                                          n_boot=200), figures=["top2"])
    assert high[0]["groups"]["hard"]["baselines"]["DP3"]["verdict"] == "above"
    assert low[0]["groups"]["hard"]["baselines"]["DP3"]["verdict"] == "below"
    mixed = _single_task("a", [1.0, 1.0]) + _single_task("b", [0.0, 0.0])  # easy: CI ~[0, 1]
    entry = like_with_like(summarize_table1(mixed, GROUPS, k=2, n_boot=200), figures=["top2"])
    assert entry[0]["groups"]["easy"]["baselines"]["DP3"]["verdict"] == "within"


def test_like_with_like_mean_averages_the_baselines_over_the_covered_groups():
    records = _single_task("a", [0.5, 0.5]) + _single_task("c", [0.5, 0.5])
    entry = like_with_like(summarize_table1(records, GROUPS, k=2, n_boot=200),
                           figures=["top2"])[0]
    dp3 = PUBLISHED_TABLE1["DP3"]
    mean = entry["groups"]["mean_of_groups"]["baselines"]["DP3"]["published"]
    assert mean == pytest.approx((dp3["easy"] + dp3["hard"]) / 2)
    text = format_like_with_like([entry])
    assert "| this repo | 50.0 [" in text and f"{(dp3['easy'] + dp3['hard']) / 2:.1f} (" in text
