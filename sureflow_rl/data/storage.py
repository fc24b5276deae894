"""On-disk demonstration datasets: a memory-mapped TensorDict of all steps plus ``metadata.json``.

Layout of a dataset directory (see ``docs/data.md``)::

    <path>/
        data/            # TensorDict.memmap_ of every step of every episode, flattened along dim 0
        metadata.json    # simulator, tasks, instructions, cameras, counts, key layout, request...
        COMPLETE         # completion marker, written LAST (atomic rename); holds the checksums

A directory without ``COMPLETE`` is a partial write (interrupted collection) and is refused by
:meth:`DemonstrationDataset.load`, as is one whose files do not match the marker / metadata.

The stored TensorDict has batch size ``[N_steps]`` and the keys

- ``("observation", *)``: whatever the episodes carry (``image``, ``wrist_image``, ``state``,
  ``env_obs``...), observation at step ``t``;
- ``"action"``: the action executed at step ``t``;
- ``"success"`` (when the episodes carry it): success flag of observation ``t``;
- ``"episode"`` (int64, global id), ``"step"`` (int64, index in the episode),
  ``"task_id"`` (int64, index into ``metadata["tasks"]``);
- ``("next", "done" | "terminated" | "truncated" | "reward" | "success")``.

Language instructions are stored once per task in the metadata (``metadata["instructions"]``), not
per step; :mod:`sureflow_rl.data.replay_buffer` re-attaches them as ``"language_instruction"``.

The writer is the public entry point for every producer of demonstrations (the scripted-expert
collector in :mod:`sureflow_rl.collectors.demonstrations`, the HDF5 importer in
:mod:`sureflow_rl.data.hdf5`). :meth:`DemonstrationDataset.concatenate` assembles several datasets
(e.g. the per-task entries of the collector's cache) into one, re-numbering episodes and task ids.
"""
from __future__ import annotations

import datetime
import hashlib
import json
import logging
import os
import shutil
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import TensorStorage
from torchrl.data.vla import ACTION_KEY, OBSERVATION_KEY

logger = logging.getLogger(__name__)

__all__ = [
    "CACHE_FILENAME",
    "DATA_DIRNAME",
    "MARKER_FILENAME",
    "METADATA_FILENAME",
    "DemonstrationDataset",
    "DemonstrationDatasetError",
    "DemonstrationWriter",
    "dataset_status",
    "key_to_str",
    "write_demonstrations",
]

FORMAT_NAME = "sureflow_rl.demonstrations"
FORMAT_VERSION = 1
DATA_DIRNAME = "data"
METADATA_FILENAME = "metadata.json"
MARKER_FILENAME = "COMPLETE"
# written at the root of a per-task demonstration cache (sureflow_rl.collectors.cache)
CACHE_FILENAME = "DEMONSTRATION_CACHE"
_EPISODES_TMP = ".episodes"

# Entries of an episode that are stored. Everything else (root done flags, which duplicate the
# previous step's ("next", ...) ones, ``is_init``, collector bookkeeping, the next observation,
# which is the following step's observation, non-tensor data such as the instruction) is dropped.
_ROOT_PREFIXES = (OBSERVATION_KEY,)
_ROOT_KEYS = (ACTION_KEY, "success")
_NEXT_KEYS = ("done", "terminated", "truncated", "reward", "success")
_INDEX_KEYS = ("episode", "step", "task_id")


class DemonstrationDatasetError(ValueError):
    """A dataset directory is partial, corrupt or inconsistent with its metadata."""


def key_to_str(key: NestedKey) -> str:
    """``("observation", "state")`` -> ``"observation.state"`` (the metadata / stats naming)."""
    if isinstance(key, str):
        return key
    return ".".join(key)


def _str_to_key(name: str) -> NestedKey:
    parts = tuple(name.split("."))
    return parts[0] if len(parts) == 1 else parts


def _sureflow_version() -> str:
    try:
        from importlib.metadata import PackageNotFoundError, version

        return version("sureflow_rl")
    except PackageNotFoundError:
        # not pip-installed (running from a checkout): read pyproject.toml next to the package
        pyproject = Path(__file__).resolve().parents[2] / "pyproject.toml"
        if pyproject.exists():
            for line in pyproject.read_text().splitlines():
                if line.strip().startswith("version"):
                    return line.split("=", 1)[1].strip().strip('"')
        return "unknown"


