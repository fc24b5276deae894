"""recipes/libero_suite.py run as a script in the LIBERO venv (tiny preset, one task, every
stage): its outputs, and that a second run recomputes nothing; its config errors through its
``main``, in this process. ``libero``-marked: runs in ``bash scripts/libero_env.sh``."""
from __future__ import annotations

import json
import re
import shutil
from pathlib import Path
from subprocess import CompletedProcess

import pytest
from _recipes import ROOT, run_script

SCRIPT = ROOT / "recipes" / "libero_suite.py"
TASK = "pick_up_the_black_bowl_between_the_plate_and_the_ramekin_and_place_it_on_the_plate"


def _run(tmp: Path, *extra: str, results: Path | None = None) -> CompletedProcess:
    args = [
        "preset=tiny", "limit_tasks=1", "expert.init_states=2", "expert.placements=1",
        "demos_per_task=1", "eval.episodes=2", "eval.max_steps=20",
        "eval.settings=[refine,no_refine,renoise]", "libero_pro.episodes=1",
        "libero_pro.perturbations=[object,task]", "libero_pro.original_instructions=[task]",
        f"results_dir={results or tmp / 'results'}",
        f"work_dir={tmp / 'work'}", f"demos_dir={tmp / 'demos'}", *extra,
    ]
    return run_script(SCRIPT, args, timeout=900)


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    pytest.importorskip("libero")
    tmp = tmp_path_factory.mktemp("libero_suite")
    _run(tmp)
    return tmp


@pytest.mark.libero
@pytest.mark.slow  # the recipe run as a script
def test_every_stage_writes_its_results(run):
    summary = json.loads((run / "results" / "summary.json").read_text())
    expert = summary["expert"]["libero_spatial"]["tasks"][TASK]
    assert expert["init_states"] == [0, 1] and len(expert["successes"]) == 2
    placed = summary["expert"]["libero_spatial"]["placements"]["tasks"][TASK]
    assert placed["init_states"] == [] and placed["episodes"] == 1
    assert placed["placement_seed"] == 1000  # expert.placement_seed + the run's seed (0)
    assert summary["collection"]["libero_spatial"]["per_task"][TASK]["successes"] == 1
    eps = {(e["setting"], e["condition"]): e for e in summary["episodes"]}
    assert set(eps) == ({(s, "") for s in ("refine", "no_refine", "renoise")}
                        | {(s, c) for s in ("refine", "no_refine")
                           for c in ("object", "task", "task/original_instruction")})
    # refinement on and off from the same init states and seeds
    assert eps["refine", ""]["episode_seeds"] == eps["no_refine", ""]["episode_seeds"]
    assert eps["refine", ""]["init_states"] == [0, 1]  # as the env reported them
    assert eps["refine", ""]["init_states_reported"]
    assert all(n <= 20 for e in eps.values() for n in e["lengths"])  # eval.max_steps
    pro = summary["libero_pro"]["libero_spatial"]
    # Table II's average is over the perturbations' own columns, not the original-instruction one
    assert pro["average_over"] == {"refine": ["object", "task"], "no_refine": ["object", "task"]}
    assert pro["paper"]["object"] == 0.92
    assert set(pro["paired"]["object"]) == {"refine_vs_no_refine"}
    pro_successes = [eps["refine", c]["successes"][0] for c in ("object", "task")]  # 1 episode
    assert pro["average"]["refine"] == sum(pro_successes) / 2
    # the task column again under the original instruction, on the same init states and seeds
    original = eps["no_refine", "task/original_instruction"]
    assert original["episode_seeds"] == eps["no_refine", "task"]["episode_seeds"]
    assert original["init_states"] == eps["no_refine", "task"]["init_states"]
    assert pro["original_instruction"]["task"]["no_refine"]["tasks"] == [TASK]
    table = (run / "results" / "table.md").read_text()
    assert "LIBERO-PRO" in table and "refine vs no_refine" in table
    assert ("| suite | expert (50 init states) | demos from | refine | no_refine | renoise "
            "| paper |") in table
    from sureflow_rl.collectors.policies import EXPERT_VERSIONS

    version = EXPERT_VERSIONS["libero"]  # the expert rate's version and the demonstrations'
    assert f"(v{version}) | expert v{version} | " in table.split("| libero_spatial (1 of")[1]
    assert "| libero_spatial object |" in table  # LIBERO-PRO's paired test
    assert "### A perturbed task under its original instruction" in table
    expert_rows = table.split("per task (nothing rendered)")[1].split("\n\n")[1]
    assert f"| {TASK} | " in expert_rows and "(2) | " in expert_rows  # 2 init states
    assert (run / "results" / "libero_spatial_per_task.png").stat().st_size > 0
    assert (run / "results" / "libero_pro.png").stat().st_size > 0  # both columns complete


