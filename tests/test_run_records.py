"""sureflow_rl.training.run_records: the per-seed stage-time log survives a run killed
mid-stage; an evaluation setting sets the sampler and restores it."""
from __future__ import annotations

import json
import time
import types
from pathlib import Path

import pytest

from sureflow_rl.training import run_records


def _on_disk(seed_dir: Path) -> dict[str, float]:
    return json.loads((seed_dir / "stages.json").read_text())


def test_flush_writes_the_open_stage_time_before_the_stage_ends(tmp_path):
    logs = run_records.SeedLogs(tmp_path)
    with logs.stage("single_task"):
        time.sleep(0.05)
        logs.flush()
        # what a SIGKILL here would leave: the time so far is already on disk
        assert _on_disk(tmp_path)["single_task"] >= 0.05


def test_stage_time_adds_up_over_resumed_runs(tmp_path):
    first = run_records.SeedLogs(tmp_path)
    with first.stage("core"):
        time.sleep(0.05)
        first.flush()
    # a later invocation resumes from the file; repeated flushes must not count twice
    second = run_records.SeedLogs(tmp_path)
    before = _on_disk(tmp_path)["core"]
    t0 = time.perf_counter()
    with second.stage("core"):
        time.sleep(0.05)
        second.flush()
        second.flush()
    block = time.perf_counter() - t0
    added = _on_disk(tmp_path)["core"] - before
    assert before >= 0.05
    assert 0.05 <= added <= block


def _trained(step: int, seconds: float, untimed: int = 0):
    import torch  # a stand-in trainer: log_training reads these attributes only
    actor = torch.nn.Linear(2, 2)
    actor.config = types.SimpleNamespace(use_mgad=True, use_urflow=True)
    return types.SimpleNamespace(step=step, tasks=["a"], train_time_s=seconds,
                                 untimed_steps=untimed, actor=actor, history=[])


def test_log_training_records_the_trainers_time_over_its_resumes(tmp_path):
    logs = run_records.SeedLogs(tmp_path)
    logs.log_training("p", _trained(2, 3.0, untimed=1), demonstrations="d")
    # a later run resumed from the checkpoint: its trainer carries the earlier time already
    logs.log_training("p", _trained(4, 5.0))
    entry = json.loads((tmp_path / "training.json").read_text())["p"]
    assert (entry["steps"], entry["train_time_s"], entry["demonstrations"]) == (4, 5.0, "d")
    assert "untimed_steps" not in entry


def test_log_training_names_the_untimed_steps(tmp_path):
    run_records.SeedLogs(tmp_path).log_training("p", _trained(4, 2.0, untimed=2))
    assert json.loads((tmp_path / "training.json").read_text())["p"]["untimed_steps"] == 2


def test_a_stage_inside_a_stage_is_an_error(tmp_path):
    logs = run_records.SeedLogs(tmp_path)
    with logs.stage("core"):
        with pytest.raises(RuntimeError, match="inside stage 'core'"):
            with logs.stage("tau"):
                pass


def test_json_keeps_scalar_lists_on_one_line_and_round_trips(tmp_path):
    obj = {"records": [{"successes": [True, False], "calls": [{"logvar_mean": [0.5, -1.25]}]}],
           "empty": {}, "none": None}
    path = tmp_path / "r.json"
    run_records.write_json(path, obj)
    text = path.read_text()
    assert json.loads(text) == obj
    assert '"logvar_mean": [0.5, -1.25]' in text
    assert '"successes": [true, false]' in text


def _actor():
    from sureflow_rl.modules import SUREFlowActor, SUREFlowConfig

    return SUREFlowActor(SUREFlowConfig.preset("tiny", use_language=False))


@pytest.mark.parametrize("setting, refines, method, tau", [
    ("refine", True, "paper", None), ("no_refine", False, "paper", None),
    ("renoise", True, "renoise", None), ("tau0.6", True, "paper", 0.6),
])
def test_an_evaluation_setting_samples_as_named_and_restores_the_sampler(
        setting, refines, method, tau):
    actor = _actor()
    before = (actor.refine_method, actor.refine_tau)
    with run_records.evaluation_setting(actor, setting) as refine:
        assert refine is refines
        assert actor.refine_method == method
        assert actor.refine_tau == (before[1] if tau is None else tau)
    assert (actor.refine_method, actor.refine_tau) == before


def test_an_evaluation_setting_is_restored_when_the_evaluation_raises():
    actor = _actor()
    before = (actor.refine_method, actor.refine_tau)
    with pytest.raises(RuntimeError, match="mid-evaluation"):
        with run_records.evaluation_setting(actor, "tau0.5"):
            raise RuntimeError("mid-evaluation")
    assert (actor.refine_method, actor.refine_tau) == before


@pytest.mark.parametrize("setting", ["refined", "tau", "tau-1", "tauX"])
def test_an_unknown_evaluation_setting_names_the_field(setting):
    with pytest.raises(run_records.ConfigError, match=f"libero_pro.settings: .*'{setting}'"):
        run_records.check_setting(setting, "libero_pro.settings")