def _dtype_str(dtype: torch.dtype) -> str:
    return str(dtype).replace("torch.", "")


def _file_sha256(path: Path, bufsize: int = 1 << 22) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while True:
            chunk = f.read(bufsize)
            if not chunk:
                break
            h.update(chunk)
    return h.hexdigest()


def _data_files(root: Path) -> dict[str, int]:
    data_dir = root / DATA_DIRNAME
    out = {}
    for p in sorted(data_dir.rglob("*")):
        if p.is_file():
            out[str(p.relative_to(root))] = p.stat().st_size
    return out


def dataset_status(path: str | os.PathLike) -> str:
    """Return ``"missing"``, ``"empty"``, ``"partial"`` or ``"complete"`` for a directory.

    ``"complete"`` only says the marker exists; :meth:`DemonstrationDataset.load` does the checks.
    """
    path = Path(path)
    if not path.exists():
        return "missing"
    if path.is_dir() and not any(path.iterdir()):
        return "empty"
    if (path / MARKER_FILENAME).is_file():
        return "complete"
    return "partial"


def _finalize_directory(path: Path, meta: dict[str, Any]) -> None:
    """Write ``metadata.json`` (with the format fields) then, LAST, the ``COMPLETE`` marker.

    ``path / DATA_DIRNAME`` must hold the complete data; ``meta`` its description (``tasks``,
    ``num_steps``, ``num_episodes``, ``per_task``, ``keys``...).
    """
    meta = {
        **meta,
        "format": FORMAT_NAME,
        "format_version": FORMAT_VERSION,
        "sureflow_rl_version": _sureflow_version(),
        "created": datetime.datetime.now(datetime.timezone.utc).isoformat(),
    }
    meta_bytes = json.dumps(meta, indent=2, sort_keys=False).encode()
    (path / METADATA_FILENAME).write_bytes(meta_bytes)
    files = _data_files(path)
    marker = {
        "num_steps": meta["num_steps"],
        "num_episodes": meta["num_episodes"],
        "metadata_sha256": hashlib.sha256(meta_bytes).hexdigest(),
        "files": {
            rel: {"size": size, "sha256": _file_sha256(path / rel)} for rel, size in files.items()
        },
    }
    tmp = path / (MARKER_FILENAME + ".tmp")
    with open(tmp, "w") as f:
        json.dump(marker, f, indent=2)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path / MARKER_FILENAME)  # atomic: the dataset is complete from here on


def _select_episode(td: TensorDictBase) -> TensorDictBase:
    """Keep the stored entries of a [T] episode (see module docstring)."""
    keys = []
    for key in td.keys(include_nested=True, leaves_only=True, is_leaf=None):
        tkey = (key,) if isinstance(key, str) else key
        if tkey[0] in _ROOT_PREFIXES or (len(tkey) == 1 and tkey[0] in _ROOT_KEYS):
            keys.append(key)
        elif len(tkey) == 2 and tkey[0] == "next" and tkey[1] in _NEXT_KEYS:
            keys.append(key)
    out = td.select(*keys)
    # drop non-tensor leaves (e.g. per-step strings): instructions live in the metadata
    nontensor = [
        k
        for k in out.keys(include_nested=True, leaves_only=True)
        if not isinstance(out.get(k), torch.Tensor)
    ]
    if nontensor:
        out = out.exclude(*nontensor)
    return out


