"""The HIL service: configuration, wiring of link, loop, pacing, telemetry and ground station.

:func:`run_service` runs until the scenario's duration is over, the stop event is set, or
SIGINT/SIGTERM arrives; then it sends the safe command, disarms the rig, flushes
telemetry, writes ``summary.json`` and returns a :class:`RunSummary`.
"""

from __future__ import annotations

import gc
import json
import math
import signal
import sys
import threading
import time
from collections import deque
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from firmware_iface.frames import ArmCommand, NodeState, SensorFrame
from sim.realtime import Privileges, acquire
from trms_hil.core.errors import LinkError
from trms_hil.links.base import Link
from trms_hil.runtime.config import (  # re-exported: the configuration's names live there
    PACINGS as PACINGS,
)
from trms_hil.runtime.config import SECTIONS as SECTIONS
from trms_hil.runtime.config import ActuatorsSection as ActuatorsSection
from trms_hil.runtime.config import GcsSection as GcsSection
from trms_hil.runtime.config import LinkSection as LinkSection
from trms_hil.runtime.config import LoopSection as LoopSection
from trms_hil.runtime.config import ServiceConfig as ServiceConfig
from trms_hil.runtime.config import TelemetrySection as TelemetrySection
from trms_hil.runtime.config import load_service_config as load_service_config
from trms_hil.runtime.config import parse_service_config as parse_service_config
from trms_hil.runtime.gcpolicy import CycleCollector
from trms_hil.runtime.loop import ServiceLoop
from trms_hil.runtime.pacing import LockstepPacer, RealTimePacer
from trms_hil.runtime.state import State
from trms_hil.telemetry.rundir import RunDir, RunDirError

#: The interpreter's GIL switch interval during real-time runs (see run_service).
REALTIME_SWITCH_INTERVAL_S = 5e-5

# ------------------------------------------------------------------ running
@dataclass
class RunSummary:
    """What a run did; also written as ``summary.json``.

    ``telemetry_errors`` lists the archive's write failures (one line each, at most the
    first 20); a run with any is not a complete record (``trms-hil serve``/``demo`` exit
    with code 4).
    """

    run_dir: str
    wall_s: float
    sim_s: float
    cycles: int
    final_state: str
    failsafe_reason: str
    transitions: list[dict[str, Any]]
    counters: dict[str, Any]
    exit_reason: str
    telemetry_errors: list[str] = field(default_factory=list)
    #: every arm request's outcome, in order: ``{"t_s", "accepted", "why"}`` (an ARM the
    #: rig did not confirm in time is ``accepted: false, why: "rig not ready within 3 s"``)
    arm_results: list[dict[str, Any]] = field(default_factory=list)
    #: real time: what was asked for and granted (sim.realtime.Privileges), and
    #: ``"text"``, the one line of :meth:`realtime_text`; empty in lockstep
    realtime: dict[str, Any] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        return asdict(self)

    def realtime_text(self) -> str:
        """The end-of-run line of a real-time run ("" in lockstep): what was granted,
        the overruns and the worst lateness."""
        if not self.realtime:
            return ""
        p = self.counters.get("pacing", {})
        return (f"real time: {self.realtime.get('text', '')}; {p.get('overruns', 0)} overruns, "
                f"max lateness {p.get('max_lateness_s', 0.0) * 1e3:.1f} ms")  # fmt: skip


#: Exit code of serve/demo when telemetry could not be written completely.
EXIT_TELEMETRY = 4


