"""Data-parallel (DDP) training helpers for ``torchrun`` launches (multi-GPU / multi-node).

Launch the training recipe with ``torchrun --nproc_per_node=N recipes/train.py ...``: every
process (rank) builds the same model from the same seed, samples a disjoint share of each global
batch and averages its gradients with the others before the optimizer step, so one step over
``W`` ranks with per-rank batch ``B`` is one step on the global batch ``W * B``.

What this module provides (and, where it is written by hand, why):

- :func:`init_distributed` -- ``torch.distributed.init_process_group`` from the torchrun
  environment variables (``RANK``, ``WORLD_SIZE``, ``LOCAL_RANK``, ``MASTER_ADDR``,
  ``MASTER_PORT``) with ``backend="auto"`` = NCCL on CUDA, Gloo on CPU; :func:`rank`,
  :func:`world_size`, :func:`is_main_process`, :func:`barrier`, :func:`main_process_first`.
- :class:`RankShardSampler` -- a TorchRL replay-buffer ``Sampler`` wrapper: every rank draws the
  *global* batch of ``W * B`` indices with the same seeded generator and keeps its slice
  ``[rank * B, (rank + 1) * B)``. ``torch.utils.data.DistributedSampler`` shards a ``Dataset``
  per epoch, not a TorchRL sampler per batch; this keeps the replay buffer (and its saved
  generator state) identical on every rank and equal to a single-process run with batch
  ``W * B``.
- :class:`shard_random` -- makes the URFlow loss's per-sample noise (``t``, ``z``, drawn with the
  loss's own generator) on rank ``r`` equal to the ``r``-th slice of the noise a single process
  would draw for the global batch: inside the context, ``torch.rand`` / ``torch.randn`` /
  ``torch.randint`` calls *with that generator* draw the global-sized tensor and return this
  rank's slice along dim 0 (a ``TorchFunctionMode``, so :class:`~sureflow_rl.objectives.URFlowLoss`
  needs no change). All ranks advance the generator identically.
- :func:`shard_loss_weight` -- the URFlow losses are means over the *valid* (non-padded) chunk
  entries of the batch; the number of valid entries differs between ranks, so the plain average
  of per-rank gradients is not the gradient of the global mean. Scaling rank ``r``'s loss by
  ``W * n_r / sum(n)`` makes the averaged gradient exactly the global-batch gradient.
- :func:`wrap_ddp` -- ``torch.nn.parallel.DistributedDataParallel`` over the **loss module**.
  :class:`~sureflow_rl.objectives.URFlowLoss` holds the actor's parameters
  (``convert_to_functional``: ``actor_network_params``, the actor's own tensors) and its
  ``forward`` is the training computation, so DDP arms its gradient hooks in ``DDP.forward`` =
  the loss forward and averages the gradients during ``backward()`` (bucketed, overlapped with
  the backward pass). DDP passes a TensorDict input through untouched (it only moves inputs
  when ``device_ids`` is set, and a TensorDict is not one of the containers it recurses into)
  and, without ``find_unused_parameters``, does not look at the output.

Examples:
    >>> from sureflow_rl.training import distributed as dist_utils
    >>> dist_utils.world_size(), dist_utils.rank(), dist_utils.is_main_process()
    (1, 0, True)
"""
from __future__ import annotations

import contextlib
import logging
import os
from collections.abc import Iterator
from datetime import timedelta
from typing import Any

import torch
import torch.distributed as dist
from torch.overrides import TorchFunctionMode
from torchrl.data.replay_buffers.samplers import Sampler

logger = logging.getLogger(__name__)

__all__ = [
    "RankShardSampler",
    "assert_same_on_all_ranks",
    "barrier",
    "cleanup",
    "init_distributed",
    "is_available",
    "is_initialized",
    "is_main_process",
    "launched_with_torchrun",
    "local_rank",
    "main_process_first",
    "rank",
    "shard_loss_weight",
    "shard_random",
    "shard_replay_buffer",
    "world_size",
    "wrap_ddp",
]

