"""Atomic, resumable training checkpoints.

A checkpoint is one ``torch.save`` file written to a temporary name in the same directory and
then renamed (``os.replace`` is atomic on POSIX), so a crash mid-write never leaves a
truncated file under a checkpoint name. :class:`CheckpointManager` keeps the newest ``keep``
files and, on resume, falls back to the previous one when the newest cannot be read
(reporting it through ``logging``).

:func:`training_state` / :func:`restore_training_state` are the schema of a training checkpoint:
state_dicts of the stateful objects (model, EMA, optimizer, scheduler, loss), the states of the
``torch.Generator`` objects a run draws from (the loss's ``t`` / ``z``, the replay buffer's
sampling), the replay buffer's sampler state (``rb.sampler.state_dict()``), the global RNGs and
any JSON-like extras. Everything in it is a tensor or a plain Python container, so
:func:`load_checkpoint` reads it with ``torch.load(weights_only=True)``: no arbitrary object is
unpickled. A trained policy to share or deploy is a saved-policy directory instead
(:mod:`sureflow_rl.training.saved_policy`).
"""
from __future__ import annotations

import logging
import os
import pickle
import random
import re
import secrets
import stat
from pathlib import Path
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np
import torch

__all__ = [
    "CHECKPOINT_FORMAT_VERSION",
    "CheckpointManager",
    "load_checkpoint",
    "restore_training_state",
    "rng_state",
    "save_checkpoint",
    "set_rng_state",
    "training_state",
    "write_atomic",
]

log = logging.getLogger(__name__)
_NAME = re.compile(r"^ckpt_(\d+)\.pt$")


#: ``"format_version"`` of the payload :func:`training_state` builds.
CHECKPOINT_FORMAT_VERSION = 2


