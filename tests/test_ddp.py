"""DDP through ``torch.nn.parallel.DistributedDataParallel`` (Gloo on CPU, 2 processes).

The property: ``DistributedDataParallel`` over the URFlow loss module (which holds the actor's
parameters, ``convert_to_functional``) trains exactly as averaging the gradients by hand after
``backward()``: after 3 AdamW steps on per-rank shards of a batch the parameters agree within
1e-6, and both equal one single-process run on the global batch (the per-rank noise is the
global batch's, ``shard_random``; the per-rank losses are reweighted, ``shard_loss_weight``). The
hand all-reduce lives here only, as the reference. The replay-buffer shards
(``RankShardSampler``) are checked on their own; the recipe's ``train.distributed`` values by
calling ``recipes/train.py``'s ``main`` in this process.
"""
from __future__ import annotations

import os
import socket
import sys
import time
from pathlib import Path

import pytest
import torch
import torch.distributed as dist
from tensordict import TensorDict

from sureflow_rl.training import distributed as dist_utils

pytestmark = pytest.mark.skipif(
    not (dist.is_available() and dist.is_gloo_available()),
    reason="torch.distributed with the Gloo backend is not available",
)

WORLD = 2
BATCH = 3  # per rank
STEPS = 3


def _hand_all_reduce(parameters) -> None:
    """The reference: average every ``.grad`` over the ranks after ``backward()``."""
    for p in parameters:
        if p.grad is not None:
            dist.all_reduce(p.grad, op=dist.ReduceOp.SUM)
            p.grad.div_(dist.get_world_size())


def _global_batch(cfg) -> TensorDict:
    g = torch.Generator().manual_seed(7)
    n = WORLD * BATCH
    pad = torch.zeros(n, cfg.chunk, dtype=torch.bool)
    pad[0, 6:] = True  # a different number of valid entries on each rank
    return TensorDict({
        ("observation", "state"): torch.randn(n, cfg.state_dim, generator=g),
        ("vla_action", "chunk"): torch.rand(n, cfg.chunk, cfg.action_dim, generator=g),
        "action_is_pad": pad,
    }, batch_size=[n])


def _train(mode: str, rank: int) -> dict:
    from sureflow_rl.modules import SUREFlowActor, SUREFlowConfig
    from sureflow_rl.objectives import URFlowLoss

    torch.manual_seed(0)
    cfg = SUREFlowConfig.preset("tiny", cameras=(), use_language=False)
    actor = SUREFlowActor(cfg)
    gen = torch.Generator().manual_seed(1)
    loss = URFlowLoss(actor, generator=gen)
    model = dist_utils.wrap_ddp(loss) if mode == "ddp" else loss
    if mode == "ddp":
        assert isinstance(model, torch.nn.parallel.DistributedDataParallel)
    optim = torch.optim.AdamW(actor.parameters(), lr=1e-3, eps=1e-3)
    batch = _global_batch(cfg)
    if mode != "single":  # this rank's shard of the global batch
        batch = batch[rank * BATCH:(rank + 1) * BATCH]
    n_valid = (~batch["action_is_pad"]).sum()
    for _ in range(STEPS):
        with dist_utils.shard_random(gen):
            out = model(batch)
        total = (out["loss_flow_matching"] + out["loss_uncertainty"])
        total = total * dist_utils.shard_loss_weight(n_valid)
        optim.zero_grad(set_to_none=True)
        total.backward()
        if mode == "hand":
            _hand_all_reduce(actor.parameters())
        optim.step()
    return {k: v.detach().clone() for k, v in actor.state_dict().items()}


