"""Benchmark: SUREFlow training-step throughput on CPU (paper and CPU presets).

A training step is the full optimization step of the recipes: observation encoders + Mamba
backbone + MGAD + heads through :class:`~sureflow_rl.objectives.URFlowLoss`, ``backward`` and an
``AdamW`` step, on synthetic data shaped like ``tests/test_urflow_loss.py::make_batch``
(uint8 images at the preset's resolution, two views, proprio, instruction, expert chunk).

* ``paper``: ``SUREFlowConfig.preset("paper")`` (128 px, 2 views), batch 8 in ``--quick``
  mode, 32 otherwise; plus its forward and backward times at batch 8 (measured in the same
  iterations: forward timed, then backward timed);
* ``cpu``: ``SUREFlowConfig.preset("cpu")`` (64 px, 2 views), batch 64.

Usage::

    python benchmarks/bench_train.py [--quick] [--json PATH]
"""
from __future__ import annotations

import statistics
import time

import torch
from tensordict import TensorDict

from sureflow_rl.modules import LearnedTaskEncoder, SUREFlowActor, SUREFlowConfig
from sureflow_rl.objectives import URFlowLoss

try:
    from ._timing import section_main, time_ms
except ImportError:  # run as a script from benchmarks/
    from _timing import section_main, time_ms

_TASKS = ["a", "b"]


def make_batch(cfg: SUREFlowConfig, batch: int, seed: int = 0) -> TensorDict:
    """Synthetic batch like ``tests/test_urflow_loss.py::make_batch``, at ``cfg.image_size``."""
    g = torch.Generator().manual_seed(seed)
    size = cfg.image_size
    data = {
        ("observation", cam): torch.randint(
            0, 256, (batch, 3, size, size), dtype=torch.uint8, generator=g
        )
        for cam in cfg.cameras
    }
    data[("observation", "state")] = torch.randn(batch, cfg.state_dim, generator=g)
    data["language_instruction"] = [_TASKS[i % 2] for i in range(batch)]
    chunk = torch.rand(batch, cfg.chunk, cfg.action_dim, generator=g)
    data[("vla_action", "chunk")] = chunk * 2 - 1
    data["action_is_pad"] = torch.zeros(batch, cfg.chunk, dtype=torch.bool)
    return TensorDict(data, batch_size=[batch])


def _setup(cfg: SUREFlowConfig):
    actor = SUREFlowActor(cfg, task_encoder=LearnedTaskEncoder(_TASKS, cfg.task_embedding_dim))
    actor.train()
    loss = URFlowLoss(actor, generator=torch.Generator().manual_seed(0))
    optim = torch.optim.AdamW(actor.parameters(), lr=1e-4, weight_decay=1e-4)
    return actor, loss, optim


def _total(out: TensorDict) -> torch.Tensor:
    return out["loss_flow_matching"] + out["loss_uncertainty"]


def train_step_ms(cfg: SUREFlowConfig, batch: int, warmup: int, repeats: int) -> dict:
    """Median time of one full training step and the resulting samples/s."""
    _, loss, optim = _setup(cfg)
    data = make_batch(cfg, batch)

    def step():
        optim.zero_grad(set_to_none=True)
        _total(loss(data)).backward()
        optim.step()

    ms = time_ms(step, warmup, repeats)
    return {
        "batch": batch,
        "image_size": cfg.image_size,
        "step_ms": ms,
        "samples_per_s": 1e3 * batch / ms,
    }


def forward_backward_ms(cfg: SUREFlowConfig, batch: int, warmup: int, repeats: int) -> dict:
    """Median forward (loss) and backward times, both measured in the same iterations."""
    actor, loss, _ = _setup(cfg)
    data = make_batch(cfg, batch)
    fwd, bwd = [], []
    for i in range(warmup + repeats):
        actor.zero_grad(set_to_none=True)
        t0 = time.perf_counter()
        total = _total(loss(data))
        t1 = time.perf_counter()
        total.backward()
        t2 = time.perf_counter()
        if i >= warmup:
            fwd.append(t1 - t0)
            bwd.append(t2 - t1)
    f, b = 1e3 * statistics.median(fwd), 1e3 * statistics.median(bwd)
    return {"batch": batch, "forward_ms": f, "backward_ms": b, "backward_over_forward": b / f}


def run(quick: bool = False, tiny: bool = False) -> dict:
    """Runs the training benchmark; returns a JSON-serializable dict.

    Args:
        quick: paper preset at batch 8 (instead of 32), fewer repeats.
        tiny: the ``"tiny"`` preset at batch 2 for every figure (for tests).
    """
    torch.manual_seed(0)
    if tiny:
        paper, cpu = SUREFlowConfig.preset("tiny"), SUREFlowConfig.preset("tiny")
        paper_batch, cpu_batch, fb_batch, (warmup, repeats) = 2, 2, 2, (0, 1)
    else:
        paper, cpu = SUREFlowConfig.preset("paper"), SUREFlowConfig.preset("cpu")
        paper_batch, cpu_batch, fb_batch = (8 if quick else 32), 64, 8
        warmup, repeats = (1, 3) if quick else (1, 5)
    t_start = time.perf_counter()
    res: dict = {"preset_paper": "tiny" if tiny else "paper", "warmup": warmup, "repeats": repeats}
    res["paper"] = train_step_ms(paper, paper_batch, warmup, repeats)
    res["paper_fwd_bwd"] = forward_backward_ms(paper, fb_batch, warmup, repeats)
    res["cpu"] = train_step_ms(cpu, cpu_batch, warmup, repeats)
    res["seconds"] = time.perf_counter() - t_start
    return res


def print_table(res: dict) -> None:
    """Prints the training figures."""
    p, c, fb = res["paper"], res["cpu"], res["paper_fwd_bwd"]
    print("train (URFlowLoss + backward + AdamW step)")
    print(f"  paper preset  {p['image_size']} px b{p['batch']:<3} {p['step_ms']:9.1f} ms/step "
          f"{p['samples_per_s']:8.2f} samples/s")
    print(f"  cpu preset     {c['image_size']} px b{c['batch']:<3} {c['step_ms']:9.1f} ms/step "
          f"{c['samples_per_s']:8.2f} samples/s")
    print(f"  paper b{fb['batch']}: forward {fb['forward_ms']:.1f} ms, backward "
          f"{fb['backward_ms']:.1f} ms "
          f"(x{fb['backward_over_forward']:.2f})")


if __name__ == "__main__":
    section_main(__doc__, run, print_table)
