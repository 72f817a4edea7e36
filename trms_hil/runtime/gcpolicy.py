"""Python's cyclic garbage collector run at a fixed point of the cycle.

Left automatic, a collection runs at whichever allocation crosses the threshold: about one
cycle in 70 of the lockstep demo, anywhere in it (a young-generation pass of 30-80 µs in
the decode-to-encode window, a middle-generation one of up to ~1 ms). During a run the
service switches the automatic collector off and calls :meth:`CycleCollector.poll`
right after a cycle's write (the slack before the next deadline; in lockstep, while the
rig computes its answer), which collects with the same schedule as CPython's automatic
one (generation 0 when its allocation count reaches the first threshold, generation 1
every ``threshold1``-th time, generation 2 every ``threshold2``-th time of those), so
garbage is bounded as before. :meth:`close` switches the automatic collector back on.
"""

from __future__ import annotations

import gc
from collections.abc import Callable

__all__ = ["CycleCollector"]


class CycleCollector:
    """Collect at :meth:`poll` only (see the module docstring).

    Parameters
    ----------
    get_count, collect, thresholds
        ``gc.get_count``, ``gc.collect`` and ``gc.get_threshold()`` (injected in tests).
    disable, enable
        ``gc.disable`` and ``gc.enable``.
    """

    def __init__(
        self,
        *,
        get_count: Callable[[], tuple[int, int, int]] = gc.get_count,
        collect: Callable[[int], int] = gc.collect,
        thresholds: tuple[int, int, int] | None = None,
        disable: Callable[[], None] = gc.disable,
        enable: Callable[[], None] = gc.enable,
    ) -> None:
        t0, t1, t2 = gc.get_threshold() if thresholds is None else thresholds
        self._t0 = max(1, t0)
        self._t1 = max(1, t1)
        self._t2 = max(1, t2)
        self._get_count = get_count
        self._collect = collect
        self._enable = enable
        self._n0 = 0  # young collections since the last middle one
        self._n1 = 0  # middle collections since the last full one
        #: collections done, per generation
        self.collections = [0, 0, 0]
        self._was_enabled = gc.isenabled()
        self._closed = False
        disable()

    def poll(self) -> None:
        """Collect if the young generation's allocation count reached its threshold."""
        if self._get_count()[0] < self._t0:
            return
        gen = 0
        self._n0 += 1
        if self._n0 >= self._t1:
            self._n0 = 0
            gen = 1
            self._n1 += 1
            if self._n1 >= self._t2:
                self._n1 = 0
                gen = 2
        self._collect(gen)
        self.collections[gen] += 1

    def close(self) -> None:
        """Switch the automatic collector back on (if it was on; idempotent)."""
        if not self._closed:
            self._closed = True
            if self._was_enabled:
                self._enable()
