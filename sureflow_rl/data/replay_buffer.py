"""Replay buffers over demonstration datasets: per-step training items with action chunks.

A training item for step ``t`` of an episode ``[s, e]`` (global indices, inclusive) is

- ``("observation", k)`` at ``t`` -- or, with ``history > 1``, the frames ``t-history+1 .. t``
  stacked on a new dim 1 (``[B, history, ...]``), frames before the episode start repeating the
  first frame and flagged in ``"observation_is_pad"`` [B, history];
- ``"action"`` [B, A] (the action at ``t``);
- ``("vla_action", "chunk")`` [B, H, A]: actions ``t .. t+H-1``. Slots past the episode end repeat
  the episode's LAST action and are flagged True in ``"action_is_pad"`` [B, H] (the chunked BC
  loss masks them out) -- the same convention as TorchRL's ``ActionChunkTransform``
  (``padding="same"``);
- ``"task_id"`` [B], ``"episode"`` [B], ``"step"`` [B], and ``"language_instruction"`` (a
  ``NonTensorStack`` of str, looked up from the per-task instructions of the metadata).

Why not :class:`~torchrl.envs.transforms.ActionChunkTransform` directly: it windows
*time-structured* ``[B, T, A]`` data (one contiguous trajectory window per row), so it would
require sampling a ``[B, t..t+H-1]`` slice of *every* key (a :class:`~torchrl.data.SliceSampler`
with ``slice_len=H``) -- H times the image gathers for the one frame a training item uses, and
slices that cannot start at the last ``H-1`` steps of an episode (``strict_length``) or come back
short.
Instead the sampler draws single steps ``t`` (uniform over all steps, with or without
replacement, so one epoch = every step once) and :class:`DemoChunkTransform` builds the chunk from
a precomputed per-step ``episode_end_index`` map over the (small, in-RAM) action tensor:
``idx = min(t + k, end[t])``, ``pad = t + k > end[t]``. Only the sampled frame(s) are read from the
memory-mapped images.

Examples:
    >>> from sureflow_rl.data import DemonstrationDataset
    >>> ds = DemonstrationDataset.load(f"{demo_dir}/reach")  # demo_dir: see sureflow_rl/conftest.py
    >>> rb = make_demo_replay_buffer(ds, batch_size=64, chunk=16, seed=0)
    >>> batch = rb.sample()
    >>> batch["vla_action", "chunk"].shape, batch["action_is_pad"].shape
    (torch.Size([64, 16, 4]), torch.Size([64, 16]))
"""
from __future__ import annotations

import logging
from collections.abc import Sequence

import torch
from tensordict import MemoryMappedTensor, NonTensorData, NonTensorStack, TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import (
    RandomSampler,
    ReplayBuffer,
    SamplerWithoutReplacement,
    TensorDictReplayBuffer,
    TensorStorage,
)
from torchrl.data.vla import (
    ACTION_CHUNK_KEY,
    ACTION_IS_PAD_KEY,
    ACTION_KEY,
    INSTRUCTION_KEY,
    OBSERVATION_KEY,
    STATE_KEY,
)
from torchrl.envs.transforms import Transform

from sureflow_rl.data.storage import DemonstrationDataset, key_to_str

logger = logging.getLogger(__name__)

__all__ = [
    "DemoChunkTransform",
    "compute_normalization_stats",
    "make_demo_replay_buffer",
]

_CHUNK_KEY = ACTION_CHUNK_KEY
_PAD_KEY = ACTION_IS_PAD_KEY
_OBS_PAD_KEY = "observation_is_pad"
_LANG_KEY = INSTRUCTION_KEY


def _as_key(key: NestedKey | Sequence[str]) -> NestedKey:
    if isinstance(key, str):
        return key
    key = tuple(key)
    return key[0] if len(key) == 1 else key


