"""The named collection policies, ``"expert"`` and ``"random"``: the policies collection and
evaluation resolve from a name.

:func:`make_collection_policy` turns a name (or a ``(task, env) -> policy`` callable) into the
policy of one task's env: ``"expert"`` is the simulator's scripted expert
(:func:`sureflow_rl.collectors.experts.make_expert`), ``"random"`` seeded uniform actions
(:class:`_RandomPolicy`). Demonstration collection (:mod:`sureflow_rl.collectors.demonstrations`)
and evaluation (:mod:`sureflow_rl.evaluation`) both resolve the names here.

Examples:
    >>> from torchrl.envs.custom import ToyVLAEnv
    >>> env = ToyVLAEnv(action_dim=2, state_dim=4)
    >>> policy = make_collection_policy("random", "toy", "a", env, seed=0)
    >>> policy(env.reset())["action"].shape
    torch.Size([2])
"""
from __future__ import annotations

from collections.abc import Callable
from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.envs import EnvBase

from sureflow_rl.envs.seeding import name_seed

__all__ = [
    "ATTEMPT_KEY",
    "ATTEMPT_STEP_KEY",
    "COLLECTION_POLICIES",
    "EXPERT_VERSIONS",
    "expert_version",
    "make_collection_policy",
]

#: The policy names :func:`make_collection_policy` resolves.
COLLECTION_POLICIES = ("expert", "random")

#: The version of each simulator's scripted expert. It is part of the demonstration cache key
#: (:meth:`~sureflow_rl.collectors.CollectionRequest.task_request`): bump a simulator's entry
#: whenever a change to its expert (:mod:`~sureflow_rl.collectors.experts`,
#: :mod:`~sureflow_rl.collectors.libero_experts`) changes the actions it takes, so that cached
#: demonstrations of the old expert are never reused.
EXPERT_VERSIONS = {"metaworld": 1, "robosuite": 1, "libero": 3}

# Entries collection's attempt seeder writes into every step (root-level: the storage does not
# keep them); the random policy seeds its draws with them
ATTEMPT_KEY = "attempt"
ATTEMPT_STEP_KEY = "attempt_step"


class _RandomPolicy(TensorDictModuleBase):
    """Seeded uniform random actions within the env's (bounded) action spec.

    For simulators without a scripted expert (dm_control). Under :func:`collect_demonstrations`
    (the env carries ``"attempt"`` / ``"attempt_step"``) the action of step ``t`` of attempt ``i``
    is drawn from a generator seeded with ``name_seed(seed, task, "random_policy.<i>", t)``: it
    depends on the task name and the attempt, not on which env copy runs it nor on how many copies
    are batched. Without those entries, draws come in sequence from one generator seeded with
    ``name_seed(seed, task, "random_policy", 0)``. (The spec's own ``rand`` draws from the global
    RNG, hence the dedicated generator.)
    """

    def __init__(self, action_spec, seed: int = 0, task: str = "", batch_dims: int = 0) -> None:
        super().__init__()
        self.in_keys = []
        self.out_keys = ["action"]
        space = getattr(action_spec, "space", None)
        if space is None or not hasattr(space, "low"):
            raise ValueError(f"policy='random' needs a bounded action spec, got {action_spec}.")
        # per-env bounds: a batched env's spec repeats the copy's bounds along the batch dims
        index = (0,) * int(batch_dims)
        low = torch.as_tensor(space.low, dtype=torch.float32)[index].clone()
        high = torch.as_tensor(space.high, dtype=torch.float32)[index].clone()
        self.register_buffer("low", low)
        self.register_buffer("high", high)
        self.seed = int(seed)
        self.task = str(task)
        self._generator = torch.Generator()
        self._generator.manual_seed(name_seed(self.seed, self.task, "random_policy", 0))
        self._step_generator = torch.Generator()

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        attempt = tensordict.get(ATTEMPT_KEY, None)
        event = self.low.shape
        if attempt is None:
            u = torch.rand((*tensordict.batch_size, *event), generator=self._generator)
        else:
            steps = tensordict.get(ATTEMPT_STEP_KEY).reshape(-1).tolist()
            draws = []
            for a, t in zip(attempt.reshape(-1).tolist(), steps):
                self._step_generator.manual_seed(
                    name_seed(self.seed, self.task, f"random_policy.{int(a)}", int(t))
                )
                draws.append(torch.rand(event, generator=self._step_generator))
            u = torch.stack(draws).reshape(*attempt.shape, *event)
        tensordict.set("action", self.low + (self.high - self.low) * u)
        return tensordict


def expert_version(policy: str | Callable[[str, EnvBase], Any], simulator: str) -> int | None:
    """The version of the scripted expert ``policy`` names on ``simulator``
    (:data:`EXPERT_VERSIONS`); None for ``"random"``, a callable, or a simulator without one.

    Examples:
        >>> expert_version("expert", "metaworld"), expert_version("random", "metaworld")
        (1, None)
    """
    if policy != "expert":
        return None
    return EXPERT_VERSIONS.get(str(simulator).lower().replace("-", "").replace("_", ""))


def make_collection_policy(
    policy: str | Callable[[str, EnvBase], Any],
    simulator: str,
    task: str,
    env: EnvBase,
    seed: int = 0,
):
    """``"expert"`` -> ``sureflow_rl.collectors.experts.make_expert(simulator, task)`` (LIBERO:
    ``make_expert("libero", task, env=env)``, one unbatched env); ``"random"``
    -> uniform actions from ``env.action_spec`` (seeded from ``seed`` and the task name, see
    :class:`_RandomPolicy`); a callable ``(task, env) -> policy`` is called."""
    if callable(policy):
        return policy(task, env)
    if policy == "expert":
        from sureflow_rl.collectors.experts import make_expert

        if str(simulator).lower() == "libero":
            # LIBERO's expert reads the simulator of the env it acts in: a worker of a
            # ParallelEnv / SerialEnv is out of its reach
            if len(env.batch_size):
                raise ValueError(
                    f"LIBERO task {task!r}: the scripted expert acts in one unbatched env (it "
                    "reads its simulator): collect with num_envs=1."
                )
            return make_expert(simulator, task, env=env)
        return make_expert(simulator, task)
    if policy == "random":
        return _RandomPolicy(
            env.full_action_spec["action"], seed=seed, task=task, batch_dims=len(env.batch_size)
        )
    raise ValueError(f"policy must be 'expert', 'random' or a callable, got {policy!r}.")
