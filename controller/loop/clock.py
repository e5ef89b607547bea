"""The fixed-rate scheduler of the controller: absolute deadlines on a monotonic clock.

Deadline k is ``t0 + k * period`` (a phase grid fixed at the start; never ``now + period``, which
drifts). The loop sleeps until ``deadline - spin`` and spins on the clock for the rest, because
``time.sleep`` wakes up tens of microseconds late (timer slack). Lateness is cyclictest's latency:
wake-up time minus the absolute deadline.

Overruns follow ros2_control's controller_manager: when a cycle ends after the next deadline, the
missed periods are skipped (no burst of cycles to catch up), the loop resynchronises to the original
phase grid, and the skipped periods are counted.

In ``paced=False`` mode (lockstep tests, "as fast as possible") the deadlines are virtual: the loop
does not wait, never overruns, and reports the phase-grid time, so a run is deterministic.

Also here: :class:`RunningStats` (Welford's mean / std-dev / min / max, as ros2_control keeps them)
and :class:`StageClock` (per-stage times of one cycle into a preallocated array).
"""

from __future__ import annotations

import math
import time
from typing import Callable

import numpy as np

NS_PER_S = 1_000_000_000


class RunningStats:
    """Welford's running mean and variance with min and max; O(1) and allocation-free per sample."""

    __slots__ = ("n", "mean", "_m2", "min", "max")

    def __init__(self) -> None:
        self.reset()

    def reset(self) -> None:
        self.n = 0
        self.mean = 0.0
        self._m2 = 0.0
        self.min = math.inf
        self.max = -math.inf

    def add(self, x: float) -> None:
        self.n += 1
        d = x - self.mean
        self.mean += d / self.n
        self._m2 += d * (x - self.mean)
        if x < self.min:
            self.min = x
        if x > self.max:
            self.max = x

    @property
    def std(self) -> float:
        return math.sqrt(self._m2 / (self.n - 1)) if self.n > 1 else 0.0

    def to_dict(self) -> dict[str, float]:
        return {"n": self.n, "mean": self.mean, "std": self.std,
                "min": self.min if self.n else math.nan, "max": self.max if self.n else math.nan}


class FixedRateLoop:
    """Wait for the next absolute deadline of a fixed-rate phase grid.

    Usage::

        loop = FixedRateLoop(rate_hz=250)
        loop.start()
        while running:
            loop.wait()          # returns at deadline k; loop.lateness_ns, loop.skipped set
            ...cycle...
            loop.finish_cycle()  # overrun check: skips the missed periods

    ``clock`` returns integer nanoseconds (monotonic); ``sleep`` takes seconds. Both can be replaced
    (tests use a simulated clock).
    """

    def __init__(self, rate_hz: float, spin_ns: int = 100_000, paced: bool = True,
                 clock: Callable[[], int] = time.monotonic_ns,
                 sleep: Callable[[float], None] = time.sleep) -> None:
        if not rate_hz > 0 or not math.isfinite(rate_hz):
            raise ValueError(f"rate {rate_hz} Hz must be positive and finite")
        self.rate_hz = float(rate_hz)
        self.period_ns = int(round(NS_PER_S / rate_hz))
        self.spin_ns = int(spin_ns)
        self.paced = paced
        self._clock = clock
        self._sleep = sleep
        self.t0_ns = 0
        self.period_index = 0     # index of the current deadline on the phase grid
        self.cycles = 0           # cycles executed
        self.overruns = 0         # cycles that ended after the next deadline
        self.skipped_total = 0    # periods skipped because of overruns
        self.skipped = 0          # periods skipped just before the current cycle
        self.lateness_ns = 0      # wake-up minus deadline of the current cycle
        self.wake_ns = 0
        self.lateness = RunningStats()
        self._started = False

    @property
    def deadline_ns(self) -> int:
        """Absolute deadline of the current cycle."""
        return self.t0_ns + self.period_index * self.period_ns

    @property
    def t_s(self) -> float:
        """Time of the current deadline since the start of the grid, s."""
        return self.period_index * self.period_ns / NS_PER_S

    def start(self, t0_ns: int | None = None) -> None:
        """Fix the phase grid: deadline 0 is ``t0_ns`` (default: now + one period)."""
        if t0_ns is None:
            t0_ns = self._clock() + self.period_ns if self.paced else 0
        self.t0_ns = int(t0_ns)
        self.period_index = 0
        self.cycles = 0
        self.overruns = 0
        self.skipped_total = 0
        self.skipped = 0
        self.lateness.reset()
        self._started = True
        self._first = True

    def wait(self) -> int:
        """Block until the current deadline (sleep, then spin); returns the lateness in ns."""
        if not self._started:
            self.start()
        if not self.paced:
            self.wake_ns = self.deadline_ns
            self.lateness_ns = 0
            self.lateness.add(0.0)
            return 0
        deadline = self.deadline_ns
        clock = self._clock
        now = clock()
        remaining = deadline - self.spin_ns - now
        if remaining > 0:
            self._sleep(remaining / NS_PER_S)
        now = clock()
        while now < deadline:   # the short spin: sub-microsecond wake-up instead of timer slack
            now = clock()
        self.wake_ns = now
        self.lateness_ns = now - deadline
        self.lateness.add(self.lateness_ns / 1000.0)
        return self.lateness_ns

    def finish_cycle(self) -> int:
        """End the current cycle: advance to the next deadline, skipping any missed ones.

        Returns the number of periods skipped (0 when the cycle ended in time). ros2_control's
        policy: no catch-up burst; the next deadline is the first one of the original grid that
        still lies in the future.
        """
        self.cycles += 1
        nxt = self.period_index + 1
        skipped = 0
        if self.paced:
            now = self._clock()
            if now > self.t0_ns + nxt * self.period_ns:
                first_future = (now - self.t0_ns) // self.period_ns + 1
                skipped = int(first_future - nxt)
                self.overruns += 1
                self.skipped_total += skipped
                nxt = int(first_future)
        self.skipped = skipped
        self.period_index = nxt
        return skipped


class StageClock:
    """Per-stage execution times of one cycle, in a preallocated array (microseconds).

    ``mark(i)`` closes stage ``i`` (its time is since the previous mark, or since ``begin``).
    """

    __slots__ = ("times_us", "_last", "_begin", "_clock", "total_us")

    def __init__(self, n_stages: int, clock: Callable[[], int] = time.perf_counter_ns) -> None:
        self.times_us = np.zeros(n_stages)
        self._clock = clock
        self._last = 0
        self._begin = 0
        self.total_us = 0.0

    def begin(self) -> None:
        self._begin = self._last = self._clock()

    def mark(self, stage: int) -> None:
        now = self._clock()
        self.times_us[stage] = (now - self._last) / 1000.0
        self._last = now

    def end(self) -> float:
        """Total time since ``begin``, us (read -> end of write)."""
        self.total_us = (self._clock() - self._begin) / 1000.0
        return self.total_us
