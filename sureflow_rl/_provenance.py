"""Which code produced a result: the git commit of the package source and whether it was dirty.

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
import subprocess
from pathlib import Path
from typing import NamedTuple

__all__ = ["GitState", "git_state"]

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