class DemonstrationWriter:
    """Stream episodes to a demonstration dataset directory.

    Episodes are spilled to disk as they arrive (one memory-mapped TensorDict each, under
    ``<path>/.episodes``), so memory stays bounded; :meth:`close` concatenates them into the final
    ``[N_steps]`` memmap, writes ``metadata.json`` and finally the ``COMPLETE`` marker (written to a
    temporary file and renamed, so it exists only once everything else is on disk).

    Args:
        path: the dataset directory (created). Must not exist or be empty, unless ``overwrite``.
        metadata: free-form description merged into ``metadata.json``. Recognized entries:
            ``simulator`` (str), ``tasks`` (list of names: fixes the ``task_id`` order; tasks
            first seen in :meth:`add_episode` are appended), ``instructions`` ({task: str}),
            ``cameras`` (list of str), ``image_size`` (int or [H, W]), ``seed``, ``request``
            (the arguments a collector compares to reuse a dataset). Must be JSON-serializable.

    Keyword Args:
        overwrite: delete an existing non-empty ``path`` first. Defaults to ``False``.

    Episode format (:meth:`add_episode`): a TensorDict with batch size ``[T]`` holding at least
    ``"action"`` [T, A]; usually ``("observation", ...)`` entries and the ``("next", "done" |
    "terminated" | "truncated" | "reward" | "success")`` flags of a TorchRL rollout. Next
    observations and non-tensor entries are not stored. When ``("next", "done")`` is absent it is
    synthesized (True at the last step, ``terminated = done``, ``truncated = False``), which is what
    an importer of plain arrays needs. Every episode must have the same keys, per-step shapes and
    dtypes as the first one.

    Examples:
        >>> import tempfile, torch
        >>> from tensordict import TensorDict
        >>> from sureflow_rl.data.storage import DemonstrationWriter, DemonstrationDataset
        >>> path = tempfile.mkdtemp() + "/demos"
        >>> ep = TensorDict({"observation": {"state": torch.randn(5, 3)},
        ...                  "action": torch.randn(5, 2)}, batch_size=[5])
        >>> with DemonstrationWriter(path, {"simulator": "toy", "tasks": ["reach"],
        ...                                 "instructions": {"reach": "reach the goal"}}) as w:
        ...     episode_id = w.add_episode(ep, task="reach")
        ...     w.record_failures("reach", 2)
        >>> ds = DemonstrationDataset.load(path)
        >>> len(ds), ds.tasks, ds.metadata["per_task"]["reach"]["attempts"]
        (5, ['reach'], 3)
    """

    def __init__(
        self,
        path: str | os.PathLike,
        metadata: Mapping[str, Any] | None = None,
        *,
        overwrite: bool = False,
    ) -> None:
        self.path = Path(path)
        status = dataset_status(self.path)
        if status not in ("missing", "empty"):
            if not overwrite:
                raise FileExistsError(
                    f"DemonstrationWriter: {self.path} already exists ({status} dataset). "
                    "Pass overwrite=True to replace it."
                )
            logger.info("Overwriting existing %s dataset at %s", status, self.path)
            if self.path.is_dir():
                shutil.rmtree(self.path)
            else:
                self.path.unlink()
        self.metadata: dict[str, Any] = dict(metadata or {})
        try:
            json.dumps(self.metadata)
        except TypeError as err:
            raise ValueError(
                f"DemonstrationWriter: metadata is not JSON-serializable: {err}"
            ) from err
        self.tasks: list[str] = [str(t) for t in self.metadata.get("tasks", [])]
        self.instructions: dict[str, str] = dict(self.metadata.get("instructions", {}))
        self._per_task: dict[str, dict[str, int]] = {
            t: {"episodes": 0, "steps": 0, "attempts": 0, "failures": 0} for t in self.tasks
        }
        self._tmp = self.path / _EPISODES_TMP
        self._tmp.mkdir(parents=True, exist_ok=True)
        self._episodes: list[tuple[Path, int, int]] = []  # (prefix, length, task_id)
        self._layout: dict[str, tuple[tuple[int, ...], torch.dtype]] | None = None
        self._closed = False

    # -- producer API -------------------------------------------------------------------------
    def _task_id(self, task: str) -> int:
        task = str(task)
        if task not in self._per_task:
            self.tasks.append(task)
            self._per_task[task] = {"episodes": 0, "steps": 0, "attempts": 0, "failures": 0}
        return self.tasks.index(task)

    def add_episode(
        self, td_episode: TensorDictBase, task: str, *, instruction: str | None = None
    ) -> int:
        """Append one (successful / kept) episode of task ``task``; returns its episode id.

        Counts one attempt for ``task``. ``instruction`` sets / checks the task's instruction.
        """
        if self._closed:
            raise RuntimeError(f"DemonstrationWriter({self.path}) is closed.")
        if td_episode.batch_dims != 1 or td_episode.shape[0] == 0:
            raise ValueError(
                "add_episode expects a non-empty TensorDict of batch size [T], got "
                f"batch_size={tuple(td_episode.shape)}."
            )
        if ACTION_KEY not in td_episode.keys():
            raise KeyError("add_episode: the episode has no 'action' entry.")
        task_id = self._task_id(task)
        if instruction is not None:
            prev = self.instructions.get(task)
            if prev is not None and prev != instruction:
                raise ValueError(
                    f"add_episode: task {task!r} has instruction {prev!r}, got {instruction!r}."
                )
            self.instructions[task] = str(instruction)
        T = td_episode.shape[0]
        ep = _select_episode(td_episode.to("cpu"))
        if ("next", "done") not in ep.keys(include_nested=True):
            done = torch.zeros(T, 1, dtype=torch.bool)
            done[-1] = True
            ep.set(("next", "done"), done)
            if ("next", "terminated") not in ep.keys(include_nested=True):
                ep.set(("next", "terminated"), done.clone())
            if ("next", "truncated") not in ep.keys(include_nested=True):
                ep.set(("next", "truncated"), torch.zeros_like(done))
        episode_id = len(self._episodes)
        ep.set("episode", torch.full((T,), episode_id, dtype=torch.int64))
        ep.set("step", torch.arange(T, dtype=torch.int64))
        ep.set("task_id", torch.full((T,), task_id, dtype=torch.int64))
        layout = {
            key_to_str(k): (tuple(v.shape[1:]), v.dtype)
            for k, v in ep.items(include_nested=True, leaves_only=True)
        }
        if self._layout is None:
            self._layout = layout
        elif layout != self._layout:
            missing = sorted(set(self._layout) - set(layout))
            extra = sorted(set(layout) - set(self._layout))
            diff = [
                f"{k}: {layout[k]} vs {self._layout[k]}"
                for k in sorted(set(layout) & set(self._layout))
                if layout[k] != self._layout[k]
            ]
            raise ValueError(
                f"add_episode: episode {episode_id} (task {task!r}) does not match the layout of "
                f"the first episode: missing keys {missing}, extra keys {extra}, "
                f"shape/dtype mismatches {diff}."
            )
        prefix = self._tmp / f"ep_{episode_id:07d}"
        ep.memmap(prefix=prefix, copy_existing=True)
        self._episodes.append((prefix, T, task_id))
        stats = self._per_task[task]
        stats["episodes"] += 1
        stats["steps"] += T
        stats["attempts"] += 1
        return episode_id

    def record_failures(self, task: str, count: int = 1) -> None:
        """Count ``count`` failed (not stored) attempts of ``task``."""
        self._task_id(task)
        self._per_task[task]["attempts"] += int(count)
        self._per_task[task]["failures"] += int(count)

    @property
    def num_episodes(self) -> int:
        return len(self._episodes)

    @property
    def num_steps(self) -> int:
        return sum(T for _, T, _ in self._episodes)

    def episodes_for(self, task: str) -> int:
        return self._per_task.get(task, {}).get("episodes", 0)

    # -- finalization -------------------------------------------------------------------------
    def close(self) -> DemonstrationDataset:
        """Concatenate the episodes, write ``metadata.json`` then the ``COMPLETE`` marker."""
        if self._closed:
            return DemonstrationDataset.load(self.path)
        if not self._episodes:
            raise ValueError(f"DemonstrationWriter({self.path}): no episode was added.")
        N = self.num_steps
        first = TensorDict.load_memmap(self._episodes[0][0])
        data_dir = self.path / DATA_DIRNAME
        if data_dir.exists():
            shutil.rmtree(data_dir)
        out = first[:1].expand(N).memmap_like(prefix=data_dir)
        start = 0
        for prefix, T, _ in self._episodes:
            out[start : start + T].update_(TensorDict.load_memmap(prefix))
            start += T
        del out, first
        shutil.rmtree(self._tmp)
        assert self._layout is not None
        meta = dict(self.metadata)
        meta.update(
            {
                "tasks": list(self.tasks),
                "instructions": {t: self.instructions.get(t, "") for t in self.tasks},
                "num_episodes": len(self._episodes),
                "num_steps": N,
                "per_task": self._per_task,
                "keys": {
                    k: {"shape": list(shape), "dtype": _dtype_str(dtype)}
                    for k, (shape, dtype) in sorted(self._layout.items())
                },
            }
        )
        _finalize_directory(self.path, meta)
        self._closed = True
        logger.info(
            "Wrote %d episodes / %d steps to %s", len(self._episodes), N, self.path
        )
        return DemonstrationDataset.load(self.path)

    def __enter__(self) -> DemonstrationWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        # on error, leave the directory partial (no marker): load() refuses it, collect() reports it
        if exc_type is None:
            self.close()


