"""Simulator-bound calls (one task's collection, one expert check) run at once in worker
processes, one per core (:func:`map_in_processes`).

TorchRL's ``ParallelEnv`` steps copies of one env together; a LIBERO scripted expert reads its
own simulator, so it acts in one unbatched env, and running *several tasks* at once is what
keeps a multi-core machine busy. ``concurrent.futures`` supplies the pool; this module adds the
single-threaded, spawned workers and the cancellation on failure.
"""
from __future__ import annotations

import concurrent.futures as cf
import multiprocessing as mp
import pickle
from collections.abc import Callable, Iterator, Sequence
from typing import Any

__all__ = ["map_in_processes"]


def _one_thread() -> None:
    import torch

    torch.set_num_threads(1)  # a worker per core: its own threads would oversubscribe them


def map_in_processes(
    fn: Callable[..., Any],
    calls: Sequence[tuple[tuple, dict]],
    workers: int,
    items: Sequence[Any] | None = None,
) -> Iterator[tuple[Any, Any]]:
    """Yields ``(item, fn(*args, **kwargs))`` for every ``(args, kwargs)`` of ``calls``.

    With ``workers <= 1`` the calls run in this process, in order; otherwise in ``workers``
    spawned, single-threaded processes, yielded as they finish. A failing call cancels the
    calls that have not started and raises its error.

    Args:
        fn: a picklable (module-level) function.
        calls: the positional and keyword arguments of each call (picklable with ``workers >
            1``).
        workers: processes at once.
        items: what to yield beside each result (default: the call itself).

    Raises:
        ValueError: ``items`` and ``calls`` differ in length, or (``workers > 1``) ``fn`` or
            a call does not pickle (a lambda, a local function).

    Examples:
        >>> import operator
        >>> list(map_in_processes(operator.sub, [((5, 2), {}), ((1, 4), {})], 1, ["a", "b"]))
        [('a', 3), ('b', -3)]
    """
    calls = list(calls)
    items = calls if items is None else list(items)
    if len(items) != len(calls):
        raise ValueError(f"map_in_processes: {len(items)} items for {len(calls)} calls.")
    if workers <= 1:
        for item, (args, kwargs) in zip(items, calls):
            yield item, fn(*args, **kwargs)
        return
    try:
        pickle.dumps((fn, calls))
    except (pickle.PicklingError, AttributeError, TypeError) as err:
        raise ValueError(f"map_in_processes(workers={workers}): {fn!r} or its arguments do not "
                         f"pickle ({err}); use a module-level function, or workers=1.") from err
    # spawn, not fork: a forked MuJoCo / OpenGL context is not safe to use in the child
    pool = cf.ProcessPoolExecutor(int(workers), mp_context=mp.get_context("spawn"),
                                  initializer=_one_thread)
    try:
        futures = {pool.submit(fn, *args, **kwargs): item
                   for item, (args, kwargs) in zip(items, calls)}
        for future in cf.as_completed(futures):
            yield futures[future], future.result()
    finally:  # an error or an abandoned generator: cancel what has not started
        pool.shutdown(wait=True, cancel_futures=True)
