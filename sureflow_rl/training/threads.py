"""Adaptive intra-op thread count for CPU training on a machine shared with other processes.

Why: a training step is thousands of short parallel regions (PyTorch's operators and the fused
kernels all run on one OpenMP pool), and each region ends at a barrier that waits for its slowest
thread. When another busy process shares the cores, the OS deschedules one of our threads for a
whole time slice (milliseconds) and every region it takes part in waits that long: on 2 cores,
2 threads beside one single-threaded busy process ran the ``cpu`` preset at x0.16 of their idle
speed, while 1 thread keeps most of a core. The fix cannot be a wait policy: ``OMP_WAIT_POLICY``
is process wide, must be set before OpenMP starts, and ``PASSIVE`` costs ~40% idle (every short
region then wakes sleeping threads). Neither a load average nor ``/proc/stat`` says what speed the
loop gets, so the thread count is chosen from the loop's own measured step times.

:class:`AdaptiveThreadCount` is called once per iteration of a loop (``tick()``). It probes the
candidate thread counts (``max``, ``max - 1``, ``max // 2``, ``1``) for a few steps each, keeps
the fastest, and probes again when the step time drifts from what the choice measured (the load
changed) or, as a backstop, after ``probe_every`` steps (doubling while the choice stays the same).
Thread counts change the float rounding of parallel reductions: fix ``torch.set_num_threads``
instead where runs must be bitwise reproducible.

Examples:
    >>> import torch
    >>> tuner = AdaptiveThreadCount(max_threads=2, warmup=0, probe_steps=1)
    >>> for _ in range(10):
    ...     _ = torch.ones(8).sum()  # one step of the loop
    ...     tuner.tick()
    >>> tuner.threads in (1, 2)
    True
    >>> tuner.restore()
"""
from __future__ import annotations

import logging
import statistics
import time
from collections.abc import Callable

import torch

logger = logging.getLogger(__name__)

__all__ = ["AdaptiveThreadCount"]


class AdaptiveThreadCount:
    """Keeps ``torch``'s intra-op thread count at the fastest measured candidate.

    Args:
        max_threads: the largest count tried (default: ``torch.get_num_threads()`` at creation).
        warmup: steps ignored before the first probe (allocations, first-call costs).
        probe_steps: timed steps per candidate in a probe (one more step after each change is
            discarded: the pool resizes).
        probe_every: steps between backstop probes; doubles (up to ``max_probe_every``) each time
            a probe keeps the same count, back to this value when the choice changes.
        max_probe_every: cap of the backstop interval.
        drift: relative change of the median step time (over ``probe_steps`` steps) that
            triggers a probe before the backstop.
        clock: time source in seconds (tests inject a fake one).
        set_threads: applies a count (default ``torch.set_num_threads``).

    Attributes:
        threads: the count in use now.
        history: ``(step, chosen count, {count: median step seconds})`` per finished probe.
    """

    def __init__(
        self,
        max_threads: int | None = None,
        *,
        warmup: int = 3,
        probe_steps: int = 3,
        probe_every: int = 100,
        max_probe_every: int = 1600,
        drift: float = 0.3,
        clock: Callable[[], float] = time.perf_counter,
        set_threads: Callable[[int], None] = torch.set_num_threads,
    ) -> None:
        self._initial = torch.get_num_threads()
        self.max_threads = int(max_threads or self._initial)
        if self.max_threads < 1:
            raise ValueError(f"AdaptiveThreadCount: max_threads must be >= 1, got {max_threads}.")
        if probe_steps < 1 or probe_every < 1 or warmup < 0 or drift <= 0:
            raise ValueError(
                "AdaptiveThreadCount: probe_steps and probe_every must be >= 1, warmup >= 0 and "
                f"drift > 0 (got {probe_steps}, {probe_every}, {warmup}, {drift})."
            )
        m = self.max_threads
        self.candidates = sorted({m, max(1, m - 1), max(1, m // 2), 1}, reverse=True)
        self.warmup, self.probe_steps, self.drift = int(warmup), int(probe_steps), float(drift)
        self.base_probe_every, self.max_probe_every = int(probe_every), int(max_probe_every)
        self.probe_every = self.base_probe_every
        self._clock, self._set = clock, set_threads
        self.threads = m
        self._set(m)
        self.history: list[tuple[int, int, dict[int, float]]] = []
        self._step = 0
        self._last: float | None = None
        self._probe: list[int] = []  # candidates still to time in the running probe
        self._times: dict[int, list[float]] = {}
        self._skip = False  # discard the step right after a change
        self._reference: float | None = None  # median step time of the current choice
        self._recent: list[float] = []
        self._since_probe = 0

    def tick(self) -> None:
        """Marks the end of one step of the loop (the first call only starts the clock)."""
        now = self._clock()
        last, self._last = self._last, now
        if last is None:
            return
        self._step += 1
        if self._step <= self.warmup:
            return
        seconds = now - last
        if self._probe or self._reference is None:
            self._probe_step(seconds)
        else:
            self._run_step(seconds)

    def restore(self) -> None:
        """Sets back the thread count found at creation."""
        self._set(self._initial)
        self.threads = self._initial

    # -- internals ---------------------------------------------------------------------------
    def _use(self, n: int) -> None:
        if n != self.threads:
            self._set(n)
            self.threads = n
            self._skip = True

    def _probe_step(self, seconds: float) -> None:
        if not self._probe:  # start a probe: the current count first (no pool resize)
            self._probe = [self.threads] + [c for c in self.candidates if c != self.threads]
            self._times = {}
            self._skip = False
            return self._use(self._probe[0])  # the step just measured ran before the probe
        if self._skip:
            self._skip = False
            return
        n = self._probe[0]
        self._times.setdefault(n, []).append(seconds)
        if len(self._times[n]) < self.probe_steps:
            return
        self._probe.pop(0)
        if self._probe:
            return self._use(self._probe[0])
        self._finish_probe()

    def _finish_probe(self) -> None:
        medians = {n: statistics.median(t) for n, t in self._times.items()}
        best = min(medians, key=lambda n: (medians[n], -n))
        previous = self.history[-1][1] if self.history else None
        self.history.append((self._step, best, medians))
        if best == previous:
            self.probe_every = min(2 * self.probe_every, self.max_probe_every)
        else:
            self.probe_every = self.base_probe_every
            logger.info(
                "adaptive threads: %d (median step seconds per count: %s)",
                best, {n: round(s, 4) for n, s in medians.items()},
            )
        self._use(best)
        self._reference = medians[best]
        self._recent, self._since_probe = [], 0

    def _run_step(self, seconds: float) -> None:
        if self._skip:
            self._skip = False
            return
        self._since_probe += 1
        self._recent = (self._recent + [seconds])[-self.probe_steps:]
        drifted = False
        if len(self._recent) == self.probe_steps:
            ratio = statistics.median(self._recent) / self._reference
            drifted = ratio > 1 + self.drift or ratio < 1 / (1 + self.drift)
        if drifted or self._since_probe >= self.probe_every:
            if drifted:
                self.probe_every = self.base_probe_every
            self._reference = None
            self._probe_step(seconds)