def write_demonstrations(
    path: str | os.PathLike,
    episodes: Iterable[tuple[str, TensorDictBase]],
    metadata: Mapping[str, Any] | None = None,
    *,
    overwrite: bool = False,
) -> DemonstrationDataset:
    """Write ``(task, episode_td)`` pairs with a :class:`DemonstrationWriter`; returns the dataset.

    Examples:
        >>> import tempfile, torch
        >>> from tensordict import TensorDict
        >>> ep = TensorDict({"action": torch.zeros(3, 1)}, batch_size=[3])
        >>> write_demonstrations(tempfile.mkdtemp() + "/d", [("t", ep)]).num_episodes
        1
    """
    writer = DemonstrationWriter(path, metadata, overwrite=overwrite)
    for task, ep in episodes:
        writer.add_episode(ep, task)
    return writer.close()


class DemonstrationDataset:
    """A loaded (memory-mapped) demonstration dataset. Build it with :meth:`load`.

    Attributes:
        path: the directory.
        data: the memory-mapped ``TensorDict`` [N_steps] (see the module docstring for keys).
        metadata: the parsed ``metadata.json``.
        tasks: task names (``task_id`` indexes this list).
        instructions: ``{task: instruction}``.
        episode_starts / episode_lengths / episode_task_ids: int64 tensors [N_episodes].
        episode_start_index / episode_end_index: int64 [N_steps], first / last global index of
            the episode each step belongs to (what the chunk sampler clamps to).

    Examples:
        >>> ds = DemonstrationDataset.load(f"{demo_dir}/reach")  # demo_dir: see conftest.py
        >>> ds.tasks, ds.num_episodes, len(ds)
        (['reach'], 2, 40)
        >>> ds.data["observation", "image"].shape
        torch.Size([40, 3, 8, 8])
    """

    def __init__(self, path: Path, data: TensorDictBase, metadata: dict[str, Any]) -> None:
        self.path = path
        self.data = data
        self.metadata = metadata
        episode = data.get("episode")
        step = data.get("step")
        if episode.numel():
            changes = torch.ones_like(episode, dtype=torch.bool)
            changes[1:] = episode[1:] != episode[:-1]
            starts = changes.nonzero().squeeze(-1)
        else:
            starts = torch.zeros(0, dtype=torch.int64)
        ends = torch.cat([starts[1:], torch.tensor([episode.numel()])])
        self.episode_starts = starts
        self.episode_lengths = ends - starts
        self.episode_task_ids = data.get("task_id")[starts].clone()
        counts = self.episode_lengths
        self.episode_start_index = torch.repeat_interleave(starts, counts)
        self.episode_end_index = torch.repeat_interleave(ends - 1, counts)
        expected_step = torch.arange(episode.numel()) - self.episode_start_index
        if not torch.equal(step.as_subclass(torch.Tensor), expected_step):
            raise DemonstrationDatasetError(
                f"{path}: 'step' is not 0..T-1 within each contiguous 'episode' run."
            )
        if len(starts) != metadata["num_episodes"]:
            raise DemonstrationDatasetError(
                f"{path}: {len(starts)} episodes in the data, metadata says "
                f"{metadata['num_episodes']}."
            )

    @classmethod
    def load(cls, path: str | os.PathLike, *, verify: str = "size") -> DemonstrationDataset:
        """Load and check a dataset directory.

        Args:
            path: the dataset directory.
            verify: ``"size"`` (default: file sizes against the marker, keys / shapes / dtypes /
                lengths against the metadata), ``"full"`` (also the sha256 of every file) or
                ``"none"`` (only the marker's presence).

        Raises:
            FileNotFoundError: ``path`` does not exist.
            DemonstrationDatasetError: partial (no marker) or corrupt (checksum, sizes, keys,
                shapes, lengths do not match) dataset; the message names the path and the problem.
        """
        path = Path(path)
        if verify not in ("none", "size", "full"):
            raise ValueError(f"verify must be 'none', 'size' or 'full', got {verify!r}.")
        if not path.is_dir():
            raise FileNotFoundError(f"Demonstration dataset {path} does not exist.")
        marker_path = path / MARKER_FILENAME
        if not marker_path.is_file() and (path / CACHE_FILENAME).is_file():
            raise DemonstrationDatasetError(
                f"{path} is a demonstration cache (one dataset per task under "
                "<simulator>/<task>/<request>/), not a dataset directory: load one of its task "
                "entries, assemble a multi-task dataset with "
                "sureflow_rl.collectors.collect_demonstrations(...).dataset(), or export one as a "
                "dataset directory (recipes/collect.py export_dir=DIR)."
            )
        if not marker_path.is_file():
            raise DemonstrationDatasetError(
                f"Demonstration dataset {path} is incomplete: no {MARKER_FILENAME} marker (the "
                "writing was interrupted or is still running). Delete it or re-collect with "
                "overwrite=True."
            )
        meta_path = path / METADATA_FILENAME
        if not meta_path.is_file():
            raise DemonstrationDatasetError(
                f"Demonstration dataset {path}: {meta_path} is missing."
            )
        try:
            marker = json.loads(marker_path.read_text())
        except json.JSONDecodeError as err:
            raise DemonstrationDatasetError(f"{marker_path} is not valid JSON: {err}") from err
        meta_bytes = meta_path.read_bytes()
        if verify != "none":
            if hashlib.sha256(meta_bytes).hexdigest() != marker.get("metadata_sha256"):
                raise DemonstrationDatasetError(
                    f"Demonstration dataset {path}: {METADATA_FILENAME} does not match the "
                    f"checksum in {MARKER_FILENAME} (edited or corrupt)."
                )
            files = _data_files(path)
            expected = marker.get("files", {})
            missing = sorted(set(expected) - set(files))
            if missing:
                raise DemonstrationDatasetError(
                    f"Demonstration dataset {path}: missing data files {missing}."
                )
            for rel, info in expected.items():
                if files[rel] != info["size"]:
                    raise DemonstrationDatasetError(
                        f"Demonstration dataset {path}: {rel} has {files[rel]} bytes, expected "
                        f"{info['size']} (truncated or corrupt)."
                    )
                if verify == "full" and _file_sha256(path / rel) != info["sha256"]:
                    raise DemonstrationDatasetError(
                        f"Demonstration dataset {path}: {rel} does not match its sha256 checksum."
                    )
        try:
            metadata = json.loads(meta_bytes)
        except json.JSONDecodeError as err:
            raise DemonstrationDatasetError(f"{meta_path} is not valid JSON: {err}") from err
        try:
            data = TensorDict.load_memmap(path / DATA_DIRNAME)
        except Exception as err:  # noqa: BLE001 - re-raised with the path, tensordict raises many kinds
            raise DemonstrationDatasetError(
                f"Demonstration dataset {path}: cannot load {path / DATA_DIRNAME}: {err!r}"
            ) from err
        n = metadata.get("num_steps")
        if data.batch_dims != 1 or data.shape[0] != n:
            raise DemonstrationDatasetError(
                f"Demonstration dataset {path}: data has batch size {tuple(data.shape)}, metadata "
                f"says num_steps={n}."
            )
        if marker.get("num_steps") != n:
            raise DemonstrationDatasetError(
                f"Demonstration dataset {path}: {MARKER_FILENAME} says {marker.get('num_steps')} "
                f"steps, metadata says {n}."
            )
        per_task_steps = sum(v["steps"] for v in metadata.get("per_task", {}).values())
        if per_task_steps != n:
            raise DemonstrationDatasetError(
                f"Demonstration dataset {path}: per-task step counts sum to {per_task_steps}, "
                f"num_steps={n}."
            )
        layout = metadata.get("keys", {})
        present = {
            key_to_str(k): v for k, v in data.items(include_nested=True, leaves_only=True)
        }
        if set(present) != set(layout):
            raise DemonstrationDatasetError(
                f"Demonstration dataset {path}: keys {sorted(present)} do not match the metadata "
                f"key layout {sorted(layout)}."
            )
        for name, spec in layout.items():
            tensor = present[name]
            if list(tensor.shape[1:]) != spec["shape"] or _dtype_str(tensor.dtype) != spec["dtype"]:
                raise DemonstrationDatasetError(
                    f"Demonstration dataset {path}: key {name!r} has per-step shape "
                    f"{list(tensor.shape[1:])} / dtype {_dtype_str(tensor.dtype)}, metadata says "
                    f"{spec['shape']} / {spec['dtype']}."
                )
        for name in _INDEX_KEYS:
            if name not in present:
                raise DemonstrationDatasetError(f"Demonstration dataset {path}: no {name!r} key.")
        return cls(path, data, metadata)

    @classmethod
    def concatenate(
        cls,
        datasets: Sequence[DemonstrationDataset],
        tasks: Sequence[str] | None = None,
        *,
        path: str | os.PathLike | None = None,
        prefix: str | os.PathLike | None = None,
        metadata: Mapping[str, Any] | None = None,
    ) -> DemonstrationDataset:
        """One dataset holding the episodes of ``datasets`` (in that order) over ``tasks``.

        ``episode`` is re-numbered (0..E-1 over the result) and ``task_id`` re-mapped to the index
        of the episode's task in ``tasks``; instructions, per-task counts and ``collection``
        entries are merged per task. Every dataset must have the same key layout (keys, per-step
        shapes and dtypes); a task may come from several datasets (its episodes keep that order).

        Memory: with ``prefix=None`` the result lives in RAM (``torch.cat`` of every key, images
        included): right for a replay buffer that copies its data to RAM anyway (``in_memory``).
        With ``prefix`` the result is written as a dataset directory there (the on-disk format of
        this module, ``COMPLETE`` marker included) and returned memory-mapped, so that a dataset
        larger than RAM stays file-backed (the pages of a memory map can be evicted, anonymous RAM
        cannot). Views over the sources without any copy are not possible: TorchRL's
        ``TensorStorage`` and the consumers index one tensor per key.

        Args:
            datasets: the source datasets (e.g. one per task).
            tasks: the task order of the result (``task_id`` indexes it); defaults to the tasks of
                ``datasets`` in order of appearance. A task without any episode is allowed (its
                ``per_task`` counts are zero unless ``metadata`` gives them).
            path: the ``path`` attribute of an in-RAM result (for messages; defaults to the first
                source's). Ignored with ``prefix``.
            prefix: a missing or empty directory to write the result to (see above).
            metadata: entries merged into the result's metadata; its ``"per_task"`` and
                ``"collection"`` entries are merged task by task (e.g. the attempt counts of a task
                that kept no episode).

        Raises:
            ValueError: no dataset, a source task missing from ``tasks``, differing key layouts,
                simulators or instructions (the message names the datasets).

        Examples:
            >>> a = DemonstrationDataset.load(f"{demo_dir}/reach")
            >>> b = DemonstrationDataset.load(f"{demo_dir}/push")
            >>> ds = DemonstrationDataset.concatenate([b, a], tasks=["reach", "push"])
            >>> ds.tasks, ds.episode_task_ids.tolist()
            (['reach', 'push'], [1, 1, 0, 0])
        """
        datasets = list(datasets)
        if not datasets:
            raise ValueError("DemonstrationDataset.concatenate: no dataset given.")
        if tasks is None:
            tasks = list(dict.fromkeys(t for ds in datasets for t in ds.tasks))
        tasks = [str(t) for t in tasks]
        if len(set(tasks)) != len(tasks):
            raise ValueError(f"DemonstrationDataset.concatenate: duplicate tasks in {tasks}.")
        first = datasets[0]
        layout = first.metadata["keys"]
        simulator = first.metadata.get("simulator")
        instructions: dict[str, str] = {}
        per_task = {t: {"episodes": 0, "steps": 0, "attempts": 0, "failures": 0} for t in tasks}
        collection: dict[str, Any] = {}
        for ds in datasets:
            if ds.metadata["keys"] != layout:
                mine, theirs = ds.metadata["keys"], layout
                diff = sorted(k for k in set(mine) | set(theirs) if mine.get(k) != theirs.get(k))
                raise ValueError(
                    f"DemonstrationDataset.concatenate: {ds.path} and {first.path} have different "
                    f"key layouts (keys / per-step shapes / dtypes differ for {diff})."
                )
            if ds.metadata.get("simulator") != simulator:
                raise ValueError(
                    f"DemonstrationDataset.concatenate: {ds.path} is from simulator "
                    f"{ds.metadata.get('simulator')!r}, {first.path} from {simulator!r}."
                )
            for task in ds.tasks:
                if task not in per_task:
                    raise ValueError(
                        f"DemonstrationDataset.concatenate: task {task!r} of {ds.path} is not in "
                        f"tasks={tasks}."
                    )
                text = ds.instructions.get(task, "")
                if instructions.get(task, text) != text:
                    raise ValueError(
                        f"DemonstrationDataset.concatenate: task {task!r} has instruction "
                        f"{instructions[task]!r} in one dataset and {text!r} in {ds.path}."
                    )
                instructions[task] = text
                for name, value in ds.metadata.get("per_task", {}).get(task, {}).items():
                    per_task[task][name] = per_task[task].get(name, 0) + int(value)
            collection.update(ds.metadata.get("collection", {}))
        extra = dict(metadata or {})
        for task, counts in dict(extra.pop("per_task", {})).items():
            if task not in per_task:
                raise ValueError(
                    f"DemonstrationDataset.concatenate: metadata['per_task'] names {task!r}, "
                    f"not in tasks={tasks}."
                )
            per_task[task].update({k: int(v) for k, v in counts.items()})
        collection.update(extra.pop("collection", {}))
        num_steps = sum(len(ds) for ds in datasets)
        num_episodes = sum(ds.num_episodes for ds in datasets)
        meta = {
            key: first.metadata[key]
            for key in ("simulator", "pixels", "image_size", "cameras", "seed")
            if key in first.metadata
        }
        meta.update(
            {
                "tasks": tasks,
                "instructions": {t: instructions.get(t, "") for t in tasks},
                "num_episodes": num_episodes,
                "num_steps": num_steps,
                "per_task": per_task,
                "keys": layout,
                "collection": collection,
                "sources": [
                    {"path": str(ds.path), "tasks": ds.tasks, "num_episodes": ds.num_episodes}
                    for ds in datasets
                ],
            }
        )
        meta.update(extra)

        def renumbered(ds: DemonstrationDataset, episode_offset: int) -> TensorDictBase:
            # a shallow copy: the source's memory maps are read, never written
            td = ds.data.copy()
            remap = torch.tensor([tasks.index(t) for t in ds.tasks], dtype=torch.int64)
            td.set("episode", ds.data.get("episode").as_subclass(torch.Tensor) + episode_offset)
            td.set("task_id", remap[ds.data.get("task_id").as_subclass(torch.Tensor)])
            return td.apply(lambda x: x.as_subclass(torch.Tensor))

        offsets = [0]
        for ds in datasets[:-1]:
            offsets.append(offsets[-1] + ds.num_episodes)
        if prefix is None:
            data = torch.cat([renumbered(ds, off) for ds, off in zip(datasets, offsets)], 0)
            return cls(Path(path) if path is not None else first.path, data, meta)
        out_path = Path(prefix)
        status = dataset_status(out_path)
        if status not in ("missing", "empty"):
            raise FileExistsError(
                f"DemonstrationDataset.concatenate: {out_path} already exists ({status})."
            )
        out = first.data[:1].expand(num_steps).memmap_like(prefix=out_path / DATA_DIRNAME)
        start = 0
        for ds, off in zip(datasets, offsets):
            out[start : start + len(ds)].update_(renumbered(ds, off))
            start += len(ds)
        del out
        _finalize_directory(out_path, meta)
        return cls.load(out_path)

    # -- accessors ------------------------------------------------------------------------------
    def __len__(self) -> int:
        return int(self.data.shape[0])

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(path={str(self.path)!r}, steps={len(self)}, "
            f"episodes={self.num_episodes}, tasks={self.tasks})"
        )

    @property
    def tasks(self) -> list[str]:
        return list(self.metadata["tasks"])

    @property
    def instructions(self) -> dict[str, str]:
        return dict(self.metadata.get("instructions", {}))

    @property
    def instruction_list(self) -> list[str]:
        """Instructions indexed by ``task_id``."""
        instr = self.instructions
        return [instr.get(t, "") for t in self.tasks]

    @property
    def num_episodes(self) -> int:
        return int(self.episode_starts.numel())

    @property
    def keys(self) -> list[NestedKey]:
        return [_str_to_key(k) for k in self.metadata["keys"]]

    def episode_slices(self) -> list[slice]:
        """``slice(start, stop)`` of every episode along dim 0, in episode-id order."""
        return [
            slice(int(s), int(s + n))
            for s, n in zip(self.episode_starts.tolist(), self.episode_lengths.tolist())
        ]

    def episode(self, index: int) -> TensorDictBase:
        """The ``index``-th episode as a [T] (memory-mapped) TensorDict view."""
        return self.data[self.episode_slices()[index]]

    def to_storage(self, keys: Sequence[NestedKey] | None = None, *, in_memory: bool = False):
        """A TorchRL :class:`~torchrl.data.TensorStorage` over (a selection of) the data.

        ``in_memory=True`` copies the selection to RAM (faster gathers for small datasets).
        """
        td = self.data if keys is None else self.data.select(*keys, strict=True)
        if in_memory:
            td = td.clone()
        return TensorStorage(td)
