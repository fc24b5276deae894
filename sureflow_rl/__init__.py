"""sureflow_rl: SUREFlow as TorchRL building blocks.

SUREFlow: State-space Uncertainty-aware REsidual Flow matching. The names below are everything a
user needs to train, save, load and evaluate a policy; they are imported on first use, so
``import sureflow_rl`` stays cheap and the optional dependencies (simulators, text encoders) stay
optional. The subpackages hold the rest: ``modules``, ``objectives``, ``training``, ``data``,
``collectors``, ``evaluation``, ``envs``.

Examples:
    Train a few steps on a small demonstration dataset, save the policy, load it, sample:

    >>> import tempfile
    >>> import torch
    >>> from sureflow_rl import (DemonstrationDataset, PolicySpec, URFlowLoss, load_policy,
    ...                          make_demo_replay_buffer, save_policy)
    >>> dataset = DemonstrationDataset.load(f"{demo_dir}/pick")  # see sureflow_rl/conftest.py
    >>> spec = PolicySpec.from_dataset(dataset, preset="tiny")
    >>> actor = spec.build()
    >>> actor.fit_normalization(spec.normalization_stats(dataset))
    >>> rb = make_demo_replay_buffer(dataset, batch_size=8, chunk=actor.config.chunk, seed=0)
    >>> loss = URFlowLoss(actor)
    >>> optim = torch.optim.AdamW(actor.parameters(), lr=1e-3)
    >>> for _ in range(2):
    ...     out = loss(rb.sample())
    ...     (out["loss_flow_matching"] + out["loss_uncertainty"]).backward()
    ...     optim.step()
    ...     optim.zero_grad()
    >>> directory = save_policy(actor, tempfile.mkdtemp(), spec=spec)
    >>> policy = load_policy(directory)
    >>> batch = rb.sample()
    >>> policy(batch)["vla_action", "chunk"].shape
    torch.Size([8, 10, 4])

    Evaluate it in a simulator (Meta-World here; the policy must match the env's observations):

    >>> from sureflow_rl import evaluate  # doctest: +SKIP
    >>> from torchrl.modules import MultiStepActorWrapper  # doctest: +SKIP
    >>> result = evaluate(MultiStepActorWrapper(policy, n_steps=policy.config.chunk),
    ...                   "metaworld", ["reach-v3"], 20, seed=0)  # doctest: +SKIP
    >>> result.success_rate  # doctest: +SKIP
"""
from __future__ import annotations

import importlib
from typing import Any

__version__ = "0.2.0"

# public name -> the module that defines it (imported on first access)
_EXPORTS = {
    # the policy
    "SUREFlowConfig": "sureflow_rl.modules",
    "SUREFlowActor": "sureflow_rl.modules",
    "make_task_encoder": "sureflow_rl.modules",
    # training
    "URFlowLoss": "sureflow_rl.objectives",
    "Trainer": "sureflow_rl.training",
    "make_ema": "sureflow_rl.training",
    "make_lr_scheduler": "sureflow_rl.training",
    "CheckpointManager": "sureflow_rl.training",
    "training_state": "sureflow_rl.training",
    "restore_training_state": "sureflow_rl.training",
    # saving and loading a trained policy
    "PolicySpec": "sureflow_rl.training",
    "PolicyFormatError": "sureflow_rl.training",
    "save_policy": "sureflow_rl.training",
    "load_policy": "sureflow_rl.training",
    "export_policy": "sureflow_rl.training",
    "policy_from_checkpoint": "sureflow_rl.training",
    "load_trained_policy": "sureflow_rl.training",
    # data
    "DemonstrationDataset": "sureflow_rl.data",
    "make_demo_replay_buffer": "sureflow_rl.data",
    "compute_normalization_stats": "sureflow_rl.data",
    # demonstrations and evaluation in the simulators
    "collect_demonstrations": "sureflow_rl.collectors",
    "evaluate": "sureflow_rl.evaluation",
    "EvaluationResult": "sureflow_rl.evaluation",
    "make_env": "sureflow_rl.envs",
    "list_tasks": "sureflow_rl.envs",
}

__all__ = sorted(_EXPORTS)


_SUBPACKAGES = (
    "collectors", "data", "envs", "evaluation", "modules", "objectives", "ops", "training",
)


def __getattr__(name: str) -> Any:
    if name in _SUBPACKAGES:  # sureflow_rl.training etc. without importing them first
        return importlib.import_module(f"{__name__}.{name}")
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'sureflow_rl' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value  # later accesses skip __getattr__
    return value


def __dir__() -> list[str]:
    return sorted({*globals(), *_EXPORTS, *_SUBPACKAGES})