def rng_state() -> dict[str, Any]:
    """Global RNG states of python, numpy and torch (CPU and CUDA), as tensors and plain types.

    numpy's state is stored as ``(name, keys tensor, pos, has_gauss, cached_gaussian)``: a numpy
    array would need an unpickling allow-list under ``torch.load(weights_only=True)``.
    """
    name, keys, pos, has_gauss, cached = np.random.get_state()
    state = {
        "python": random.getstate(),
        "numpy": (str(name), torch.from_numpy(keys.astype(np.int64)), int(pos), int(has_gauss),
                  float(cached)),
        "torch": torch.get_rng_state(),
    }
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict[str, Any]) -> None:
    """Inverse of :func:`rng_state`."""
    random.setstate(_as_tuple(state["python"]))
    name, keys, pos, has_gauss, cached = state["numpy"]
    keys = keys.numpy() if isinstance(keys, torch.Tensor) else np.asarray(keys)
    np.random.set_state((name, keys.astype(np.uint32), int(pos), int(has_gauss), float(cached)))
    torch.set_rng_state(state["torch"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def _as_tuple(obj: Any) -> Any:
    # random.setstate wants tuples; a state that went through a list-producing copy is accepted
    return tuple(_as_tuple(x) for x in obj) if isinstance(obj, (list, tuple)) else obj


def training_state(
    step: int,
    *,
    stateful: Mapping[str, Any],
    generators: Mapping[str, torch.Generator | None] | None = None,
    replay_buffer: Any = None,
    **extra: Any,
) -> dict[str, Any]:
    """The payload of a training checkpoint.

    Args:
        step: the number of optimization steps done.

    Keyword Args:
        stateful: name -> object with ``state_dict()`` (model, EMA, optimizer, scheduler, loss).
        generators: name -> ``torch.Generator`` whose state to save (``None`` entries skipped),
            e.g. the loss's generator and the one given to the replay buffer
            (``rb.set_rng(generator)``: TorchRL exposes no getter for it).
        replay_buffer: a TorchRL replay buffer: its sampler's ``state_dict()`` (the storage,
            i.e. the dataset, is not saved).
        **extra: JSON-like entries stored as they are (config, policy spec, history).

    Returns:
        a dict of tensors and plain containers (``torch.load(weights_only=True)`` reads it).

    Examples:
        >>> net = torch.nn.Linear(2, 2)
        >>> g = torch.Generator().manual_seed(0)
        >>> state = training_state(3, stateful={"model": net}, generators={"noise": g})
        >>> a = torch.rand(2, generator=g)
        >>> restore_training_state(state, stateful={"model": net}, generators={"noise": g})
        3
        >>> bool((torch.rand(2, generator=g) == a).all())
        True
    """
    payload: dict[str, Any] = {
        "format_version": CHECKPOINT_FORMAT_VERSION,
        "step": int(step),
        "rng": rng_state(),
        "generators": {k: g.get_state() for k, g in (generators or {}).items() if g is not None},
    }
    for name, obj in stateful.items():
        payload[name] = obj.state_dict()
    if replay_buffer is not None:
        payload["replay_buffer"] = {"sampler": replay_buffer.sampler.state_dict()}
    clash = sorted(set(extra) & set(payload))
    if clash:
        raise ValueError(f"training_state: extra entries {clash} clash with reserved names.")
    payload.update(extra)
    return payload


def _current_schema(payload: Mapping[str, Any]) -> Mapping[str, Any]:
    """``payload`` in the :data:`CHECKPOINT_FORMAT_VERSION` schema.

    An unversioned payload (schema 1: the generator states under ``loss_rng`` and
    ``replay_buffer["rng"]``) is converted; any other version is refused.
    """
    version = payload.get("format_version")
    if version == CHECKPOINT_FORMAT_VERSION:
        return payload
    if version is not None:
        raise ValueError(
            f"{payload.get('_path', 'the checkpoint')} has format_version={version!r}; this "
            f"sureflow_rl reads training checkpoints of format_version "
            f"{CHECKPOINT_FORMAT_VERSION} (and unversioned ones)."
        )
    generators = {}
    if payload.get("loss_rng") is not None:
        generators["loss"] = payload["loss_rng"]
    rb = dict(payload.get("replay_buffer") or {})
    if rb.get("rng") is not None:
        generators["replay_buffer"] = rb.pop("rng")
    return dict(payload, generators=generators, replay_buffer=rb,
                format_version=CHECKPOINT_FORMAT_VERSION)


def restore_training_state(
    payload: Mapping[str, Any],
    *,
    stateful: Mapping[str, Any],
    generators: Mapping[str, torch.Generator | None] | None = None,
    replay_buffer: Any = None,
) -> int:
    """Inverse of :func:`training_state` (in place); returns the step.

    Generators are restored in place (``set_state``), so a replay buffer that was given the
    generator keeps drawing from it; the global RNGs are restored last. An unversioned payload
    (schema 1, generator states under ``loss_rng`` / ``replay_buffer["rng"]``) is read too.

    Raises:
        ValueError: a payload of another ``format_version``.
        KeyError: an entry is missing from the payload (named, with the checkpoint path when
            known).
    """
    payload = _current_schema(payload)
    where = payload.get("_path", "the checkpoint")
    for name, obj in stateful.items():
        if name not in payload:
            raise KeyError(f"{where} has no {name!r} entry (keys: {sorted(payload)}).")
        obj.load_state_dict(payload[name])
    saved = payload.get("generators", {})
    for name, gen in (generators or {}).items():
        if gen is None:
            continue
        if name not in saved:
            raise KeyError(f"{where} has no state for the generator {name!r}.")
        gen.set_state(saved[name])
    if replay_buffer is not None:
        if "replay_buffer" not in payload:
            raise KeyError(f"{where} has no 'replay_buffer' entry.")
        replay_buffer.sampler.load_state_dict(payload["replay_buffer"]["sampler"])
    set_rng_state(payload["rng"])
    return int(payload["step"])


def write_atomic(path: str | os.PathLike, write: Callable[[Path], Any]) -> Path:
    """Calls ``write(tmp)`` on a temporary file beside ``path``, syncs it and renames it to
    ``path`` (``os.replace`` is atomic on POSIX); on any error the temporary file is removed and
    ``path`` is left as it was.

    The file gets the permissions a plain ``open(path, "w")`` would give it: those of the file it
    replaces, else ``0o666`` less the process umask. (``tempfile.mkstemp`` alone would leave every
    checkpoint, saved policy and result owner-only, ``0o600``, unreadable to a collaborator.)
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = _create_beside(path)
    try:
        if path.exists():
            os.chmod(tmp, stat.S_IMODE(path.stat().st_mode))
        write(Path(tmp))
        with open(tmp, "rb") as f:
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path


def _create_beside(path: Path) -> str:
    """Creates a new, empty, uniquely named temporary file in ``path``'s directory and returns its
    name. ``os.open`` with mode ``0o666`` lets the kernel apply the umask (changing the umask to
    read it would race with other threads)."""
    for _ in range(100):
        tmp = os.path.join(path.parent, f".{path.name}.{secrets.token_hex(6)}.tmp")
        try:
            os.close(os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666))
        except FileExistsError:
            continue
        return tmp
    raise FileExistsError(f"no free temporary name beside {path} after 100 tries")


def save_checkpoint(path: str | os.PathLike, payload: dict[str, Any]) -> Path:
    """Writes ``payload`` to ``path`` atomically (temporary file + rename)."""
    return write_atomic(path, lambda tmp: torch.save(payload, tmp))


def load_checkpoint(
    path: str | os.PathLike, map_location: str | torch.device = "cpu"
) -> dict[str, Any]:
    """Loads a checkpoint written by :func:`save_checkpoint`, with ``weights_only=True``.

    A checkpoint whose global RNG state holds numpy's state as ``np.random.get_state()``
    returns it (a numpy array) loads too: numpy's array reconstruction is allow-listed for the
    read.

    Raises:
        FileNotFoundError: the file does not exist.
        RuntimeError: the file is not a readable checkpoint (names the path).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"No checkpoint at {path}.")
    try:
        with torch.serialization.safe_globals(_numpy_globals()):
            payload = torch.load(path, map_location=map_location, weights_only=True)
    except (RuntimeError, EOFError, OSError, ValueError, KeyError, pickle.UnpicklingError) as err:
        raise RuntimeError(f"Checkpoint {path} is corrupt or unreadable: {err}") from err
    if not isinstance(payload, dict) or "step" not in payload:
        raise RuntimeError(f"Checkpoint {path} does not hold a sureflow_rl checkpoint dict.")
    return payload


def _numpy_globals() -> list:
    """What unpickling a numpy array needs (a numpy RNG state stored as an array)."""
    try:  # numpy >= 2 moved the module; either name reconstructs the array
        from numpy._core.multiarray import _reconstruct
    except ImportError:  # pragma: no cover - numpy < 2
        from numpy.core.multiarray import _reconstruct
    dtypes = [type(np.dtype(t)) for t in ("uint32", "int64", "float64")]
    return [_reconstruct, np.ndarray, np.dtype, *dtypes]


class CheckpointManager:
    """Numbered checkpoints ``ckpt_<step>.pt`` in one directory.

    Args:
        directory: where checkpoints live.
        keep: how many of the newest to keep (older ones are deleted after a save).

    Examples:
        >>> import tempfile
        >>> mgr = CheckpointManager(tempfile.mkdtemp())
        >>> _ = mgr.save(5, {"step": 5})
        >>> mgr.load_latest()["step"]
        5
    """

    def __init__(self, directory: str | os.PathLike, keep: int = 3) -> None:
        self.directory = Path(directory)
        self.keep = max(int(keep), 1)

    def checkpoints(self) -> list[Path]:
        """Existing checkpoint files, oldest first."""
        if not self.directory.is_dir():
            return []
        found = []
        for p in self.directory.iterdir():
            m = _NAME.match(p.name)
            if m:
                found.append((int(m.group(1)), p))
        return [p for _, p in sorted(found)]

    def save(self, step: int, payload: dict[str, Any]) -> Path:
        """Saves ``payload`` (its ``step`` entry set to ``step``) and prunes old files."""
        payload = dict(payload, step=int(step))
        path = save_checkpoint(self.directory / f"ckpt_{int(step):09d}.pt", payload)
        for old in self.checkpoints()[: -self.keep]:
            old.unlink()
        return path

    def load_latest(self, map_location: str | torch.device = "cpu") -> dict[str, Any] | None:
        """The newest readable checkpoint, or ``None`` when there is none.

        A newest checkpoint that cannot be read is reported (logged with its path and the
        error) and the previous one is tried.
        """
        for path in reversed(self.checkpoints()):
            try:
                payload = load_checkpoint(path, map_location)
            except RuntimeError as err:
                log.error("Skipping corrupt checkpoint %s: %s", path, err)
                continue
            payload["_path"] = str(path)
            return payload
        return None
