"""The CUDA paths, checked and timed on a machine with a GPU (``benchmarks/gpu_check.sh``).

Sections (each one line of the printed table and one entry of the JSON):

* ``scan``: the PyTorch selective scan on CUDA against the CPU reference (forward and every
  gradient), and mamba_ssm's CUDA kernel against it where mamba_ssm imports;
* ``bf16_train``: training steps of the ``cpu`` preset under bf16 autocast (losses finite and
  falling, samples/s beside fp32 in the same run);
* ``compiled_update``: ``torch.compile`` of the whole update (loss, backward, optimizer step)
  against eager over 3 steps;
* ``captured_flow``: the flow loop with ``actor.compile_velocity(mode="reduce-overhead")`` (CUDA
  graphs) against eager at batch 1: the same chunk for the same noise, and the latency of both.

``--device cpu`` runs the same checks on the CPU (what the tests do to keep this script
working on machines without a GPU); the figures worth recording are the CUDA ones.

Usage::

    python benchmarks/bench_gpu.py [--device cuda] [--json PATH] [--quick]
"""
from __future__ import annotations

import argparse
import copy
import importlib.util
import json
import time
from pathlib import Path

import torch
from tensordict import TensorDict

from sureflow_rl import SUREFlowActor, SUREFlowConfig, URFlowLoss
from sureflow_rl.data import synthetic_batch
from sureflow_rl.modules import LearnedTaskEncoder
from sureflow_rl.ops import selective_scan_fn, selective_scan_ref

