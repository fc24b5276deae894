"""Demonstration collection: scripted experts, the collection harness and its cache.

See ``docs/data.md``. :func:`collect_demonstrations` (:mod:`~sureflow_rl.collectors.demonstrations`)
runs a scripted expert (or seeded random actions) on simulator tasks and keeps the successful
episodes in a per-task cache (:mod:`~sureflow_rl.collectors.cache`). The scripted experts live in
:mod:`~sureflow_rl.collectors.experts` (Meta-World, robosuite) and
:mod:`~sureflow_rl.collectors.libero_experts` (LIBERO); the named policies ``"expert"`` /
``"random"`` are resolved by :mod:`~sureflow_rl.collectors.policies`, which evaluation
(:mod:`sureflow_rl.evaluation`) uses too.

The names below are imported on first access, so that importing one submodule (evaluation
imports :mod:`~sureflow_rl.collectors.policies`) does not import the collection harness.

Examples:
    >>> from sureflow_rl.collectors import CollectionRequest
    >>> CollectionRequest("metaworld", 2, pixels=False).max_attempts
    6
"""
from __future__ import annotations

import importlib
from typing import Any

# public name -> the submodule that defines it (imported on first access)
_EXPORTS = {
    "CollectionOptions": "demonstrations",
    "CollectionRequest": "demonstrations",
    "CollectionSummary": "demonstrations",
    "TaskCollectionStats": "demonstrations",
    "collect_demonstrations": "demonstrations",
    "collect_request": "demonstrations",
    "task_seed": "demonstrations",
    "COLLECTION_POLICIES": "policies",
    "make_collection_policy": "policies",
    "map_in_processes": "workers",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'sureflow_rl.collectors' has no attribute {name!r}")
    value = getattr(importlib.import_module(f"{__name__}.{module}"), name)
    globals()[name] = value  # later accesses skip __getattr__
    return value


def __dir__() -> list[str]:
    return sorted({*globals(), *_EXPORTS})
