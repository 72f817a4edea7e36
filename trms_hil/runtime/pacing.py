"""Clocks and pacing policies, kept apart from the loop (as ros2_control does).

A pacer owns *when* a cycle runs and what it reads: :meth:`next_cycle` returns a
:class:`Tick` (the cycle's loop time and the frames the link delivered), or None when the
rig is gone. The service runner is the same for both policies::

    tick = pacer.next_cycle(link)
    loop.ingest(tick.frames); loop.cycle(tick.now_s, tick.t_read)

- :class:`RealTimePacer`: absolute deadlines ``t0 + k*period`` on a monotonic clock; a
  cycle that starts after its deadline has passed by more than ``overrun_tolerance``
  counts as an overrun, and deadlines that were missed entirely are skipped (never
  bunched up). It reads whatever arrived, without blocking.
- :class:`LockstepPacer`: the rig's sensor frame is the clock (the virtual rig advances one
  period per actuator frame, as PX4 lockstep does). A cycle runs only on a *new* sensor
  frame; the loop time is the rig time (kept monotone through a rig restart). While
  waiting, a resend of the sample already answered (our answer was lost) or a timeout
  makes the pacer send the last actuator frame again; a rig silent for ``silent_s`` ends
  the run (None).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from firmware_iface.frames import SensorFrame
from firmware_iface.link.spin import SpinPolicy


@dataclass
class PacingStats:
    """What a pacer counted."""

    cycles: int = 0
    overruns: int = 0
    skipped_deadlines: int = 0
    max_lateness_s: float = 0.0
    #: the last cycle's lateness (the status line shows it)
    last_lateness_s: float = 0.0
    lockstep_resends: int = 0
    clock_restarts: int = 0
    #: lockstep: waits that stopped polling because the core was wanted by another
    #: task (:class:`~firmware_iface.link.spin.SpinPolicy`)
    spin_backoffs: int = 0
    #: lockstep: wall time the first cycle waited for the rig's first sample (a rig
    #: process starting up), part of the run's wall time
    first_sample_wait_s: float = 0.0


@dataclass(frozen=True, slots=True)
class Tick:
    """One cycle's start: loop time, the frames read, and when they were read.

    Attributes
    ----------
    now_s : float
        Loop time of the cycle (s since the pacer's start; the rig's clock in lockstep).
    frames : list
        What the link delivered for this cycle.
    t_read : float
        ``time.perf_counter()`` when the frames were read (start of the compute time).
    """

    now_s: float
    frames: list[Any]
    t_read: float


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

    def idle_s(self) -> float:
        """Seconds until the loop thread wakes for its next deadline (the spin included;
        negative when it is due or late). Safe to call from another thread: the
        recorder's writer uses it to keep its GIL-holding steps out of the loop's way."""
        t0 = self._t0
        if t0 is None:
            return math.inf
        return t0 + self._k * self.period_s - self.spin_s - self.clock()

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
        st = self.stats
        st.cycles += 1
        st.last_lateness_s = late
        if late > st.max_lateness_s:
            st.max_lateness_s = late
        if late > self.tolerance_s:
            st.overruns += 1
        # next deadline: skip the ones already missed entirely
        self._k += 1
        missed = int(late // self.period_s)
        if missed > 0:
            self._k += missed
            self.stats.skipped_deadlines += missed
        return now

    def next_cycle(self, link: Any) -> Tick:
        """Wait for the next deadline, then take what the link has (never blocks on it)."""
        now = self.wait()
        if self._t0 is None:  # pragma: no cover - wait() starts the pacer
            self._t0 = now
        link.begin_cycle()
        frames = link.recv(0.0)
        return Tick(now - self._t0, frames, time.perf_counter())


class LockstepPacer:
    """Lockstep: a cycle per new sensor frame; the rig's clock is the loop's clock.

    Parameters
    ----------
    period_s : float
        Nominal period (the loop time advances by it through a rig restart).
    resend : callable
        Sends the last actuator frame again (the rig advances only on it).
    timeout_s : float
        Wall time to wait for the rig's answer before resending (default 1 s).
    spin_s : float
        Poll without blocking at most this long before sleeping in the transport's wait
        (0: always sleep), and only while the machine is not contended
        (:class:`~firmware_iface.link.spin.SpinPolicy`; see ``docs/service.md``).
    silent_s : float
        The rig is gone when nothing new came for this long (default ``2 * timeout_s``).
    startup_s : float
        How long to wait for the rig's first sample (default 30 s).
    idle : callable, optional
        Called at least every ``idle_period_s`` while waiting (the runner's heartbeats).
    clock : callable
        Wall clock (default :func:`time.perf_counter`).
    """

    lockstep = True

    def __init__(
        self,
        period_s: float,
        resend: Callable[[], object] | None = None,
        *,
        timeout_s: float = 1.0,
        spin_s: float = 0.002,
        silent_s: float | None = None,
        startup_s: float = 30.0,
        idle: Callable[[], object] | None = None,
        idle_period_s: float = 0.1,
        clock: Callable[[], float] = time.perf_counter,
    ) -> None:
        if not (period_s > 0 and math.isfinite(period_s)):
            raise ValueError(f"period_s must be > 0, got {period_s!r}")
        self.period_s = period_s
        self.resend = resend
        self.timeout_s = timeout_s
        self.spin_s = spin_s
        self.silent_s = 2.0 * timeout_s if silent_s is None else silent_s
        self.startup_s = startup_s
        self.idle = idle
        self.idle_period_s = idle_period_s
        self.clock = clock
        self.spin = SpinPolicy(spin_s, clock=clock)
        self.stats = PacingStats()
        self._offset_s = 0.0
        self._last_s: float | None = None

    def start(self) -> float:
        return self.clock()

    def _now_s(self, f: SensorFrame) -> float:
        t = f.rig_time_us * 1e-6 + self._offset_s
        last = self._last_s
        if last is not None and t <= last:
            # the rig's clock restarted (a reboot resynchronised by the link): keep the
            # loop's clock monotone, one period on
            self._offset_s += last + self.period_s - t
            t = last + self.period_s
            self.stats.clock_restarts += 1
        self._last_s = t
        return t

    def _resend(self) -> None:
        if self.resend is not None:
            self.resend()
            self.stats.lockstep_resends += 1

    def next_cycle(self, link: Any) -> Tick | None:
        """Wait for the rig's next sample; None if the rig stayed silent ``silent_s``."""
        clock = self.clock
        start = now = clock()
        deadline = now + self.timeout_s
        spin = self.spin
        spin_until = spin.until(now)
        seq = link.seq_counters
        dups = seq.duplicates
        got: list[Any] = []
        idle = self.idle
        resent_on_dup = False
        waiting = link.input_waiting
        while True:
            spinning = now < spin_until
            if spinning and now < deadline and not waiting():
                # nothing queued: one poll of the sockets (an empty read costs more)
                if not spin.pause():  # the core is wanted: sleep from now on
                    spin_until = now
                    self.stats.spin_backoffs += 1
                now = clock()
                continue
            # the read budget is per read here: a wait can be long (a rig restarting),
            # and a budget spent on the rig's repeats must not hide its next sample
            link.begin_cycle()
            if spinning:
                wait = 0.0
            elif idle is not None:
                idle()
                wait = max(0.0, min(deadline - now, self.idle_period_s))
            else:
                wait = max(0.0, deadline - now)
            frames = link.recv(wait)
            if frames:
                got.extend(frames)
                for f in reversed(frames):
                    if type(f) is SensorFrame:
                        st = self.stats
                        if st.cycles == 0:
                            st.first_sample_wait_s = clock() - start
                        st.cycles += 1
                        return Tick(self._now_s(f), got, time.perf_counter())
            elif spinning and not spin.pause():  # the core is wanted: sleep from now on
                spin_until = now
                self.stats.spin_backoffs += 1
            now = clock()
            if seq.duplicates != dups:
                # the rig repeated the sample we answered: our answer was lost. Once per
                # cycle: with a slow link both ends would otherwise echo each other
                dups = seq.duplicates
                if not resent_on_dup:
                    resent_on_dup = True
                    self._resend()
            if now >= deadline:
                if now - start >= (self.silent_s if self._last_s is not None else self.startup_s):
                    return None
                self._resend()
                deadline = now + self.timeout_s
