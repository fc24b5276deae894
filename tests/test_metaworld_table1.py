"""recipes/metaworld_table1.py run as a script (tiny preset, one task; the ``slow`` tier): its
outputs, and that a second run recomputes nothing; its config errors through its ``main``, in
this process."""
from __future__ import annotations

import json
from pathlib import Path
from subprocess import CompletedProcess

import pytest
from _recipes import ROOT, run_script

SCRIPT = ROOT / "recipes" / "metaworld_table1.py"


def _run(tmp: Path, *overrides: str) -> CompletedProcess:
    args = [
        "preset=tiny", "groups=[hard]", "limit_tasks=1",
        f"work_dir={tmp / 'work'}", f"results_dir={tmp / 'results'}",
        f"demos_dir={tmp / 'demos'}", "demos_per_task=2", "demos_max_steps=200",
        "eval.episodes=3", "eval.max_steps=20", "eval.num_envs=2", "analysis.horizons=[10,20]",
        "analysis.taus=[0.6]", "stages=[collect,core,tau,single_task]",
        # demonstrations and evaluations in this process: no ParallelEnv workers to start beside
        # the other slow test files' (a ParallelEnv reset timed out under the full tier's load)
        "train_overrides=['dataset.num_envs=1','eval.parallel=false']", *overrides,
    ]
    return run_script(SCRIPT, args, timeout=600)


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("table1")
    first = _run(tmp)
    return tmp, first


def _records(tmp: Path) -> list[dict]:
    return json.loads((tmp / "results" / "seed0" / "hard.json").read_text())["records"]


@pytest.mark.slow  # the recipe run as a script
def test_every_evaluation_is_a_record_with_per_episode_outcomes(run):
    tmp, _ = run
    records = _records(tmp)
    assert {r["task"] for r in records} == {"assembly-v3"}  # limit_tasks=1
    keys = {(r["kind"], r["setting"], r["train_step"]) for r in records}
    assert keys == {("multi_task", "refine", 4), ("multi_task", "no_refine", 4),
                    ("multi_task", "tau0.6", 4), ("single_task", "refine", 2),
                    ("single_task", "no_refine", 2), ("single_task", "refine", 4),
                    ("single_task", "no_refine", 4)}
    for r in records:
        assert len(r["episode_seeds"]) == len(r["successes"]) == len(r["lengths"]) == 3
        assert r["final"] == (r["train_step"] == 4)
        assert r["render_interval"] == 10  # the chunk: frames rendered only where it plans
        if r["setting"] != "no_refine":  # one refined fraction per planning call
            assert [len(t) for t in r["refinement_trace"]] == [-(-n // 10) for n in r["lengths"]]
    by = {(r["kind"], r["setting"], r["train_step"]): r for r in records}
    # refinement on and off ran the same episode seeds
    assert (by["multi_task", "refine", 4]["episode_seeds"]
            == by["multi_task", "no_refine", 4]["episode_seeds"])


@pytest.mark.slow  # the recipe run as a script
def test_summary_holds_the_table_and_the_paired_tests(run):
    tmp, first = run
    summary = json.loads((tmp / "results" / "summary.json").read_text())
    hard = summary["table"]["multi_task"]["sureflow"]["hard"]["final"]
    assert set(hard) == {"refine", "no_refine", "tau0.6"}
    assert hard["refine"]["n_tasks"] == 1 and len(hard["refine"]["ci"]) == 2
    assert "top5" in summary["table"]["single_task"]["sureflow"]["hard"]
    assert "refine_vs_no_refine" in summary["paired"]["multi_task"]["sureflow"]
    assert summary["preset"] == "tiny" and summary["image_size"] == 32
    assert len(summary["episodes"]) == len(_records(tmp))
    assert "mcnemar_p" in summary["paired"]["multi_task"]["sureflow"]["refine_vs_no_refine"][
        "hard"]
    table = (tmp / "results" / "table.md").read_text()
    assert "DP3" in table and "this repo: sureflow, single-task" in table
    # the baselines are single-task: only the single-task policies are set beside them
    lwl = {(e["figure"], e["setting"]): e for e in summary["like_with_like"]}
    assert set(lwl) == {(f, s) for f in ("top5", "final") for s in ("refine", "no_refine")}
    assert list(lwl["top5", "refine"]["groups"]) == ["hard"]
    assert "## Like with like" in table
    assert "Meta-World Table I" in first.stdout
    for png in ("table1.png", "success_vs_horizon.png", "single_task_periodic.png"):
        assert (tmp / "results" / png).stat().st_size > 0, png


@pytest.mark.slow  # the recipe run as a script
def test_a_second_run_recomputes_nothing(run):
    tmp, _ = run
    before = _records(tmp)
    training = json.loads((tmp / "results" / "seed0" / "training.json").read_text())
    _run(tmp)
    assert _records(tmp) == before
    assert json.loads((tmp / "results" / "seed0" / "training.json").read_text()) == training
    invocations = json.loads((tmp / "results" / "invocations.json").read_text())
    assert len(invocations) == 2


def test_unknown_stage_is_an_error(tmp_path):
    from conftest import run_recipe

    with pytest.raises(ValueError, match="bogus"):
        run_recipe("metaworld_table1", ["stages=[core,bogus]", f"results_dir={tmp_path / 'r'}"])
    assert not (tmp_path / "r").exists()  # refused before any stage or record


@pytest.mark.slow  # the recipe run as a script
def test_collection_record_names_each_demonstration_seed(run):
    tmp, _ = run
    record = json.loads((tmp / "results" / "collection" / "seed0.json").read_text())
    task = record["per_task"]["assembly-v3"]
    assert len(task["episodes"]) == task["successes"] == 2
    assert all(set(e) >= {"attempt", "seed", "length"} for e in task["episodes"])
    # the evaluation episodes ran on other seeds than the demonstrations
    evaluated = {s for r in _records(tmp) for s in r["episode_seeds"]}
    assert not evaluated & {e["seed"] for e in task["episodes"]}