def test_table_i_names_the_expert_a_suites_demonstrations_came_from(monkeypatch):
    monkeypatch.syspath_prepend(str(ROOT / "recipes"))
    from libero_suite import _demos_from

    assert _demos_from({"expert_version": 1, "per_task": {}}) == "expert v1"
    assert _demos_from({"per_task": {}}) == "expert (version not recorded)"
    assert _demos_from(None) == "-"  # no demonstrations collected


def _pro_record(task: str, setting: str, condition: str, successes: list[bool], seeds=None,
                group: str = "libero_spatial"):
    from sureflow_rl.evaluation.records import EvaluationRecord

    seeds = seeds or list(range(len(successes)))
    return EvaluationRecord(model="sureflow", kind="multi_task", group=group,
                            task=task, seed=0, setting=setting, train_step=8000, final=True,
                            episode_seeds=seeds, successes=successes,
                            lengths=[10] * len(successes), condition=condition)


def test_a_task_under_its_original_instruction_is_paired_with_its_perturbed_column(monkeypatch):
    monkeypatch.syspath_prepend(str(ROOT / "recipes"))
    from libero_suite import (
        _original_instruction_lines,
        condition_perturbation,
        original_instruction_table,
    )
    from omegaconf import OmegaConf

    cfg = OmegaConf.create({"libero_pro": {"original_instructions": ["task"],
                                           "settings": ["no_refine"]}})
    records = [  # task a: the new instruction 2 of 4, the original 4 of 4; task b: 1 and 1
        _pro_record("a", "no_refine", "task", [True, False, True, False]),
        _pro_record("a", "no_refine", "task/original_instruction", [True] * 4),
        _pro_record("b", "no_refine", "task", [True, False, False, False]),
        _pro_record("b", "no_refine", "task/original_instruction", [False, True, False, False]),
        _pro_record("a", "no_refine", "object", [False] * 4),  # another column: not paired
    ]
    c = original_instruction_table(records, cfg, "libero_spatial")["task"]["no_refine"]
    assert c["tasks"] == ["a", "b"]
    o = c["overall"]  # original - new, over the 8 paired episodes
    assert (o["rate_a"], o["rate_b"]) == (0.625, 0.375) and o["difference"] == 0.25
    assert o["discordant"] == [3, 1]  # only under the original / only under the new
    assert condition_perturbation("task/original_instruction") == ("task", True)
    row = _original_instruction_lines({"libero_spatial": {"original_instruction": {
        "task": {"no_refine": c}}}})[-1]
    assert row.startswith("| libero_spatial | task | no_refine | 37.5 [") and "| +25.0 [" in row
    records[1] = _pro_record("a", "no_refine", "task/original_instruction", [True] * 4,
                             seeds=[7, 8, 9, 10])
    with pytest.raises(ValueError, match="task 'a' was evaluated on different episode seeds"):
        original_instruction_table(records, cfg, "libero_spatial")


