"""Benchmark: CPU training beside another busy process (a shared laptop or server).

Starts its own competitor (a single-threaded Python busy loop, a second process) and measures
training steps of the ``cpu`` preset (batch 64, the recipes' full step: URFlowLoss, backward,
AdamW) at torch's default thread count (``fixed``: what a user gets without adaptation) and with
:class:`sureflow_rl.training.AdaptiveThreadCount` (``adaptive``: what the training recipe uses),
each on the idle machine and beside the competitor, in one run. The target: beside the competitor,
training keeps at least half of its idle throughput, and the idle throughput of ``adaptive`` is
that of ``fixed``.

Also, where the loaded step's time goes: the profiler's self CPU time of PyTorch's operators
(``aten::*``) against the rest of the step (the fused kernels, called through ctypes, and Python),
idle and loaded, at the fixed thread count; and (full mode) the same fixed / adaptive comparison
with the PyTorch scan (``SUREFLOW_KERNEL_BACKEND=torch``, the fallback without a compiler), and the
process-wide alternative, ``OMP_WAIT_POLICY=PASSIVE``, idle and loaded, each in a fresh process.

Usage::

    python benchmarks/bench_shared.py [--quick] [--json PATH]
"""
from __future__ import annotations

import contextlib
import os
import subprocess
import sys
import time

import torch

from sureflow_rl.modules import SUREFlowConfig
from sureflow_rl.training import AdaptiveThreadCount

try:
    from . import bench_train
    from ._timing import section_main
except ImportError:  # run as a script from benchmarks/
    import bench_train
    from _timing import section_main


@contextlib.contextmanager
def competitor():
    """A second process spinning on one core for the duration of the block."""
    proc = subprocess.Popen([sys.executable, "-c", "while True: pass"])
    try:
        time.sleep(0.5)  # let it start spinning
        yield proc
    finally:
        proc.kill()
        proc.wait()


@contextlib.contextmanager
def _scan_backend(name: str | None):
    saved = os.environ.get("SUREFLOW_KERNEL_BACKEND")
    if name is not None:
        os.environ["SUREFLOW_KERNEL_BACKEND"] = name
    try:
        yield
    finally:
        if saved is None:
            os.environ.pop("SUREFLOW_KERNEL_BACKEND", None)
        else:
            os.environ["SUREFLOW_KERNEL_BACKEND"] = saved


def _step_fn(cfg: SUREFlowConfig, batch: int):
    _, loss, optim = bench_train._setup(cfg)
    data = bench_train.make_batch(cfg, batch)

    def step():
        optim.zero_grad(set_to_none=True)
        bench_train._total(loss(data)).backward()
        optim.step()

    return step


def steps_per_s(step, threads: int, steps: int, adaptive: bool, settle: int) -> dict:
    """Throughput over ``steps`` timed steps; ``adaptive`` runs the tuner from ``settle`` steps
    before the timed window (its first probe) and keeps it running inside the window."""
    torch.set_num_threads(threads)
    tuner = AdaptiveThreadCount(threads) if adaptive else None
    step()  # warm-up
    if tuner is not None:
        tuner.tick()
        for _ in range(settle):
            step()
            tuner.tick()
    t0 = time.perf_counter()
    for _ in range(steps):
        step()
        if tuner is not None:
            tuner.tick()
    elapsed = time.perf_counter() - t0
    out = {"steps": steps, "steps_per_s": steps / elapsed}
    if tuner is not None:
        out["threads_end"] = tuner.threads
        out["probes"] = [{"step": s, "chosen": n, "median_s": {str(k): v for k, v in m.items()}}
                         for s, n, m in tuner.history]
        tuner.restore()
    torch.set_num_threads(threads)
    return out


_CHILD = """
import sys, time
sys.path.insert(0, {here!r})
import bench_shared
from sureflow_rl.modules import SUREFlowConfig
step = bench_shared._step_fn(SUREFlowConfig.preset({preset!r}), {batch})
step()
t0 = time.perf_counter()
for _ in range({steps}):
    step()
print({steps} / (time.perf_counter() - t0))
"""


def wait_policy_steps_per_s(preset: str, batch: int, steps: int, policy: str | None) -> float:
    """Fixed-thread steps/s in a fresh process with ``OMP_WAIT_POLICY=policy`` (``None``: unset):
    the wait policy is read once, when OpenMP starts, so it needs its own process."""
    env = dict(os.environ)
    env.pop("OMP_WAIT_POLICY", None)
    if policy is not None:
        env["OMP_WAIT_POLICY"] = policy
    code = _CHILD.format(here=os.path.dirname(os.path.abspath(__file__)), preset=preset,
                         batch=batch, steps=steps)
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                         check=True)
    return float(out.stdout.strip().splitlines()[-1])


def _wait_policies(preset: str, batch: int, steps: int) -> dict:
    res = {}
    for load in ("idle", "loaded"):
        with competitor() if load == "loaded" else contextlib.nullcontext():
            for name, policy in (("default", None), ("passive", "PASSIVE")):
                res[f"{load}_{name}"] = wait_policy_steps_per_s(preset, batch, steps, policy)
    res["passive_idle_over_default_idle"] = res["idle_passive"] / res["idle_default"]
    res["passive_loaded_over_default_idle"] = res["loaded_passive"] / res["idle_default"]
    return res