class DemoChunkTransform(Transform):
    """Replay-buffer transform turning sampled steps into chunked training items.

    Reads ``"episode"`` / ``"step"`` of the sampled steps, recovers their global index and writes
    the action chunk, its pad mask, the instruction and (``history > 1``) the stacked past frames.
    See the module docstring for the exact semantics.

    Args:
        dataset: the :class:`~sureflow_rl.data.storage.DemonstrationDataset` sampled from.
        chunk: the chunk horizon ``H`` (>= 1).
        history: number of observation frames (>= 1). Defaults to 1.
        observation_keys: observation keys gathered for ``history > 1`` (defaults to all).

    Keyword Args:
        action_key, chunk_key, pad_key, observation_pad_key, instruction_key: output / input keys.
    """

    def __init__(
        self,
        dataset: DemonstrationDataset,
        chunk: int,
        history: int = 1,
        observation_keys: Sequence[NestedKey] | None = None,
        *,
        action_key: NestedKey = ACTION_KEY,
        chunk_key: NestedKey = _CHUNK_KEY,
        pad_key: NestedKey = _PAD_KEY,
        observation_pad_key: NestedKey = _OBS_PAD_KEY,
        instruction_key: NestedKey = _LANG_KEY,
    ) -> None:
        super().__init__()
        if chunk < 1:
            raise ValueError(f"chunk must be >= 1, got {chunk}.")
        if history < 1:
            raise ValueError(f"history must be >= 1, got {history}.")
        self.chunk = int(chunk)
        self.history = int(history)
        self.action_key = action_key
        self.chunk_key = chunk_key
        self.pad_key = pad_key
        self.observation_pad_key = observation_pad_key
        self.instruction_key = instruction_key
        # small per-step tables kept in RAM: the actions ([N, A] floats) and the episode bounds
        self._actions = dataset.data.get(action_key).as_subclass(torch.Tensor).clone()
        self._episode_starts = dataset.episode_starts.clone()
        self._start_index = dataset.episode_start_index.clone()
        self._end_index = dataset.episode_end_index.clone()
        self._instructions = dataset.instruction_list
        self._instruction_cache: dict = {}
        self._offsets = torch.arange(self.chunk)
        self._hist_offsets = torch.arange(self.history - 1, -1, -1)
        if self.history > 1:
            keys = observation_keys
            if keys is None:
                keys = [
                    (OBSERVATION_KEY, k) for k in dataset.data.get(OBSERVATION_KEY).keys()
                ]
            self._obs_source = dataset.data.select(*keys, strict=True).apply(
                lambda x: x.as_subclass(torch.Tensor)
            )
        else:
            self._obs_source = None

    def global_index(self, tensordict: TensorDictBase) -> torch.Tensor:
        return self._episode_starts[tensordict.get("episode")] + tensordict.get("step")

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        t = self.global_index(tensordict)
        end = self._end_index[t].unsqueeze(-1)
        idx = t.unsqueeze(-1) + self._offsets
        pad = idx > end
        chunk = self._actions[torch.minimum(idx, end)]
        tensordict.set(self.chunk_key, chunk)
        tensordict.set(self.pad_key, pad)
        if self._obs_source is not None:
            start = self._start_index[t].unsqueeze(-1)
            hidx = t.unsqueeze(-1) - self._hist_offsets
            hpad = hidx < start
            hidx = torch.maximum(hidx, start)
            frames = self._obs_source[hidx.reshape(-1)].reshape(*hidx.shape)
            tensordict.update(frames.to(tensordict.device) if tensordict.device else frames)
            tensordict.set(self.observation_pad_key, hpad)
        task_id = tensordict.get("task_id")
        device = tensordict.device
        # one NonTensorData per task, reused: building B of them per batch dominated the sampling
        # time
        cache = self._instruction_cache.get(device)
        if cache is None:
            cache = [NonTensorData(s, device=device) for s in self._instructions]
            self._instruction_cache[device] = cache
        ids = task_id.reshape(-1).tolist()
        tensordict.set(
            self.instruction_key,
            NonTensorStack(*[cache[i] for i in ids]).reshape(task_id.shape)
            if task_id.ndim
            else cache[ids[0]],
        )
        return tensordict

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        # env path: a pure data transform, no-op on environments (like ActionChunkTransform)
        return next_tensordict


def make_demo_replay_buffer(
    dataset: DemonstrationDataset,
    batch_size: int,
    chunk: int,
    history: int = 1,
    with_replacement: bool = True,
    seed: int | None = None,
    observation_keys: Sequence[NestedKey] | None = None,
    *,
    extra_keys: Sequence[NestedKey] = (),
    in_memory: bool = False,
    drop_last: bool = False,
    prefetch: int | None = None,
    pin_memory: bool = False,
) -> TensorDictReplayBuffer:
    """A TorchRL ``TensorDictReplayBuffer`` sampling chunked training items from ``dataset``.

    Args:
        dataset: a loaded :class:`~sureflow_rl.data.storage.DemonstrationDataset`.
        batch_size: items per :meth:`sample`.
        chunk: action-chunk horizon ``H``.
        history: observation frames per item (1 = the current frame only).
        with_replacement: ``True``: i.i.d. uniform steps (``RandomSampler``); ``False``:
            ``SamplerWithoutReplacement`` -- each step exactly once per epoch (iterate the buffer
            for one epoch: ``for batch in rb``).
        seed: seeds a dedicated ``torch.Generator`` (same seed -> identical batches).
        observation_keys: the observation keys to load (e.g. ``[("observation", "image"),
            ("observation", "state")]``); defaults to every observation key of the dataset.
            Loading fewer keys means fewer memmap reads.

    Keyword Args:
        extra_keys: other stored keys to return (e.g. ``("next", "reward")``).
        in_memory: copy the selected (memory-mapped) keys to RAM first (for small datasets /
            many epochs).
        drop_last: without replacement, drop the last incomplete batch of an epoch.
        prefetch: number of batches prefetched by background threads (TorchRL ``prefetch``).
        pin_memory: pin the sampled batches (for fast host-to-GPU copies).

    Returns:
        a ``TensorDictReplayBuffer`` (its ``dataset`` attribute is the source dataset).
    """
    if observation_keys is None:
        observation_keys = [
            (OBSERVATION_KEY, k) for k in dataset.data.get(OBSERVATION_KEY).keys()
        ]
    observation_keys = [_as_key(k) for k in observation_keys]
    present = set(dataset.data.keys(include_nested=True, leaves_only=True))
    for key in [*observation_keys, *extra_keys]:
        if _as_key(key) not in present:
            raise KeyError(
                f"make_demo_replay_buffer: key {key!r} is not in the dataset {dataset.path} "
                f"(keys: {sorted(key_to_str(k) for k in present)})."
            )
    base_keys = [ACTION_KEY, "episode", "step", "task_id", *[_as_key(k) for k in extra_keys]]
    # with history, the transform gathers the observation frames itself (no wasted frame read)
    storage_keys = base_keys + (list(observation_keys) if history == 1 else [])
    td = dataset.data.select(*storage_keys, strict=True)
    if in_memory:
        # memory maps are copied to RAM; tensors already in RAM (e.g. a multi-task dataset
        # concatenated by DemonstrationDataset.concatenate) are shared, not copied a second time
        td = td.apply(
            lambda x: x.as_subclass(torch.Tensor).clone()
            if isinstance(x, MemoryMappedTensor)
            else x.as_subclass(torch.Tensor)
        )
    else:
        # plain-tensor views of the memory maps (same file-backed storage, no copy): indexing a
        # MemoryMappedTensor goes through its Python __getitem__, ~10x slower per key in our runs
        td = td.apply(lambda x: x.as_subclass(torch.Tensor))
    storage = TensorStorage(td)
    generator = None
    if seed is not None:
        generator = torch.Generator()
        generator.manual_seed(int(seed))
    sampler = (
        RandomSampler()
        if with_replacement
        else SamplerWithoutReplacement(drop_last=drop_last, shuffle=True)
    )
    transform = DemoChunkTransform(dataset, chunk, history, observation_keys)
    rb = TensorDictReplayBuffer(
        storage=storage,
        sampler=sampler,
        batch_size=batch_size,
        transform=transform,
        generator=generator,
        prefetch=prefetch,
        pin_memory=pin_memory,
    )
    rb.dataset = dataset
    return rb


