"""Sequence and clock tracking of one incoming frame stream, which no single frame can poison.

The service tracks the rig's sensor stream (``seq`` and ``rig_time_us``), a real-time rig
tracks the host's actuator stream (``seq`` only). A frame is *in sequence* when its
sequence number is ahead of the last accepted one by 1 .. ``window`` (modulo 2**32, so a
32-bit wrap is just the next frame) and, when the stream carries a clock, its time is
ahead by more than 0 and at most ``max_step_us``. Everything else is counted and dropped:

- ``duplicates``: the same sequence number again (a resend);
- ``stale``: behind the last accepted one (by at most ``window``, its clock not ahead)
  while the stream is alive: reordered or replayed;
- ``seq_jumps``: far ahead or far behind, or a clock that stands still, runs backwards or
  leaps; such a frame starts a *candidate* stream.

A candidate replaces the stream (``resyncs``; a restart of the sender such as a rig reboot
or a new host process, or a genuine clock jump) only when

- ``confirm`` frames in sequence with each other (the first one included) arrived while
  the old stream was silent, or
- the old stream has been silent for ``quiet_s`` and the candidate is heard again (a
  lockstep rig that restarted resends its first sample instead of sending more).

A candidate that confirms while the old stream keeps arriving is a second live sender
(``stream_conflicts``) and is dropped: that is the only way to see a second rig on a bus
without addresses (CAN). So one bad frame, however far off its numbers, never becomes the
stream, and the genuine frames after it are never judged against it.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

MASK32 = 0xFFFFFFFF
HALF32 = 0x80000000

#: Defaults: a gap of up to 1000 frames (1 s at 1 kHz) is a loss, not a jump.
DEFAULT_WINDOW = 1000
#: A clock step beyond 10 s between two frames is a jump (a drop-out is shorter).
DEFAULT_MAX_STEP_US = 10_000_000
DEFAULT_CONFIRM = 3
DEFAULT_QUIET_S = 0.5


@dataclass
class SequenceCounters:
    """What a :class:`SequenceTracker` counted (all cumulative)."""

    accepted: int = 0
    duplicates: int = 0
    stale: int = 0
    seq_gaps: int = 0
    seq_jumps: int = 0
    resyncs: int = 0
    stream_conflicts: int = 0


class SequenceTracker:
    """Decide, frame by frame, whether a frame continues the stream (see the module doc).

    Parameters
    ----------
    window : int
        Largest forward step of the sequence number that is a loss (1..2**31-1).
    max_step_us : int
        Largest forward step of the clock (µs) between two accepted frames.
    confirm : int
        Frames in sequence that confirm a candidate stream (>= 2).
    quiet_s : float
        Silence of the stream after which a candidate heard again replaces it.
    clock : callable
        Monotonic clock in s (injected in tests).
    counters : SequenceCounters, optional
        Where to count (a link shares its own).
    """

    __slots__ = (
        "_cand_main",
        "_cand_n",
        "_cand_seq",
        "_cand_t",
        "_last_heard",
        "_seq",
        "_t",
        "clock",
        "confirm",
        "counters",
        "max_step_us",
        "quiet_s",
        "window",
    )

    def __init__(
        self,
        *,
        window: int = DEFAULT_WINDOW,
        max_step_us: int = DEFAULT_MAX_STEP_US,
        confirm: int = DEFAULT_CONFIRM,
        quiet_s: float = DEFAULT_QUIET_S,
        clock: Callable[[], float] = time.monotonic,
        counters: SequenceCounters | None = None,
    ) -> None:
        if not 1 <= window < HALF32:
            raise ValueError(f"window {window!r} not in 1..2**31-1")
        if confirm < 2:
            raise ValueError(f"confirm {confirm!r} must be >= 2")
        self.window = window
        self.max_step_us = max_step_us
        self.confirm = confirm
        self.quiet_s = quiet_s
        self.clock = clock
        self.counters = counters if counters is not None else SequenceCounters()
        self._seq: int | None = None
        self._t: int | None = None
        self._last_heard = 0.0
        self._cand_seq: int | None = None
        self._cand_t: int | None = None
        self._cand_n = 0
        self._cand_main = False

    def reset(self) -> None:
        """Forget the stream (a new peer): the next frame is accepted as its first."""
        self._seq = None
        self._t = None
        self._cand_seq = None

    @property
    def last_seq(self) -> int | None:
        """Sequence number of the last accepted frame (None before the first)."""
        return self._seq

    def _follows(self, seq: int, t: int | None, ref_seq: int, ref_t: int | None) -> bool:
        d = (seq - ref_seq) & MASK32
        if not 0 < d <= self.window:
            return False
        if t is None or ref_t is None:
            return True
        dt = t - ref_t
        return 0 < dt <= self.max_step_us

    def admit(self, seq: int, t_us: int | None = None, now: float | None = None) -> bool:
        """Whether the frame ``(seq, t_us)`` continues the stream; counts what it is not.

        ``now``: the clock's time, if the caller has just read it (saves a read).
        """
        last = self._seq
        if last is not None and self._cand_seq is None and (seq - last) & MASK32 == 1:
            # the common case, the next frame and no candidate stream: _follows and _take
            # inlined (a lockstep step's every frame comes this way)
            t = self._t
            if t_us is None or t is None or 0 < t_us - t <= self.max_step_us:
                self._seq = seq
                self._t = t_us
                self._last_heard = self.clock() if now is None else now
                self.counters.accepted += 1
                return True
        c = self.counters
        if last is None:
            self._take(seq, t_us)
            return True
        if self._follows(seq, t_us, last, self._t):
            gap = ((seq - last) & MASK32) - 1
            if gap:
                c.seq_gaps += gap
            if self._cand_seq is not None:
                self._cand_main = True
            self._take(seq, t_us, new_stream=False)
            return True
        d = (seq - last) & MASK32
        if d == 0:
            c.duplicates += 1
            return False
        if (
            d >= HALF32
            and (MASK32 + 1 - d) <= self.window
            and (t_us is None or self._t is None or t_us <= self._t)
            and self.clock() - self._last_heard < self.quiet_s
        ):
            # behind, and the stream is alive: reordered or replayed
            c.stale += 1
            return False
        return self._candidate(seq, t_us)

    def _candidate(self, seq: int, t_us: int | None) -> bool:
        c = self.counters
        now = self.clock()
        cs = self._cand_seq
        if cs is not None and (seq == cs or self._follows(seq, t_us, cs, self._cand_t)):
            if seq != cs:
                self._cand_n += 1
            quiet = now - self._last_heard >= self.quiet_s
            if self._cand_n >= self.confirm or quiet:
                if self._cand_main and not quiet:
                    c.stream_conflicts += 1
                    self._cand_seq = None
                    c.seq_jumps += 1
                    return False
                c.resyncs += 1
                self._take(seq, t_us)
                return True
            self._cand_seq, self._cand_t = seq, t_us
            c.seq_jumps += 1
            return False
        self._cand_seq, self._cand_t, self._cand_n, self._cand_main = seq, t_us, 1, False
        c.seq_jumps += 1
        return False

    def _take(self, seq: int, t_us: int | None, *, new_stream: bool = True) -> None:
        self._seq = seq
        self._t = t_us
        if new_stream:
            self._cand_seq = None
        self._last_heard = self.clock()
        self.counters.accepted += 1