_TORCHRUN_VARS = ("RANK", "WORLD_SIZE", "MASTER_ADDR", "MASTER_PORT")


# ---------------------------------------------------------------------------- process group
def is_available() -> bool:
    """Whether ``torch.distributed`` is built into this torch."""
    return dist.is_available()


def is_initialized() -> bool:
    """Whether a default process group exists."""
    return dist.is_available() and dist.is_initialized()


def launched_with_torchrun() -> bool:
    """``True`` when the torchrun variables are set and ``WORLD_SIZE > 1``."""
    return int(os.environ.get("WORLD_SIZE", "1")) > 1


def world_size() -> int:
    """Number of ranks (1 without a process group)."""
    return dist.get_world_size() if is_initialized() else 1


def rank() -> int:
    """Global rank of this process (0 without a process group)."""
    return dist.get_rank() if is_initialized() else 0


def local_rank() -> int:
    """Rank of this process on its node (``LOCAL_RANK``; 0 when unset)."""
    return int(os.environ.get("LOCAL_RANK", "0"))


_get_rank, _get_world_size = rank, world_size  # for functions whose arguments shadow the names


def is_main_process() -> bool:
    """Rank 0 (also ``True`` in a single-process run): logs, checkpoints, evaluates."""
    return rank() == 0


def barrier() -> None:
    """``torch.distributed.barrier()`` when a process group exists, else a no-op."""
    if is_initialized():
        dist.barrier()


@contextlib.contextmanager
def main_process_first() -> Iterator[None]:
    """Rank 0 runs the block first (e.g. writes a dataset), the other ranks after it.

    Examples:
        >>> with main_process_first():
        ...     pass
    """
    if not is_initialized():
        yield
        return
    if not is_main_process():
        dist.barrier()
    try:
        yield
    finally:
        if is_main_process():
            dist.barrier()


def init_distributed(
    backend: str = "auto", device: str | torch.device | None = None, timeout_s: float = 1800.0
) -> torch.device | None:
    """Initializes the default process group from the torchrun environment variables.

    Args:
        backend: ``"auto"`` (NCCL when ``device`` is CUDA, Gloo otherwise), ``"nccl"`` or
            ``"gloo"``.
        device: the device this process trains on; ``"cuda"`` / ``cuda`` devices are mapped to
            ``cuda:LOCAL_RANK`` (one GPU per process) and made current.
        timeout_s: collective timeout (rank 0 evaluating while the others wait counts).

    Returns:
        the per-rank device (``None`` if ``device`` was ``None``).

    Raises:
        RuntimeError: ``torch.distributed`` is unavailable, or a torchrun variable is missing.
    """
    if not dist.is_available():
        raise RuntimeError("torch.distributed is not available in this torch build.")
    missing = [v for v in _TORCHRUN_VARS if v not in os.environ]
    if missing:
        raise RuntimeError(
            f"init_distributed: environment variables {missing} are not set; launch with "
            "`torchrun --nproc_per_node=N recipes/train.py ...`."
        )
    dev = None if device is None else torch.device(device)
    if dev is not None and dev.type == "cuda":
        if local_rank() >= torch.cuda.device_count():
            raise RuntimeError(
                f"LOCAL_RANK={local_rank()} but only {torch.cuda.device_count()} CUDA devices are "
                "visible: use --nproc_per_node <= the number of GPUs."
            )
        dev = torch.device("cuda", local_rank())
        torch.cuda.set_device(dev)
    if backend == "auto":
        backend = "nccl" if dev is not None and dev.type == "cuda" else "gloo"
    if backend not in ("nccl", "gloo"):
        raise ValueError(f"backend={backend!r}; valid: auto, nccl, gloo.")
    if not is_initialized():
        kwargs: dict[str, Any] = {"backend": backend, "timeout": timedelta(seconds=timeout_s)}
        if backend == "nccl":
            kwargs["device_id"] = dev
        dist.init_process_group(**kwargs)
    logger.info("distributed: rank %d/%d (local %d), backend %s, device %s", rank(), world_size(),
                local_rank(), dist.get_backend(), dev)
    return dev


