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
from firmware_iface.link import SIGNING_MODES
from firmware_iface.units import VOLTAGE_MAX_V
from sim.errors import ConfigError as _BaseConfigError
from sim.realtime import DEFAULT_PRIORITY, Privileges, acquire
from sim.validate import (
    check_fields,
    flag,
    from_table,
    integer,
    integers,
    number,
    read_toml,
    text,
)
from trms_hil.core.errors import ConfigError, LinkError
from trms_hil.links.base import Link
from trms_hil.runtime.gcpolicy import CycleCollector
from trms_hil.runtime.loop import ServiceLoop
from trms_hil.runtime.pacing import LockstepPacer, RealTimePacer
from trms_hil.runtime.state import SafetyLimits, State, max_timeout_periods
from trms_hil.telemetry.rundir import RunDir, RunDirError

PACINGS = ("realtime", "lockstep")
#: The interpreter's GIL switch interval during real-time runs (see run_service).
REALTIME_SWITCH_INTERVAL_S = 5e-5

# ------------------------------------------------------------------ configuration
# Every field has its unit, default and bounds in its spec (sim.validate, the one
# validation layer): the file, code that builds a section and the ground station all
# meet the same bounds. docs/service.md shows the tables (field_table of each section).
@dataclass(frozen=True)
class LoopSection:
    """``[loop]``: rate, pacing and the loop's timeouts."""

    rate_hz: float = number(100.0, unit="Hz", lo=1.0, hi=1000.0, doc="control rate")
    pacing: str = text("realtime", choices=PACINGS,
                       doc="realtime (monotonic deadlines) or lockstep (virtual rig)")  # fmt: skip
    lockstep_timeout_s: float = number(1.0, unit="s", lo=0.001, hi=60.0,
                                       doc="the rig is gone after twice this without a new sample")  # fmt: skip
    lockstep_resend_s: float = number(0.01, unit="s", lo=0.001, hi=10.0,
                                      doc="resend the last actuator frame after this without an answer")  # fmt: skip
    lockstep_spin_s: float = number(0.002, unit="s", lo=0.0, hi=0.1,
                                    doc="poll without blocking this long before sleeping (0: always sleep)")  # fmt: skip
    startup_timeout_s: float = number(30.0, unit="s", lo=0.1, hi=3600.0,
                                      doc="wait this long for the rig's first sensor frame (else exit 3)")  # fmt: skip
    arm_timeout_s: float = number(3.0, unit="s", lo=0.1, hi=30.0,
                                  doc="an arm request the rig has not confirmed by then expires")  # fmt: skip
    rt_priority: int = integer(DEFAULT_PRIORITY, lo=0, hi=99,
                               doc="real time: SCHED_FIFO priority asked for the loop thread (0: do not ask)")  # fmt: skip
    lock_memory: bool = flag(True, doc="real time: lock the process's memory (mlockall, on fault)")

    def __post_init__(self) -> None:
        check_fields(self, "loop")


@dataclass(frozen=True)
class GcsSection:
    """``[gcs]``: the ground-station link."""

    url: str = text("mavlink:udpout:127.0.0.1:14550", max_len=256,
                    doc='MAVLink URL of the ground station ("" disables it)')  # fmt: skip
    attitude_rate_hz: float = number(20.0, unit="Hz", lo=0.0, hi=100.0, doc="ATTITUDE rate (0: none)")
    values_rate_hz: float = number(10.0, unit="Hz", lo=0.0, hi=50.0,
                                   doc="NAMED_VALUE_FLOAT rate: reference, voltages, state (0: none)")  # fmt: skip
    system_id: int = integer(1, lo=1, hi=254, doc="our system id towards the ground station")
    ground_station_ids: tuple[int, ...] = integers((255,), lo=1, hi=255, max_len=16,
                                                   doc="system ids whose commands are taken")  # fmt: skip

    def __post_init__(self) -> None:
        check_fields(self, "gcs")


