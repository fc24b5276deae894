"""Benchmark: Mamba-1 selective scan on CPU (ours vs per-step loop vs mambapy.pscan) and backbone.

Measures fwd+bwd time (median over interleaved rounds after warm-up, ratios as the median of
per-round ratios: ``_timing.compare_ms``) of one Mamba mixer (d_model 256,
d_state 64, expand 2, batch 64, L in {16, 64}) with these scan implementations, run side by side:

* ``ours``: the mixer's own path,
  :func:`sureflow_rl.ops.selective_scan_dt_proj_fn`, i.e. the fused C++
  kernel (``dt_proj`` included) with its own backward (``sureflow_rl/ops/csrc``) when it builds,
* ``ours_torch``: :func:`~sureflow_rl.ops.selective_scan_fn` with
  ``SUREFLOW_KERNEL_BACKEND=torch`` (the pure-PyTorch scan with a hand-written backward; the
  fallback without a C++ compiler),
* ``loop``: a plain eager per-step autograd loop (``exp(dt_t A)`` per step, no [B, L, D, N]),
* ``mambapy``: ``mambapy.pscan`` (Blelloch parallel scan over materialized [B, L, D, N] tensors),
* ``noscan``: the scan replaced by ``u * silu(z)`` (a lower bound: the projections, convolution
  and gate alone; ``loop_ms / noscan_ms`` is the most any scan could make of ``loop/ours``),
* ``ours_<variant>``: the fused kernel built as each other ISA variant this machine can build
  (``avx512``, ``avx2``, ``portable``: :func:`sureflow_rl.ops._cpu_build.buildable_variants`;
  ``kernel`` in the results says which one the default build is),

plus a training step of a paper-size :class:`MambaBackbone` (d 256, 5 layers, d_state 64,
d_intermediate 256) vs an ``nn.TransformerEncoder`` of equal width/depth (8 heads,
dim_feedforward 256 = d_intermediate, pre-norm, GELU, dropout 0) on a [64, 15, 256] sequence:
``mamba_ms`` (fused kernels), ``mamba_torch_ms`` (PyTorch scan and ``F.conv1d``),
``mamba_noscan_ms`` (a lower bound: the scan replaced by ``u * silu(z)``, so only the
projections, convolution, norms and MLPs remain), and B=1 inference latency of both backbones
(the rollout case). The other scans get ``delta`` from ``dt_proj`` through ``F.linear``.

Usage::

    python benchmarks/bench_scan.py [--quick] [--json PATH]
"""
from __future__ import annotations

import argparse
import contextlib
import importlib.util
import json
import os

import torch
import torch.nn.functional as F
from torch import nn

from sureflow_rl.modules import mamba as mamba_mod
from sureflow_rl.modules.mamba import Mamba, MambaBackbone
from sureflow_rl.ops import _cpu_build, cpu_kernels_available, selective_scan_fn

try:
    from . import bench_kernels
    from ._timing import compare_ms, time_ms
except ImportError:  # run as a script from benchmarks/
    import bench_kernels
    from _timing import compare_ms, time_ms

_has_mambapy = importlib.util.find_spec("mambapy") is not None


def loop_scan(u, delta, A, B, C, D=None, z=None, delta_bias=None, delta_softplus=False):
    """Plain eager per-step selective scan (autograd records every step)."""
    if delta_bias is not None:
        delta = delta + delta_bias[:, None]
    if delta_softplus:
        delta = F.softplus(delta)
    batch, dim, seqlen = u.shape
    x = u.new_zeros(batch, dim, A.shape[1])
    ys = []
    for t in range(seqlen):
        dt = delta[:, :, t]
        x = torch.exp(dt[:, :, None] * A) * x + (dt * u[:, :, t])[:, :, None] * B[:, None, :, t]
        ys.append(torch.bmm(x, C[:, :, t, None]).squeeze(-1))
    y = torch.stack(ys, dim=2)
    if D is not None:
        y = y + u * D[:, None]
    if z is not None:
        y = y * F.silu(z)
    return y