def _collective_device() -> torch.device:
    if dist.get_backend() == "nccl":
        return torch.device("cuda", torch.cuda.current_device())
    return torch.device("cpu")


def assert_same_on_all_ranks(value: int, what: str) -> None:
    """Raises ``RuntimeError`` unless every rank passes the same integer ``value``.

    E.g. the step every rank resumed from: a rank that cannot read the checkpoint directory
    (``out_dir`` not on a shared file system) would otherwise silently train from step 0.
    """
    if not is_initialized() or world_size() == 1:
        return
    t = torch.tensor([int(value), -int(value)], dtype=torch.long, device=_collective_device())
    dist.all_reduce(t, op=dist.ReduceOp.MAX)
    hi, lo = int(t[0]), -int(t[1])
    if hi != lo:
        raise RuntimeError(
            f"{what} differs between ranks (min {lo}, max {hi}; rank {rank()} has {value}): every "
            "rank must see the same checkpoint directory (out_dir on a shared file system)."
        )


def cleanup() -> None:
    """Destroys the default process group if there is one."""
    if is_initialized():
        dist.destroy_process_group()


# ---------------------------------------------------------------------------- gradients
def wrap_ddp(
    loss_module: torch.nn.Module,
    device: torch.device | str | None = None,
    **ddp_kwargs: Any,
) -> torch.nn.Module:
    """``DistributedDataParallel`` over a loss module (returned as is without a process group).

    Call the result like the loss (``ddp(batch)``); its gradients are averaged over the ranks
    during ``backward()``. Construction broadcasts rank 0's parameters and buffers (the actor's
    included: the loss holds them). The wrapped loss stays reachable as ``.module``.

    Args:
        loss_module: a loss whose ``forward`` computes the training loss from the model's
            parameters (e.g. :class:`~sureflow_rl.objectives.URFlowLoss`).
        device: the per-rank device; a CUDA device becomes DDP's ``device_ids``.
        **ddp_kwargs: passed to ``DistributedDataParallel`` (``find_unused_parameters``,
            ``bucket_cap_mb``, ``static_graph``, ...).

    Examples:
        >>> loss = torch.nn.Linear(2, 1)
        >>> wrap_ddp(loss) is loss  # no process group: nothing to wrap
        True
    """
    if not is_initialized() or world_size() == 1:
        return loss_module
    dev = None if device is None else torch.device(device)
    if dev is not None and dev.type == "cuda":
        ddp_kwargs.setdefault("device_ids", [dev.index if dev.index is not None else
                                             torch.cuda.current_device()])
    return torch.nn.parallel.DistributedDataParallel(loss_module, **ddp_kwargs)


def shard_loss_weight(local_count: torch.Tensor | float) -> torch.Tensor:
    """``W * n_r / sum_r n_r``: turns per-rank masked means into the global-batch mean.

    Multiply rank ``r``'s loss (a mean over its ``n_r`` valid entries) by this before
    ``backward()``; after DDP's gradient average (:func:`wrap_ddp`) the gradient equals the
    gradient of the mean over all ``sum_r n_r`` entries of the global batch.
    """
    count = torch.as_tensor(local_count, dtype=torch.float64).detach()
    if not is_initialized() or world_size() == 1:
        return torch.ones((), dtype=torch.float32)
    total = count.to(_collective_device()).clone()
    dist.all_reduce(total, op=dist.ReduceOp.SUM)
    return (world_size() * count / total.cpu().clamp_min(1.0)).float()


