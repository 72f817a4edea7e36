"""When a lockstep waiter may poll instead of sleeping in the kernel.

Both ends of a lockstep link wait for each other once per step. On an idle machine the
answer comes within ~100 µs, and sleeping in the kernel costs more than that (an idle
core's wake-up), so a waiter polls for a moment first, yielding the core between polls in
case the peer shares it. On a loaded machine that same yield hands the core to another
process for a whole time slice (ms), and polling makes every step slower instead of
faster: there a waiter must sleep in the kernel, where a wake-up is quick (the core is
awake) and the scheduler favours the woken task.

:class:`SpinPolicy` tells the two cases apart by the yield itself: a yield that comes back
at once found nobody else waiting for the core; one that took longer than
``contended_s`` ran somebody else. After such a yield the waiter stops polling for this
wait and the next ``backoff_s`` of waits (then it tries again). Measured in
``tools/bench_wire.py`` (``udp_lockstep_roundtrips_per_s_*``).
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable

#: A yield that took longer than this ran another task: the machine is contended. Off by
#: default (infinite): a yield cannot tell the peer (which the yield is for, when both
#: share a core) from a stranger; with 20 µs, measured on a quiet 2-core machine, the
#: peer's own turns backed the waiters off and the lockstep demo ran at 0.43x.
DEFAULT_CONTENDED_S = float("inf")
#: After a contended yield, sleep in the kernel (no polling) for this long.
DEFAULT_BACKOFF_S = 0.05


class SpinPolicy:
    """Polling budget of one waiter (see the module docstring).

    Parameters
    ----------
    spin_s : float
        Poll at most this long per wait before sleeping in the kernel (0: never poll).
    contended_s : float
        A yield longer than this means another task wanted the core.
    backoff_s : float
        After a contended yield, no polling for this long.
    clock : callable
        Monotonic clock in s (injected in tests).
    yield_ : callable
        Gives up the core (default :func:`os.sched_yield`; injected in tests).

    Attributes
    ----------
    contended : int
        Yields that ran another task (each started a back-off).
    """

    __slots__ = ("_quiet_at", "backoff_s", "clock", "contended", "contended_s", "spin_s",
                 "yield_")  # fmt: skip

    def __init__(
        self,
        spin_s: float,
        *,
        contended_s: float = DEFAULT_CONTENDED_S,
        backoff_s: float = DEFAULT_BACKOFF_S,
        clock: Callable[[], float] = time.perf_counter,
        yield_: Callable[[], None] = os.sched_yield,
    ) -> None:
        if not spin_s >= 0.0:
            raise ValueError(f"spin_s must be >= 0, got {spin_s!r}")
        self.spin_s = spin_s
        self.contended_s = contended_s
        self.backoff_s = backoff_s
        self.clock = clock
        self.yield_ = yield_
        self.contended = 0
        self._quiet_at = -float("inf")

    def until(self, now: float) -> float:
        """When a wait starting at ``now`` stops polling (``now``: no polling at all)."""
        if self.spin_s <= 0.0 or now < self._quiet_at:
            return now
        return now + self.spin_s

    def pause(self) -> bool:
        """Yield the core between two polls; False if the yield ran another task (stop
        polling: sleep in the kernel for the rest of this wait)."""
        clock = self.clock
        t = clock()
        self.yield_()
        if clock() - t > self.contended_s:
            self.contended += 1
            self._quiet_at = t + self.backoff_s
            return False
        return True
