"""Uncertainty-gated execution of action chunks: re-plan at the first uncertain step.

TorchRL's :class:`~torchrl.modules.MultiStepActorWrapper` executes a chunk for a fixed number of
steps (``replan_interval``, else the whole chunk). :class:`GatedChunkWrapper` executes, per env
row, the number of steps the actor wrote with the chunk (its ``horizon`` statistic:
:meth:`SUREFlowActor.set_sampling(gate=...) <sureflow_rl.modules.SUREFlowActor.set_sampling>`,
:func:`~sureflow_rl.modules.uncertainty.gate_horizon`), and re-plans that row then. It is the
TorchRL wrapper with one change -- when a row re-plans --, so everything else (the chunk cache,
the ``is_init`` handling, the rows passed to the actor) is TorchRL's own.

Why a subclass: the wrapper keeps only the chunk of the actor's output (the actor runs on a
filtered copy of the re-planning rows), so the horizon is read from that output with a forward
hook during the call and cached per row at ``horizon_cache_key``; a row whose executed steps
reach its horizon is handed to the parent as one whose counter reached the interval.

:func:`chunk_executor` picks the wrapper an actor needs (gated or not).
"""
from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torchrl.modules import MultiStepActorWrapper

__all__ = ["GatedChunkWrapper", "chunk_executor"]


class GatedChunkWrapper(MultiStepActorWrapper):
    """A ``MultiStepActorWrapper`` that re-plans each row after the steps its actor chose.

    Args:
        actor: the chunking actor; it writes, with every chunk, the steps to execute ``[*B]``
            at ``horizon_key`` (a :class:`~sureflow_rl.modules.SUREFlowActor` with a gate).
        n_steps: the chunk length (required: a row never executes past its chunk).

    Keyword Args:
        horizon_key: the actor's output with the steps to execute. Defaults to the actor's
            ``("refinement", "horizon")`` statistic (``tensor_keys.refinement``).
        horizon_cache_key: where each row's current horizon is kept between steps. Defaults to
            ``"chunk_horizon"``.
        replan_interval: also re-plan after this many steps (the smaller of the two applies).
        **kwargs: the other keyword arguments of ``MultiStepActorWrapper``.

    Examples:
        >>> from tensordict import TensorDict
        >>> from sureflow_rl.modules import SUREFlowActor, SUREFlowConfig
        >>> cfg = SUREFlowConfig.preset("tiny", use_language=False, cameras=(), state_dim=3,
        ...                             action_dim=2)
        >>> actor = SUREFlowActor(cfg).set_sampling(gate="logvar", gate_threshold=-1e9)
        >>> policy = GatedChunkWrapper(actor, n_steps=cfg.chunk)
        >>> td = TensorDict({("observation", "state"): torch.zeros(2, 3),
        ...                  "is_init": torch.ones(2, 1, dtype=torch.bool)}, batch_size=[2])
        >>> policy(td)["chunk_horizon"].squeeze(-1)  # every step is "uncertain": 1 step each
        tensor([1, 1])
    """

    def __init__(
        self,
        actor: TensorDictModuleBase,
        n_steps: int,
        *,
        horizon_key: NestedKey | None = None,
        horizon_cache_key: NestedKey = "chunk_horizon",
        **kwargs,
    ) -> None:
        if n_steps is None:
            raise ValueError("GatedChunkWrapper needs n_steps (the chunk length).")
        super().__init__(actor, n_steps, **kwargs)
        if horizon_key is None:
            keys = getattr(actor, "tensor_keys", None)
            if keys is None:
                raise ValueError("GatedChunkWrapper: pass horizon_key for an actor without "
                                 "tensor_keys.")
            horizon_key = (keys.refinement, "horizon")
        self.horizon_key = horizon_key
        self.horizon_cache_key = horizon_cache_key

    @property
    def out_keys(self):
        return [*super().out_keys, self.horizon_cache_key]

    def _interval(self) -> int:
        return self.replan_interval if self.replan_interval is not None else self.n_steps

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        is_init = tensordict.get(self.init_key, default=None)
        if is_init is None:
            raise KeyError(f"GatedChunkWrapper: no {self.init_key!r} entry (InitTracker).")
        counter = tensordict.get(self.counter_key, None)
        cache = tensordict.get(self.horizon_cache_key, None)
        interval = self._interval()
        if counter is not None and cache is not None:
            # a row that executed its horizon re-plans: the parent re-plans at the interval
            counter = torch.where(counter >= cache, torch.full_like(counter, interval), counter)
            tensordict.set(self.counter_key, counter)
        first = is_init.int() if counter is None else counter
        replan = is_init | (first >= interval)  # [*B, 1]: the rows the parent passes on
        captured: list[torch.Tensor] = []

        def keep_horizon(module, args, output):
            captured.append(output.get(self.horizon_key))

        handle = self.actor.register_forward_hook(keep_horizon)
        try:
            tensordict = super().forward(tensordict)
        finally:
            handle.remove()
        if captured:
            if cache is None:
                cache = torch.full_like(replan, interval, dtype=torch.long)
            new = captured[-1].reshape(-1).round().long().clamp(1, interval).to(cache.device)
            cache = cache.masked_scatter(replan, new)
        tensordict.set(self.horizon_cache_key, cache)
        return tensordict


def chunk_executor(actor, replan_interval: int | None = None) -> MultiStepActorWrapper:
    """The wrapper that executes ``actor``'s chunks: a :class:`GatedChunkWrapper` when its
    ``gate`` is on, else TorchRL's ``MultiStepActorWrapper`` (whole chunks, or every
    ``replan_interval`` steps).

    Examples:
        >>> from sureflow_rl.modules import SUREFlowActor, SUREFlowConfig
        >>> actor = SUREFlowActor(SUREFlowConfig.preset("tiny", use_language=False))
        >>> type(chunk_executor(actor)).__name__
        'MultiStepActorWrapper'
        >>> type(chunk_executor(actor.set_sampling(gate="logvar"))).__name__
        'GatedChunkWrapper'
    """
    n = actor.config.chunk
    if getattr(actor, "gate", "none") != "none":
        return GatedChunkWrapper(actor, n, replan_interval=replan_interval)
    return MultiStepActorWrapper(actor, n_steps=n, replan_interval=replan_interval)