# ---------------------------------------------------------------------------- sampling
class RankShardSampler(Sampler):
    """Every rank draws the global batch with the shared generator and keeps its slice.

    Wraps any TorchRL sampler (``RandomSampler``, ``SamplerWithoutReplacement``, ...). The replay
    buffer's ``batch_size`` is the per-rank batch ``B``: each :meth:`sample` asks the wrapped
    sampler for ``world_size * B`` indices -- with the replay buffer's generator, seeded
    identically on every rank -- and returns ``[rank * B, (rank + 1) * B)``. The slices of one
    global batch are disjoint (as positions; with replacement, the same step may appear twice,
    exactly as in a single-process batch of ``W * B``), the generator / sampler state is the
    same on every rank, and the union over ranks is the single-process batch of ``W * B``.

    Args:
        sampler: the sampler to wrap.
        rank: this process's rank.
        world_size: the number of ranks.

    Examples:
        >>> import torch
        >>> from torchrl.data import LazyTensorStorage, RandomSampler, ReplayBuffer
        >>> rbs = []
        >>> for r in range(2):
        ...     rb = ReplayBuffer(storage=LazyTensorStorage(100), batch_size=3,
        ...                       sampler=RankShardSampler(RandomSampler(), r, 2),
        ...                       generator=torch.Generator().manual_seed(0))
        ...     _ = rb.extend(torch.arange(100))
        ...     rbs.append(rb)
        >>> full = ReplayBuffer(storage=LazyTensorStorage(100), batch_size=6,
        ...                     generator=torch.Generator().manual_seed(0))
        >>> _ = full.extend(torch.arange(100))
        >>> bool((torch.cat([rb.sample() for rb in rbs]) == full.sample()).all())
        True
    """

    def __init__(self, sampler: Sampler, rank: int, world_size: int) -> None:
        if world_size < 1 or not 0 <= rank < world_size:
            raise ValueError(f"RankShardSampler: need 0 <= rank < world_size, got rank={rank}, "
                             f"world_size={world_size}.")
        self.sampler = sampler
        self.rank = int(rank)
        self.world_size = int(world_size)

    # the replay buffer sets ``_rng`` on its sampler: forward it to the wrapped one
    @property
    def _rng(self):
        return self.sampler._rng

    @_rng.setter
    def _rng(self, value) -> None:
        self.sampler._rng = value

    def _slice(self, x: Any, batch_size: int, global_size: int) -> Any:
        if isinstance(x, torch.Tensor) and x.ndim >= 1 and x.shape[0] == global_size:
            return x[self.rank * batch_size : (self.rank + 1) * batch_size]
        if isinstance(x, tuple):
            return tuple(self._slice(v, batch_size, global_size) for v in x)
        if isinstance(x, dict):
            return {k: self._slice(v, batch_size, global_size) for k, v in x.items()}
        return x

    def sample(self, storage, batch_size: int) -> tuple[Any, dict]:
        global_size = batch_size * self.world_size
        index, info = self.sampler.sample(storage, global_size)
        if isinstance(index, torch.Tensor) and index.shape[0] != global_size:
            raise RuntimeError(
                f"RankShardSampler: the wrapped {type(self.sampler).__name__} returned "
                f"{index.shape[0]} indices for a global batch of {global_size} (an incomplete last "
                "batch of an epoch cannot be split evenly: use drop_last=True)."
            )
        return (self._slice(index, batch_size, global_size),
                self._slice(info, batch_size, global_size))

    # -- delegation
    def _sampleable_count(self, storage, batch_size: int):
        return self.sampler._sampleable_count(storage, batch_size * self.world_size)

    def can_sample(self, storage, batch_size: int) -> bool:
        return self.sampler.can_sample(storage, batch_size * self.world_size)

    def add(self, index) -> None:
        return self.sampler.add(index)

    def extend(self, index) -> None:
        return self.sampler.extend(index)

    def update_priority(self, index, priority, *, storage=None):
        return self.sampler.update_priority(index, priority, storage=storage)

    def mark_update(self, index, *, storage=None) -> None:
        return self.sampler.mark_update(index, storage=storage)

    @property
    def default_priority(self) -> float:
        return self.sampler.default_priority

    @property
    def _remaining_batches(self):
        return self.sampler._remaining_batches

    @property
    def ran_out(self) -> bool:
        return self.sampler.ran_out

    @ran_out.setter
    def ran_out(self, value: bool) -> None:
        self.sampler.ran_out = value

    def state_dict(self) -> dict[str, Any]:
        return self.sampler.state_dict()

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        self.sampler.load_state_dict(state_dict)

    def _empty(self) -> None:
        self.sampler._empty()

    def dumps(self, path) -> None:
        self.sampler.dumps(path)

    def loads(self, path) -> None:
        self.sampler.loads(path)

    def __getattr__(self, name: str):
        # drop_last, shuffle, ... of the wrapped sampler (only reached for missing attributes)
        if name == "sampler":
            raise AttributeError(name)
        return getattr(self.sampler, name)

    def __repr__(self) -> str:
        return (f"{type(self).__name__}({self.sampler!r}, rank={self.rank}, "
                f"world_size={self.world_size})")