TASKS = ["reach the goal", "push the puck"]


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _time_ms(fn, device: torch.device, repeats: int) -> float:
    """Median wall time of ``fn()`` in ms after one warm-up call."""
    fn()
    _sync(device)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        _sync(device)
        times.append((time.perf_counter() - t0) * 1e3)
    return sorted(times)[len(times) // 2]


def _batch(cfg: SUREFlowConfig, batch: int, device: torch.device, seed: int = 0) -> TensorDict:
    return synthetic_batch(cfg, batch, TASKS, torch.Generator().manual_seed(seed)).to(device)


def _actor(preset: str, device: torch.device, seed: int = 0) -> SUREFlowActor:
    torch.manual_seed(seed)
    cfg = SUREFlowConfig.preset(preset)
    actor = SUREFlowActor(cfg, task_encoder=LearnedTaskEncoder(TASKS, cfg.task_embedding_dim))
    ref = _batch(cfg, 64, torch.device("cpu"))
    actor.fit_normalization({"action": ref["vla_action", "chunk"],
                             ("observation", "state"): ref["observation", "state"]})
    return actor.to(device)


# ------------------------------------------------------------------------------------ sections
def bench_scan(device: torch.device) -> dict:
    """Our PyTorch scan on ``device`` vs the CPU reference; mamba_ssm's kernel where present."""
    g = torch.Generator().manual_seed(0)
    b, d, n, seqlen = 4, 64, 16, 128
    ins = {
        "u": torch.randn(b, d, seqlen, generator=g),
        "delta": torch.randn(b, d, seqlen, generator=g) * 0.5,
        "A": -torch.rand(d, n, generator=g) - 0.5,
        "B": torch.randn(b, n, seqlen, generator=g),
        "C": torch.randn(b, n, seqlen, generator=g),
        "D": torch.randn(d, generator=g),
        "z": torch.randn(b, d, seqlen, generator=g),
        "delta_bias": torch.randn(d, generator=g) * 0.1,
    }
    w = torch.randn(b, d, seqlen, generator=g)

    def run(fn, dev):
        args = {k: v.to(dev).requires_grad_() for k, v in ins.items()}
        out = fn(**args, delta_softplus=True)
        grads = torch.autograd.grad((out * w.to(dev)).sum(), list(args.values()))
        return [out.detach().cpu(), *(x.cpu() for x in grads)]

    ref = run(selective_scan_ref, torch.device("cpu"))
    ours = run(selective_scan_fn, device)
    result = {"shape": [b, d, n, seqlen],
              "max_abs_diff_vs_cpu_reference": max(float((a - r).abs().max())
                                                   for a, r in zip(ours, ref))}
    if device.type == "cuda" and importlib.util.find_spec("mamba_ssm") is not None:
        from mamba_ssm.ops.selective_scan_interface import selective_scan_fn as mamba_fn

        theirs = run(mamba_fn, device)
        result["mamba_ssm_max_abs_diff_vs_cpu_reference"] = max(
            float((a - r).abs().max()) for a, r in zip(theirs, ref))
    else:
        result["mamba_ssm"] = "not installed" if device.type == "cuda" else "needs CUDA"
    return result


def _train_steps(actor, batch, steps: int, amp: bool) -> tuple[list[float], float]:
    loss = URFlowLoss(actor, generator=torch.Generator(batch.device).manual_seed(1))
    optim = torch.optim.AdamW(actor.parameters(), lr=1e-3)
    losses, device = [], batch.device
    _sync(device)
    t0 = time.perf_counter()
    for _ in range(steps):
        with torch.autocast(device.type, dtype=torch.bfloat16, enabled=amp):
            out = loss(batch)
            total = out["loss_flow_matching"] + out["loss_uncertainty"]
        optim.zero_grad(set_to_none=True)
        total.backward()
        optim.step()
        losses.append(float(out["loss_flow_matching"].detach()))
    _sync(device)
    return losses, steps * batch.shape[0] / (time.perf_counter() - t0)


def bench_bf16_train(device: torch.device, steps: int) -> dict:
    """bf16 autocast training steps beside fp32 (same weights, same batch)."""
    batch = _batch(SUREFlowConfig.preset("cpu"), 32, device)
    base = _actor("cpu", device)
    fp32, sps32 = _train_steps(copy.deepcopy(base).train(), batch, steps, amp=False)
    bf16, sps16 = _train_steps(copy.deepcopy(base).train(), batch, steps, amp=True)
    finite = all(torch.isfinite(torch.tensor(bf16)).tolist())
    return {"steps": steps, "batch": 32, "loss_fp32": [fp32[0], fp32[-1]],
            "loss_bf16": [bf16[0], bf16[-1]], "bf16_finite": finite,
            "bf16_falls": bf16[-1] < bf16[0], "samples_per_s_fp32": sps32,
            "samples_per_s_bf16": sps16}


def bench_compiled_update(device: torch.device) -> dict:
    """``torch.compile`` of the whole update against eager over 3 steps (same seeds)."""
    batch = _batch(SUREFlowConfig.preset("tiny"), 8, device)
    base = _actor("tiny", device)
    params, losses, timings = {}, {}, {}
    for mode in ("eager", "compiled"):
        actor = copy.deepcopy(base).train()
        loss = URFlowLoss(actor, generator=torch.Generator(device).manual_seed(1))
        optim = torch.optim.AdamW(actor.parameters(), lr=1e-3)

        def update(data):
            out = loss(data)
            total = out["loss_flow_matching"] + out["loss_uncertainty"]
            optim.zero_grad(set_to_none=True)
            total.backward()
            optim.step()
            return total.detach()

        step = torch.compile(update) if mode == "compiled" else update
        t0 = time.perf_counter()
        losses[mode] = torch.stack([step(batch) for _ in range(3)]).cpu()
        _sync(device)
        timings[mode] = time.perf_counter() - t0
        params[mode] = torch.cat([p.detach().flatten().cpu() for p in actor.parameters()])
    # AdamW's first steps move every parameter by ~lr whatever the gradient's size, so a
    # rounding difference in a near-zero gradient shows as ~lr in the parameters: the losses
    # are the tighter comparison
    return {"steps": 3, "losses_eager": losses["eager"].tolist(),
            "max_abs_loss_diff": float((losses["eager"] - losses["compiled"]).abs().max()),
            "max_abs_param_diff": float((params["eager"] - params["compiled"]).abs().max()),
            "compile_and_3_steps_s": timings["compiled"], "eager_3_steps_s": timings["eager"]}


def bench_captured_flow(device: torch.device, repeats: int) -> dict:
    """CUDA-graph flow loop (``compile_velocity(mode="reduce-overhead")``) vs eager, batch 1."""
    actor = _actor("paper", device).eval()
    obs = _batch(actor.config, 1, device).exclude(("vla_action", "chunk"), "action_is_pad")
    noise = torch.randn(1, actor.config.chunk, actor.config.action_dim, device=device)

    def chunk():
        with torch.no_grad():
            return actor(obs.clone(), noise=noise)["vla_action", "chunk"]

    eager = chunk()
    eager_ms = _time_ms(chunk, device, repeats)
    mode = "reduce-overhead" if device.type == "cuda" else "default"
    t0 = time.perf_counter()
    actor.compile_velocity(mode=mode)
    captured = chunk()
    _sync(device)
    first_s = time.perf_counter() - t0
    captured_ms = _time_ms(chunk, device, repeats)
    return {"batch": 1, "flow_steps": actor.flow_steps, "refine_steps": actor.refine_steps,
            "compile_mode": mode, "max_abs_diff": float((captured - eager).abs().max()),
            "eager_ms": eager_ms, "captured_ms": captured_ms, "first_call_s": first_s}


def run(device: str = "cuda", quick: bool = False) -> dict:
    dev = torch.device(device)
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise SystemExit("bench_gpu.py: CUDA is not available (use --device cpu to check the "
                         "script itself).")
    info = {"device": torch.cuda.get_device_name(dev) if dev.type == "cuda" else "cpu",
            "torch": torch.__version__, "cuda": torch.version.cuda}
    torch.backends.cuda.matmul.allow_tf32 = False  # the comparisons are against fp32 references
    torch.backends.cudnn.allow_tf32 = False
    return {
        "machine": info,
        "scan": bench_scan(dev),
        "bf16_train": bench_bf16_train(dev, steps=5 if quick else 30),
        "compiled_update": bench_compiled_update(dev),
        "captured_flow": bench_captured_flow(dev, repeats=3 if quick else 20),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cuda")
    parser.add_argument("--json", type=Path, default=None)
    parser.add_argument("--quick", action="store_true")
    args = parser.parse_args()
    results = run(args.device, args.quick)
    text = json.dumps(results, indent=2)
    print(text)
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(text)


if __name__ == "__main__":
    main()
