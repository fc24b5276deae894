"""Env transforms shared by demonstration collection and evaluation."""
from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torchrl.envs.transforms import Transform

__all__ = ["StopAfterSuccess"]


class StopAfterSuccess(Transform):
    """Truncate an episode ``steps`` steps after its first success.

    Sets ``("next", "truncated")`` (when the env has it) and ``("next", "done")`` once ``steps``
    steps have elapsed since ``success`` first turned True (``steps=0``: at the success step).
    TorchRL has no such transform (``StepCounter`` truncates on a fixed length only). Meant for a
    single (unbatched) env; wrap each worker of a batched env.

    Examples:
        >>> from torchrl.envs import TransformedEnv
        >>> from torchrl.envs.custom import ToyVLAEnv
        >>> env = TransformedEnv(
        ...     ToyVLAEnv(action_dim=2, state_dim=4, success_steps=1), StopAfterSuccess(0))
        >>> policy = lambda td: td.set("action", td["observation", "state"][..., 2:4])
        >>> bool(env.rollout(5, policy)["next", "success"][-1])
        True
    """

    def __init__(self, steps: int, success_key: str = "success") -> None:
        super().__init__()
        if steps < 0:
            raise ValueError(f"StopAfterSuccess: steps must be >= 0, got {steps}.")
        self.steps = int(steps)
        self.success_key = success_key
        self._since: int = -1

    def _reset(
        self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase
    ) -> TensorDictBase:
        self._since = -1
        return tensordict_reset

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        success = next_tensordict.get(self.success_key, None)
        if success is None:
            raise KeyError(
                f"StopAfterSuccess: the env does not emit {self.success_key!r}; it needs a "
                "success flag."
            )
        if self._since >= 0:
            self._since += 1
        elif bool(success.any()):
            self._since = 0
        if self._since >= self.steps:
            done = next_tensordict.get("done")
            next_tensordict.set("done", torch.ones_like(done))
            if "truncated" in next_tensordict.keys():
                trunc = next_tensordict.get("truncated")
                terminated = next_tensordict.get("terminated", torch.zeros_like(trunc))
                next_tensordict.set("truncated", ~terminated)
        return next_tensordict