class TelemetryAlarm:
    """Telemetry write errors, surfaced at once: a line on stderr (the first one, then at
    most one every ``period_s`` with a count), a STATUSTEXT through the ground station,
    and the list in the summary. ``report`` is called from the recorder's writer thread;
    the loop thread drains the STATUSTEXT queue (a deque: no lock on the loop's side)."""

    def __init__(self, period_s: float = 5.0, clock: Any = time.monotonic,
                 stream: Any = None) -> None:  # fmt: skip
        self.period_s = period_s
        self.clock = clock
        self.stream = stream
        self.errors: list[str] = []
        self.count = 0
        self._next_print = -math.inf
        self._pending: deque[str] = deque(maxlen=8)

    def report(self, message: str) -> None:
        self.count += 1
        if len(self.errors) < 20:
            self.errors.append(message)
        now = self.clock()
        if now >= self._next_print:
            self._next_print = now + self.period_s
            more = f" ({self.count} so far)" if self.count > 1 else ""
            print(f"trms-hil: telemetry write error{more}: {message}; the loop keeps "
                  "controlling, rows are being lost", file=self.stream or sys.stderr, flush=True)  # fmt: skip
            self._pending.append(f"TELEMETRY ERROR: {message}")

    def drain(self, gcs: Any) -> None:
        """Loop thread: send the queued STATUSTEXTs."""
        while self._pending:
            text = self._pending.popleft()
            if gcs is not None:
                gcs.statustext(text, 2)


class _StopFlag:
    """Set by SIGINT/SIGTERM or by the caller."""

    def __init__(self) -> None:
        self.event = threading.Event()
        self.reason = ""

    def set(self, reason: str) -> None:
        if not self.event.is_set():
            self.reason = reason
            self.event.set()


