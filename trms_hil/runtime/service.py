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
import threading
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from firmware_iface.frames import ArmCommand, NodeState, SensorFrame
from sim.tomlfile import read_toml
from trms_hil.core.errors import ConfigError, LinkError
from trms_hil.links.base import Link
from trms_hil.runtime.loop import ServiceLoop
from trms_hil.runtime.pacing import LockstepPacer, RealTimePacer
from trms_hil.runtime.state import SafetyLimits, State


# ------------------------------------------------------------------ configuration
@dataclass(frozen=True)
class LoopSection:
    """``[loop]``: rate_hz (Hz, 1..1000, default 100), pacing ("realtime" | "lockstep"),
    lockstep_timeout_s (s, wall time to wait for the rig's answer, default 1.0),
    lockstep_spin_s (s, poll without blocking this long before sleeping, default 0.002;
    0 when the rig is a thread of this process, where spinning only fights for the GIL),
    startup_timeout_s (s, real time: how long to wait for the rig's first sensor frame,
    which starts the loop's clock; default 30), arm_timeout_s (s of loop time an arm
    request waits for the rig before it expires; default 3)."""

    rate_hz: float = 100.0
    pacing: str = "realtime"
    lockstep_timeout_s: float = 1.0
    lockstep_spin_s: float = 0.002
    startup_timeout_s: float = 30.0
    arm_timeout_s: float = 3.0


@dataclass(frozen=True)
class GcsSection:
    """``[gcs]``: url (default udpout 127.0.0.1:14550; "" disables), attitude_rate_hz (20),
    system_id (1), ground_station_ids (system ids whose commands are taken; [255])."""

    url: str = "mavlink:udpout:127.0.0.1:14550"
    attitude_rate_hz: float = 20.0
    system_id: int = 1
    ground_station_ids: tuple[int, ...] = (255,)


@dataclass(frozen=True)
class LinkSection:
    """``[link]``: signing_key (path to a 32-byte key file), signing ("auto": on with a
    key, required on a link that is not loopback; "on"; "off"), signing_window_s (a new
    signed stream must be within this of our clock; 5 s), raw_log (write the .tlog /
    candump .log into the run directory)."""

    signing_key: str = ""
    signing: str = "auto"
    signing_window_s: float = 5.0
    raw_log: bool = False


@dataclass(frozen=True)
class TelemetrySection:
    """``[telemetry]``: rerun (save the .rrd beside the archive), viewer (none | spawn |
    web | connect URL)."""

    rerun: bool = True
    viewer: str = "none"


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
    saturation_v: float = 2.5

    @property
    def period_s(self) -> float:
        return 1.0 / self.loop.rate_hz


def _section(cls: type, data: Any, where: str) -> Any:
    if data is None:
        return cls()
    if not isinstance(data, dict):
        raise ConfigError(f"{where}: expected a table")
    fields = {f.name: f for f in cls.__dataclass_fields__.values()}  # type: ignore[attr-defined]
    kwargs = {}
    for key, value in data.items():
        if key not in fields:
            raise ConfigError(f"{where}: unknown field {key!r}")
        default = getattr(cls(), key)
        if isinstance(default, tuple):
            ok = isinstance(value, list) and all(
                isinstance(v, int) and not isinstance(v, bool) for v in value
            )
            value = tuple(value) if ok else value
        elif isinstance(default, bool):
            ok = isinstance(value, bool)
        elif isinstance(default, int):
            ok = isinstance(value, int) and not isinstance(value, bool)
        elif isinstance(default, float):
            ok = isinstance(value, int | float) and not isinstance(value, bool)
            if ok and not math.isfinite(value):
                raise ConfigError(f"{where}.{key}: not a finite number ({value!r})")
            value = float(value) if ok else value
        else:
            ok = isinstance(value, str)
        if not ok:
            raise ConfigError(f"{where}.{key}: expected {type(default).__name__}, got {value!r}")
        kwargs[key] = value
    return cls(**kwargs)