def mambapy_scan(u, delta, A, B, C, D=None, z=None, delta_bias=None, delta_softplus=False):
    """mambapy's pscan-based selective scan (as in ``mambapy.mamba.MambaBlock.selective_scan``)."""
    from mambapy.pscan import pscan

    if delta_bias is not None:
        delta = delta + delta_bias[:, None]
    if delta_softplus:
        delta = F.softplus(delta)
    delta = delta.transpose(1, 2)  # (B, L, D)
    ut = u.transpose(1, 2)
    Bt, Ct = B.transpose(1, 2), C.transpose(1, 2)  # (B, L, N)
    deltaA = torch.exp(delta.unsqueeze(-1) * A)  # (B, L, D, N)
    BX = (delta.unsqueeze(-1) * Bt.unsqueeze(2)) * ut.unsqueeze(-1)  # (B, L, D, N)
    hs = pscan(deltaA, BX)
    y = (hs @ Ct.unsqueeze(-1)).squeeze(3).transpose(1, 2)  # (B, D, L)
    if D is not None:
        y = y + u * D[:, None]
    if z is not None:
        y = y * F.silu(z)
    return y


def noscan(u, delta, A, B, C, D=None, z=None, delta_bias=None, delta_softplus=False):
    """Stand-in for the scan that costs nothing (``u * silu(z)``): bounds the rest of Mamba."""
    return u * F.silu(z) if z is not None else u


@contextlib.contextmanager
def _backend(name: str):
    """Sets ``SUREFLOW_KERNEL_BACKEND`` (read on every call) for the duration."""
    old = os.environ.get("SUREFLOW_KERNEL_BACKEND")
    os.environ["SUREFLOW_KERNEL_BACKEND"] = name
    try:
        yield
    finally:
        if old is None:
            del os.environ["SUREFLOW_KERNEL_BACKEND"]
        else:
            os.environ["SUREFLOW_KERNEL_BACKEND"] = old


def _in_context(step, scan_fn, backend: str, lib=None):
    """``step`` run with ``scan_fn`` as the mixer's scan, ``SUREFLOW_KERNEL_BACKEND=backend``
    and the fused kernels of ``lib`` (a :func:`~sureflow_rl.ops._cpu_build.load_kernel_variant`
    library; ``None``: the default build)."""

    def run():
        with _use_scan(scan_fn), _backend(backend), _kernels(lib):
            step()

    return run


def _kernels(lib):
    return _cpu_build.use_kernels(lib) if lib is not None else contextlib.nullcontext()


@contextlib.contextmanager
def _use_scan(fn):
    """Runs the mixer's scan through ``fn`` (``selective_scan_fn``'s signature, ``delta`` from
    ``dt_proj`` with ``F.linear``); ``None`` keeps the library's own path (the fused kernel with
    ``dt_proj`` inside, :func:`~sureflow_rl.ops.selective_scan_dt_proj_fn`)."""
    if fn is None:
        yield
        return

    def scan(u, dt, dt_proj_weight, A, B, C, D=None, z=None, delta_bias=None,
             delta_softplus=False, return_last_state=False):
        delta = F.linear(dt, dt_proj_weight).transpose(1, 2)
        return fn(u, delta, A, B, C, D, z, delta_bias, delta_softplus)

    old = mamba_mod.selective_scan_dt_proj_fn
    mamba_mod.selective_scan_dt_proj_fn = scan
    try:
        yield
    finally:
        mamba_mod.selective_scan_dt_proj_fn = old


def _train_step(model, x):
    def step():
        model.zero_grad(set_to_none=True)
        model(x).square().mean().backward()

    return step


