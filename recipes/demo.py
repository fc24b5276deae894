"""A short demo of the SUREFlow policy: build, count parameters, sample, train a few steps.

Runs fully offline on generated data (no simulator, no download):

    python recipes/demo.py [--preset paper] [--steps 20]
"""
from __future__ import annotations

import argparse
import time

import torch
from tqdm import tqdm

from sureflow_rl.data import synthetic_batch
from sureflow_rl.modules import LearnedTaskEncoder, SUREFlowActor, SUREFlowConfig
from sureflow_rl.objectives import URFlowLoss

# CLIP ViT-B/32 (openai/clip-vit-base-patch32), all of it: text tower 63.2M + vision tower
# 87.8M + projections. The paper's 179.1M counts this frozen model with the trainable policy.
CLIP_VIT_B32_PARAMS = 151_277_313


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--preset", default="paper")
    parser.add_argument("--steps", type=int, default=10)
    parser.add_argument("--batch", type=int, default=8)
    args = parser.parse_args()
    torch.manual_seed(0)
    cfg = SUREFlowConfig.preset(args.preset)
    tasks = ["pick up the black bowl and place it on the plate", "open the top drawer"]
    actor = SUREFlowActor(cfg, task_encoder=LearnedTaskEncoder(tasks, cfg.task_embedding_dim))
    counts = actor.network.num_parameters()
    task_params = sum(p.numel() for p in actor.task_encoder.parameters())
    print(f"SUREFlow preset {args.preset!r}: trainable parameters per component")
    for name, n in counts.items():
        print(f"  {name:16s} {n / 1e6:8.3f} M")
    print(f"  {'task table':16s} {task_params / 1e6:8.3f} M (learned per-task embedding)")
    if args.preset == "paper":
        total = counts["total"] + CLIP_VIT_B32_PARAMS
        print(
            f"  + frozen CLIP ViT-B/32 {CLIP_VIT_B32_PARAMS / 1e6:.2f} M -> {total / 1e6:.1f} M "
            "(the paper reports 179.1M)"
        )
    g = torch.Generator().manual_seed(0)
    obs = synthetic_batch(cfg, 2, tasks, g).exclude(("vla_action", "chunk"), "action_is_pad")
    actor.eval()
    t0 = time.perf_counter()
    out = actor(obs, generator=torch.Generator().manual_seed(0))
    dt = time.perf_counter() - t0
    print(
        f"sampled chunk {tuple(out['vla_action', 'chunk'].shape)} with {cfg.flow_steps} Euler "
        f"steps + K={cfg.refine_steps} refinement in {dt * 1e3:.0f} ms (batch 2); refined "
        f"fraction {out['refinement', 'fraction'].mean():.3f}"
    )
    actor.train()
    loss_fn = URFlowLoss(actor, lambda_u=1e-3)
    optim = torch.optim.AdamW(actor.parameters(), lr=1e-4, betas=(0.9, 0.9), weight_decay=0.05)
    bar = tqdm(range(args.steps), desc="train")
    for _ in bar:
        batch = synthetic_batch(cfg, args.batch, tasks, g)
        losses = loss_fn(batch)
        total = losses["loss_flow_matching"] + losses["loss_uncertainty"]
        optim.zero_grad()
        total.backward()
        optim.step()
        bar.set_postfix(fm=f"{losses['loss_flow_matching'].item():.3f}",
                        s_max=f"{losses['logvar_max'].item():.2f}")
    print(f"final flow-matching loss {losses['loss_flow_matching'].item():.4f}")


if __name__ == "__main__":
    main()
