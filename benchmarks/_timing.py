"""Shared timing helpers for the benchmarks (median of repeats after warm-up, side by side).

Every figure the benchmarks report is a median over ``repeats`` timed calls after ``warmup``
untimed ones. Comparisons go through :func:`compare_ms`, which *interleaves* the candidates
(A B C, B C A, C A B, ...) so that all of them see the same machine load and none always follows
the same neighbour; the ratio it reports is the median of the per-round ratios, which is much more
stable on a shared machine than the ratio of two medians taken at different moments.
"""
from __future__ import annotations

import os
import platform
import statistics
import time
from collections.abc import Callable, Mapping

import torch

__all__ = ["time_ms", "compare_ms", "machine_info", "is_noisy"]


def _sync() -> None:
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        torch.cuda.synchronize()


def time_ms(fn: Callable[[], object], warmup: int = 1, repeats: int = 5) -> float:
    """Median wall time of ``fn()`` in milliseconds over ``repeats`` calls after ``warmup``."""
    if repeats < 1:
        raise ValueError(f"repeats must be >= 1, got {repeats}.")
    for _ in range(warmup):
        fn()
    _sync()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        _sync()
        times.append(time.perf_counter() - t0)
    return 1e3 * statistics.median(times)


def compare_ms(
    fns: Mapping[str, Callable[[], object]], warmup: int = 1, repeats: int = 5
) -> tuple[dict[str, float], dict[str, float]]:
    """Times several callables side by side, interleaved round by round.

    Args:
        fns: name -> zero-argument callable; the first one is the reference.
        warmup: untimed rounds.
        repeats: timed rounds (each round calls every candidate once; round ``r`` starts with
            candidate ``r mod len(fns)`` and goes on in order, wrapping around).

    Returns:
        ``(medians_ms, ratios)``: per-candidate median milliseconds, and for every candidate
        but the reference the median over rounds of ``time(candidate) / time(reference)``.
    """
    if not fns:
        raise ValueError("compare_ms needs at least one callable.")
    names = list(fns)
    for _ in range(warmup):
        for name in names:
            fns[name]()
    _sync()
    times: dict[str, list[float]] = {name: [] for name in names}
    for r in range(repeats):
        # Each round starts one candidate further on (A B C, B C A, C A B, ...). Why: a call pays
        # for what the one before it left behind (freed memory the allocator hands back to the
        # OS and faults in again, evicted caches); in a fixed order the same candidate always
        # follows the same neighbour. Measured: the fused mixer step right after mambapy's
        # 0.5 GB of [B, L, D, N] tensors took 71 ms (median) against 57 ms in its own rounds.
        for name in names[r % len(names):] + names[:r % len(names)]:
            t0 = time.perf_counter()
            fns[name]()
            _sync()
            times[name].append(time.perf_counter() - t0)
    medians = {name: 1e3 * statistics.median(ts) for name, ts in times.items()}
    ref = times[names[0]]
    ratios = {
        name: statistics.median(t / r for t, r in zip(times[name], ref)) for name in names[1:]
    }
    return medians, ratios


def is_noisy(load_average: float, cores: int) -> bool:
    """A run is flagged noisy when the 1-minute load average exceeds the core count."""
    return load_average > cores


def machine_info() -> dict:
    """Cores, torch version/threads, device name, CPU (model name, family / model numbers, vector
    extensions: :func:`sureflow_rl._provenance.cpu_description`) and load average (taken now)."""
    cores = os.cpu_count() or 1
    load = os.getloadavg() if hasattr(os, "getloadavg") else (float("nan"),) * 3
    from sureflow_rl._provenance import cpu_description

    cpu = cpu_description()
    device = torch.cuda.get_device_name(0) if torch.cuda.is_available() else cpu
    return {
        "cores": cores,
        "torch": torch.__version__,
        "torch_threads": torch.get_num_threads(),
        "device": device,
        "cpu": cpu,
        "cuda": torch.cuda.is_available(),
        "python": platform.python_version(),
        "load_average": [float(x) for x in load],
        "noisy": is_noisy(float(load[0]), cores),
    }


def section_main(doc: str, run: Callable[..., dict], print_table: Callable[[dict], None]) -> None:
    """Command line of a benchmark section module: ``--quick``, ``--tiny``, ``--json PATH``."""
    import argparse
    import json

    parser = argparse.ArgumentParser(description=doc.splitlines()[0])
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--tiny", action="store_true", help="tiny preset (smoke test)")
    parser.add_argument("--json", type=str, default=None)
    args = parser.parse_args()
    out = run(quick=args.quick, tiny=args.tiny)
    print_table(out)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=2)