def test_the_average_over_suites_pools_their_tasks_and_pairs_the_settings(monkeypatch):
    monkeypatch.syspath_prepend(str(ROOT / "recipes"))
    from libero_suite import suite_average

    records = [  # the same task name in two suites stays two tasks
        _pro_record("a", "refine", "", [True, False, True, False], group="libero_spatial"),
        _pro_record("a", "no_refine", "", [True] * 4, group="libero_spatial"),
        _pro_record("a", "refine", "", [False] * 4, group="libero_goal"),
        _pro_record("a", "no_refine", "", [True, True, True, False], group="libero_goal"),
    ]
    out = suite_average(records, ["libero_goal", "libero_spatial"])
    assert out["n_tasks"] == 2 and out["cells"] == ["libero_goal", "libero_spatial"]
    rates = {s: f["success_rate"] for s, f in out["settings"].items()}
    assert rates == {"refine": 0.25, "no_refine": 0.875}  # the mean of the suites' rates
    lo, hi = out["settings"]["refine"]["ci"]
    assert lo <= 0.25 <= hi
    (test,) = out["paired"].values()  # refine against no_refine, on the same 8 episodes
    assert test["discordant"] == [0, 5]
    assert suite_average([], []) == {}


def test_only_cells_evaluated_on_all_their_tasks_enter_the_averages(monkeypatch):
    monkeypatch.syspath_prepend(str(ROOT / "recipes"))
    import libero_suite

    monkeypatch.setattr(libero_suite, "suite_tasks", lambda cfg, suite, p=None: ["a", "b"])
    done = [_pro_record(t, s, "", [True], group="libero_spatial")
            for t in "ab" for s in ("refine", "no_refine")]
    # a run stopped mid-stage: task b has only its refine evaluation
    partial = [_pro_record("a", s, "", [False], group="libero_goal")
               for s in ("refine", "no_refine")] + [
        _pro_record("b", "refine", "", [False], group="libero_goal")]
    pro = [_pro_record(t, s, "object", [True], group="libero_goal")
           for t in "ab" for s in ("refine", "no_refine")]
    kept = libero_suite.complete_cells(done + partial + pro, None, ["refine", "no_refine"])
    assert kept == done + pro
    assert libero_suite._partial(1, 2) == " (1 of 2 tasks)" and libero_suite._partial(2, 2) == ""


def test_the_libero_pro_plot_draws_only_columns_evaluated_on_all_their_tasks(monkeypatch,
                                                                          tmp_path):
    monkeypatch.syspath_prepend(str(ROOT / "recipes"))
    from libero_suite import plot_libero_pro

    def col(n_tasks):
        return {s: {"success_rate": 0.5, "ci": [0.3, 0.7], "n_tasks": n_tasks, "tasks_total": 10}
                for s in ("refine", "no_refine")}

    pro = {"libero_spatial": {"perturbations": {"object": col(10), "task": col(4)},
                              "paper": {"object": 0.92, "task": 0.0}},
           "libero_goal": {"perturbations": {}, "paper": {"object": 0.93}}}
    path = tmp_path / "libero_pro.png"
    drawn = plot_libero_pro(path, pro, ["refine", "no_refine"], "t")
    assert drawn == [("libero_spatial", "object")]
    assert path.stat().st_size > 0
    pro["libero_spatial"]["perturbations"]["object"]["refine"]["n_tasks"] = 9
    other = tmp_path / "none.png"
    assert plot_libero_pro(other, pro, ["refine", "no_refine"], "t") == []
    assert not other.exists()


@pytest.mark.libero
def test_an_unknown_setting_fails_before_any_stage(tmp_path):
    """The recipe's ``main``, in this process, refuses the setting before any stage."""
    pytest.importorskip("libero")
    from conftest import run_recipe

    with pytest.raises(ValueError, match=re.escape(
            "libero_pro.settings: unknown evaluation setting 'bogus'")):
        run_recipe("libero_suite", [
            "libero_pro.settings=[refine,bogus]", f"results_dir={tmp_path / 'results'}",
            f"work_dir={tmp_path / 'work'}", f"demos_dir={tmp_path / 'demos'}"])
    assert not (tmp_path / "results").exists()


