"""DDP training (recipes/train.py under torch.distributed, Gloo on CPU, 2 processes).

The property: two DDP steps over 2 ranks with per-rank batch B give the same parameters (model,
EMA), the same sampled items and the same generator states as two single-process steps with
batch 2B. The per-rank draws match the combined batch by construction: every rank draws the
global batch's indices (RankShardSampler) and the global batch's flow-matching noise t / z
(shard_random) with the shared seeded generators and keeps its slice; per-rank losses (masked
means over a different number of valid chunk entries per rank -- the tiny dataset pads chunks at
episode ends) are reweighted by shard_loss_weight, so the averaged gradient is the global one.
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
from hydra import compose, initialize_config_dir

from sureflow_rl.training import distributed as dist_utils

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))
from _synthetic import write_synthetic_dataset  # noqa: E402

RECIPES = ROOT / "recipes"

pytestmark = pytest.mark.skipif(
    not (dist.is_available() and dist.is_gloo_available()),
    reason="torch.distributed with the Gloo backend is not available",
)

WORLD = 2
BATCH = 3  # per rank
STEPS = 2


def _write_dataset(path: Path) -> Path:
    return write_synthetic_dataset(path, episodes=2)


def _cfg(tmp: Path, out: str, batch: int):
    with initialize_config_dir(config_dir=str(RECIPES), version_base="1.3"):
        return compose("config", overrides=[
            f"out_dir={tmp / out}",
            "dataset.source=dir",
            f"dataset.dir={tmp / 'demos'}",
            "env.tasks=[reach-v3,push-v3]",
            "model.preset=tiny",
            f"train.batch_size={batch}",
            f"train.steps={STEPS}",
            "train.ckpt_every=0",
            "train.log_every=1",
            "train.num_threads=1",
            "optim.warmup_steps=1",
            "logger.backend=",
        ])


def _run(trainer) -> dict:
    """Trains ``trainer`` and returns its parameters, sampled items and generator states."""
    # AdamW's first steps normalize each gradient entry by its own magnitude (m / sqrt(v) ~
    # sign(g) for |g| >> eps): entries whose exact gradient is 0 (e.g. the attention key biases,
    # softmax being shift-invariant) turn float rounding noise -- which differs between a 2-rank
    # sum and a single-batch sum -- into +-lr updates. eps = 1e-3 (far above that ~1e-9 noise)
    # keeps the parameter comparison a comparison of the gradients.
    for group in trainer.optim.param_groups:
        group["eps"] = 1e-3
    items = []
    sample = trainer.rb.sample

    def recording_sample(*args, **kwargs):
        batch = sample(*args, **kwargs)
        items.append(torch.stack([batch["episode"], batch["step"]], -1).clone())
        return batch

    trainer.rb.sample = recording_sample
    trainer.train()
    return {
        "actor": {k: v.detach().clone() for k, v in trainer.actor.state_dict().items()},
        "ema": {k: v.detach().clone() for k, v in trainer.ema.state_dict().items()},
        "items": items,
        "loss_rng": trainer.loss.generator.get_state(),
        "rb_rng": trainer.rb._rng.get_state(),
        "history": trainer.history,
    }


def _worker(rank: int, tmp: str, port: int) -> None:
    os.environ.update(RANK=str(rank), LOCAL_RANK=str(rank), WORLD_SIZE=str(WORLD),
                      MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port))
    if sys.platform.startswith("linux"):
        os.environ.setdefault("GLOO_SOCKET_IFNAME", "lo")
    torch.set_num_threads(1)
    sys.path.insert(0, str(RECIPES))
    import train

    tmp_path = Path(tmp)
    trainer = train.Trainer(_cfg(tmp_path, "ddp", BATCH))
    assert (
        trainer.distributed
        and dist_utils.world_size() == WORLD
        and trainer.is_main == (rank == 0)
    )
    out = _run(trainer)
    torch.save(out, tmp_path / f"rank{rank}.pt")
    dist_utils.cleanup()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _spawn(tmp_path: Path, timeout: float = 75.0) -> None:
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


def test_ddp_step_equals_single_process_step_on_combined_batch(tmp_path, monkeypatch):
    _write_dataset(tmp_path / "demos")
    _spawn(tmp_path)
    ranks = [torch.load(tmp_path / f"rank{r}.pt", weights_only=False) for r in range(WORLD)]

    # single process, batch WORLD * BATCH (no torchrun variables in this process)
    for var in ("RANK", "WORLD_SIZE", "LOCAL_RANK"):
        monkeypatch.delenv(var, raising=False)
    sys.path.insert(0, str(RECIPES))
    import train

    single = train.Trainer(_cfg(tmp_path, "single", WORLD * BATCH))
    assert not single.distributed
    ref = _run(single)

    # same samples: the rank slices of each step concatenate to the single-process batch
    assert len(ref["items"]) == STEPS
    for step in range(STEPS):
        parts = [r["items"][step] for r in ranks]
        assert all(p.shape[0] == BATCH for p in parts)
        torch.testing.assert_close(torch.cat(parts), ref["items"][step], rtol=0, atol=0)
    for r in ranks:
        assert torch.equal(r["loss_rng"], ref["loss_rng"]) and torch.equal(
            r["rb_rng"], ref["rb_rng"]
        )
    # the all-reduced gradient is the global-batch gradient (its norm is logged every step)
    for r in ranks:
        torch.testing.assert_close([h["grad_norm"] for h in r["history"]],
                                   [h["grad_norm"] for h in ref["history"]], rtol=1e-5, atol=1e-7)
    for name in ("actor", "ema"):
        for k, v in ref[name].items():
            for r, out in enumerate(ranks):
                torch.testing.assert_close(
                    out[name][k], v, rtol=1e-5, atol=1e-6, msg=f"rank {r} {name}.{k}"
                )
    # the parameters actually moved (the comparison is not vacuous)
    init = train.Trainer(_cfg(tmp_path, "init", WORLD * BATCH)).actor.state_dict()
    moved = [
        k
        for k, v in ref["actor"].items()
        if v.is_floating_point() and not torch.equal(v, init[k])
    ]
    assert len(moved) > 10
    # only rank 0 wrote the final checkpoint into the shared out_dir
    ckpts = (tmp_path / "ddp" / "checkpoints").glob("ckpt_*.pt")
    assert sorted(p.name for p in ckpts) == ["ckpt_000000002.pt"]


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


def test_train_distributed_config_values(tmp_path, monkeypatch):
    from omegaconf import OmegaConf

    sys.path.insert(0, str(RECIPES))
    from utils import ConfigError, resolve_distributed

    cfg = _cfg(tmp_path, "cfg", BATCH)
    for var in ("RANK", "WORLD_SIZE"):
        monkeypatch.delenv(var, raising=False)
    assert resolve_distributed(cfg) is False  # auto (or a config without the key), no torchrun
    OmegaConf.update(cfg, "train.distributed", True, force_add=True)
    with pytest.raises(ConfigError, match="train.distributed=true.*torchrun"):
        resolve_distributed(cfg)
    monkeypatch.setenv("RANK", "0")
    monkeypatch.setenv("WORLD_SIZE", "2")
    assert resolve_distributed(cfg) is True
    OmegaConf.update(cfg, "train.distributed", "auto")
    assert resolve_distributed(cfg) is True
    OmegaConf.update(cfg, "train.distributed", False)
    with pytest.raises(ConfigError, match="train.distributed=false under torchrun"):
        resolve_distributed(cfg)
    OmegaConf.update(cfg, "train.distributed", "sometimes")
    with pytest.raises(ConfigError, match="sometimes"):
        resolve_distributed(cfg)
