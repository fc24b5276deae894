"""benchmarks/: every section runs at tiny sizes and reports positive float figures."""
from __future__ import annotations

import json
import math
import sys
import time
from pathlib import Path

import pytest
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))

import _timing  # noqa: E402
import run as bench_run  # noqa: E402


@pytest.fixture(autouse=True)
def _one_thread():
    # a shared CI machine: one thread keeps the tiny runs fast and predictable
    saved = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(saved)


def _positive(value) -> bool:
    return isinstance(value, float) and math.isfinite(value) and value > 0


def _check(section: dict, keys) -> None:
    missing = [k for k in keys if k not in section]
    assert not missing, f"missing keys {missing}; got {sorted(section)}"
    bad = {k: section[k] for k in keys if not _positive(section[k])}
    assert not bad, f"not positive floats: {bad}"


def test_compare_ms_interleaves_and_ratios():
    fns = {"short": lambda: time.sleep(0.002), "long": lambda: time.sleep(0.006)}
    med, ratio = _timing.compare_ms(fns, warmup=1, repeats=5)
    assert set(med) == {"short", "long"} and set(ratio) == {"long"}
    assert med["long"] > med["short"] and 1.5 < ratio["long"] < 6
    assert _timing.time_ms(lambda: time.sleep(0.002), 0, 3) >= 2.0
    with pytest.raises(ValueError):
        _timing.time_ms(lambda: None, 0, 0)


def test_machine_info():
    info = _timing.machine_info()
    assert info["cores"] >= 1 and info["torch"] == torch.__version__
    assert info["torch_threads"] == 1 and isinstance(info["device"], str)
    assert len(info["load_average"]) == 3 and isinstance(info["noisy"], bool)
    assert _timing.is_noisy(3.0, 2) and not _timing.is_noisy(1.0, 2)


def test_inference_tiny(tmp_path):
    res = bench_run.main(["--tiny", "--sections", "inference", "--json", str(tmp_path / "r.json")])
    inf = json.loads((tmp_path / "r.json").read_text())["inference"]
    assert inf == json.loads(json.dumps(res["inference"]))
    _check(inf, [
        "chunk_ms_b1", "chunk_ms_b16", "encode_ms", "flow_ms", "refine_ms",
        "encode_ms_b16", "flow_ms_b16", "refine_ms_b16",
        "naive_chunk_ms_b1", "cached_chunk_ms_b1", "naive_over_cached",
        "flow_step_ms", "network_forward_ms", "flow_step_over_network",
        "flow_step_tensordict_ms", "tensordict_over_network",
        "from_any_ms_per_step", "td_build_ms_per_step",
    ])
    assert inf["flow_steps"] >= 1 and inf["tensor_path_matches"] is True
    assert inf["caching_flow_steps"] >= 1
    assert "machine" in res and res["seconds"]["inference"] > 0


def test_train_tiny():
    import bench_train

    res = bench_train.run(tiny=True)
    for name in ("paper", "cpu"):
        _check(res[name], ["step_ms", "samples_per_s"])
    _check(res["paper_fwd_bwd"], ["forward_ms", "backward_ms", "backward_over_forward"])


def test_env_tiny():
    pytest.importorskip("metaworld")
    import bench_env

    res = bench_env.run(tiny=True, parallel=False)
    for name in ("single", "serial2", "policy_serial2"):
        _check(res[name], ["frames_per_s", "batch_steps_per_s"])
    assert res["serial2"]["batch"] == 2
    _check(res, ["policy_over_serial2"])


@pytest.mark.slow
def test_env_parallel_tiny():
    pytest.importorskip("metaworld")
    import bench_env

    res = bench_env.run(tiny=True, parallel=True)
    _check(res["parallel2"], ["frames_per_s", "batch_steps_per_s", "start_s"])
    _check(res, ["parallel_over_serial2"])


@pytest.mark.slow
def test_scan_section_quick():
    res = bench_run.run_all(quick=True, sections=["scan"])
    assert res["scan"] and "backbone" in res
    for row in res["scan"]:
        _check(row, ["ours_ms", "loop_ms", "loop_over_ours"])
    _check(res["backbone"], ["mamba_ms", "transformer_ms", "mamba_over_transformer"])
    bench_run.print_table(res)


def test_unknown_section_raises():
    with pytest.raises(ValueError, match="bogus"):
        bench_run.run_all(sections=["bogus"])


def test_shared_tiny():
    import bench_shared

    res = bench_shared.run(tiny=True)
    for name in ("idle_fixed", "idle_adaptive", "loaded_fixed", "loaded_adaptive"):
        _check(res["fused"][name], ["steps_per_s"])
    assert res["fused"]["loaded_adaptive"]["probes"], "the tuner never finished a probe"
    _check(res["fused"], ["fixed_loaded_over_idle", "adaptive_loaded_over_idle"])
    for name in ("split_idle", "split_loaded"):
        _check(res[name], ["step_s", "aten_s"])
    bench_shared.print_table(res)