def run(quick: bool = False, tiny: bool = False, baseline: str | None = None) -> dict:
    """Run the benchmark; returns a JSON-serializable dict of results.

    Args:
        quick: fewer repeats.
        tiny: tiny sizes and single rounds (for tests: the figures mean nothing).
        baseline: a git revision whose kernels (built with the default build's flags) are
            timed in the mixer step too (``ours_baseline_ms``, ``baseline_over_ours``).
    """
    torch.manual_seed(0)
    warmup, repeats = (1, 3) if quick else (2, 7)
    d_model, d_state, batch = 256, 64, 64
    if tiny:
        warmup, repeats, d_model, d_state, batch = 0, 1, 32, 8, 4
    results = {
        "config": {
            "d_model": d_model,
            "d_state": d_state,
            "expand": 2,
            "batch": batch,
            "threads": torch.get_num_threads(),
            "quick": quick,
            "tiny": tiny,
            "torch": torch.__version__,
        },
        "scan": [],
    }
    mixer = Mamba(d_model, d_state=d_state, expand=2)
    impls = [("ours", None, "auto", None), ("ours_torch", selective_scan_fn, "torch", None),
             ("loop", loop_scan, "auto", None), ("noscan", noscan, "auto", None)]
    if _has_mambapy:
        impls.append(("mambapy", mambapy_scan, "auto", None))
    # the other kernel variants this machine builds (the default one is "ours")
    variants = []
    if cpu_kernels_available():
        results["kernel"] = _cpu_build.kernel_info()
        variants = [v for v in _cpu_build.buildable_variants() if v != results["kernel"]["isa"]]
        impls += [(f"ours_{v}", None, "auto", _cpu_build.load_kernel_variant(v))
                  for v in variants]
        if baseline is not None:
            results["baseline"] = baseline
            variants.append("baseline")
            impls.append(("ours_baseline", None, "auto", bench_kernels.baseline_kernels(baseline)))
    else:
        results["note"] = (
            "mambapy not installed (pip install sureflow_rl[bench]): mambapy_ms skipped"
        )
    results["fused_kernels"] = cpu_kernels_available()
    for seqlen in (16, 64):
        x = torch.randn(batch, seqlen, d_model)
        row = {"L": seqlen}
        outs = {}
        fns = {}
        for name, fn, backend, lib in impls:
            fns[name] = _in_context(_train_step(mixer, x), fn, backend, lib)
            with _use_scan(fn), _backend(backend), _kernels(lib), torch.no_grad():
                outs[name] = mixer(x)
        med, ratio = compare_ms(fns, warmup, repeats)  # interleaved rounds, "ours" first
        for name in fns:
            row[f"{name}_ms"] = med[name]
        row["max_abs_err_vs_loop"] = (outs["ours"] - outs["loop"]).abs().max().item()
        row["loop_over_ours"] = ratio["loop"]
        # the mixer step with a scan that costs nothing: what bounds every ratio to ours
        row["noscan_over_ours"] = ratio["noscan"]
        row["torch_over_ours"] = ratio["ours_torch"]
        if "mambapy" in outs:
            row["mambapy_over_ours"] = ratio["mambapy"]
        for v in variants:
            row[f"{v}_over_ours"] = ratio[f"ours_{v}"]
            row[f"max_abs_err_{v}_vs_loop"] = (outs[f"ours_{v}"] - outs["loop"]).abs().max().item()
        results["scan"].append(row)

    # backbone vs transformer, training step on a [64, 15, 256] token sequence
    n_layer, d_inter, seqlen = (2, d_model, 15) if tiny else (5, 256, 15)
    x = torch.randn(batch, seqlen, d_model)
    backbone = MambaBackbone(
        d_model, n_layer, d_intermediate=d_inter, ssm_cfg={"d_state": d_state}
    )
    layer = nn.TransformerEncoderLayer(
        d_model, nhead=8, dim_feedforward=d_inter, dropout=0.0, activation="gelu",
        batch_first=True, norm_first=True,
    )
    transformer = nn.TransformerEncoder(layer, n_layer, enable_nested_tensor=False)
    bb = {
        "batch": batch,
        "L": seqlen,
        "n_layer": n_layer,
        "d_intermediate": d_inter,
        "transformer": "nn.TransformerEncoder(nhead=8, dim_feedforward=256, norm_first, gelu)",
        "mamba_params": sum(p.numel() for p in backbone.parameters()),
        "transformer_params": sum(p.numel() for p in transformer.parameters()),
    }
    # the fused path and the lower bound interleaved with the Transformer; the PyTorch scan (its
    # multi-GB workspace evicts every cache) in a comparison of its own
    med, ratio = compare_ms(
        {
            "transformer": _train_step(transformer, x),
            "mamba": _train_step(backbone, x),
            "mamba_noscan": _in_context(_train_step(backbone, x), noscan, "auto"),
        },
        warmup + 1,
        repeats * 2,
    )
    for name in ("transformer", "mamba", "mamba_noscan"):
        bb[f"{name}_ms"] = med[name]
    bb["mamba_over_transformer"] = ratio["mamba"]
    bb["mamba_noscan_over_transformer"] = ratio["mamba_noscan"]
    med, ratio = compare_ms(
        {
            "transformer": _train_step(transformer, x),
            "mamba_torch": _in_context(_train_step(backbone, x), selective_scan_fn, "torch"),
        },
        warmup,
        repeats,
    )
    bb["mamba_torch_ms"] = med["mamba_torch"]
    bb["mamba_torch_over_transformer"] = ratio["mamba_torch"]
    x1 = torch.randn(1, seqlen, d_model)
    with torch.no_grad():
        bb["mamba_b1_infer_ms"] = time_ms(lambda: backbone(x1), warmup + 2, repeats * 3)
        bb["transformer_b1_infer_ms"] = time_ms(lambda: transformer(x1), warmup + 2, repeats * 3)
    results["backbone"] = bb
    return results