def shard_replay_buffer(rb, rank: int | None = None, world_size: int | None = None):
    """Wraps ``rb``'s sampler in a :class:`RankShardSampler` (in place; returns ``rb``).

    ``rb.batch_size`` stays the per-rank batch; the global batch is ``world_size * batch_size``.
    """
    r = _get_rank() if rank is None else int(rank)
    w = _get_world_size() if world_size is None else int(world_size)
    if w == 1:
        return rb
    if isinstance(rb._sampler, RankShardSampler):
        raise ValueError("shard_replay_buffer: the replay buffer is already sharded.")
    rb.set_sampler(RankShardSampler(rb._sampler, r, w))
    return rb


_RANDOM_FACTORIES = {torch.rand: 0, torch.randn: 0, torch.randint: None}


class shard_random(TorchFunctionMode):
    """Inside the context, draws made with ``generator`` are global-batch draws, sliced per rank.

    ``torch.rand(size, generator=generator)`` / ``torch.randn`` / ``torch.randint`` draw a tensor
    whose dim 0 is ``world_size`` times larger and return the rows
    ``[rank * n, (rank + 1) * n)``; other calls are untouched. With the generator seeded the same
    on every rank, rank ``r`` gets exactly the ``r``-th slice of what one process would draw for
    the concatenated batch, and the generator ends in the same state everywhere.

    Args:
        generator: the generator whose draws are sharded (the URFlow loss's ``generator``).
        rank: this rank (defaults to :func:`rank`).
        world_size: number of ranks (defaults to :func:`world_size`).

    Examples:
        >>> g0, g1, g = (torch.Generator().manual_seed(0) for _ in range(3))
        >>> with shard_random(g0, rank=0, world_size=2):
        ...     a = torch.randn(2, 3, generator=g0)
        >>> with shard_random(g1, rank=1, world_size=2):
        ...     b = torch.randn(2, 3, generator=g1)
        >>> bool((torch.cat([a, b]) == torch.randn(4, 3, generator=g)).all())
        True
    """

    def __init__(self, generator: torch.Generator | None, rank: int | None = None,
                 world_size: int | None = None) -> None:
        super().__init__()
        if generator is None:
            raise ValueError("shard_random needs the loss's torch.Generator (got None): give the "
                             "loss a seeded generator so that every rank draws the same noise.")
        self.generator = generator
        self.rank = _get_rank() if rank is None else int(rank)
        self.world_size = _get_world_size() if world_size is None else int(world_size)

    def __torch_function__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        if (func not in _RANDOM_FACTORIES or kwargs.get("generator") is not self.generator
                or self.world_size == 1):
            return func(*args, **kwargs)
        # the size is the positional argument after (low, high) for randint, the first otherwise
        if func is torch.randint:
            n_lead = sum(1 for a in args if isinstance(a, int))
            lead, size_args = args[:n_lead], args[n_lead:]
            if "size" in kwargs:
                size_args = (kwargs.pop("size"),)
        else:
            lead, size_args = (), args
            if "size" in kwargs:
                size_args = (kwargs.pop("size"),)
        if len(size_args) == 1 and not isinstance(size_args[0], int):
            size = tuple(size_args[0])
        else:
            size = tuple(size_args)
        if not size:
            raise ValueError(f"shard_random: cannot shard a 0-d {func.__name__} draw.")
        n = size[0]
        out = func(*lead, (n * self.world_size, *size[1:]), **kwargs)
        return out[self.rank * n : (self.rank + 1) * n]
