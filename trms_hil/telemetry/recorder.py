"""The recorder: O(1) row hand-off from the loop, a writer thread fanning out to sinks.

The loop thread calls :meth:`Recorder.record` once per cycle with a row tuple laid out as
the recorder's :class:`~trms_hil.telemetry.schema.TelemetrySchema`. ``record`` appends
the tuple to a bounded :class:`collections.deque` (one ``len`` and one ``append``: no
I/O, no allocation beyond the caller's tuple, lock-free for one producer and one
consumer under the GIL). When the queue is full the row is dropped and counted: the
newest row is dropped rather than the oldest, so the archive has no silent holes before
the drop counter starts.

A writer thread drains the queue every ``flush_period_s`` (default 50 ms, at most 100 ms),
converts the batch to typed numpy columns and hands it to every sink. It does so right
after the loop's next :meth:`Recorder.record`, i.e. after a cycle's write, in the slack
before the loop's next deadline: the conversion holds the GIL, and while it ran into the
loop's wake-up, the loop waited for the GIL and started late. A batch costs ~0.2 ms when
the caches are warm but ~0.9 ms right after the writer's 50 ms sleep (measured on the
2-core VM: 26 columns, 50 rows), more than a 1 kHz loop's slack, so the flush is done in
steps of at most ~0.2 ms (a few columns each; the archive serialises in three) and, when
the loop tells when it next wakes (:attr:`Recorder.loop_idle_s`, set by the real-time
service), a step only starts with at least ``step_guard_s`` (0.4 ms) of that slack left; otherwise
the writer waits for the end of the loop's next cycle. When the loop records nothing for
another period (it stopped, or is stalled) the writer drains anyway. A sink has

    sink.write_batch(columns: dict[str, np.ndarray]) -> None
    sink.write_batch_steps(columns) -> Iterator[None]    (optional: the same write, in
                                                          steps; the writer may pause at
                                                          each yield)
    sink.write_events(events: list[Event]) -> None
    sink.write_summary(stats: RecorderStats) -> None     (optional, once, before close)
    sink.close() -> None

A failing sink is counted (``sink_errors``), reported at once through ``on_error`` (the
service prints it and tells the ground station) and the others keep receiving data; a
sink that failed :data:`MAX_SINK_FAILURES` times in a row is detached, except the
*primary* one (``sink.primary``, the archive: the source of truth), which is tried again
with every batch (a full disk may free up). ``rows_written`` counts the rows the primary
sink reports as stored (``sink.rows_written``), not the rows handed to it.
"""

from __future__ import annotations

import threading
from collections import deque
from collections.abc import Callable, Generator, Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from trms_hil.telemetry.schema import LOOP_SCHEMA, TelemetrySchema

__all__ = ["Event", "Recorder", "RecorderStats", "Sink"]

#: consecutive failures after which a sink is detached
MAX_SINK_FAILURES = 5
#: columns converted per step of a flush (~7 us each when cold: a step stays ~0.1 ms)
CONVERT_CHUNK = 13
#: a flush step starts only with this much of the loop's slack left (the longest step,
#: the archive's serialisation, takes ~0.2 ms cold, but 1 % of the steps took 0.3-0.37 ms
#: in 1 kHz runs on the 2-core VM; the loop also spins its last 0.2 ms)
DEFAULT_STEP_GUARD_S = 4e-4
_CONVERSION_ERRORS = (ValueError, TypeError, OverflowError)


@dataclass(frozen=True)
class Event:
    """One event: state change, failsafe reason, operator command ..."""

    t_s: float
    kind: str
    text: str


class Sink(Protocol):
    """What the writer thread calls; all calls come from one thread."""

    def write_batch(self, columns: dict[str, np.ndarray]) -> None: ...

    def write_events(self, events: list[Event]) -> None: ...

    def close(self) -> None: ...


