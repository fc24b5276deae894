"""sureflow_rl.collectors.map_in_processes: simulator-bound calls in worker processes."""
from __future__ import annotations

import operator

import pytest

from sureflow_rl.collectors import map_in_processes


def test_calls_in_this_process_come_back_in_order_with_their_items():
    out = list(map_in_processes(operator.sub, [((5, 2), {}), ((1, 4), {})], 1, items=["a", "b"]))
    assert out == [("a", 3), ("b", -3)]


def test_a_call_that_does_not_pickle_is_refused_before_any_process_starts():
    with pytest.raises(ValueError, match="do not pickle"):
        list(map_in_processes(lambda x: x, [((1,), {})], 2))


def test_items_must_match_the_calls():
    with pytest.raises(ValueError, match="1 items for 2 calls"):
        list(map_in_processes(operator.neg, [((1,), {}), ((2,), {})], 1, items=["a"]))


@pytest.mark.slow  # spawns processes
def test_calls_in_worker_processes_return_every_result_and_raise_a_failure():
    calls = [((i, 2), {}) for i in range(6)]
    got = sorted(map_in_processes(operator.floordiv, calls, 2))
    assert got == sorted((c, c[0][0] // 2) for c in calls)
    with pytest.raises(ZeroDivisionError):
        list(map_in_processes(operator.floordiv, [((1, 1), {}), ((1, 0), {})], 2))
