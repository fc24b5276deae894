"""Synthetic observation + expert-chunk batches in the policy's schema (no simulator, no data).

For smoke runs, benchmarks and the GPU checks: the shapes of a real training batch of a given
:class:`~sureflow_rl.modules.SUREFlowConfig`, with an expert chunk that depends on the state so
that there is something to learn.
"""
from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDict
from torchrl.data.vla import ACTION_CHUNK_KEY, ACTION_IS_PAD_KEY, INSTRUCTION_KEY, STATE_KEY

__all__ = ["synthetic_batch"]


def synthetic_batch(
    config,
    batch: int,
    instructions: Sequence[str],
    generator: torch.Generator | None = None,
) -> TensorDict:
    """A training batch ``[batch]`` for ``config``: random uint8 images, Gaussian proprio, the
    instructions in turn, the expert chunk ``tanh(state[:A])`` repeated over the chunk, no padding.

    Args:
        config: a :class:`~sureflow_rl.modules.SUREFlowConfig` (cameras, image size, dims).
        batch: number of samples.
        instructions: cycled over the samples.
        generator: for the images and the state (default: torch's global RNG).

    Examples:
        >>> from sureflow_rl.modules import SUREFlowConfig
        >>> td = synthetic_batch(SUREFlowConfig.preset("tiny"), 4, ["lift"])
        >>> td["observation", "image"].shape, td["vla_action", "chunk"].shape
        (torch.Size([4, 3, 32, 32]), torch.Size([4, 10, 7]))
    """
    if not instructions:
        raise ValueError("synthetic_batch: instructions is empty.")
    size = config.image_size
    data = {
        ("observation", cam): torch.randint(
            0, 256, (batch, 3, size, size), dtype=torch.uint8, generator=generator
        )
        for cam in config.cameras
    }
    data[STATE_KEY] = torch.randn(batch, config.state_dim, generator=generator)
    data[INSTRUCTION_KEY] = [instructions[i % len(instructions)] for i in range(batch)]
    # [B, A] -> [B, H, A]: a state-dependent target (padded with zeros when A > state_dim)
    target = torch.zeros(batch, config.action_dim)
    k = min(config.action_dim, config.state_dim)
    target[:, :k] = torch.tanh(data[STATE_KEY][:, :k])
    data[ACTION_CHUNK_KEY] = target.unsqueeze(1).expand(batch, config.chunk, -1).clone()
    data[ACTION_IS_PAD_KEY] = torch.zeros(batch, config.chunk, dtype=torch.bool)
    return TensorDict(data, batch_size=[batch])