@dataclass(frozen=True)
class RecorderStats:
    """Counters of a recorder (a snapshot).

    Attributes
    ----------
    rows_recorded : int
        Rows accepted by :meth:`Recorder.record`.
    rows_dropped : int
        Rows refused because the queue was full.
    rows_written : int
        Rows that reached the archive file (the primary sink's count; without one, rows
        handed to the sinks).
    rows_lost : int
        Rows handed to the archive whose write failed (a full disk ...).
    rows_bad : int
        Rows dropped by the writer because they did not fit the schema.
    events_recorded, events_dropped : int
        The same for the event stream.
    batches : int
        Batches handed to the sinks.
    sink_errors : int
        Exceptions raised by sinks (all sinks together).
    last_sink_error : str
        The last of them, one line ("" if none).
    max_queue_depth : int
        Largest queue length seen by the writer when it drained.
    capacity : int
        Queue capacity in rows.
    viewer : dict or None
        The live viewer, when one was asked for (a sink's ``viewer_report()``: mode, URL,
        web URL, error, notes such as a fallback from spawn to web).
    """

    rows_recorded: int
    rows_dropped: int
    rows_written: int
    rows_lost: int
    rows_bad: int
    events_recorded: int
    events_dropped: int
    batches: int
    sink_errors: int
    last_sink_error: str
    max_queue_depth: int
    capacity: int
    viewer: dict[str, Any] | None = None

    def to_json(self) -> dict[str, Any]:
        """The counters as a JSON-ready dict."""
        return dict(self.__dict__)


