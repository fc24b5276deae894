"""recipes/run_records.py: the per-seed stage-time log survives a run killed mid-stage."""
from __future__ import annotations

import json
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture
def run_records(monkeypatch):
    monkeypatch.syspath_prepend(str(ROOT / "recipes"))
    import run_records

    return run_records


def _on_disk(seed_dir: Path) -> dict[str, float]:
    return json.loads((seed_dir / "stages.json").read_text())


def test_flush_writes_the_open_stage_time_before_the_stage_ends(run_records, tmp_path):
    logs = run_records.SeedLogs(tmp_path)
    with logs.stage("single_task"):
        time.sleep(0.05)
        logs.flush()
        # what a SIGKILL here would leave: the time so far is already on disk
        assert _on_disk(tmp_path)["single_task"] >= 0.05


def test_stage_time_adds_up_over_resumed_runs(run_records, tmp_path):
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


def test_a_stage_inside_a_stage_is_an_error(run_records, tmp_path):
    logs = run_records.SeedLogs(tmp_path)
    with logs.stage("core"):
        with pytest.raises(RuntimeError, match="inside stage 'core'"):
            with logs.stage("tau"):
                pass
