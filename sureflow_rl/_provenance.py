"""Which code and machine produced a result: the git commit of the package source and whether it
was dirty (:func:`git_state`), and the CPU (:func:`cpu_description`).

:func:`git_state` asks ``git`` about the repository that contains the *package source* (the
directory of this file), not about the current working directory: a recipe started from
another directory still records the commit of the code it imported. ``path`` queries another
directory instead. Outside a git checkout (an installed wheel) or without the ``git`` command,
the state is ``GitState("", False)``, never an exception.

``dirty`` means that tracked files differ from ``HEAD`` (staged or not; untracked files do not
count). The state of the package source is computed once per process and then cached: a long
run records the state it started with, even if files are edited while it runs.

Examples:
    >>> state = git_state()
    >>> isinstance(state.commit, str) and isinstance(state.dirty, bool)
    True
"""
from __future__ import annotations

import functools
import logging
import os
import platform
import subprocess
from pathlib import Path
from typing import NamedTuple

__all__ = ["GitState", "cpu_description", "git_state"]

logger = logging.getLogger(__name__)

#: The directory :func:`git_state` queries by default: the package source.
PACKAGE_DIR = Path(__file__).resolve().parent


class GitState(NamedTuple):
    """The git state of a checkout.

    Attributes:
        commit: the full hash of ``HEAD``; ``""`` outside a git checkout.
        dirty: tracked files differ from ``HEAD`` (always ``False`` when ``commit`` is ``""``).
    """

    commit: str
    dirty: bool


def _git(path: Path, *args: str) -> str:
    return subprocess.run(["git", "-C", str(path), *args], capture_output=True, text=True,
                          check=True).stdout.strip()


def _query(path: Path) -> GitState:
    try:
        commit = _git(path, "rev-parse", "--verify", "HEAD")
        changes = _git(path, "status", "--porcelain", "--untracked-files=no")
    except (FileNotFoundError, subprocess.CalledProcessError, OSError) as err:
        # no git command, not a checkout, no commit yet, or an unreadable directory
        detail = err.stderr.strip() if isinstance(err, subprocess.CalledProcessError) else err
        logger.debug("git_state(%s): no git state (%s)", path, detail)
        return GitState("", False)
    return GitState(commit, bool(changes))


@functools.lru_cache(maxsize=None)
def _cached(path: Path) -> GitState:
    return _query(path)


def git_state(path: str | os.PathLike | None = None, *, cached: bool = True) -> GitState:
    """The git commit of the checkout containing ``path`` and whether it is dirty.

    Args:
        path: a directory inside the checkout; ``None``: the package source (module docstring).

    Keyword Args:
        cached: reuse the state computed for ``path`` earlier in this process (the default:
            once per process); ``False`` asks ``git`` again.

    Returns:
        ``GitState(commit, dirty)``; ``GitState("", False)`` outside a git checkout or without
        the ``git`` command.
    """
    where = PACKAGE_DIR if path is None else Path(path).resolve()
    return _cached(where) if cached else _query(where)


# The vector extensions that decide which kernel variant a CPU builds (ops/_cpu_build.py).
_SIMD_FLAGS = ("avx512f", "avx512dq", "avx2", "fma", "asimd", "sve")


def cpu_description(cpuinfo: str | None = None) -> str:
    """The CPU's model name with its family / model numbers and vector extensions.

    Why more than the model name: virtual machines often report a bare ``AMD EPYC`` for CPUs a
    generation apart (family 23 and 25 run the same code at a third of the speed of each other),
    so a timing is tied to the machine by the numbers, not the name.

    Args:
        cpuinfo: the text of ``/proc/cpuinfo`` (default: this machine's; where there is none,
            ``platform.processor()`` or ``platform.machine()``).

    Examples:
        >>> cpu_description("vendor_id : AuthenticAMD\\ncpu family : 25\\nmodel : 1\\n"
        ...                 "model name : AMD EPYC\\nflags : fpu sse2 avx avx2 fma\\n")
        'AMD EPYC (family 25, model 1; avx2 fma)'
    """
    if cpuinfo is None:
        try:
            cpuinfo = Path("/proc/cpuinfo").read_text()
        except OSError:
            return platform.processor() or platform.machine() or "unknown CPU"
    fields: dict[str, str] = {}
    for line in cpuinfo.splitlines():
        key, sep, value = line.partition(":")
        if not sep:
            if fields:  # a blank line ends the first processor's block
                break
            continue
        fields.setdefault(key.strip(), value.strip())
    name = fields.get("model name") or platform.processor() or platform.machine() or "unknown CPU"
    numbers = [f"{label} {fields[key]}" for key, label in
               (("cpu family", "family"), ("model", "model")) if key in fields]
    flags = set((fields.get("flags") or fields.get("Features") or "").split())
    simd = " ".join(f for f in _SIMD_FLAGS if f in flags)
    detail = "; ".join(x for x in (", ".join(numbers), simd) if x)
    return f"{name} ({detail})" if detail else name