class Recorder:
    """Bounded row queue plus a writer thread.

    Parameters
    ----------
    schema : TelemetrySchema
        Row layout (default :data:`LOOP_SCHEMA`).
    sinks : sequence of Sink
        Receivers of the batches (archive, rerun ...). The recorder closes them.
    capacity : int
        Queue capacity in rows (default 65536: 65 s at 1 kHz).
    flush_period_s : float
        Writer wake-up period, 0 < period <= 0.1 s.
    start : bool
        Start the writer thread now (False: call :meth:`flush` yourself, e.g. in tests
        and lockstep runs that want determinism).
    on_error : callable, optional
        Called (from the writer thread) with a one-line message for every sink failure.
    loop_idle_s : callable, optional
        Returns the seconds until the loop thread next runs (its next wake-up; None: not
        known, every flush runs straight through). Also an attribute: the real-time
        service sets it to its pacer's :meth:`~trms_hil.runtime.pacing.RealTimePacer.idle_s`
        for the run.
    step_guard_s : float
        A flush step starts only with at least this much of ``loop_idle_s`` left.

    Examples
    --------
    >>> with Recorder(LOOP_SCHEMA, [sink]) as rec:        # doctest: +SKIP
    ...     rec.record(row)
    """

    def __init__(
        self,
        schema: TelemetrySchema = LOOP_SCHEMA,
        sinks: Sequence[Sink] = (),
        *,
        capacity: int = 65536,
        event_capacity: int = 4096,
        flush_period_s: float = 0.05,
        start: bool = True,
        on_error: Callable[[str], None] | None = None,
        loop_idle_s: Callable[[], float] | None = None,
        step_guard_s: float = DEFAULT_STEP_GUARD_S,
    ) -> None:
        if capacity < 1 or event_capacity < 1:
            raise ValueError("capacity must be >= 1")
        if not 0.0 < flush_period_s <= 0.1:
            raise ValueError(f"flush_period_s must be in (0, 0.1], got {flush_period_s}")
        self.schema = schema
        self.on_error = on_error
        self.loop_idle_s = loop_idle_s
        self.step_guard_s = step_guard_s
        #: flush steps that waited for the end of a loop cycle (the loop was about to wake)
        self.steps_deferred = 0
        self._sinks: list[Sink] = list(sinks)
        self._primary = next((k for k in self._sinks if getattr(k, "primary", False)), None)
        self._failures = [0] * len(self._sinks)
        self._capacity = capacity
        self._event_capacity = event_capacity
        self._flush_period_s = flush_period_s
        self._rows: deque[tuple[Any, ...]] = deque()
        self._events: deque[Event] = deque()
        # producer-side counters (only the loop thread writes them)
        self._recorded = 0
        self._dropped = 0
        self._events_recorded = 0
        self._events_dropped = 0
        # consumer-side counters (only under _drain_lock)
        self._written = 0
        self._bad = 0
        self._batches = 0
        self._sink_errors = 0
        self._last_error = ""
        self._max_depth = 0
        self._drain_lock = threading.Lock()
        self._event_lock = threading.Lock()
        self._stop = threading.Event()
        # the writer's period has passed: the next record() wakes it (see _run)
        self._due = False
        self._kick = threading.Event()
        self._closed = False
        self._thread: threading.Thread | None = None
        if start:
            self._thread = threading.Thread(
                target=self._run, name="trms-telemetry-writer", daemon=True
            )
            self._thread.start()

    # ---------------------------------------------------------------- producer side
    def record(self, row: tuple[Any, ...]) -> bool:
        """Queue one row (loop thread; O(1), no I/O).

        Returns
        -------
        bool
            False if the queue was full and the row was dropped (counted).
        """
        rows = self._rows
        if len(rows) >= self._capacity:
            self._dropped += 1
            return False
        rows.append(row)
        self._recorded += 1
        if self._due:  # the writer waits for this: it drains now, in the cycle's slack
            self._due = False
            self._kick.set()
        return True

    def record_event(self, t_s: float, kind: str, text: str = "") -> bool:
        """Queue one event (any thread; events are rare, so this one takes a lock).

        Conventional kinds: ``state`` (state machine transition), ``failsafe`` (reason),
        ``operator`` (arm/disarm/command), ``link`` (connect, timeout), ``error``.
        """
        with self._event_lock:
            if len(self._events) >= self._event_capacity:
                self._events_dropped += 1
                return False
            self._events.append(Event(float(t_s), str(kind), str(text)))
            self._events_recorded += 1
            return True

    # ---------------------------------------------------------------- consumer side
    def _run(self) -> None:
        period = self._flush_period_s
        stop = self._stop
        while not stop.wait(period):
            # wait for the loop's next row (the end of a cycle), at most another period
            self._next_cycle(period)
            try:
                with self._drain_lock:
                    gated = True
                    for _ in self._flush_steps():
                        # closing (no more cycles to wait for): the rest straight through
                        if gated and not stop.is_set() and not self._slack_left():
                            self.steps_deferred += 1
                            # no cycle within a period: the loop stalled or stopped, go on
                            gated = self._next_cycle(period)
            except Exception as exc:  # the writer thread must survive anything
                self._note_error("flush", exc)

    def _next_cycle(self, timeout_s: float) -> bool:
        """Wait for the loop's next :meth:`record` (the end of a cycle), at most
        ``timeout_s``; returns whether it came."""
        # cleared first: a record() that saw _due just as the previous wait ran out sets
        # the event after that wait, and would end this one at once
        self._kick.clear()
        if self._stop.is_set():  # closing: close()'s own kick may have been cleared
            return False
        self._due = True
        came = self._kick.wait(timeout_s)
        self._due = False
        self._kick.clear()
        return came

    def _slack_left(self) -> bool:
        idle = self.loop_idle_s
        if idle is None:
            return True
        try:
            return idle() >= self.step_guard_s
        except Exception:  # a broken clock must not stop the writer
            return True

    def flush(self) -> int:
        """Drain the queues now and hand everything to the sinks (not from the loop thread).

        Returns
        -------
        int
            Rows written by this call.
        """
        with self._drain_lock:
            steps = self._flush_steps()
            while True:
                try:
                    next(steps)
                except StopIteration as done:
                    return int(done.value)

    def _flush_steps(self) -> Generator[None, None, int]:
        """One flush as steps (the caller holds ``_drain_lock``); returns the rows written."""
        rows = self._rows
        n = len(rows)
        self._max_depth = max(self._max_depth, n)
        batch = [rows.popleft() for _ in range(n)]
        ne = len(self._events)
        events = [self._events.popleft() for _ in range(ne)]
        written = 0
        if batch:
            yield
            cols = yield from self._convert_steps(batch)
            k = len(next(iter(cols.values())))
            if k:
                yield from self._dispatch_steps("write_batch", cols)
                self._written += k
                self._batches += 1
                written = k
        if events:
            yield
            self._dispatch("write_events", events)
        return written

    def _convert_steps(self, batch: list[tuple[Any, ...]]) -> Generator[None, None, dict[str, np.ndarray]]:
        """The batch's columns, in steps of :data:`CONVERT_CHUNK` columns; a batch with a
        row that does not fit is converted row by row."""
        try:
            return (yield from self.schema.rows_to_columns_steps(batch, CONVERT_CHUNK))
        except _CONVERSION_ERRORS:
            return self._convert_row_by_row(batch)

    def _convert_row_by_row(self, batch: list[tuple[Any, ...]]) -> dict[str, np.ndarray]:
        good = []
        for r in batch:
            try:
                self.schema.rows_to_columns([r])
            except _CONVERSION_ERRORS:
                self._bad += 1
            else:
                good.append(r)
        return self.schema.rows_to_columns(good)

    def _dispatch(self, method: str, payload: Any) -> None:
        for _ in self._dispatch_steps(method, payload):
            pass

    def _dispatch_steps(self, method: str, payload: Any) -> Generator[None, None, None]:
        """Hand ``payload`` to every attached sink's ``method``, a step per sink (the sink's
        own steps where it has ``<method>_steps``)."""
        for i, sink in enumerate(self._sinks):
            if self._failures[i] >= MAX_SINK_FAILURES and sink is not self._primary:
                continue
            yield
            try:
                steps = getattr(sink, f"{method}_steps", None)
                if steps is None:
                    getattr(sink, method)(payload)
                else:
                    for _ in steps(payload):
                        yield
            except Exception as exc:  # a broken sink must not stop the others
                self._failures[i] += 1
                self._note_error(f"{type(sink).__name__}.{method}", exc)
            else:
                self._failures[i] = 0

    def _note_error(self, where: str, exc: BaseException) -> None:
        self._sink_errors += 1
        self._last_error = f"{where}: " + (" ".join(str(exc).split()) or type(exc).__name__)
        if self.on_error is not None:
            try:
                self.on_error(self._last_error)
            except Exception:  # a broken reporter must not stop the writer
                pass

    # ---------------------------------------------------------------- lifecycle
    def close(self) -> RecorderStats:
        """Stop the writer, flush everything, close the sinks (idempotent).

        Returns
        -------
        RecorderStats
            The final counters.
        """
        if self._closed:
            return self.stats()
        self._closed = True
        self._stop.set()
        self._kick.set()
        if self._thread is not None:
            self._thread.join()
        try:
            self.flush()
        except Exception as exc:
            self._note_error("flush", exc)
        with self._drain_lock:
            final = self.stats()
            for sink in self._sinks:
                summary = getattr(sink, "write_summary", None)
                try:
                    if summary is not None:
                        summary(final)
                    sink.close()
                except Exception as exc:
                    self._note_error(f"{type(sink).__name__}.close", exc)
        return self.stats()

    def stats(self) -> RecorderStats:
        """A snapshot of the counters."""
        prim = self._primary
        return RecorderStats(
            rows_recorded=self._recorded,
            rows_dropped=self._dropped,
            rows_written=self._written if prim is None else int(getattr(prim, "rows_written", 0)),
            rows_lost=0 if prim is None else int(getattr(prim, "rows_lost", 0)),
            rows_bad=self._bad,
            events_recorded=self._events_recorded,
            events_dropped=self._events_dropped,
            batches=self._batches,
            sink_errors=self._sink_errors,
            last_sink_error=self._last_error,
            max_queue_depth=self._max_depth,
            capacity=self._capacity,
            viewer=self._viewer_report(),
        )

    def _viewer_report(self) -> dict[str, Any] | None:
        for sink in self._sinks:
            report = getattr(sink, "viewer_report", None)
            if report is not None:
                got: dict[str, Any] | None = report()
                if got is not None:
                    return got
        return None

    @property
    def closed(self) -> bool:
        """Whether :meth:`close` was called."""
        return self._closed

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
