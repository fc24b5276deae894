"""The demonstration cache on disk: where entries live, how they are published, read and replaced.

The default root is :func:`default_cache_dir`, ``<user cache>/demos``
(``~/.cache/sureflow_rl/demos``, or ``$SUREFLOW_CACHE_DIR/demos``;
:func:`sureflow_rl._cache_root.cache_root`): one cache per user, shared by every checkout and
working directory, as Hugging Face datasets keeps its own.
Any other directory can be passed as the root (``dataset.dir`` of the recipes), e.g. a ``./demos``
cache written before the default moved.

A cache root holds one dataset (:mod:`sureflow_rl.data.storage`) per task and request::

    <root>/<simulator>/<task>/<px<size>|state>_<demos>demos_seed<seed>_<digest>/

named by the digest of the per-task request (what changes the task's demonstrations:
:meth:`sureflow_rl.collectors.CollectionRequest.task_request`). A cache root carries the marker
file :data:`~sureflow_rl.data.storage.CACHE_FILENAME`. An entry is written into a temporary
sibling and moved into place with one ``os.rename`` (atomic), so concurrent runs sharing the cache
never see a half-written entry (:func:`rename_into_place`); ``overwrite=True`` replaces an entry
(:func:`replace_entry`). :func:`load_entry` checks that an entry holds the request its name says.
``<root>/_combined/`` holds multi-task assemblies (:func:`combined_on_disk`), derived data.

Collection (:mod:`sureflow_rl.collectors.demonstrations`) is the only writer.
"""
from __future__ import annotations

import errno
import hashlib
import json
import logging
import os
import re
import shutil
import uuid
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from sureflow_rl._cache_root import cache_root
from sureflow_rl.data.storage import (
    CACHE_FILENAME,
    MARKER_FILENAME,
    DemonstrationDataset,
    DemonstrationDatasetError,
    dataset_status,
)

logger = logging.getLogger(__name__)

__all__ = [
    "CACHE_VERSION",
    "COMBINED_DIRNAME",
    "combined_on_disk",
    "default_cache_dir",
    "entry_path",
    "legacy_request",
    "load_entry",
    "makedirs",
    "place_entry",
    "remove_if_empty",
    "rename_into_place",
    "replace_entry",
    "tmp_sibling",
    "write_cache_marker",
]

# Bumped when the collection scheme (seeding, stopping rule) changes what a request produces, so
# that entries of another scheme are never reused.
CACHE_VERSION = 1

COMBINED_DIRNAME = "_combined"

# The version of the scripted experts whose cache entries were written before the key carried an
# ``expert_version`` field: such an entry is found under its key without the field
# (:func:`legacy_request`), so caches written before the field existed are still reused.
LEGACY_EXPERT_VERSION = 1


def default_cache_dir() -> Path:
    """``<user cache root>/demos``: where demonstrations are cached unless a root is given.

    Examples:
        >>> from sureflow_rl._cache_root import cache_root
        >>> default_cache_dir() == cache_root() / "demos"
        True
    """
    return cache_root() / "demos"


def legacy_request(request: Mapping[str, Any]) -> dict[str, Any] | None:
    """The key under which an entry of ``request`` was cached before the key named the expert's
    version (the same request without ``expert_version``), or None when ``request`` is not one
    such an entry can hold (another expert version, or not the scripted expert)."""
    if request.get("expert_version") != LEGACY_EXPERT_VERSION:
        return None
    return {k: v for k, v in request.items() if k != "expert_version"}


def entry_path(root: Path, request: Mapping[str, Any]) -> Path:
    """``<root>/<simulator>/<task>/<px64|state>_<demos>demos_seed<seed>_<digest>``."""
    try:
        text = json.dumps(request, sort_keys=True)
    except TypeError as err:
        raise ValueError(
            f"collect_demonstrations: the request of task {request['task']!r} is not "
            f"JSON-serializable (env_kwargs={request['env_kwargs']!r}): {err}"
        ) from err
    digest = hashlib.sha256(text.encode()).hexdigest()[:16]
    view = f"px{request['image_size']}" if request["pixels"] else "state"
    name = f"{view}_{request['demos_per_task']}demos_seed{request['seed']}_{digest}"
    return root / _slug(request["simulator"]) / _slug(request["task"]) / name


def tmp_sibling(path: Path) -> Path:
    return path.parent / f".tmp-{path.name}-{os.getpid()}-{uuid.uuid4().hex[:8]}"


def rename_into_place(tmp: Path, final: Path) -> bool:
    """``os.rename(tmp, final)``; False when ``final`` already exists (another process won).

    The rename is atomic and refuses a non-empty target: readers see either no entry or a
    complete one (an empty directory left at ``final`` is replaced).
    """
    try:
        os.rename(tmp, final)
    except OSError as err:
        if err.errno not in (errno.EEXIST, errno.ENOTEMPTY):
            raise
        return False
    return True


def place_entry(tmp: Path, final: Path, overwrite: bool) -> bool:
    """Moves the written ``tmp`` to ``final``: :func:`replace_entry` with ``overwrite``, else
    :func:`rename_into_place`; False when another process wrote ``final`` first (only without
    ``overwrite``)."""
    if overwrite:
        replace_entry(tmp, final)
        return True
    return rename_into_place(tmp, final)