def parse_service_config(data: dict[str, Any], where: str = "config") -> ServiceConfig:
    """Validate a parsed TOML document into :class:`ServiceConfig`."""
    known = {"loop", "safety", "gcs", "link", "telemetry", "actuators"}
    for key in data:
        if key not in known:
            raise ConfigError(f"{where}: unknown table [{key}]")
    loop = _section(LoopSection, data.get("loop"), f"{where}.loop")
    if not 1.0 <= loop.rate_hz <= 1000.0:
        raise ConfigError(f"{where}.loop.rate_hz: must be in [1, 1000], got {loop.rate_hz}")
    if loop.pacing not in ("realtime", "lockstep"):
        raise ConfigError(f"{where}.loop.pacing: must be realtime or lockstep, got {loop.pacing!r}")
    if not loop.lockstep_timeout_s > 0:
        raise ConfigError(f"{where}.loop.lockstep_timeout_s: must be > 0")
    if not loop.startup_timeout_s > 0:
        raise ConfigError(f"{where}.loop.startup_timeout_s: must be > 0")
    if not 0 <= loop.lockstep_spin_s <= 0.1:
        raise ConfigError(f"{where}.loop.lockstep_spin_s: must be in [0, 0.1] s")
    safety = _section(SafetyLimits, data.get("safety"), f"{where}.safety")
    if safety.sensor_timeout_periods < 1:
        raise ConfigError(f"{where}.safety.sensor_timeout_periods: must be >= 1")
    for name in ("pitch_limit_rad", "yaw_limit_rad", "rate_limit_rad_s", "rotor_limit_rad_s"):
        if getattr(safety, name) <= 0:
            raise ConfigError(f"{where}.safety.{name}: must be > 0")
    gcs = _section(GcsSection, data.get("gcs"), f"{where}.gcs")
    if gcs.system_id in (0, 255) or not 1 <= gcs.system_id <= 254:
        raise ConfigError(f"{where}.gcs.system_id: must be in 1..254, got {gcs.system_id}")
    if not gcs.ground_station_ids or not all(1 <= v <= 255 for v in gcs.ground_station_ids):
        raise ConfigError(f"{where}.gcs.ground_station_ids: system ids in 1..255, at least one")
    if not 0.1 <= loop.arm_timeout_s <= 30:
        raise ConfigError(f"{where}.loop.arm_timeout_s: must be in [0.1, 30] s")
    link = _section(LinkSection, data.get("link"), f"{where}.link")
    if link.signing not in ("auto", "on", "off"):
        raise ConfigError(f"{where}.link.signing: must be auto, on or off, got {link.signing!r}")
    if not 0 < link.signing_window_s <= 60:
        raise ConfigError(f"{where}.link.signing_window_s: must be in (0, 60] s")
    tel = _section(TelemetrySection, data.get("telemetry"), f"{where}.telemetry")
    from trms_hil.telemetry.rerun_sink import parse_viewer

    try:
        parse_viewer(tel.viewer)
    except ConfigError as exc:
        raise ConfigError(f"{where}.telemetry.viewer: {exc}") from None
    act = data.get("actuators") or {}
    if not isinstance(act, dict) or set(act) - {"saturation_v"}:
        raise ConfigError(f"{where}.actuators: only saturation_v is allowed")
    sat = act.get("saturation_v", 2.5)
    if isinstance(sat, bool) or not isinstance(sat, int | float) or not (0 < sat <= 10):
        raise ConfigError(f"{where}.actuators.saturation_v: must be in (0, 10] V, got {sat!r}")
    return ServiceConfig(loop=loop, safety=safety, gcs=gcs, link=link, telemetry=tel,
                         saturation_v=float(sat))  # fmt: skip


def load_service_config(path: str | Path | None) -> ServiceConfig:
    """Read a service TOML file (None: the defaults)."""
    if path is None:
        return ServiceConfig()
    return parse_service_config(read_toml(path, "config file", ConfigError), str(path))


# ------------------------------------------------------------------ running
@dataclass
class RunSummary:
    """What a run did; also written as ``summary.json``."""

    run_dir: str
    wall_s: float
    sim_s: float
    cycles: int
    final_state: str
    failsafe_reason: str
    transitions: list[dict[str, Any]]
    counters: dict[str, Any]
    exit_reason: str

    def to_json(self) -> dict[str, Any]:
        return asdict(self)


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
    run_dir: Path,
    recorder: Any,
    duration_s: float | None = None,
    arm: bool = True,
    gcs: Any = None,
    stop: threading.Event | None = None,
    install_signals: bool = True,
) -> RunSummary:
    """Run the loop on ``link`` until done; see the module docstring.

    Parameters
    ----------
    duration_s : float or None
        Stop after this much loop time (None: until stopped).
    arm : bool
        Request arming at start (the demo); otherwise wait for a ground-station command.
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
        pacer = LockstepPacer(period, loop.resend_last, timeout_s=config.loop.lockstep_timeout_s,
                              spin_s=config.loop.lockstep_spin_s, idle=beats.poll,
                              startup_s=config.loop.startup_timeout_s)  # fmt: skip
    else:
        pacer = RealTimePacer(period)
    loop.set_overrun_source(lambda: pacer.stats.overruns)
    if arm:
        loop.request_arm()
    # Everything allocated so far (libraries, controller, sinks) is long-lived: move it out
    # of the cyclic collector's reach so that a full collection during the run does not
    # walk it (measured: 118 ms stalls at 1 kHz without this).
    gc.collect()
    gc.freeze()
    wall0 = time.perf_counter()
    t_sim = 0.0
    exit_reason = "duration reached"
    error: LinkError | None = None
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
            beats.poll()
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
        # safe command and disarm, whatever happened
        try:
            link.send(loop.safe_frame())
            link.send(ArmCommand(arm=False))
        except Exception:  # the link may be gone; the rig cuts its motors on timeout
            pass
        for sig, h in old_handlers.items():
            signal.signal(sig, h)
    wall = time.perf_counter() - wall0
    rec_stats = recorder.close() if recorder is not None else None
    if gcs is not None:
        gcs.close()
    sm = loop.sm
    counters: dict[str, Any] = {
        "loop": loop.counters.to_json(),
        "link": link.all_counters(),
        "codec": link.codec_counters(),
        "pacing": asdict(pacer.stats),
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
    )
    run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir / "summary.json").write_text(json.dumps(summary.to_json(), indent=2) + "\n")
    if error is not None:
        raise error
    return summary


class _HostHeartbeat:
    """The service's heartbeat to the rig, 1 Hz of wall time (the rig disarms when it
    stops; a rig link locks to the host on it)."""

    PERIOD_S = 1.0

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
