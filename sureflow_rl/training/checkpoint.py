"""Atomic, resumable checkpoints.

A checkpoint is one ``torch.save`` file written to a temporary name in the same directory and
then renamed (``os.replace`` is atomic on POSIX), so a crash mid-write never leaves a
truncated file under a checkpoint name. :class:`CheckpointManager` keeps the newest ``keep``
files and, on resume, falls back to the previous one when the newest cannot be read
(reporting it through ``logging``).
"""
from __future__ import annotations

import logging
import os
import pickle
import random
import re
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import torch

__all__ = ["CheckpointManager", "save_checkpoint", "load_checkpoint", "rng_state", "set_rng_state"]

log = logging.getLogger(__name__)
_NAME = re.compile(r"^ckpt_(\d+)\.pt$")


def rng_state() -> dict[str, Any]:
    """Global RNG states of python, numpy and torch (CPU and CUDA)."""
    state = {
        "python": random.getstate(),
        "numpy": np.random.get_state(),
        "torch": torch.get_rng_state(),
    }
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict[str, Any]) -> None:
    """Inverse of :func:`rng_state`."""
    random.setstate(state["python"])
    np.random.set_state(state["numpy"])
    torch.set_rng_state(state["torch"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def save_checkpoint(path: str | os.PathLike, payload: dict[str, Any]) -> Path:
    """Writes ``payload`` to ``path`` atomically (temporary file + rename)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            torch.save(payload, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path


def load_checkpoint(
    path: str | os.PathLike, map_location: str | torch.device = "cpu"
) -> dict[str, Any]:
    """Loads a checkpoint written by :func:`save_checkpoint`.

    Raises:
        FileNotFoundError: the file does not exist.
        RuntimeError: the file is not a readable checkpoint (names the path).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"No checkpoint at {path}.")
    try:
        payload = torch.load(path, map_location=map_location, weights_only=False)
    except (RuntimeError, EOFError, OSError, ValueError, KeyError, pickle.UnpicklingError) as err:
        raise RuntimeError(f"Checkpoint {path} is corrupt or unreadable: {err}") from err
    if not isinstance(payload, dict) or "step" not in payload:
        raise RuntimeError(f"Checkpoint {path} does not hold a sureflow_rl checkpoint dict.")
    return payload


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
