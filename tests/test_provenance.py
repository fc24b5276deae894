"""Provenance of evaluation records: the git state (sureflow_rl._provenance) and the record's
commit / dirty / init-state fields."""
from __future__ import annotations

import json
import re
import shutil
import subprocess
from pathlib import Path

import pytest

from sureflow_rl._provenance import GitState, cpu_description, git_state
from sureflow_rl.evaluation.records import EvaluationRecord
from sureflow_rl.training.run_records import RecordStore, git_commit

_ROOT = Path(__file__).resolve().parents[1]
_needs_git = pytest.mark.skipif(shutil.which("git") is None, reason="needs the git command")

_IDENTITY = {"model": "sureflow", "kind": "multi_task", "group": "g", "task": "t", "seed": 0,
             "setting": "refine", "train_step": 10, "final": True, "episode_seeds": [1, 2],
             "successes": [True, False], "lengths": [40, 200]}


def test_record_round_trips_commit_dirty_and_init_states_through_json():
    r = EvaluationRecord(**_IDENTITY, commit="ab" * 20, dirty=True, init_state_indices=[0, 1])
    back = EvaluationRecord.from_dict(json.loads(json.dumps(r.to_dict())))
    assert back == r
    assert (back.commit, back.dirty, back.init_state_indices) == ("ab" * 20, True, [0, 1])


def test_a_record_written_without_the_provenance_fields_loads_with_defaults():
    old = EvaluationRecord.from_dict(json.loads(json.dumps(_IDENTITY)), source="old.json")
    assert (old.commit, old.dirty, old.init_state_indices) == ("", False, [])


def test_init_state_indices_need_one_entry_per_episode():
    with pytest.raises(ValueError, match="init_state_indices"):
        EvaluationRecord(**_IDENTITY, init_state_indices=[3])


@pytest.mark.parametrize("benchmark", ["metaworld", "libero"])
def test_the_committed_results_still_load(benchmark):
    results = _ROOT / "results" / benchmark
    if not any(results.glob("seed*/*.json")):
        pytest.skip(f"no committed records under results/{benchmark}")
    store = RecordStore(results, header={})
    assert store.records
    # written before records carried their provenance ("", False), or with a full commit hash
    for key, r in store.records.items():
        assert r.commit == "" or re.fullmatch(r"[0-9a-f]{40}", r.commit), (key, r.commit)
        assert isinstance(r.dirty, bool), (key, r.dirty)


def test_no_committed_metaworld_evaluation_episode_reuses_a_demonstration_seed():
    """Train/test disjointness read from the data: the (task, seed) of every kept demonstration
    in collection/seed0.json against those of every committed evaluation episode."""
    results = _ROOT / "results" / "metaworld"
    per_task = json.loads((results / "collection" / "seed0.json").read_text())["per_task"]
    demos = {(task, e["seed"]) for task, t in per_task.items() for e in t["episodes"]}
    assert len(demos) == sum(t["successes"] for t in per_task.values())
    store = RecordStore(results, header={})
    episodes = {(r.task, s) for r in store.records.values() for s in r.episode_seeds}
    assert episodes and {task for task, _ in episodes} <= set(per_task)
    assert not demos & episodes


def test_git_state_outside_a_repository_is_empty(tmp_path, monkeypatch):
    monkeypatch.setenv("GIT_CEILING_DIRECTORIES", str(tmp_path.parent))  # no repository above
    assert git_state(tmp_path, cached=False) == GitState("", False)
    assert git_state(tmp_path / "missing", cached=False) == GitState("", False)


def _git(repo: Path, *args: str) -> None:
    subprocess.run(["git", "-C", str(repo), *args], check=True, capture_output=True)


@_needs_git
def test_git_state_of_a_repository_with_a_modified_tracked_file(tmp_path):
    _git(tmp_path, "init", "-q")
    _git(tmp_path, "config", "user.email", "test@example.com")
    _git(tmp_path, "config", "user.name", "test")
    (tmp_path / "a.txt").write_text("one\n")
    _git(tmp_path, "add", "a.txt")
    _git(tmp_path, "commit", "-q", "-m", "first")
    head = subprocess.run(["git", "-C", str(tmp_path), "rev-parse", "HEAD"], check=True,
                          capture_output=True, text=True).stdout.strip()

    (tmp_path / "untracked.txt").write_text("not tracked\n")  # untracked files do not count
    assert git_state(tmp_path, cached=False) == GitState(head, False)
    (tmp_path / "a.txt").write_text("two\n")
    assert git_state(tmp_path, cached=False) == GitState(head, True)


def test_git_commit_keeps_its_format(monkeypatch):
    import sureflow_rl.training.run_records as run_records

    monkeypatch.setattr(run_records, "git_state", lambda: GitState("f" * 40, True))
    assert git_commit() == "f" * 40 + "+dirty"
    monkeypatch.setattr(run_records, "git_state", lambda: GitState("f" * 40, False))
    assert git_commit() == "f" * 40
    monkeypatch.setattr(run_records, "git_state", lambda: GitState("", False))
    assert git_commit() == "unknown"


def test_the_recipes_records_carry_the_commit_and_the_reported_init_states(monkeypatch):
    """recipes/utils.py evaluate_record (what the benchmark recipes store) with the harness
    replaced by a fixed result: the record gets the process' git state and the env's indices."""
    import torch.nn as nn
    from conftest import import_recipe
    from omegaconf import OmegaConf

    from sureflow_rl.evaluation.runner import EvaluationResult, TaskEvaluation

    utils = import_recipe("utils")

    class _Actor(nn.Module):  # what RefinementTrace reads of an actor
        noise_row_key = "noise_row"

        def _stat_keys(self):
            return {"fraction": "refine_fraction"}

    def fake_evaluate_actor(actor, tcfg, tasks, *, refine, episodes=None, seed=None,
                            replan_interval=None):
        task = TaskEvaluation(tasks[0], seeds=[5, 6], successes=[True, False], lengths=[3, 20],
                              init_state_indices=[0, 1])
        result = EvaluationResult("toy", per_task={tasks[0]: task})
        result.refinement = {}
        return result

    monkeypatch.setattr(utils, "evaluate_actor", fake_evaluate_actor)
    tcfg = OmegaConf.create({"eval": {"num_envs": 1, "max_steps": 20}})
    rec = utils.evaluate_record(_Actor(), tcfg, "t", refine=False, model="sureflow",
                                kind="multi_task", group="g", seed=0, setting="no_refine",
                                train_step=1, final=True)
    assert (rec.commit, rec.dirty) == tuple(git_state())
    assert rec.init_state_indices == [0, 1] and rec.episode_seeds == [5, 6]


_TWO_PROCESSORS = """processor : 0
vendor_id : AuthenticAMD
cpu family : 23
model : 49
model name : AMD EPYC
flags : fpu sse2 avx avx2 fma

processor : 1
cpu family : 99
model name : Other
"""


def test_cpu_description_tells_apart_cpus_that_share_a_model_name():
    zen2 = cpu_description(_TWO_PROCESSORS)
    zen3 = cpu_description(_TWO_PROCESSORS.replace("family : 23", "family : 25"))
    assert zen2 == "AMD EPYC (family 23, model 49; avx2 fma)"  # the first processor's block only
    assert zen3 != zen2


def test_cpu_description_names_the_vector_extensions_of_an_arm_cpu():
    text = "processor : 0\nFeatures : fp asimd sve\nCPU implementer : 0x41\n"
    assert cpu_description(text).endswith("(asimd sve)")
