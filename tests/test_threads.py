"""AdaptiveThreadCount: picks the fastest thread count from measured step times (fake clock)."""
from __future__ import annotations

import re

import pytest
import torch

from sureflow_rl.training import AdaptiveThreadCount

# seconds per step by thread count: idle, 2 threads win; beside a busy process, 1 thread wins
IDLE = {2: 1.0, 1: 1.7}
LOADED = {2: 6.0, 1: 1.9}


class FakeLoop:
    """A training loop whose step time depends on the tuner's thread count and the load."""

    def __init__(self, **kwargs):
        self.now, self.load, self.set_calls = 0.0, IDLE, []
        self.tuner = AdaptiveThreadCount(
            2, clock=lambda: self.now, set_threads=self.set_calls.append, **kwargs
        )
        self.tuner.tick()

    def run(self, steps):
        used = []
        for _ in range(steps):
            n = self.tuner.threads
            self.now += self.load[n]
            used.append(n)
            self.tuner.tick()
        return used


def test_idle_keeps_max_threads_and_backs_off():
    loop = FakeLoop(warmup=2, probe_steps=3, probe_every=10, max_probe_every=80)
    used = loop.run(400)
    assert loop.tuner.threads == 2
    assert all(chosen == 2 for _, chosen, _ in loop.tuner.history)
    assert loop.tuner.history[0][2] == pytest.approx(IDLE)
    # probes get rarer while the choice holds: the backstop interval doubled up to its cap
    assert loop.tuner.probe_every == 80
    # probes after ~10, 20, 40, 80, 80, 80 run steps: each costs one discarded + 3 timed
    # steps at 1 thread
    assert len(loop.tuner.history) <= 7
    assert used.count(1) <= 4 * len(loop.tuner.history)


def test_load_switches_to_one_thread_then_back():
    loop = FakeLoop(warmup=0, probe_steps=3, probe_every=20, max_probe_every=20)
    loop.run(30)
    assert loop.tuner.threads == 2
    loop.load = LOADED
    used = loop.run(15)  # the step time drifts at once: a probe, then 1 thread
    assert loop.tuner.threads == 1 and used[-3:] == [1, 1, 1]
    loop.load = IDLE  # 1 thread barely speeds up (no drift): the backstop probe finds 2 again
    loop.run(40)
    assert loop.tuner.threads == 2
    assert loop.set_calls[-1] == 2


def test_candidates_and_validation():
    saved = torch.get_num_threads()
    try:
        assert AdaptiveThreadCount(8, set_threads=lambda n: None).candidates == [8, 7, 4, 1]
        assert AdaptiveThreadCount(1, set_threads=lambda n: None).candidates == [1]
        with pytest.raises(ValueError, match="probe_steps"):
            AdaptiveThreadCount(2, probe_steps=0, set_threads=lambda n: None)
    finally:
        torch.set_num_threads(saved)


@pytest.mark.parametrize("bad, shown", [("-1", "-1"), ("two", "'two'"), ("1.5", "1.5")])
def test_recipe_rejects_a_bad_num_threads(tmp_path, bad, shown):
    """recipes/train.py validates train.num_threads before anything else (the error names it)."""
    from conftest import run_recipe

    with pytest.raises(ValueError, match=re.escape(f"train.num_threads={shown}; valid: auto")):
        run_recipe("train", [f"train.num_threads={bad}", f"out_dir={tmp_path / 'run'}"])
    assert not (tmp_path / "run").exists()  # refused before the run directory was made
