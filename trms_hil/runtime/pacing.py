"""Clocks and pacing policies, kept apart from the loop (as ros2_control does).

The loop asks its pacer for the start of every cycle and passes the returned time on;
it never reads a clock itself. Two policies:

- :class:`RealTimePacer`: absolute deadlines ``t0 + k*period`` on a monotonic clock; a
  cycle that starts after its deadline has passed by more than ``overrun_tolerance``
  counts as an overrun, and deadlines that were missed entirely are skipped (never
  bunched up).
- :class:`LockstepPacer`: no waiting; the link's sensor frame is the clock (the virtual
  rig advances one period per actuator frame, as PX4 lockstep does).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass


@dataclass
class PacingStats:
    """What a pacer counted."""

    cycles: int = 0
    overruns: int = 0
    skipped_deadlines: int = 0
    max_lateness_s: float = 0.0


class RealTimePacer:
    """Absolute-deadline pacing on a monotonic clock.

    Parameters
    ----------
    period_s : float
        Cycle period.
    clock : callable, optional
        Returns seconds (default :func:`time.monotonic`); injected for tests.
    sleep : callable, optional
        Sleeps for a duration in seconds (default :func:`time.sleep`).
    overrun_tolerance_s : float, optional
        Lateness above which a cycle counts as an overrun (default: 10 % of the period).
    spin_s : float
        The last part of each wait is spent polling the clock instead of sleeping, for a
        tighter start (default 200 µs, 0 to disable).
    """

    lockstep = False

    def __init__(
        self,
        period_s: float,
        clock: Callable[[], float] = time.monotonic,
        sleep: Callable[[float], None] = time.sleep,
        overrun_tolerance_s: float | None = None,
        spin_s: float = 2e-4,
    ) -> None:
        if not (period_s > 0 and math.isfinite(period_s)):
            raise ValueError(f"period_s must be > 0, got {period_s!r}")
        self.period_s = period_s
        self.clock = clock
        self.sleep = sleep
        self.tolerance_s = 0.1 * period_s if overrun_tolerance_s is None else overrun_tolerance_s
        self.spin_s = spin_s
        self.stats = PacingStats()
        self._t0: float | None = None
        self._k = 0

    def start(self) -> float:
        """Fix the time origin; returns it."""
        self._t0 = self.clock()
        self._k = 0
        return self._t0

    @property
    def next_deadline(self) -> float:
        if self._t0 is None:
            self.start()
        assert self._t0 is not None
        return self._t0 + self._k * self.period_s

    def wait(self) -> float:
        """Wait for the next deadline; return the cycle's start time (clock seconds)."""
        deadline = self.next_deadline
        now = self.clock()
        remaining = deadline - now
        if remaining > self.spin_s:
            self.sleep(remaining - self.spin_s)
        while self.clock() < deadline:
            pass
        now = self.clock()
        late = now - deadline
        self.stats.cycles += 1
        self.stats.max_lateness_s = max(self.stats.max_lateness_s, late)
        if late > self.tolerance_s:
            self.stats.overruns += 1
        # next deadline: skip the ones already missed entirely
        self._k += 1
        missed = int(late // self.period_s)
        if missed > 0:
            self._k += missed
            self.stats.skipped_deadlines += missed
        return now


class LockstepPacer:
    """Lockstep: the loop runs as fast as the sensor frames arrive; nothing to wait for."""

    lockstep = True

    def __init__(self, period_s: float, clock: Callable[[], float] = time.monotonic) -> None:
        self.period_s = period_s
        self.clock = clock
        self.stats = PacingStats()

    def start(self) -> float:
        return self.clock()

    def wait(self) -> float:
        self.stats.cycles += 1
        return self.clock()
