"""recipes/urflow_study.py run as a script (tiny preset, one task per group; the ``slow``
tier): every setting is a record on the episodes of ``off``, thresholds come from held-out
episodes, the matched control gets its horizon, and a second run recomputes nothing."""
from __future__ import annotations

import json
from pathlib import Path
from subprocess import CompletedProcess

import pytest
from _recipes import ROOT, run_script

SCRIPT = ROOT / "recipes" / "urflow_study.py"
# the demonstrations from one env in this process (dataset.num_envs=1): no ParallelEnv workers
# to start beside the other slow test files' (a ParallelEnv reset once timed out under that load)
PROTOCOL = ('protocol_overrides=["preset=tiny","eval.num_envs=1","eval.max_steps=12",'
            '"demos_max_steps=200","demos_per_task=2","demos_dir={demos}",'
            '"train_overrides=[\'dataset.num_envs=1\']"]')


def _run(tmp: Path, *overrides: str) -> CompletedProcess:
    args = ["limit_tasks=1", "episodes=2", "tune.episodes=1",
            f"results_dir={tmp / 'results'}", f"work_dir={tmp / 'work'}",
            PROTOCOL.format(demos=tmp / "demos"), "cost.repeats=2", "candidates=3",
            "benchmarks.metaworld.groups=[very_hard]", "earlier_records=[]", *overrides]
    return run_script(SCRIPT, args, timeout=900)


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("urflow_study")
    return tmp, _run(tmp)


def _records(path: Path) -> list[dict]:
    return json.loads(path.read_text())["records"]


@pytest.mark.slow  # the recipe run as a script
def test_every_setting_runs_on_the_episodes_of_off(run):
    tmp, _ = run
    records = _records(tmp / "results" / "metaworld" / "seed0" / "very_hard.json")
    by = {r["setting"]: r for r in records}
    assert "off" in by and len(by) == 12  # every setting of recipes/urflow_study.yaml
    for r in records:
        assert r["episode_seeds"] == by["off"]["episode_seeds"]
        assert len(r["calls"]) == 2 and all(ep["steps"] for ep in r["calls"])
        assert sum(r["calls"][0]["steps"]) == r["lengths"][0]


@pytest.mark.slow
def test_thresholds_come_from_held_out_episodes(run):
    tmp, _ = run
    tuning = _records(tmp / "results" / "metaworld" / "tuning" / "seed0" / "very_hard.json")
    held_out = {s for r in tuning for s in r["episode_seeds"]}
    evaluated = {s for r in _records(tmp / "results" / "metaworld" / "seed0" / "very_hard.json")
                 for s in r["episode_seeds"]}
    assert held_out and not held_out & evaluated
    choices = json.loads((tmp / "results" / "metaworld" / "choices.json").read_text())
    for gate in ("gate_logvar", "gate_spread"):
        entry = choices["very_hard"][gate]
        assert entry["threshold"] in [g["threshold"] for g in entry["grid"]]
        assert len(entry["grid"]) == 3
    assert 1 <= choices["very_hard"]["fixed_logvar"]["replan_interval"] <= 10


@pytest.mark.slow
def test_summary_has_paired_tests_costs_and_the_warning(run):
    tmp, _ = run
    summary = json.loads((tmp / "results" / "summary.json").read_text())
    pooled = summary["benchmarks"]["metaworld"]["pooled"]
    for name, entry in pooled.items():
        assert 0 <= entry["success_ci"][0] <= entry["success"] <= entry["success_ci"][1] <= 1
        assert entry["ms_per_call"] > 0
        if name != "off":
            assert entry["vs_off"]["mcnemar_p_holm"] >= entry["vs_off"]["mcnemar_p"]
    assert "warning" in summary["benchmarks"]["metaworld"]
    assert (tmp / "results" / "table.md").read_text().startswith("# The URFlow study")
    assert (tmp / "results" / "metaworld_success.png").is_file()


@pytest.mark.slow
def test_a_second_run_recomputes_nothing(run):
    tmp, _ = run
    path = tmp / "results" / "metaworld" / "seed0" / "very_hard.json"
    before = path.read_text()
    second = _run(tmp, "stages=[train,tune,evaluate]")
    assert path.read_text() == before
    assert "[off]" not in second.stdout + second.stderr  # no evaluation was logged
