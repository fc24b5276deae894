"""benchmarks/: every section runs at tiny sizes and reports positive float figures.

The benchmark scripts run as scripts (a subprocess per run, ``benchmarks/`` on its own
``sys.path`` as for any script: the ``slow`` tier); ``_timing``'s functions and ``run.py``'s
argument parser are loaded from their files, in this process.
"""
from __future__ import annotations

import importlib.util
import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from sureflow_rl._provenance import cpu_description

_BENCH = Path(__file__).resolve().parents[1] / "benchmarks"


def _load(name: str, module_name: str):
    spec = importlib.util.spec_from_file_location(module_name, _BENCH / name)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


_timing = _load("_timing.py", "_bench_timing")


def _script(name: str, *args: str, tmp_path: Path) -> dict:
    """Runs ``benchmarks/<name>`` with ``args`` and ``--json``; returns the JSON it wrote."""
    out = tmp_path / f"{Path(name).stem}.json"
    # a shared CI machine: one thread keeps the tiny runs fast and predictable
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    proc = subprocess.run([sys.executable, str(_BENCH / name), *args, "--json", str(out)],
                          capture_output=True, text=True, env=env, cwd=tmp_path, timeout=900)
    assert proc.returncode == 0, proc.stderr[-4000:]
    return json.loads(out.read_text())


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


def test_compare_ms_rotates_which_candidate_opens_a_round():
    calls = []
    fns = {name: (lambda name=name: calls.append(name)) for name in "abc"}
    _timing.compare_ms(fns, warmup=0, repeats=3)
    assert calls == list("abc" "bca" "cab")


def test_machine_info():
    info = _timing.machine_info()
    assert info["cores"] >= 1 and info["torch"] == torch.__version__
    assert info["torch_threads"] == 1 and isinstance(info["device"], str)
    assert info["cpu"] == cpu_description()  # the family / model numbers, not only the name
    assert len(info["load_average"]) == 3 and isinstance(info["noisy"], bool)
    assert _timing.is_noisy(3.0, 2) and not _timing.is_noisy(1.0, 2)


_compare_runs = _load("compare_runs.py", "_bench_compare_runs")


def test_compare_runs_pairs_rounds_and_takes_the_median_ratio():
    old = [{"train": {"cpu": {"samples_per_s": v}}, "quick": True} for v in (100.0, 200.0, 100.0)]
    new = [{"train": {"cpu": {"samples_per_s": v}}, "quick": True} for v in (110.0, 180.0, 150.0)]
    row = _compare_runs.compare(old, new)["train.cpu.samples_per_s"]
    # per round 1.1, 0.9, 1.5: the median pairs round i with round i (not 140 / 133.3)
    assert row["old"] == [100.0, 200.0, 100.0] and row["ratio_new_over_old"] == pytest.approx(1.1)
    assert "| `train.cpu.samples_per_s` | 100 / 200 / 100 | 110 / 180 / 150 | x1.10 |" in (
        _compare_runs.markdown(_compare_runs.compare(old, new)))


def test_compare_runs_refuses_unequal_rounds():
    with pytest.raises(ValueError, match="1 old and 2 new"):
        _compare_runs.compare([{"a": 1.0}], [{"a": 1.0}, {"a": 2.0}])


@pytest.mark.slow
def test_inference_tiny(tmp_path):
    res = _script("run.py", "--tiny", "--sections", "inference", tmp_path=tmp_path)
    inf = res["inference"]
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


@pytest.mark.slow
def test_train_tiny(tmp_path):
    res = _script("bench_train.py", "--tiny", tmp_path=tmp_path)
    for name in ("paper", "cpu"):
        _check(res[name], ["step_ms", "samples_per_s"])
    _check(res["paper_fwd_bwd"], ["forward_ms", "backward_ms", "backward_over_forward"])


@pytest.mark.slow
def test_env_tiny(tmp_path):
    pytest.importorskip("metaworld")
    res = _script("bench_env.py", "--tiny", "--no-parallel", tmp_path=tmp_path)
    for name in ("single", "serial2", "policy_serial2"):
        _check(res[name], ["frames_per_s", "batch_steps_per_s"])
    assert res["serial2"]["batch"] == 2
    _check(res, ["policy_over_serial2"])


