"""Benchmark: the fused scan kernels alone, per ISA variant, against the CPU's FMA limit.

For every kernel variant this machine can build (:func:`sureflow_rl.ops._cpu_build.
buildable_variants`: ``avx512``, ``avx2``, ``portable``), and optionally the kernels of an older
revision (``--baseline REV``, built with the same flags), times the scan's forward and backward
kernels at the mixer's shapes of ``bench_scan.py`` (batch 64, d_inner 512, d_state 64, dt_rank
16, L in {16, 64}, the low-rank delta and the z gate of a Mamba layer), side by side and
interleaved round by round.

The FMA limit of a variant is the time its vector arithmetic would take at the CPU's measured
peak of vector FMAs (``csrc/fma_peak.cpp``, built with the same flags and lane width, on the same
threads): the vector instructions per vector of state updates, counted from the kernels' code
(:data:`SCAN_VECTOR_OPS`), times ``B D L N / lanes``, over the peak. Every instruction counts as
one FMA slot (multiplies, adds, compares, rounding and integer shifts share the vector pipes);
loads, stores and broadcasts are left out, so the limit is a lower bound on the time.

Usage::

    python benchmarks/bench_kernels.py [--quick] [--baseline REV] [--json PATH]
"""
from __future__ import annotations

import argparse
import ctypes
import json
import subprocess
import tempfile
import time
from pathlib import Path

import torch

from sureflow_rl.ops import _cpu_build
from sureflow_rl.ops import selective_scan_interface as ss

try:
    from ._timing import compare_ms
except ImportError:  # run as a script from benchmarks/
    from _timing import compare_ms

ROOT = Path(__file__).resolve().parents[1]
CSRC_REL = "sureflow_rl/ops/csrc"

# Vector instructions per vector of state updates (one (b, d, t, n) per lane), (forward,
# backward), counted from selective_scan_cpu.cpp / cpu_simd.h (docs/benchmarks.md lists them):
# forward dt A (1), exp, h = e h + dt u B (2), y += h C (1); backward the same recomputation
# without y (exp + 3) and the adjoint step (8). exp: avx512 8 (vreduceps, 6 FMA, vscalefps),
# avx2 14 (2 clamps, vroundps, sub, cvt, 6 FMA, add, shift, mul), portable 20 (2 clamps of 2,
# Cody-Waite 3, rounding 3, 7 polynomial, 2 adds, 1 scale).
_EXP_OPS = {"avx512": 8, "avx2": 14, "portable": 20}
SCAN_VECTOR_OPS = {isa: (4 + e, 11 + e) for isa, e in _EXP_OPS.items()}


def _sources_at(rev: str, dest: Path) -> Path:
    """The kernel sources of git revision ``rev`` written to ``dest``."""
    dest.mkdir(parents=True, exist_ok=True)
    for name in (*_cpu_build._SOURCES, *_cpu_build._HEADERS):
        text = subprocess.run(["git", "show", f"{rev}:{CSRC_REL}/{name}"], cwd=ROOT, check=True,
                              capture_output=True, text=True).stdout
        (dest / name).write_text(text)
    return dest


def baseline_kernels(rev: str):
    """The kernels of git revision ``rev``, built with the default build's flags (cached like
    every build, under a key of their sources)."""
    with tempfile.TemporaryDirectory() as tmp:
        src = _sources_at(rev, Path(tmp) / "csrc")
        return _cpu_build._load(_cpu_build._build(_cpu_build._compiler(), (), src))


def fma_peak(variant: str, threads: int, seconds: float = 0.5) -> float:
    """Measured vector FMAs per second of ``threads`` threads, with a variant's flags: the
    fastest of three runs of at least ``seconds`` each."""
    cxx = _cpu_build._compiler()
    version = subprocess.run([cxx, "--version"], capture_output=True, text=True).stdout
    with tempfile.TemporaryDirectory() as tmp:
        lib_path = Path(tmp) / "fma_peak.so"
        subprocess.run([cxx, *_cpu_build._flags(version), *_cpu_build._variant_flags(variant),
                        str(Path(__file__).resolve().parent / "csrc" / "fma_peak.cpp"),
                        "-o", str(lib_path)], check=True, capture_output=True, text=True)
        lib = ctypes.CDLL(str(lib_path))
    lib.sureflow_fma_peak.restype = ctypes.c_double
    lib.sureflow_fma_peak.argtypes = [ctypes.c_int64, ctypes.c_int64]
    chains = lib.sureflow_fma_chains()
    iters = 1 << 16
    lib.sureflow_fma_peak(iters, threads)  # warm-up (threads, clocks)
    while True:
        t0 = time.perf_counter()
        lib.sureflow_fma_peak(iters, threads)
        dt = time.perf_counter() - t0
        if dt >= seconds:
            break
        iters *= 2
    # The best of three: a peak is what the CPU can do, and on a shared host one measurement
    # came out at half of the others (5.8 against 11.5 G/s for the same instructions).
    for _ in range(2):
        t0 = time.perf_counter()
        lib.sureflow_fma_peak(iters, threads)
        dt = min(dt, time.perf_counter() - t0)
    return iters * chains * threads / dt