def _print_table(res: dict) -> None:
    print(f"config: {res['config']}; fused CPU kernels: {res.get('fused_kernels')} "
          f"({res.get('kernel')})")
    if "note" in res:
        print(res["note"])
    hdr = f"{'L':>4} {'ours_ms':>9} {'torch_ms':>9} {'loop_ms':>9} {'mambapy_ms':>11} "
    hdr += f"{'loop/ours':>10} {'torch/ours':>11} {'mambapy/ours':>13} {'max|ours-loop|':>15}"
    print(hdr)
    for r in res["scan"]:
        mp = r.get("mambapy_ms", float("nan"))
        mr = r.get("mambapy_over_ours", float("nan"))
        print(
            f"{r['L']:>4} {r['ours_ms']:>9.1f} {r['ours_torch_ms']:>9.1f} {r['loop_ms']:>9.1f} "
            f"{mp:>11.1f} {r['loop_over_ours']:>10.2f} {r['torch_over_ours']:>11.2f} {mr:>13.2f} "
            f"{r['max_abs_err_vs_loop']:>15.2e}"
        )
        if "noscan_ms" in r:
            print(f"{'':>4} without the scan: {r['noscan_ms']:.1f} ms "
                  f"(x{r['noscan_over_ours']:.2f} ours; bounds loop/ours at "
                  f"x{r['loop_ms'] / r['noscan_ms']:.2f}, torch/ours at "
                  f"x{r['ours_torch_ms'] / r['noscan_ms']:.2f})")
        for v in (v for v in (*_cpu_build.KERNEL_VARIANTS, "baseline") if f"ours_{v}_ms" in r):
            print(f"{'':>4} variant {v}: {r[f'ours_{v}_ms']:.1f} ms (x{r[f'{v}_over_ours']:.2f} "
                  f"the default build's)")
    bb = res["backbone"]
    print(
        f"backbone [{bb['batch']}, {bb['L']}, {res['config']['d_model']}] x{bb['n_layer']} "
        f"train step: "
        f"mamba {bb['mamba_ms']:.1f} ms ({bb['mamba_params']} params), "
        f"transformer {bb['transformer_ms']:.1f} ms ({bb['transformer_params']} params), "
        f"ratio {bb['mamba_over_transformer']:.2f} (target <= 2); PyTorch scan "
        f"{bb['mamba_torch_ms']:.1f} ms (x{bb['mamba_torch_over_transformer']:.2f}); "
        f"without the scan {bb['mamba_noscan_ms']:.1f} ms "
        f"(x{bb['mamba_noscan_over_transformer']:.2f}); B=1 inference: mamba "
        f"{bb['mamba_b1_infer_ms']:.2f} ms, transformer {bb['transformer_b1_infer_ms']:.2f} ms"
    )


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer repeats (~60 s)")
    parser.add_argument("--json", type=str, default=None, help="write results to this path")
    parser.add_argument("--threads", type=int, default=None, help="torch.set_num_threads")
    parser.add_argument("--baseline", default=None, help="git revision whose kernels to time too")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    res = run(quick=args.quick, baseline=args.baseline)
    _print_table(res)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(res, f, indent=2)
