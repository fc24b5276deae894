"""The URFlow study's analysis (sureflow_rl.evaluation.urflow_study and its report): settings,
paired comparisons with the Holm correction, matched horizons, thresholds, failure warning."""
from __future__ import annotations

import math

import numpy as np
import pytest

from sureflow_rl.evaluation.records import EvaluationRecord
from sureflow_rl.evaluation.urflow_study import (
    StudySetting,
    against_controls,
    applied,
    matched_interval,
    paired_against,
    summarize_settings,
    threshold_grid,
    warning_analysis,
)
from sureflow_rl.evaluation.urflow_study_report import format_warning, recommended_settings
from sureflow_rl.modules import SUREFlowActor, SUREFlowConfig


def record(setting, task, successes, *, calls=None, seeds=None, time_s=1.0):
    n = len(successes)
    calls = calls or [{"logvar_mean": [0.0], "steps": [10]} for _ in range(n)]
    return EvaluationRecord(
        model="sureflow", kind="multi_task", group="hard", task=task, seed=0, setting=setting,
        train_step=5, final=True, episode_seeds=seeds or list(range(n)),
        successes=list(successes), lengths=[10 * len(c["steps"]) for c in calls], calls=calls,
        policy_time_s=time_s, policy_calls=sum(len(c["steps"]) for c in calls))


def test_setting_from_dict_names_unknown_fields_and_impossible_gates():
    assert StudySetting.from_dict("g", {"gate": "logvar"}).needs_tuning
    assert not StudySetting.from_dict("g", {"gate": "logvar", "threshold": 1.0}).needs_tuning
    with pytest.raises(ValueError, match="unknown fields \\['tau'\\]"):
        StudySetting.from_dict("x", {"tau": 0.9})
    with pytest.raises(ValueError, match="candidates >= 2"):
        StudySetting.from_dict("x", {"gate": "spread"})


def test_matched_interval_matches_the_planning_calls():
    lengths = [200] * 10
    assert matched_interval(lengths, 20.0, 10) == 10
    assert matched_interval(lengths, 40.0, 10) == 5
    assert matched_interval(lengths, 200.0, 10) == 1
    # 200 / 7 and 200 / 6 give 29 and 34 calls: 31 is closer to 29
    assert matched_interval(lengths, 31.0, 10) == 7


def test_threshold_grid_takes_quantiles_of_finite_scores():
    assert threshold_grid([None, 0.0, 10.0, math.nan], [0.5]) == [5.0]
    with pytest.raises(ValueError, match="no finite"):
        threshold_grid([None], [0.5])
    with pytest.raises(ValueError, match="not in"):
        threshold_grid([1.0], [1.0])


def test_paired_against_pairs_by_task_and_seed_not_by_order():
    a = [record("x", "t1", [True, False], seeds=[1, 2]), record("x", "t2", [True], seeds=[3])]
    b = [record("off", "t2", [False], seeds=[3]), record("off", "t1", [False, True], seeds=[2, 1])]
    cmp = paired_against(a, b)
    # t1 seed 1: x succeeds, off succeeds; seed 2: both fail; t2: only x
    assert cmp["discordant"] == [1, 0] and cmp["n"] == 3
    with pytest.raises(ValueError, match="not paired"):
        paired_against(a, [record("off", "t1", [True, True], seeds=[1, 2])])


def test_summarize_settings_holm_corrects_over_the_settings():
    off = record("off", "t", [False] * 30)
    good = record("good", "t", [True] * 30, time_s=3.0)
    same = record("same", "t", [False] * 30)
    out = summarize_settings([off, good, same], ["off", "good", "same"])
    raw, holm = out["good"]["vs_off"]["mcnemar_p"], out["good"]["vs_off"]["mcnemar_p_holm"]
    assert raw < 1e-8 and holm == pytest.approx(2 * raw)  # two settings compared with off
    assert out["same"]["vs_off"]["mcnemar_p_holm"] == 1.0
    assert out["good"]["cost_vs_off"] == pytest.approx(3.0)
    assert out["good"]["planning_calls_mean"] == 1.0


def test_recommended_needs_a_significant_gain_on_every_benchmark():
    def bench(diff, p):
        return {"pooled": {"off": {}, "x": {"vs_off": {"difference": diff, "mcnemar_p_holm": p}}}}

    assert recommended_settings({"a": bench(0.1, 0.01), "b": bench(0.05, 0.04)}) == ["x"]
    assert recommended_settings({"a": bench(0.1, 0.01), "b": bench(0.05, 0.2)}) == []
    assert recommended_settings({"a": bench(-0.1, 0.001)}) == []