def _worker(rank: int, tmp: str, port: int) -> None:
    os.environ.update(RANK=str(rank), LOCAL_RANK=str(rank), WORLD_SIZE=str(WORLD),
                      MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port))
    if sys.platform.startswith("linux"):
        os.environ.setdefault("GLOO_SOCKET_IFNAME", "lo")
    torch.set_num_threads(1)
    dist_utils.init_distributed(backend="gloo")
    out = {mode: _train(mode, rank) for mode in ("ddp", "hand")}
    torch.save(out, Path(tmp) / f"rank{rank}.pt")
    dist_utils.cleanup()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _spawn(tmp_path: Path, timeout: float = 120.0) -> None:
    import torch.multiprocessing as mp

    ctx = mp.start_processes(_worker, args=(str(tmp_path), _free_port()), nprocs=WORLD,
                             join=False, start_method="spawn")
    deadline = time.monotonic() + timeout
    try:
        while not ctx.join(timeout=1.0):  # re-raises a worker's exception
            if time.monotonic() > deadline:
                raise TimeoutError(f"DDP workers did not finish within {timeout} s")
    finally:
        for p in ctx.processes:
            if p.is_alive():
                p.kill()


@pytest.mark.slow  # starts two processes (the DDP ranks)
def test_ddp_over_the_loss_equals_hand_all_reduce(tmp_path):
    _spawn(tmp_path)
    ranks = [torch.load(tmp_path / f"rank{r}.pt", weights_only=False) for r in range(WORLD)]
    torch.manual_seed(0)
    from sureflow_rl.modules import SUREFlowActor, SUREFlowConfig

    init = SUREFlowActor(SUREFlowConfig.preset("tiny", cameras=(), use_language=False))
    init = init.state_dict()
    worst = 0.0
    for r, out in enumerate(ranks):
        for k, v in out["hand"].items():
            if v.is_floating_point():
                worst = max(worst, (out["ddp"][k] - v).abs().max().item())
                # the ranks hold the same model (DDP and the reference alike)
                torch.testing.assert_close(out["ddp"][k], ranks[0]["ddp"][k], rtol=0, atol=0)
    assert worst < 1e-6, worst
    # and both are one single-process run on the global batch (same samples, same noise)
    single = _train("single", 0)
    for k, v in single.items():
        torch.testing.assert_close(ranks[0]["ddp"][k], v, rtol=1e-5, atol=1e-6, msg=k)
    moved = [k for k, v in ranks[0]["ddp"].items()
             if v.is_floating_point() and not torch.equal(v, init[k])]
    assert len(moved) > 10  # the comparison is not vacuous


def test_rank_shard_sampler_and_noise_slices():
    from torchrl.data import LazyTensorStorage, ReplayBuffer, SamplerWithoutReplacement

    # without replacement: one epoch of 12 items over 2 ranks x batch 3 -> disjoint, complete
    seen = []
    for r in range(WORLD):
        sampler = dist_utils.RankShardSampler(SamplerWithoutReplacement(drop_last=True), r, WORLD)
        rb = ReplayBuffer(storage=LazyTensorStorage(12), batch_size=3, sampler=sampler,
                          generator=torch.Generator().manual_seed(0))
        rb.extend(torch.arange(12))
        seen.append(torch.cat([rb.sample() for _ in range(2)]))
    assert sorted(torch.cat(seen).tolist()) == list(range(12))
    g = [torch.Generator().manual_seed(1) for _ in range(WORLD + 1)]
    parts = []
    for r in range(WORLD):
        with dist_utils.shard_random(g[r], rank=r, world_size=WORLD):
            parts.append((torch.rand(3, generator=g[r]),
                          torch.randn(torch.Size([3, 2]), generator=g[r]),
                          torch.randn(3)))  # no generator: untouched
    full = (torch.rand(6, generator=g[-1]), torch.randn(6, 2, generator=g[-1]))
    torch.testing.assert_close(torch.cat([p[0] for p in parts]), full[0])
    torch.testing.assert_close(torch.cat([p[1] for p in parts]), full[1])
    assert parts[0][2].shape == (3,)


@pytest.mark.parametrize("value, shown", [("true", "train.distributed=true"),
                                          ("sometimes", "sometimes")])
def test_train_distributed_config_values(tmp_path, monkeypatch, value, shown):
    """recipes/train.py refuses train.distributed=true outside torchrun and an unknown value."""
    from conftest import run_recipe

    monkeypatch.delenv("RANK", raising=False)
    monkeypatch.delenv("WORLD_SIZE", raising=False)
    with pytest.raises(ValueError, match=shown):
        run_recipe("train", [f"out_dir={tmp_path}", "logger.backend=",
                             f"train.distributed={value}"])
