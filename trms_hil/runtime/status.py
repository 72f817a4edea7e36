"""A live status line for real-time runs (``trms-hil serve``, ``trms-hil demo --realtime``).

One line, redrawn in place at most 4 times a second::

    RUNNING  t 12.34 s  late 0.08 ms (max 3.1, 2 overruns)  pitch +0.198 yaw +0.402 rad
    rx 1234 tx 1234 bad 0 dropped 0

It does not disturb the loop: the loop does nothing for it. A separate thread (rich's
``Live`` refresher) takes a :class:`Snapshot` by reading plain attributes the loop keeps
anyway (the newest sensor frame, the state, the pacer's and the link's counters: every
read is one atomic attribute load) and formats it. It is created before the loop thread
asks for SCHED_FIFO, so it stays SCHED_OTHER. Off when stdout is not a terminal, and
with ``--quiet``.
"""

from __future__ import annotations

import math
import sys
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, TextIO

#: Redraws per second at most.
MAX_RATE_HZ = 4.0


@dataclass(frozen=True, slots=True)
class Snapshot:
    """What the status line shows (SI; formatted in ms and rad)."""

    t_s: float
    state: str
    reason: str
    lateness_s: float
    max_lateness_s: float
    overruns: int
    pitch_rad: float
    yaw_rad: float
    rx_frames: int
    tx_frames: int
    rx_bad: int
    rx_dropped: int


def take_snapshot(loop: Any, pacer: Any, link: Any) -> Snapshot:
    """Read the loop, the pacer and the link without touching them (any thread)."""
    m = loop.last_sensor
    sm = loop.sm
    stats = pacer.stats
    lc = link.counters
    sc = link.seq_counters
    t_prev = loop._t_prev
    t0 = loop._t0
    t_s = 0.0 if t_prev is None or t0 is None else t_prev - t0
    return Snapshot(
        t_s=t_s,
        state=sm.state.name,
        reason=sm.reason.name,
        lateness_s=stats.last_lateness_s,
        max_lateness_s=stats.max_lateness_s,
        overruns=stats.overruns,
        pitch_rad=math.nan if m is None else m.pitch_rad,
        yaw_rad=math.nan if m is None else m.yaw_rad,
        rx_frames=lc.rx_frames,
        tx_frames=lc.tx_frames,
        rx_bad=link.bad_frames(),
        rx_dropped=sc.duplicates + sc.stale + sc.seq_jumps + lc.budget_dropped,
    )


_STYLE = {"DISARMED": "yellow", "ARMED": "cyan", "RUNNING": "bold green", "FAILSAFE": "bold red"}


def render_text(s: Snapshot) -> str:
    """The status line as plain text (what :func:`render` styles)."""
    state = s.state if s.reason == "NONE" else f"{s.state} {s.reason}"
    return (
        f"{state:<8}  t {s.t_s:7.2f} s  late {s.lateness_s * 1e3:5.2f} ms "
        f"(max {s.max_lateness_s * 1e3:.1f}, {s.overruns} overruns)  "
        f"pitch {s.pitch_rad:+.3f} yaw {s.yaw_rad:+.3f} rad  "
        f"rx {s.rx_frames} tx {s.tx_frames} bad {s.rx_bad} dropped {s.rx_dropped}"
    )


def render(s: Snapshot) -> Any:
    """The status line as a rich ``Text`` (the state coloured)."""
    from rich.text import Text

    text = Text(render_text(s), no_wrap=True, overflow="ellipsis")
    n = len(s.state if s.reason == "NONE" else f"{s.state} {s.reason}")
    text.stylize(_STYLE.get(s.state, ""), 0, n)
    return text


class StatusLine:
    """The live line, drawn by rich's refresh thread from :func:`take_snapshot`.

    Parameters
    ----------
    snapshot : callable
        Returns a :class:`Snapshot` (called from the refresh thread only).
    rate_hz : float
        Redraws per second (at most :data:`MAX_RATE_HZ`).
    file : text stream
        Where to draw (default stdout); nothing is drawn unless it is a terminal.
    """

    def __init__(self, snapshot: Callable[[], Snapshot], *, rate_hz: float = MAX_RATE_HZ,
                 file: TextIO | None = None) -> None:  # fmt: skip
        self.snapshot = snapshot
        self.rate_hz = min(float(rate_hz), MAX_RATE_HZ)
        self.file = file if file is not None else sys.stdout
        self._live: Any = None

    @staticmethod
    def wanted(quiet: bool, file: TextIO | None = None) -> bool:
        """A status line is drawn unless ``quiet`` or the stream is not a terminal."""
        f = file if file is not None else sys.stdout
        try:
            return not quiet and f.isatty()
        except (AttributeError, ValueError):  # closed or replaced streams
            return False

    def _renderable(self) -> Any:
        try:
            return render(self.snapshot())
        except Exception as exc:  # never let a display problem reach the run
            from rich.text import Text

            return Text(f"(status unavailable: {exc})")

    def start(self) -> StatusLine:
        """Start drawing (its thread is created here, with this thread's policy)."""
        from rich.console import Console
        from rich.live import Live

        console = Console(file=self.file, highlight=False)
        self._live = Live(get_renderable=self._renderable, console=console,
                          refresh_per_second=self.rate_hz, transient=False,
                          redirect_stdout=True, redirect_stderr=True)  # fmt: skip
        self._live.start()
        return self

    def stop(self) -> None:
        """Draw the last line and stop (idempotent)."""
        live, self._live = self._live, None
        if live is not None:
            live.stop()

    def __enter__(self) -> StatusLine:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()