def test_applied_restores_the_sampler_and_leaves_the_policy_alone():
    cfg = SUREFlowConfig.preset("tiny", use_language=False, cameras=(), state_dim=3)
    actor = SUREFlowActor(cfg)
    gate = StudySetting("g", gate="logvar", candidates=3, selection="lowest_logvar")
    with applied(actor, gate, threshold=0.5) as target:
        assert target is actor and actor.gate_threshold == 0.5 and actor.refine_steps == 0
    assert (actor.gate, actor.candidates, actor.refine_steps) == ("none", 1, cfg.refine_steps)
    authors = StudySetting("a", refine=True, logvar_head="authors", head_seed=1)
    with applied(actor, authors) as target:
        assert target is not actor and target.config.logvar_head == "authors"
    assert actor.config.logvar_head == "features"
    with pytest.raises(ValueError, match="needs a threshold"):
        with applied(actor, StudySetting("g", gate="logvar")):
            pass


def test_warning_analysis_finds_an_informative_score_within_tasks():
    rng = np.random.default_rng(0)
    records = []
    for task in ("t1", "t2"):
        ok = rng.random(60) < 0.5
        calls = [{"s": [float(not o) + 0.3 * rng.standard_normal() for _ in range(4)],
                  "noise": [float(rng.standard_normal()) for _ in range(4)],
                  "steps": [10, 10, 10, 10]} for o in ok]
        records.append(record("ref", task, ok.tolist(), calls=calls))
    out = warning_analysis(records, ["s", "noise"], ks=(1, 3), calls_at=(2,), n_boot=200)
    assert out["s"]["first3"]["within_task_auroc"] > 0.95
    assert out["s"]["first3"]["warning_step_median"] == 20  # the 3rd call is made at step 20
    lo, hi = out["noise"]["first3"]["within_task_auroc_ci"]
    assert lo < 0.5 < hi
    assert out["s"]["call2"]["episodes"] == 120


def test_warning_table_names_a_score_the_reference_does_not_record():
    rng = np.random.default_rng(0)
    ok = (rng.random(40) < 0.5).tolist()
    # one chunk drawn per call: the spread of the samples is NaN (None in the record)
    calls = [{"s": [float(rng.standard_normal())] * 3, "spread": [math.nan] * 3,
              "steps": [0, 10, 20]} for _ in ok]
    out = warning_analysis([record("off", "t", ok, calls=calls)], ["s", "spread"], ks=(1,),
                           calls_at=(0,), n_boot=50)
    text = format_warning({"reference": "off", **out})
    assert "| s | first1 |" in text
    assert "| spread |" not in text
    assert "Not recorded on the `off` episodes: `spread`." in text


def test_records_write_nan_statistics_as_none():
    rec = record("x", "t", [True], calls=[{"spread": [math.nan], "steps": [10]}])
    assert rec.calls[0]["spread"] == [None]


def test_records_store_call_statistics_to_six_digits_and_steps_as_ints():
    rec = record("x", "t", [True], calls=[{"spread": [0.123456789], "steps": [10]}])
    assert rec.calls[0] == {"spread": [0.123457], "steps": [10]}


def test_against_controls_pairs_each_setting_with_its_control_and_holm_corrects():
    gate = record("gate", "t", [True] * 30)
    fixed = record("fixed", "t", [False] * 30)
    best = record("best", "t", [False] * 30)
    mean = record("mean", "t", [False] * 30)
    out = against_controls([gate, fixed, best, mean],
                           {"gate": "fixed", "best": "mean", "absent": "fixed"})
    assert list(out) == ["gate", "best"] and out["gate"]["control"] == "fixed"
    assert out["gate"]["discordant"] == [30, 0] and out["best"]["discordant"] == [0, 0]
    assert out["gate"]["mcnemar_p_holm"] == pytest.approx(2 * out["gate"]["mcnemar_p"])


def test_observation_batch_uses_a_known_instruction_of_a_precomputed_encoder():
    import torch

    from sureflow_rl.evaluation.urflow_study import observation_batch
    from sureflow_rl.modules.language import PrecomputedTaskEncoder

    cfg = SUREFlowConfig.preset("tiny", cameras=(), state_dim=3, task_embedding_dim=4)
    encoder = PrecomputedTaskEncoder({"pick up the bowl": torch.zeros(4)})
    actor = SUREFlowActor(cfg, task_encoder=encoder)
    td = observation_batch(actor, 2, "pick_up_the_bowl")  # a task's name, not its instruction
    assert td[actor.tensor_keys.instruction] == ["pick up the bowl"] * 2
    actor(td)  # an unknown instruction would raise KeyError