@pytest.mark.slow
def test_eval_tiny(tmp_path):
    pytest.importorskip("metaworld")
    res = _script("run.py", "--tiny", "--sections", "eval", tmp_path=tmp_path)
    ev = res["eval"]
    parts = ["physics", "render", "packing", "reset", "policy", "torchrl"]
    for n in (1, 4):
        r = ev[f"num_envs{n}"]
        assert r["num_envs"] == n
        _check(r, ["total_ms", "episode_s", "mj_step_ms", "encode_ms", "flow_ms", "refine_ms",
                   "render_corner_ms", "render_gripperPOV_ms", "physics_ms", "render_ms",
                   "policy_ms", "fraction_render", "fraction_policy", "fraction_physics"])
        # the parts add up to the wall time (torchrl is the remainder); no timing comparison
        # here: medians of separately timed parts need not order like their sums
        assert abs(sum(r[f"fraction_{p}"] for p in parts) - 1) < 0.02
        assert r["actor_calls"] >= 1
    _check(ev["policy_batch"], ["chunk_ms_b1", "chunk_ms_b4", "chunk_ms_b16",
                                "chunk_ms_b4_norefine", "tasks4x4_over_b16",
                                "per_episode_step_ms_b4", "per_episode_step_ms_b16"])
    sizes = ev["render_sizes"]
    assert sizes["renderer_hw"] == [32, 32] and sizes["msaa_offsamples"] == 0
    assert all(shape[:2] == [32, 32] for shape in sizes["frame_shape"].values())
    _check(sizes, ["render_ms_32px", "render_ms_64px"])
    so = ev["state_only"]
    assert so["pixels_false"]["render_calls_per_step"] == 0
    assert not so["pixels_false"]["has_renderer"]
    assert so["pixels_true_state_policy"]["render_calls_per_step"] == 2  # two cameras, every step
    ri = ev["render_interval"]
    assert ri["every_step"]["render_interval"] == 1
    assert ri["every_chunk"]["render_interval"] == ri["render_interval"] > 1  # the tiny chunk
    assert len(ri["rounds_speedup"]) == len(ri["every_chunk"]["rounds_total_ms"])
    _check(ri, ["speedup"])
    assert res["seconds"]["eval"] > 0


@pytest.mark.slow
def test_env_parallel_tiny(tmp_path):
    pytest.importorskip("metaworld")
    res = _script("bench_env.py", "--tiny", tmp_path=tmp_path)
    _check(res["parallel2"], ["frames_per_s", "batch_steps_per_s", "start_s"])
    _check(res, ["parallel_over_serial2"])


@pytest.mark.slow
def test_scan_and_kernel_sections_tiny(tmp_path):
    """The scan section times every kernel variant the machine builds beside the default one;
    the kernels section has a row per variant and length, each against its FMA limit."""
    from sureflow_rl.ops import _cpu_build

    res = _script("run.py", "--tiny", "--sections", "scan", "kernels", tmp_path=tmp_path)
    assert res["scan"] and "backbone" in res
    others = [v for v in _cpu_build.buildable_variants() if v != res["scan_kernel"]["isa"]]
    for row in res["scan"]:
        _check(row, ["ours_ms", "loop_ms", "loop_over_ours", "noscan_ms", "noscan_over_ours"])
        _check(row, [f"ours_{v}_ms" for v in others] + [f"{v}_over_ours" for v in others])
    _check(res["backbone"], ["mamba_ms", "transformer_ms", "mamba_over_transformer"])
    rows = res["kernels"]["rows"]
    assert sorted((r["variant"], r["L"]) for r in rows) == sorted(
        (v, L) for v in _cpu_build.buildable_variants() for L in (16, 64))
    for row in rows:
        assert row["isa"] == row["variant"]
        _check(row, ["fwd_ms", "bwd_ms", "fma_limit_ms", "over_limit"])


def test_unknown_section_rejected(tmp_path, monkeypatch, capsys):
    run = _load("run.py", "_bench_run")
    monkeypatch.chdir(tmp_path)  # where run.py writes its default ./benchmark_results.json
    with pytest.raises(SystemExit) as exit_info:
        run.main(["--sections", "bogus"])
    stderr = capsys.readouterr().err
    assert exit_info.value.code != 0 and "bogus" in stderr, stderr
    assert not list(tmp_path.iterdir())  # nothing ran, no results written


@pytest.mark.slow
def test_shared_tiny(tmp_path):
    res = _script("bench_shared.py", "--tiny", tmp_path=tmp_path)
    for name in ("idle_fixed", "idle_adaptive", "loaded_fixed", "loaded_adaptive"):
        _check(res["fused"][name], ["steps_per_s"])
    assert res["fused"]["loaded_adaptive"]["probes"], "the tuner never finished a probe"
    _check(res["fused"], ["fixed_loaded_over_idle", "adaptive_loaded_over_idle"])
    for name in ("split_idle", "split_loaded"):
        _check(res[name], ["step_s", "aten_s"])


@pytest.mark.slow
def test_lerobot_tiny(tmp_path):
    pytest.importorskip("pyarrow")
    pytest.importorskip("av")
    res = _script("run.py", "--tiny", "--sections", "lerobot", tmp_path=tmp_path)["lerobot"]
    _check(res["export"], ["seconds"])
    _check(res["import"], ["seconds", "frames_per_second"])
    _check(res["sample"], ["eager_ms", "lazy_ms", "lazy_over_eager"])