def run_service(
    link: Link,
    loop: ServiceLoop,
    config: ServiceConfig,
    *,
    run_dir: Path | RunDir,
    recorder: Any,
    duration_s: float | None = None,
    arm: bool = True,
    gcs: Any = None,
    stop: threading.Event | None = None,
    install_signals: bool = True,
    alarm: TelemetryAlarm | None = None,
    crash: bool = False,
    status: bool = False,
) -> RunSummary:
    """Run the loop on ``link`` until done; see the module docstring.

    Parameters
    ----------
    duration_s : float or None
        Stop after this much loop time (None: until stopped).
    arm : bool
        Request arming at start (the demo); otherwise wait for a ground-station command.
    crash : bool
        End like a process that died: no safe command, no disarm (fault injection: the
        demo's ``--fault restart``).
    status : bool
        Draw the live status line (:mod:`trms_hil.runtime.status`; the caller decides:
        a terminal, no ``--quiet``).

    In real time the loop thread asks for SCHED_FIFO (``[loop] rt_priority``) and the
    process for locked memory (``[loop] lock_memory``) where permitted; what was granted
    is in the summary (``realtime``); a refusal only means normal priority.
    """
    flag = _StopFlag()
    if stop is not None:

        def _watch(ev: threading.Event = stop) -> None:
            ev.wait()
            flag.set("stopped")

        threading.Thread(target=_watch, daemon=True).start()
    old_handlers: dict[Any, Any] = {}
    if install_signals and threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            old_handlers[sig] = signal.signal(
                sig, lambda s, f: flag.set(signal.Signals(s).name)
            )
    lockstep = config.loop.pacing == "lockstep"
    period = config.period_s
    beats = _HostHeartbeat(link, loop)
    pacer: RealTimePacer | LockstepPacer
    if lockstep:
        pacer = LockstepPacer(period, loop.resend_last, timeout_s=config.loop.lockstep_resend_s,
                              silent_s=2.0 * config.loop.lockstep_timeout_s,
                              spin_s=config.loop.lockstep_spin_s, idle=beats.poll,
                              startup_s=config.loop.startup_timeout_s)  # fmt: skip
    else:
        pacer = RealTimePacer(period)
    loop.set_overrun_source(lambda: pacer.stats.overruns)
    line = None
    if status:  # its thread starts before the loop thread's priority is raised
        from trms_hil.runtime.status import StatusLine, take_snapshot

        line = StatusLine(lambda: take_snapshot(loop, pacer, link)).start()
    arm_results: list[dict[str, Any]] = []
    loop.arm_listeners.append(lambda t, ok, why: arm_results.append(
        {"t_s": round(t, 6), "accepted": ok, "why": why}))  # fmt: skip
    if arm:
        loop.request_arm()
    # Everything allocated so far (libraries, controller, sinks) is long-lived: move it out
    # of the cyclic collector's reach so that a full collection during the run does not
    # walk it (measured: 118 ms stalls at 1 kHz without this).
    gc.collect()
    gc.freeze()
    privileges: Privileges | None = None
    switch_interval = sys.getswitchinterval()
    if not lockstep:
        privileges = acquire(config.loop.rt_priority, config.loop.lock_memory)
        me = threading.current_thread()
        privileges = privileges.raise_helpers(
            [t.native_id for t in threading.enumerate() if t is not me and t.native_id])
        # a thread that wants the GIL gets it within this much of the holder's running
        # (default 5 ms: a 1 kHz loop woken while the writer converts a batch was late)
        sys.setswitchinterval(REALTIME_SWITCH_INTERVAL_S)
        # and the writer does its steps in the loop's slack, not into its wake-up
        if isinstance(pacer, RealTimePacer) and hasattr(recorder, "loop_idle_s"):
            recorder.loop_idle_s = pacer.idle_s
    wall0 = time.perf_counter()
    t_sim = 0.0
    exit_reason = "duration reached"
    error: LinkError | None = None
    # the run's garbage is collected at a fixed point of the cycle, after its write,
    # instead of inside whichever cycle crosses the threshold (runtime/gcpolicy.py)
    collector = CycleCollector()
    try:
        beats.poll()  # the rig locks to this service on its heartbeat
        if not lockstep:
            # The loop's clock starts with the rig's sensor stream, so that time 0 (and the
            # scenario's references and duration) line up with the rig's own clock.
            first = _wait_for_sensor(link, config.loop.startup_timeout_s, flag.event, gcs,
                                     beats)  # fmt: skip
            if first is None:
                if flag.event.is_set():
                    raise _Stopped
                raise LinkError(
                    f"{link.url}: no sensor frame from the rig within "
                    f"{config.loop.startup_timeout_s:g} s"
                )
            loop.ingest(first)
        pacer.start()
        loop.start(0.0)
        # Lockstep: the rig sends its first sample unprompted and answers every actuator
        # frame that echoes it with the next one; the rig's clock is the loop's clock.
        while not flag.event.is_set():
            tick = pacer.next_cycle(link)
            if tick is None:
                loop.fail_link(t_sim, "rig silent in lockstep")
                exit_reason = "rig silent"
                break
            loop.ingest(tick.frames)
            loop.cycle(tick.now_s, tick.t_read)
            collector.poll()
            beats.poll()
            if alarm is not None and alarm.count:
                alarm.drain(gcs)
            if gcs is not None:
                gcs.poll(tick.now_s)
            t_sim = tick.now_s
            if duration_s is not None and tick.now_s >= duration_s - 1e-9:
                break
        else:
            exit_reason = flag.reason or "stopped"
    except _Stopped:
        exit_reason = flag.reason or "stopped"
    except LinkError as exc:
        error = exc
        exit_reason = f"link error: {exc}"
    finally:
        # safe command and disarm, whatever happened (unless we play a crash)
        try:
            if not crash:
                link.send(loop.safe_frame())
                link.send(ArmCommand(arm=False))
        except Exception:  # the link may be gone; the rig cuts its motors on timeout
            pass
        collector.close()
        if privileges is not None:
            privileges.release()
            sys.setswitchinterval(switch_interval)
            if recorder is not None and hasattr(recorder, "loop_idle_s"):
                recorder.loop_idle_s = None  # no loop to keep out of the way of
        if line is not None:
            line.stop()
        for sig, h in old_handlers.items():
            signal.signal(sig, h)
    wall = time.perf_counter() - wall0
    rec_stats = recorder.close() if recorder is not None else None
    if alarm is not None:
        alarm.drain(gcs)
    if gcs is not None:
        gcs.farewell(exit_reason)
        gcs.close()
    sm = loop.sm
    counters: dict[str, Any] = {
        "loop": loop.counters.to_json(),
        "link": link.all_counters(),
        "codec": link.codec_counters(),
        "pacing": asdict(pacer.stats),
        "gc": {"collections": list(collector.collections)},
    }
    if rec_stats is not None:
        counters["telemetry"] = rec_stats.to_json()
    if gcs is not None:
        counters["gcs"] = asdict(gcs.counters)
    summary = RunSummary(
        run_dir=str(run_dir),
        wall_s=round(wall, 3),
        sim_s=round(t_sim, 6),
        cycles=loop.counters.cycles,
        final_state=sm.state.name,
        failsafe_reason=sm.reason.name,
        transitions=[
            {"t_s": round(t, 6), "from": a.name, "to": b.name, "why": why}
            for t, a, b, why in sm.transitions
        ],
        counters=counters,
        exit_reason=exit_reason,
        telemetry_errors=list(alarm.errors) if alarm is not None else [],
        arm_results=arm_results,
        realtime={} if privileges is None else {**privileges.to_json(),
                                                "text": privileges.describe()},
    )
    text = json.dumps(summary.to_json(), indent=2) + "\n"
    try:
        if isinstance(run_dir, RunDir):
            run_dir.write_text("summary.json", text)
        else:
            with RunDir.open_existing(run_dir) as rd:
                rd.write_text("summary.json", text)
    except RunDirError as exc:
        summary.telemetry_errors.append(str(exc))
        print(f"trms-hil: telemetry write error: {exc}", file=sys.stderr, flush=True)
    if error is not None:
        raise error
    return summary