def time_split(step, threads: int) -> dict:
    """One profiled step: PyTorch operators' self CPU time against the rest of the wall time."""
    from torch.profiler import ProfilerActivity, profile

    torch.set_num_threads(threads)
    step()
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        t0 = time.perf_counter()
        step()
        wall = time.perf_counter() - t0
    aten = sum(e.self_cpu_time_total for e in prof.key_averages() if e.key.startswith("aten::"))
    return {"step_s": wall, "aten_s": aten * 1e-6, "other_s": max(0.0, wall - aten * 1e-6)}


def _compare(step, threads: int, steps: int, settle: int) -> dict:
    res = {
        "idle_fixed": steps_per_s(step, threads, steps, False, settle),
        "idle_adaptive": steps_per_s(step, threads, steps, True, settle),
    }
    with competitor():
        res["loaded_fixed"] = steps_per_s(step, threads, steps, False, settle)
        res["loaded_adaptive"] = steps_per_s(step, threads, steps, True, settle)
    # idle again, in the same order: the two idle rounds of each setting bracket the loaded ones
    res["idle_fixed_again"] = steps_per_s(step, threads, steps, False, settle)
    res["idle_adaptive_again"] = steps_per_s(step, threads, steps, True, settle)
    idle = 0.5 * (res["idle_fixed"]["steps_per_s"] + res["idle_fixed_again"]["steps_per_s"])
    idle_adaptive = 0.5 * (
        res["idle_adaptive"]["steps_per_s"] + res["idle_adaptive_again"]["steps_per_s"]
    )
    res["fixed_loaded_over_idle"] = res["loaded_fixed"]["steps_per_s"] / idle
    res["adaptive_loaded_over_idle"] = res["loaded_adaptive"]["steps_per_s"] / idle
    res["adaptive_idle_over_fixed_idle"] = idle_adaptive / idle
    return res


def run(quick: bool = False, tiny: bool = False) -> dict:
    """Runs the shared-machine benchmark; returns a JSON-serializable dict.

    Args:
        quick: fewer timed steps, no PyTorch-scan comparison.
        tiny: the ``"tiny"`` preset at batch 4 and a few steps (for tests).
    """
    torch.manual_seed(0)
    threads = torch.get_num_threads()
    cfg = SUREFlowConfig.preset("tiny" if tiny else "cpu")
    batch = 4 if tiny else 64
    steps, settle = (4, 10) if tiny else ((8, 12) if quick else (16, 12))
    t_start = time.perf_counter()
    step = _step_fn(cfg, batch)
    res: dict = {"preset": "tiny" if tiny else "cpu", "batch": batch, "threads": threads,
                 "competitor": "1 busy Python process"}
    res["fused"] = _compare(step, threads, steps, settle)
    res["split_idle"] = time_split(step, threads)
    with competitor():
        res["split_loaded"] = time_split(step, threads)
    if not quick and not tiny:
        with _scan_backend("torch"):
            res["torch_scan"] = _compare(_step_fn(cfg, batch), threads, steps // 2, settle)
        # the process-wide alternative: OpenMP threads that sleep at once at a barrier
        res["wait_policy"] = _wait_policies(res["preset"], batch, steps)
    torch.set_num_threads(threads)
    res["seconds"] = time.perf_counter() - t_start
    return res


def print_table(res: dict) -> None:
    """Prints the shared-machine figures."""
    print(f"shared machine ({res['preset']} preset, batch {res['batch']}, {res['threads']} "
          f"threads, competitor: {res['competitor']}): steps/s")
    for name in ("fused", "torch_scan"):
        if name not in res:
            continue
        r = res[name]
        print(f"  {name:<10} idle fixed {r['idle_fixed']['steps_per_s']:6.2f} "
              f"(again {r['idle_fixed_again']['steps_per_s']:5.2f}), idle adaptive "
              f"{r['idle_adaptive']['steps_per_s']:6.2f} "
              f"(again {r['idle_adaptive_again']['steps_per_s']:5.2f}) | loaded fixed "
              f"{r['loaded_fixed']['steps_per_s']:6.2f} (x{r['fixed_loaded_over_idle']:.2f}), "
              f"loaded adaptive {r['loaded_adaptive']['steps_per_s']:6.2f} "
              f"(x{r['adaptive_loaded_over_idle']:.2f}, {r['loaded_adaptive']['threads_end']} "
              f"threads); adaptive idle / fixed idle x{r['adaptive_idle_over_fixed_idle']:.2f}")
    if "wait_policy" in res:
        w = res["wait_policy"]
        print(f"  OMP_WAIT_POLICY (fixed threads, own process): idle default "
              f"{w['idle_default']:.2f}, idle PASSIVE {w['idle_passive']:.2f} "
              f"(x{w['passive_idle_over_default_idle']:.2f}); loaded default "
              f"{w['loaded_default']:.2f}, loaded PASSIVE {w['loaded_passive']:.2f} "
              f"(x{w['passive_loaded_over_default_idle']:.2f} of idle default)")
    for name in ("split_idle", "split_loaded"):
        s = res[name]
        print(f"  {name:<12} step {1e3 * s['step_s']:7.1f} ms: aten ops {1e3 * s['aten_s']:7.1f} "
              f"ms, rest (fused kernels, Python) {1e3 * s['other_s']:7.1f} ms")


if __name__ == "__main__":
    section_main(__doc__, run, print_table)
