"""The package's user cache root, shared by the CPU kernels and the demonstration cache.

``$SUREFLOW_CACHE_DIR`` when set, else ``$XDG_CACHE_HOME/sureflow_rl``, else
``~/.cache/sureflow_rl``: one directory per user, shared by every checkout and working directory
(the kernels under ``cpu_kernels/``, the demonstrations under ``demos/``).

Examples:
    >>> import os
    >>> os.environ["SUREFLOW_CACHE_DIR"] = "/tmp/sureflow_cache"
    >>> str(cache_root())
    '/tmp/sureflow_cache'
    >>> del os.environ["SUREFLOW_CACHE_DIR"]
"""
from __future__ import annotations

import os
from pathlib import Path

__all__ = ["cache_root"]


def cache_root() -> Path:
    """The user cache root of ``sureflow_rl`` (module docstring); read at every call, so a
    changed ``SUREFLOW_CACHE_DIR`` applies to what is cached next."""
    if os.environ.get("SUREFLOW_CACHE_DIR"):
        return Path(os.environ["SUREFLOW_CACHE_DIR"])
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "sureflow_rl"