def _scan_inputs(L: int, batch=64, dim=512, dstate=64, rank=16):
    g = torch.Generator().manual_seed(0)

    def r(*s, scale=1.0):
        return torch.randn(*s, generator=g) * scale

    u, z, dout = (r(batch, L, dim).transpose(1, 2) for _ in range(3))  # [B, D, L] views
    return dict(u=u, z=z, dout=dout, dt_low=r(batch, L, rank, scale=0.3),
                dt_wt=r(rank, dim, scale=0.3),
                A_t=(-torch.rand(dim, dstate, generator=g) * 2 - 0.05).t().contiguous(),
                B=r(batch, 1, L, dstate), C=r(batch, 1, L, dstate), D=r(dim),
                bias=r(dim, scale=0.3))


def _kernel_calls(x: dict, lib):
    """(forward, backward) callables of the scan kernels of ``lib`` on inputs ``x``."""

    def fwd():
        with _cpu_build.use_kernels(lib):
            return ss._scan_fwd_op(x["u"], None, x["bias"], x["A_t"], x["B"], x["C"], x["D"],
                                   x["z"], True, 1, True, False, x["dt_low"], x["dt_wt"])

    y_pre = fwd()[2]

    def bwd():
        with _cpu_build.use_kernels(lib):
            return ss._scan_bwd_op(x["u"], None, x["bias"], x["A_t"], x["B"], x["C"], x["D"],
                                   x["z"], y_pre, x["dout"], None, True, 1, x["dt_low"],
                                   x["dt_wt"])

    return fwd, bwd


def run(quick: bool = False, baseline: str | None = None, tiny: bool = False) -> dict:
    """Run the benchmark; returns a JSON-serializable dict of results.

    Args:
        quick: fewer repeats.
        baseline: a git revision whose kernels are timed beside these.
        tiny: tiny sizes, one round, a short peak measurement (for tests).
    """
    warmup, repeats = (1, 5) if quick else (2, 11)
    sizes = {}
    if tiny:
        warmup, repeats, sizes = 0, 1, dict(batch=2, dim=40, dstate=8, rank=4)
    threads = torch.get_num_threads()
    libs = {v: _cpu_build.load_kernel_variant(v) for v in _cpu_build.buildable_variants()}
    default_isa = _cpu_build.kernel_info()["isa"]
    if baseline is not None:
        libs[f"baseline {baseline}"] = baseline_kernels(baseline)
    peaks = {v: fma_peak(v, threads, 0.05 if tiny else 0.5)
             for v in _cpu_build.buildable_variants()}
    res: dict = {"threads": threads, "default_variant": default_isa, "baseline": baseline,
                 "vector_ops_per_state": {k: list(v) for k, v in SCAN_VECTOR_OPS.items()},
                 "fma_peak_per_s": peaks, "rows": []}
    for L in (16, 64):
        x = _scan_inputs(L, **sizes)
        fns = {}
        for name, lib in libs.items():
            fns[f"{name} fwd"], fns[f"{name} bwd"] = _kernel_calls(x, lib)
        med, _ = compare_ms(fns, warmup, repeats)
        states = x["u"].shape[0] * x["u"].shape[1] * L * x["A_t"].shape[0]
        for name, lib in libs.items():
            info = _cpu_build.kernel_info(lib)
            isa = info["isa"] or default_isa  # a baseline too old to say: the default's flags
            lanes = (info["vec_bytes"] or 64) // 4
            fwd_ops, bwd_ops = SCAN_VECTOR_OPS[isa] if info["isa"] else (None, None)
            row = {"variant": name, **info, "L": L, "fwd_ms": med[f"{name} fwd"],
                   "bwd_ms": med[f"{name} bwd"]}
            row["fwd_bwd_ms"] = row["fwd_ms"] + row["bwd_ms"]
            if fwd_ops is not None:
                peak = peaks.get(isa, peaks[default_isa])
                row["fma_limit_ms"] = 1e3 * (fwd_ops + bwd_ops) * states / lanes / peak
                row["over_limit"] = row["fwd_bwd_ms"] / row["fma_limit_ms"]
            res["rows"].append(row)
    return res


def print_table(res: dict) -> None:
    peaks = ", ".join(f"{k} {v / 1e9:.2f}" for k, v in res["fma_peak_per_s"].items())
    print(f"scan kernels ({res['threads']} threads; default build {res['default_variant']}; "
          f"vector FMA peak, G/s: {peaks})")
    print(f"{'variant':>22} {'vec':>4} {'NB':>3} {'L':>3} {'fwd ms':>8} {'bwd ms':>8} "
          f"{'sum ms':>8} {'limit ms':>9} {'x limit':>8}")
    for r in res["rows"]:
        lim = r.get("fma_limit_ms", float("nan"))
        over = r.get("over_limit", float("nan"))
        print(f"{r['variant']:>22} {r['vec_bytes'] or '?':>4} {r['state_block'] or '?':>3} "
              f"{r['L']:>3} {r['fwd_ms']:>8.1f} {r['bwd_ms']:>8.1f} {r['fwd_bwd_ms']:>8.1f} "
              f"{lim:>9.1f} {over:>8.1f}")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer repeats")
    parser.add_argument("--tiny", action="store_true", help="tiny sizes (smoke test)")
    parser.add_argument("--baseline", default=None, help="git revision to time beside this one")
    parser.add_argument("--json", default=None, help="write results to this path")
    parser.add_argument("--threads", type=int, default=None, help="torch.set_num_threads")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    out = run(quick=args.quick, baseline=args.baseline, tiny=args.tiny)
    print_table(out)
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=2))
