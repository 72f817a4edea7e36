"""The service's configuration: ``[loop]``, ``[safety]``, ``[gcs]``, ``[link]``,
``[telemetry]``, ``[actuators]`` parsed once into frozen dataclasses.

Apart from :mod:`trms_hil.runtime.service` so that reading a configuration costs no
numpy or pyarrow import (the demo reads it before it starts the virtual rig's process,
whose start-up then overlaps its own); :mod:`trms_hil.runtime.service` re-exports every
name here.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from firmware_iface.errors import WireError
from firmware_iface.link import SIGNING_MODES
from firmware_iface.mavlink.signing import SigningConfig
from firmware_iface.units import VOLTAGE_MAX_V
from sim.errors import ConfigError as _BaseConfigError
from sim.realtime import DEFAULT_PRIORITY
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
from trms_hil.core.errors import ConfigError
from trms_hil.runtime.state import SafetyLimits, max_timeout_periods

PACINGS = ("realtime", "lockstep")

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
    from trms_hil.core.viewer import parse_viewer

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




def signing_for(url: str, link: LinkSection, name: str) -> SigningConfig | None:
    """MAVLink signing for the link at ``url`` under ``[link]`` (see
    :func:`firmware_iface.link.resolve_signing`: on with a key, required when the link is
    not loopback). ``name`` keeps one timestamp file per use of the key."""
    if not url.startswith("mavlink:"):
        return None
    from firmware_iface.link import resolve_signing

    try:
        signing: SigningConfig | None = resolve_signing(
            url, link.signing, link.signing_key or None, name=name, window_s=link.signing_window_s
        )
    except WireError as exc:
        raise ConfigError(str(exc)) from None
    return signing
