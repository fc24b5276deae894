"""The CUDA paths: our PyTorch scan on CUDA, bf16 training steps, the CUDA-graph flow loop.

Every test here is marked ``gpu`` and skips without CUDA (``benchmarks/gpu_check.sh`` runs them
on a machine with a GPU; ``tests/test_mamba.py`` holds the mamba_ssm kernel comparison).
"""
from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from sureflow_rl import SUREFlowActor, SUREFlowConfig, URFlowLoss
from sureflow_rl.data import synthetic_batch
from sureflow_rl.modules import LearnedTaskEncoder
from sureflow_rl.ops import selective_scan_fn, selective_scan_ref

pytestmark = [
    pytest.mark.gpu,
    pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA"),
]
TASKS = ["reach the goal", "push the puck"]


def _actor(preset: str) -> SUREFlowActor:
    torch.manual_seed(0)
    cfg = SUREFlowConfig.preset(preset)
    return SUREFlowActor(cfg, task_encoder=LearnedTaskEncoder(TASKS, cfg.task_embedding_dim))


def _batch(cfg: SUREFlowConfig, n: int) -> TensorDict:
    return synthetic_batch(cfg, n, TASKS, torch.Generator().manual_seed(0))


def test_torch_scan_on_cuda_matches_cpu_reference():
    g = torch.Generator().manual_seed(0)
    b, d, n, seqlen = 2, 16, 8, 33
    ins = [torch.randn(b, d, seqlen, generator=g), torch.randn(b, d, seqlen, generator=g) * 0.5,
           -torch.rand(d, n, generator=g) - 0.5, torch.randn(b, n, seqlen, generator=g),
           torch.randn(b, n, seqlen, generator=g), torch.randn(d, generator=g),
           torch.randn(b, d, seqlen, generator=g), torch.randn(d, generator=g) * 0.1]
    w = torch.randn(b, d, seqlen, generator=g)
    cpu = [x.clone().requires_grad_() for x in ins]
    gpu = [x.cuda().requires_grad_() for x in ins]
    ref = selective_scan_ref(*cpu, delta_softplus=True)
    out = selective_scan_fn(*gpu, delta_softplus=True, backend="torch")
    torch.testing.assert_close(out.cpu(), ref, rtol=1e-4, atol=1e-5)
    for a, r in zip(torch.autograd.grad((out * w.cuda()).sum(), gpu),
                    torch.autograd.grad((ref * w).sum(), cpu)):
        torch.testing.assert_close(a.cpu(), r, rtol=1e-4, atol=1e-4)


def test_bf16_training_steps_are_finite_and_learn():
    actor = _actor("tiny").cuda().train()
    batch = _batch(actor.config, 16).cuda()
    actor.fit_normalization({"action": batch["vla_action", "chunk"].cpu(),
                             ("observation", "state"): batch["observation", "state"].cpu()})
    loss = URFlowLoss(actor, generator=torch.Generator("cuda").manual_seed(1))
    optim = torch.optim.AdamW(actor.parameters(), lr=1e-3)
    values = []
    for _ in range(20):
        with torch.autocast("cuda", dtype=torch.bfloat16):
            out = loss(batch)
            total = out["loss_flow_matching"] + out["loss_uncertainty"]
        optim.zero_grad(set_to_none=True)
        total.backward()
        optim.step()
        values.append(float(out["loss_flow_matching"]))
    assert all(torch.isfinite(torch.tensor(values)).tolist())
    assert sum(values[-5:]) < sum(values[:5])


def test_captured_flow_loop_matches_eager_at_batch_1():
    actor = _actor("tiny").cuda().eval()
    obs = _batch(actor.config, 1).cuda().exclude(("vla_action", "chunk"))
    noise = torch.randn(1, actor.config.chunk, actor.config.action_dim, device="cuda")
    with torch.no_grad():
        eager = actor(obs.clone(), noise=noise)["vla_action", "chunk"]
        actor.compile_velocity(mode="reduce-overhead")
        for _ in range(3):  # the first calls record the CUDA graphs; the later ones replay them
            captured = actor(obs.clone(), noise=noise)["vla_action", "chunk"]
    torch.testing.assert_close(captured, eager, rtol=1e-4, atol=1e-4)