def replace_entry(tmp: Path, final: Path) -> None:
    """``overwrite=True``: move the old ``final`` aside, rename ``tmp`` in place, delete the old."""
    old = final.parent / f".old-{final.name}-{os.getpid()}-{uuid.uuid4().hex[:8]}"
    if final.exists():
        os.rename(final, old)
    try:
        if not rename_into_place(tmp, final):
            raise FileExistsError(
                f"collect_demonstrations: another process wrote {final} while it was overwritten."
            )
    finally:
        if old.exists():
            shutil.rmtree(old)


def makedirs(path: Path) -> list[Path]:
    """``mkdir -p path``; returns the directories it created, outermost first."""
    created = []
    for parent in [*reversed(path.parents), path]:
        if not parent.exists():
            created.append(parent)
    path.mkdir(parents=True, exist_ok=True)
    return created


def remove_if_empty(directories: Sequence[Path]) -> None:
    for directory in reversed(directories):
        try:
            directory.rmdir()
        except OSError:
            # not empty: another run sharing the cache put an entry there meanwhile; keep it
            return


def write_cache_marker(root: Path) -> None:
    marker = root / CACHE_FILENAME
    if marker.is_file():
        return
    tmp = tmp_sibling(marker)
    tmp.write_text(
        json.dumps(
            {
                "format": "sureflow_rl.demonstration_cache",
                "layout": "<simulator>/<task>/<px<size>|state>_<demos>demos_seed<seed>_<digest>",
            },
            indent=2,
        )
    )
    os.replace(tmp, marker)


def load_entry(path: Path, request: Mapping[str, Any]) -> DemonstrationDataset:
    """Load a complete cache entry and check it holds ``request``; raise naming ``path`` if not."""
    if dataset_status(path) == "partial":
        raise DemonstrationDatasetError(
            f"collect_demonstrations: {path} holds a partial dataset (no completion marker). "
            "Pass overwrite=True to redo it."
        )
    try:
        ds = DemonstrationDataset.load(path)
    except DemonstrationDatasetError as err:
        raise DemonstrationDatasetError(
            f"collect_demonstrations: {path} is corrupt ({err}). Pass overwrite=True to redo it."
        ) from err
    stored = _canonical(ds.metadata.get("request", {}))
    wanted = _canonical(dict(request))
    if stored != wanted:
        diff = {
            k: (stored.get(k), wanted.get(k))
            for k in sorted(set(stored) | set(wanted))
            if stored.get(k) != wanted.get(k)
        }
        raise DemonstrationDatasetError(
            f"collect_demonstrations: {path} is corrupt: it holds another request than its name "
            f"(field: (on disk, requested)) {diff}. Pass overwrite=True to redo it."
        )
    return ds


def combined_on_disk(
    root: Path, parts: list[DemonstrationDataset], tasks: list[str], extra: dict[str, Any]
) -> DemonstrationDataset:
    """The memory-mapped concatenation under ``<root>/_combined/<digest>``, written once."""
    # keyed by the task order and the entries' metadata checksums: an entry redone with
    # overwrite=True gets a new checksum, hence a new assembly
    identity = {
        "tasks": tasks,
        "parts": [
            [
                Path(os.path.relpath(ds.path, root)).as_posix(),
                json.loads((ds.path / MARKER_FILENAME).read_text())["metadata_sha256"],
            ]
            for ds in parts
        ],
        "extra": extra,
    }
    digest = hashlib.sha256(json.dumps(identity, sort_keys=True).encode()).hexdigest()[:16]
    final = root / COMBINED_DIRNAME / digest
    if dataset_status(final) not in ("missing", "empty"):
        return _load_combined(final, tasks)
    final.parent.mkdir(parents=True, exist_ok=True)
    tmp = tmp_sibling(final)
    try:
        DemonstrationDataset.concatenate(parts, tasks, prefix=tmp, metadata=extra)
        if not rename_into_place(tmp, final):
            logger.info("Another process assembled %s first: reusing it.", final)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp)
    return _load_combined(final, tasks)


def _load_combined(path: Path, tasks: list[str]) -> DemonstrationDataset:
    try:
        ds = DemonstrationDataset.load(path)
    except DemonstrationDatasetError as err:
        raise DemonstrationDatasetError(
            f"CollectionSummary.dataset: the assembled dataset {path} is partial or corrupt "
            f"({err}); it is derived from the per-task entries: delete it to rebuild it."
        ) from err
    if ds.tasks != tasks:
        raise DemonstrationDatasetError(
            f"CollectionSummary.dataset: {path} holds tasks {ds.tasks}, expected {tasks}; it is "
            "derived from the per-task entries: delete it to rebuild it."
        )
    return ds


def _canonical(value: Any) -> Any:
    return json.loads(json.dumps(value, sort_keys=True))


def _slug(name: str) -> str:
    slug = re.sub(r"[^A-Za-z0-9._-]+", "_", str(name)).strip(".")
    return slug or "_"