def compute_normalization_stats(
    dataset_or_buffer: DemonstrationDataset | ReplayBuffer | TensorDictBase,
    keys: Sequence[NestedKey] = ((ACTION_KEY,), STATE_KEY),
    *,
    chunk_size: int = 1 << 16,
) -> dict[str, dict[str, torch.Tensor]]:
    """Per-dimension ``min`` / ``max`` / ``mean`` / ``std`` of ``keys`` over all stored steps.

    ``std`` is the population standard deviation (``unbiased=False``), accumulated in float64 over
    chunks of ``chunk_size`` steps (bounded memory on large datasets). Results are float32, shaped
    like one step of the key; the dict is keyed by the dotted key name (``"action"``,
    ``"observation.state"``), the format :meth:`sureflow_rl.modules.normalization.Normalizer.fit`
    accepts per entry.

    Examples:
        >>> from sureflow_rl.data import DemonstrationDataset
        >>> stats = compute_normalization_stats(DemonstrationDataset.load(f"{demo_dir}/reach"))
        >>> stats["action"]["min"].shape
        torch.Size([4])
    """
    if isinstance(dataset_or_buffer, DemonstrationDataset):
        data = dataset_or_buffer.data
    elif isinstance(dataset_or_buffer, ReplayBuffer):
        source = getattr(dataset_or_buffer, "dataset", None)
        if isinstance(source, DemonstrationDataset):
            data = source.data
        else:
            data = dataset_or_buffer.storage[: len(dataset_or_buffer)]
    elif isinstance(dataset_or_buffer, TensorDictBase):
        data = dataset_or_buffer
    else:
        raise TypeError(
            "compute_normalization_stats expects a DemonstrationDataset, a ReplayBuffer or a "
            f"TensorDict, got {type(dataset_or_buffer).__name__}."
        )
    n = data.shape[0]
    if n == 0:
        raise ValueError("compute_normalization_stats: the data is empty.")
    out: dict[str, dict[str, torch.Tensor]] = {}
    for key in keys:
        key = _as_key(key)
        if key not in data.keys(include_nested=True, leaves_only=True):
            raise KeyError(f"compute_normalization_stats: no {key!r} entry in the data.")
        tensor = data.get(key)
        lo = hi = None
        s = torch.zeros(tensor.shape[1:], dtype=torch.float64)
        s2 = torch.zeros_like(s)
        for i in range(0, n, chunk_size):
            x = tensor[i : i + chunk_size].as_subclass(torch.Tensor).to(torch.float64)
            cmin, cmax = x.min(0).values, x.max(0).values
            lo = cmin if lo is None else torch.minimum(lo, cmin)
            hi = cmax if hi is None else torch.maximum(hi, cmax)
            s += x.sum(0)
            s2 += (x * x).sum(0)
        mean = s / n
        var = (s2 / n - mean * mean).clamp_min(0.0)
        out[key_to_str(key)] = {
            "min": lo.float(),
            "max": hi.float(),
            "mean": mean.float(),
            "std": var.sqrt().float(),
        }
    return out