@pytest.mark.libero
@pytest.mark.slow  # the recipe run as a script
def test_success_vs_horizon_ends_at_the_success_rate(run):
    summary = json.loads((run / "results" / "summary.json").read_text())
    entry = summary["success_vs_horizon"]["libero_spatial"]
    assert entry["horizons"] == [2, 5, 8, 10, 12, 15, 18, 20]  # 8 points up to eval.max_steps
    eps = {e["setting"]: e for e in summary["episodes"] if not e["condition"]}
    for setting, e in entry["settings"].items():
        within = e["success_within"]
        assert within == sorted(within)
        assert within[-1] == sum(eps[setting]["successes"]) / len(eps[setting]["successes"])
    assert (run / "results" / "libero_spatial_success_vs_horizon.png").stat().st_size > 0


@pytest.mark.libero
def test_tasks_picks_a_suites_tasks_by_index(monkeypatch):
    pytest.importorskip("libero")
    monkeypatch.syspath_prepend(str(ROOT / "recipes"))
    from libero_suite import suite_tasks
    from omegaconf import OmegaConf
    from utils import ConfigError

    from sureflow_rl.envs.libero import list_libero_tasks

    names = list_libero_tasks("libero_10")
    cfg = OmegaConf.create({"tasks": {"libero_10": [4, 0]}, "limit_tasks": None})
    assert suite_tasks(cfg, "libero_10") == [names[4], names[0]]
    assert suite_tasks(cfg, "libero_spatial") == list_libero_tasks("libero_spatial")
    with pytest.raises(ConfigError, match=r"tasks.libero_10: \[10\]"):
        suite_tasks(OmegaConf.create({"tasks": {"libero_10": [10]}}), "libero_10")


@pytest.mark.libero
@pytest.mark.slow  # the recipe run as a script
def test_second_run_recomputes_nothing(run):
    before = (run / "results" / "seed0" / "libero_spatial.json").read_text()
    demos = sorted(p.name for p in (run / "demos" / "libero").rglob("*"))
    _run(run)
    assert (run / "results" / "seed0" / "libero_spatial.json").read_text() == before
    assert sorted(p.name for p in (run / "demos" / "libero").rglob("*")) == demos
    invocations = json.loads((run / "results" / "invocations.json").read_text())
    assert len(invocations) == 2


@pytest.mark.libero
@pytest.mark.slow  # the recipe run as a script
def test_a_reworded_instruction_is_embedded_by_the_loaded_policy(run, tmp_path):
    """LIBERO-PRO `semantic` rewords the instruction; the policy trained by an earlier run is
    loaded from disk, whose saved embedding table knows only the trained instructions."""
    results = tmp_path / "results"
    shutil.copytree(run / "results", results)  # the module's run stays as it was
    _run(run, "stages=[libero_pro]", "libero_pro.perturbations=[semantic]",
         "libero_pro.settings=[no_refine]", results=results)
    summary = json.loads((results / "summary.json").read_text())
    eps = [e for e in summary["episodes"] if e["condition"] == "semantic"]
    assert [(e["setting"], len(e["successes"])) for e in eps] == [("no_refine", 1)]


@pytest.mark.libero
@pytest.mark.slow  # the recipe run as a script
def test_a_run_of_another_suite_keeps_the_earlier_suites_tables(run, tmp_path):
    results = tmp_path / "results"
    shutil.copytree(run / "results", results)
    _run(run, "suites=[libero_object]", "stages=[]", results=results)
    summary = json.loads((results / "summary.json").read_text())
    assert summary["suites"] == ["libero_spatial", "libero_object"]
    assert TASK in summary["expert"]["libero_spatial"]["tasks"]
    assert summary["libero_pro"]["libero_spatial"]["average_over"]["refine"] == ["object", "task"]
    assert {e["group"] for e in summary["episodes"]} == {"libero_spatial"}
    table = (results / "table.md").read_text()
    assert f"| {TASK} | " in table and "| libero_spatial object |" in table