class _HostHeartbeat:
    """The service's heartbeat to the rig, 4 Hz of wall time (the rig disarms when it
    stops for 3 s: a dozen heartbeats have to be lost in a row; a rig link locks to the
    host on it)."""

    PERIOD_S = 0.25

    def __init__(self, link: Link, loop: ServiceLoop,
                 clock: Any = time.perf_counter) -> None:  # fmt: skip
        self.link = link
        self.loop = loop
        self.clock = clock
        self._next = -math.inf
        self._epoch = link.peer_lock.epoch

    def poll(self) -> None:
        now = self.clock()
        epoch = self.link.peer_lock.epoch
        if now >= self._next or epoch != self._epoch:  # at once to a newly locked rig
            self._epoch = epoch
            self._next = now + self.PERIOD_S
            st = self.loop.state
            self.link.send(self.link.heartbeat(_NODE_STATE[st], st in _ARMED_STATES))


_NODE_STATE = {
    State.DISARMED: NodeState.STANDBY,
    State.ARMED: NodeState.ACTIVE,
    State.RUNNING: NodeState.ACTIVE,
    State.FAILSAFE: NodeState.CRITICAL,
}
_ARMED_STATES = (State.ARMED, State.RUNNING)


class _Stopped(Exception):
    """Stopped (signal) before the rig was heard."""


def _wait_for_sensor(
    link: Link, timeout_s: float, stop: threading.Event, gcs: Any = None,
    beats: _HostHeartbeat | None = None,
) -> list[Any] | None:  # fmt: skip
    """Real time: wait for the rig's first sensor frame; returns everything received.
    The ground station and the rig's heartbeat keep being served meanwhile."""
    t_start = time.perf_counter()
    deadline = t_start + timeout_s
    got: list[Any] = []
    while not stop.is_set() and time.perf_counter() < deadline:
        if gcs is not None:
            gcs.poll(time.perf_counter() - t_start)
        if beats is not None:
            beats.poll()
        frames = link.recv(0.05)
        got.extend(frames)
        if any(isinstance(f, SensorFrame) for f in frames):
            return got
    return None