@dataclass(frozen=True)
class LinkSection:
    """``[link]``: signing and raw traffic logs."""

    signing_key: str = text("", max_len=4096, doc="32-byte MAVLink 2 key file (mode 600)")
    signing: str = text("auto", choices=SIGNING_MODES,
                        doc="auto: on with a key, required off loopback; on; off")  # fmt: skip
    signing_window_s: float = number(5.0, unit="s", lo=0.0, hi=60.0, lo_open=True,
                                     doc="a new signed stream must be this close to our clock")  # fmt: skip
    raw_log: bool = flag(False, doc="traffic.tlog / traffic.log in the run directory")

    def __post_init__(self) -> None:
        check_fields(self, "link")


@dataclass(frozen=True)
class TelemetrySection:
    """``[telemetry]``: Rerun recording and live viewer."""

    rerun: bool = flag(True, doc="save telemetry.rrd beside the archive")
    viewer: str = text("none", max_len=256, doc="none | spawn | web | connect [URL] (127.0.0.1)")

    def __post_init__(self) -> None:
        check_fields(self, "telemetry")


@dataclass(frozen=True)
class ActuatorsSection:
    """``[actuators]``: the controller's voltage limit."""

    saturation_v: float = number(2.5, unit="V", lo=0.0, hi=VOLTAGE_MAX_V, lo_open=True,
                                 doc="symmetric motor-voltage limit (at most what the wire carries)")  # fmt: skip

    def __post_init__(self) -> None:
        check_fields(self, "actuators")


@dataclass(frozen=True)
class ServiceConfig:
    """The service's configuration file, parsed once at the edge.

    Each constructor gets only its own section.
    """

    loop: LoopSection = field(default_factory=LoopSection)
    safety: SafetyLimits = field(default_factory=SafetyLimits)
    gcs: GcsSection = field(default_factory=GcsSection)
    link: LinkSection = field(default_factory=LinkSection)
    telemetry: TelemetrySection = field(default_factory=TelemetrySection)
    actuators: ActuatorsSection = field(default_factory=ActuatorsSection)

    def __post_init__(self) -> None:
        top = max_timeout_periods(self.period_s)
        if self.safety.sensor_timeout_periods > top:
            raise ConfigError(
                f"safety.sensor_timeout_periods: {self.safety.sensor_timeout_periods} periods "
                f"is more than 1 s at {self.loop.rate_hz:g} Hz (at most {top})"
            )

    @property
    def period_s(self) -> float:
        return 1.0 / self.loop.rate_hz

    @property
    def saturation_v(self) -> float:
        """``[actuators] saturation_v``."""
        return self.actuators.saturation_v


SECTIONS = ("loop", "safety", "gcs", "link", "telemetry", "actuators")


def parse_service_config(
    data: dict[str, Any], where: str = "config", *, rate_hz: float | None = None
) -> ServiceConfig:
    """Validate a parsed TOML document into :class:`ServiceConfig` (one line per error).

    ``rate_hz``: the rate the configuration will run at when something else sets it (a
    demo runs at its scenario's rate); the limits that depend on the period (the 1 s
    sensor timeout) are judged at it.
    """
    for key in data:
        if key not in SECTIONS:
            raise ConfigError(f"{where}: unknown table [{key}]")
    if rate_hz is not None and isinstance(data.get("loop", {}), dict):
        data = {**data, "loop": {**data.get("loop", {}), "rate_hz": rate_hz}}
    try:
        cfg = from_table(ServiceConfig, data, where)
    except _BaseConfigError as exc:  # the layer's own class: the service's is exit code 2 too
        raise ConfigError(str(exc)) from None
    from trms_hil.telemetry.rerun_sink import parse_viewer

    try:
        parse_viewer(cfg.telemetry.viewer)
    except ConfigError as exc:
        raise ConfigError(f"{where}.telemetry.viewer: {exc}") from None
    return cfg


def load_service_config(path: str | Path | None, *, rate_hz: float | None = None) -> ServiceConfig:
    """Read a service TOML file (None: the defaults); ``rate_hz`` as in
    :func:`parse_service_config`."""
    data = {} if path is None else read_toml(path, "config file", ConfigError)
    return parse_service_config(data, "config" if path is None else str(path), rate_hz=rate_hz)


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
