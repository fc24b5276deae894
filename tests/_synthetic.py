"""A tiny synthetic demonstration dataset (two Meta-World task names, random images and actions)
for recipe tests that must not start a simulator."""
from __future__ import annotations

from pathlib import Path

import torch
from tensordict import TensorDict

from sureflow_rl.data import DemonstrationWriter


def write_synthetic_dataset(path: Path, steps: int = 15, episodes: int = 3) -> Path:
    g = torch.Generator().manual_seed(0)
    tasks = ["reach-v3", "push-v3"]
    instructions = {"reach-v3": "reach the goal", "push-v3": "push the puck"}
    meta = {"simulator": "metaworld", "tasks": tasks, "instructions": instructions}
    with DemonstrationWriter(path, meta) as w:
        for task in tasks:
            for _ in range(episodes):
                image = lambda: torch.randint(  # noqa: E731
                    0, 256, (steps, 3, 32, 32), dtype=torch.uint8, generator=g
                )
                ep = TensorDict({
                    "observation": {
                        "image": image(),
                        "wrist_image": image(),
                        "state": torch.randn(steps, 4, generator=g),
                    },
                    "action": torch.rand(steps, 4, generator=g) * 2 - 1,
                }, batch_size=[steps])
                w.add_episode(ep, task=task)
    return path
