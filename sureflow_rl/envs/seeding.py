"""Seeds derived from task *names*, so that a task's demonstrations and evaluation episodes do not
depend on the task's position in a task list or on the number of env copies that run them.

A task's name is hashed with SHA-256 (Python's ``hash`` of a string changes from process to
process), combined with the run seed and a stream tag (``"collect"``, ``"evaluate"``,
``"noise"``...) that keeps the streams of one task apart, and an index (attempt / episode).

Examples:
    >>> name_seed(0, "reach-v3", "collect", 0) == name_seed(0, "reach-v3", "collect", 0)
    True
    >>> name_seed(0, "reach-v3", "collect", 0) != name_seed(0, "push-v3", "collect", 0)
    True
    >>> 0 <= name_seed(7, "reach-v3", "evaluate", 3) < 2**31
    True
"""
from __future__ import annotations

import hashlib

__all__ = ["name_seed"]


def name_seed(seed: int, task: str, stream: str, index: int = 0) -> int:
    """A seed in ``[0, 2**31)`` for item ``index`` of ``stream`` of ``task`` in a run seeded
    ``seed``.

    Args:
        seed: the run's base seed.
        task: the task's name (the seed depends on the name only, not on a list position).
        stream: what the seed is for (``"collect"``, ``"evaluate"``...): different streams of the
            same task and index get unrelated seeds.
        index: attempt / episode number within the stream.

    Returns:
        A 31-bit non-negative int (valid for ``torch.manual_seed``, NumPy, MuJoCo and gymnasium).
    """
    text = f"{int(seed)}\0{task}\0{stream}\0{int(index)}".encode()
    return int.from_bytes(hashlib.sha256(text).digest()[:4], "little") & 0x7FFF_FFFF
