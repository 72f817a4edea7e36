"""The virtual rig: the TRMS rig firmware's behaviour on the real wire.

Two layers:

- :class:`RigCore` is the firmware as a pure object: time is passed in, no sockets. It
  samples the plant, applies actuator frames (sample-and-hold from the moment they arrive),
  cuts the motors when no command came for ``command_timeout_s`` (MOTOR_CUT_TIMEOUT),
  refuses non-zero commands while disarmed (COMMAND_REFUSED), arms/disarms by command and
  withholds sensor frames during the scenario's drop-outs.
- :class:`RigRunner` binds a core to the rig's end of a link (the shared
  :mod:`firmware_iface.link` MAVLink and CAN backends in the ``rig`` role, which lock to
  one host, bound the input per cycle and keep the host's stream in order) and a pacing:

  * ``realtime``: its own monotonic clock with absolute deadlines ``t0 + k·T``; the rig
    keeps rig time: after a stall of this process (a loaded host) the plant is integrated
    through it with the held command and the samples owed go out at once, each stamped
    with its own rig time, as a real rig's transmit queue would hold them (at most
    ``backlog_samples``; older ones are counted and not sent);
  * ``lockstep``: exactly one control period per actuator frame answering the current
    sensor frame, as PX4 lockstep does, so a run is deterministic for a seed whatever
    the machine's speed. The rig time is the clock: during a drop-out the rig advances by
    itself and the next sensor frame's ``rig_time_us`` jumps. The rig resends the current
    sensor frame if no answer came within ``resend_s`` (a lost datagram never deadlocks),
    and exits by itself, motors cut first, when it hears nothing for ``idle_timeout_s``
    of wall-clock time.

Imports :mod:`firmware_iface` and :mod:`sim` only.
"""

from __future__ import annotations

import dataclasses
import math
import os
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from firmware_iface.frames import (
    ARM_DISARM_COMMAND,
    AckResult,
    ActuatorFrame,
    ArmCommand,
    CommandAck,
    Heartbeat,
    NodeRole,
    NodeState,
    SensorFrame,
    StatusFlags,
)
from firmware_iface.link import Link
from firmware_iface.link.spin import SpinPolicy
from firmware_iface.units import (
    ANGLE_MAX_RAD,
    RATE_MAX_RAD_S,
    ROTOR_MAX_RAD_S,
)
from sim.errors import ConfigError
from sim.faults import (
    RIG_KINDS,
    SENSORS,
    ActuatorModel,
    Fault,
    WireFaultSpec,
    saturate,
    wire_filters,
)
from sim.model import ActuatorPath, Plant, TRMSParams, lowpass_coefficients, lowpass_step
from sim.realtime import DEFAULT_RIG_PRIORITY, Privileges, acquire
from sim.scenario import Scenario
from sim.sensors import SensorModel
from sim.tomlfile import read_toml
from sim.validate import check_fields, flag, from_table, integer, number, text

PACINGS = ("lockstep", "realtime")


# ---------------------------------------------------------------------- configuration
@dataclass(frozen=True)
class RigConfig:
    """Rig firmware settings (TOML table ``[rig]``, plus ``[faults]``).

    Attributes
    ----------
    rate_hz : float or None
        Sample rate; None: the scenario's rate.
    pacing : str
        ``"lockstep"`` or ``"realtime"``.
    system_id, component_id : int
        MAVLink system/component id (CAN node id = system_id).
    host_system : int or None
        Only this host system is listened to (None: any).
    command_timeout_s : float
        Motor cut when no actuator frame came for this long (rig time), default 0.1 s.
    heartbeat_period_s : float
        Rig heartbeat period (wall clock), default 1 s.
    heartbeat_timeout_s : float
        Armed and no host heartbeat for this long (wall clock, counted from the last
        heartbeat or the arming, whichever is later): the rig disarms (HEARTBEAT_LOST).
        Also the silence after which the rig forgets its host. Default 3 s, (0, 60].
    idle_timeout_s : float
        Lockstep: exit (motors cut) after this much wall-clock silence, default 2 s.
    startup_timeout_s : float
        Lockstep: how long to wait for the host's first frame, default 30 s.
    resend_s : float
        Lockstep: resend the current sensor frame after this wall-clock silence.
    backlog_samples : int
        Real time: after a stall of this process, the samples owed are sent at once, each
        stamped with its own rig time, at most this many (the newest; a real rig's
        transmit queue). The older ones beyond are integrated and measured but not sent
        (``backlog_dropped``): the host sees the jump of the rig clock. Default 32, which a
        service cycle's read budget (64 frames) takes in one read.
    rt_priority, lock_memory : int, bool
        Real time: ask for SCHED_FIFO at this priority for the rig's thread (0: do not;
        default 49, one below the service's loop: :data:`sim.realtime.DEFAULT_RIG_PRIORITY`)
        and, when the rig is its process's main thread (``trms-hil sim``), locked memory,
        where permitted (:mod:`sim.realtime`; the summary says what was granted). A rig
        thread inside the service's process (the CAN demo) runs at the loop's priority,
        or it would starve behind it; the process's memory is the service's to lock.
    signing_key_file : str or None
        MAVLink 2 signing key (32 bytes); relative paths are relative to the config file.
    signing : str
        "auto" (on with a key; required when the link is not loopback), "on" or "off".
    duration_s : float
        Stop after this much rig time (0: run until stopped or idle).
    start_armed : bool
        Start armed (for tests and open-loop experiments); default False.
    faults : WireFaultSpec
        Injected wire faults on outgoing frames.
    """

    rate_hz: float | None = number(None, unit="Hz", lo=0.0, hi=10_000.0, lo_open=True,
                                   optional=True, doc="sample rate (absent: the scenario's)")  # fmt: skip
    pacing: str = text("lockstep", choices=PACINGS, doc="lockstep or realtime")
    system_id: int = integer(1, lo=1, hi=255, doc="MAVLink system id (CAN node id)")
    component_id: int = integer(1, lo=1, hi=255, doc="MAVLink component id")
    host_system: int | None = integer(None, lo=1, hi=255, optional=True,
                                      doc="listen only to this host system (absent: any)")  # fmt: skip
    command_timeout_s: float = number(0.1, unit="s", lo=0.0, hi=10.0, lo_open=True,
                                      doc="motor cut when no actuator frame came for this long")  # fmt: skip
    heartbeat_period_s: float = number(1.0, unit="s", lo=0.0, hi=60.0, lo_open=True,
                                       doc="rig heartbeat period (wall clock)")  # fmt: skip
    heartbeat_timeout_s: float = number(3.0, unit="s", lo=0.0, hi=60.0, lo_open=True,
                                        doc="armed and no host heartbeat this long: disarm")  # fmt: skip
    idle_timeout_s: float = number(2.0, unit="s", lo=0.0, hi=3600.0, lo_open=True,
                                   doc="lockstep: exit (motors cut) after this much silence")  # fmt: skip
    startup_timeout_s: float = number(30.0, unit="s", lo=0.0, hi=3600.0, lo_open=True,
                                      doc="lockstep: wait this long for the host's first frame")  # fmt: skip
    resend_s: float = number(0.05, unit="s", lo=0.0, hi=60.0, lo_open=True,
                             doc="lockstep: resend the current sample after this silence")  # fmt: skip
    backlog_samples: int = integer(32, lo=1, hi=1024,
                                   doc="real time: samples owed after a stall sent at most")  # fmt: skip
    rt_priority: int = integer(DEFAULT_RIG_PRIORITY, lo=0, hi=99,
                               doc="real time: SCHED_FIFO priority asked for (0: do not ask)")  # fmt: skip
    lock_memory: bool = flag(True, doc="real time: lock the process's memory (mlockall, on fault)")
    signing_key_file: str | None = text(None, max_len=4096, optional=True,
                                        doc="MAVLink 2 key file, relative to the config file")  # fmt: skip
    signing: str = text("auto", choices=("auto", "on", "off"),
                        doc="auto: on with a key, required off loopback; on; off")  # fmt: skip
    duration_s: float = number(0.0, unit="s", lo=0.0, hi=1e7, doc="stop after this rig time (0: never)")
    start_armed: bool = flag(False, doc="start armed (tests, open loop)")
    faults: WireFaultSpec = field(default_factory=WireFaultSpec)

    def __post_init__(self) -> None:
        check_fields(self, "rig")

    @property
    def host_timeout_s(self) -> float:
        """Silence of the host after which the rig forgets it (its peer lock)."""
        return self.heartbeat_timeout_s

    def replace(self, **changes: Any) -> RigConfig:
        """A copy with some fields changed (validated again)."""
        return dataclasses.replace(self, **changes)


def parse_rig_config(
    data: dict[str, Any], where: str = "rig config", base_dir: Path | None = None
) -> RigConfig:
    """Build a :class:`RigConfig` from parsed TOML (tables ``rig`` and ``faults``).

    Raises
    ------
    ConfigError
        Unknown key, wrong type or invalid value (one line naming the field).
    """
    unknown_tables = set(data) - {"rig", "faults"}
    if unknown_tables:
        raise ConfigError(f"{where}: unknown table(s) {', '.join(sorted(unknown_tables))}")
    rig = data.get("rig", {})
    if not isinstance(rig, dict):
        raise ConfigError(f"{where}: [rig] must be a table")
    if "faults" in rig:
        raise ConfigError(f"{where}.rig: unknown field 'faults'")

    def key_path(value: str) -> str:
        if base_dir is None or Path(value).is_absolute():
            return value
        return str((base_dir / value).resolve())

    table = dict(rig)
    if "faults" in data:
        table["faults"] = data["faults"]
    return from_table(RigConfig, table, f"{where}: rig", convert={"signing_key_file": key_path})


def load_rig_config(path: str | os.PathLike[str]) -> RigConfig:
    """Read and validate a rig config TOML file.

    Raises
    ------
    ConfigError
        Unreadable file, TOML syntax error or invalid content.
    """
    p = Path(path)
    return parse_rig_config(read_toml(p, "rig config"), str(p), p.parent)


# ---------------------------------------------------------------------- the core
@dataclass
class RigStats:
    """Counters of one rig run."""

    sensor_frames: int = 0
    withheld_frames: int = 0
    actuator_frames: int = 0
    stale_actuator_frames: int = 0
    refused_commands: int = 0
    motor_cuts: int = 0
    saturated_samples: int = 0
    arm_commands: int = 0
    host_heartbeats: int = 0
    resent_frames: int = 0
    overruns: int = 0
    range_faults: int = 0
    heartbeat_losses: int = 0
    host_changes: int = 0
    rotor_failures: int = 0
    reboots: int = 0
    stalls: int = 0
    late_samples: int = 0
    backlog_dropped: int = 0
    #: lockstep: waits that stopped polling because another task wanted the core
    spin_backoffs: int = 0
    #: real time: the longest stall of this process (how late it woke for a sample, in
    #: s) and the rig time of the sample it was late for
    max_stall_s: float = 0.0
    max_stall_at_s: float = 0.0
    #: real time: [rig time, s late] of the first STALL_LOG_LEN stalls of two periods or
    #: more (what a host heard as the rig's silence; ``tools/bench_loop.py`` matches its
    #: failsafes against them), and how many more there were
    long_stalls: list[list[float]] = field(default_factory=list)
    long_stalls_dropped: int = 0


#: stalls kept in :attr:`RigStats.long_stalls` (a 10-minute run on the 2-core VM had 10-17)
STALL_LOG_LEN = 1000

_ARMED = int(StatusFlags.ARMED)
_MOTOR_CUT = int(StatusFlags.MOTOR_CUT_TIMEOUT)
_FAULT = int(StatusFlags.FAULT)
_SATURATED = int(StatusFlags.SATURATED)
_LOCKSTEP = int(StatusFlags.LOCKSTEP)
_DROPOUT = int(StatusFlags.SENSOR_DROPOUT)
_HB_LOST = int(StatusFlags.HEARTBEAT_LOST)
_REFUSED = int(StatusFlags.COMMAND_REFUSED)


def _clamp(v: float, lim: float) -> tuple[float, bool]:
    v = float(v)  # plain floats on the wire side (the sensor model may hand numpy scalars)
    if v != v:
        return 0.0, True
    if v > lim:
        return lim, True
    if v < -lim:
        return -lim, True
    return v, False


class RigCore:
    """The rig firmware as a pure object; every method takes the rig time ``t_s``.

    Parameters
    ----------
    scenario : Scenario
        Plant variant, sensors, actuators, disturbances, drop-outs, perturbation, seed.
    config : RigConfig
        Timeouts, ids, rate.
    params : TRMSParams or None
        Nominal parameters (perturbed by the scenario's perturbation spec); default nominal.
    lockstep : bool
        Only sets the LOCKSTEP status bit.
    faults : sequence of sim.faults.Fault
        Rig faults to inject (``stuck``, ``rotor``, ``reboot``; others are ignored here).

    Attributes
    ----------
    x : list of float
        Plant state, valid at :attr:`t_plant_s`.
    seq : int
        Sequence number of the last sensor frame produced (-1 before the first).
    armed : bool
    stats : RigStats
    """

    def __init__(
        self,
        scenario: Scenario,
        config: RigConfig | None = None,
        *,
        params: TRMSParams | None = None,
        lockstep: bool = True,
        faults: Sequence[Fault] = (),
    ) -> None:
        self.scenario = scenario
        self.faults = tuple(f for f in faults if f.kind in RIG_KINDS)
        self._stuck: dict[int, float] = {}
        self._rotor_failed = False
        self._rebooted = False
        self._time_offset_s = 0.0
        self.config = config if config is not None else RigConfig()
        self.period_s = 1.0 / (self.config.rate_hz or scenario.rate_hz)
        self.params = scenario.plant_params(params)
        self.plant = Plant(self.params, scenario.plant_variant)
        self.sensors = SensorModel(
            scenario.sensors, np.random.default_rng(scenario.seed), self.period_s, self.params
        )
        self.actuators = ActuatorModel(scenario)
        self._h_max = self.period_s / max(1, scenario.substeps)
        # [actuators] delay_s / filter_cutoff_hz (off by default; see _advance_path)
        self.actuator_path = ActuatorPath(scenario.actuators.delay_s,
                                          scenario.actuators.filter_cutoff_hz,
                                          self.period_s, self._h_max)  # fmt: skip
        self.x = self.plant.x0()
        self.t_plant_s = 0.0
        self.seq = -1
        self.armed = self.config.start_armed
        self.lockstep = lockstep
        self.u_cmd = (0.0, 0.0)
        self.last_cmd_t_s = 0.0
        self.last_actuator_seq = -1
        self.motor_cut = False
        self.saturated = False
        self.refused = False
        self.fault = False
        self.heartbeat_lost = False
        self._was_dropout = False
        self.stats = RigStats()
        #: (rig time, what, rig time of the last applied command): motor cuts and
        #: disarms, for the kill tests' figures
        self.events: list[tuple[float, str, float]] = []
        self.last_echo = -1
        # lockstep harness (see :meth:`first_sample` and :meth:`answer`)
        self.k = 0
        self.current: SensorFrame | None = None
        self.finished = False

    # -- state
    @property
    def status(self) -> int:
        """Current status bits (:class:`StatusFlags` values, as a plain int: frames carry
        flags as ints, and this runs once per sample)."""
        return (
            (_ARMED if self.armed else 0)
            | (_MOTOR_CUT if self.motor_cut else 0)
            | (_FAULT if self.fault else 0)
            | (_SATURATED if self.saturated else 0)
            | (_LOCKSTEP if self.lockstep else 0)
            | (_DROPOUT if self._was_dropout else 0)
            | (_HB_LOST if self.heartbeat_lost else 0)
            | (_REFUSED if self.refused else 0)
        )

    @property
    def applied_u_v(self) -> tuple[float, float]:
        """The command held on the motors now (0 when disarmed, cut or faulted; 0 on a
        failed rotor)."""
        return self._gate(self.u_cmd)

    def _gate(self, u: tuple[float, float]) -> tuple[float, float]:
        """What of command ``u`` reaches the motors now (0 when disarmed, cut or faulted;
        0 on a failed rotor)."""
        if not self.armed or self.motor_cut or self.fault:
            return (0.0, 0.0)
        if self._rotor_failed:
            main = self._fault("rotor").get("which") == "main"
            return (0.0, u[1]) if main else (u[0], 0.0)
        return u

    # -- injected rig faults (--fault)
    def _fault(self, kind: str) -> Fault:
        return next(f for f in self.faults if f.kind == kind)

    def _inject(self, t_s: float) -> None:
        """Start the injected faults due at rig time ``t_s`` (before the interval to it)."""
        for f in self.faults:
            if f.kind == "rotor" and not self._rotor_failed and t_s >= f.get("at") - 1e-9:
                self._rotor_failed = True
                self.stats.rotor_failures += 1
                if f.get("report"):  # the motor driver reports it: the firmware cuts all
                    self.fault = True
                    self.armed = False
            elif f.kind == "reboot" and not self._rebooted and t_s >= f.get("at") - 1e-9:
                self._reboot(t_s)

    def _reboot(self, t_s: float) -> None:
        """The firmware restarts at ``t_s``: numbering and clock from 0, disarmed; the
        plant goes on (it is physics)."""
        self._rebooted = True
        self.stats.reboots += 1
        self._time_offset_s = t_s
        self.seq = -1
        self.armed = False
        self.u_cmd = (0.0, 0.0)
        self.motor_cut = self.fault = self.refused = self.heartbeat_lost = False
        self.last_actuator_seq = -1

    def _stuck_values(self, t_s: float, values: list[float]) -> None:
        for f in self.faults:
            if f.kind != "stuck":
                continue
            i = SENSORS.index(f.get("sensor"))
            if f.get("at") - 1e-9 <= t_s < f.get("at") + f.get("for") - 1e-9:
                values[i] = self._stuck.setdefault(i, values[i])
            else:
                self._stuck.pop(i, None)

    # -- physics
    def advance_to(self, t_s: float) -> None:
        """Integrate the plant from :attr:`t_plant_s` to ``t_s`` with the held input."""
        if self.faults:
            self._inject(t_s)
        dt = t_s - self.t_plant_s
        if dt <= 0.0:
            return
        if self.actuator_path.active:
            self._advance_path(t_s)
            return
        u = self.applied_u_v
        pin = self.actuators.plant_input(u[0], u[1], self.t_plant_s)
        self.saturated = pin.saturated
        if pin.saturated:
            self.stats.saturated_samples += 1
        substeps = max(1, math.ceil(dt / self._h_max - 1e-9))
        x = self.plant.step(self.x, pin.u_v, dt, substeps, pin.torque_nm)
        # a NaN or inf anywhere makes the sum non-finite (a state this far out of range
        # to overflow it is a fault as well)
        if not math.isfinite(sum(x)):
            self._set_fault()
            x = self.plant.x0()
        self.x = x
        self.t_plant_s = t_s

    def _advance_path(self, t_s: float) -> None:
        """:meth:`advance_to` through the actuator path (:class:`sim.model.ActuatorPath`):
        the firmware's command ``delay_s`` late, gated now, saturated, then filtered per
        RK4 step (the plant stepped one RK4 step at a time with the filter's mean voltage
        plus the disturbance voltage). The batched engine's kernel does the same."""
        path = self.actuator_path
        path.record(self.t_plant_s, self.u_cmd)
        x = self.x
        clipped = False
        for ta, tb, cmd in path.arriving(self.t_plant_s, t_s):
            u = self._gate(cmd)
            s = saturate(u[0], u[1], self.actuators.limit_v)
            clipped = clipped or s.clipped
            d = self.scenario.disturbance_at(ta)
            dt = tb - ta
            substeps = max(1, math.ceil(dt / self._h_max - 1e-9))
            if not path.filtered:
                x = self.plant.step(x, (s.u1_v + d.voltage_v[0], s.u2_v + d.voltage_v[1]), dt,
                                    substeps, d.torque_nm)  # fmt: skip
                continue
            h = dt / substeps
            a, m = (path.a, path.m) if abs(h - path.h_s) <= 1e-12 * path.h_s else (
                lowpass_coefficients(path.cutoff_hz, h))  # fmt: skip
            for _ in range(substeps):
                o1, path.y[0] = lowpass_step(path.y[0], s.u1_v, a, m)
                o2, path.y[1] = lowpass_step(path.y[1], s.u2_v, a, m)
                x = self.plant.step(x, (o1 + d.voltage_v[0], o2 + d.voltage_v[1]), h, 1,
                                    d.torque_nm)  # fmt: skip
        self.saturated = clipped
        if clipped:
            self.stats.saturated_samples += 1
        if not all(math.isfinite(v) for v in x):
            self._set_fault()
            x = self.plant.x0()
        self.x = x
        self.t_plant_s = t_s

    def _set_fault(self) -> None:
        if not self.fault:
            self.stats.range_faults += 1
        self.fault = True
        self.armed = False

    def watchdog(self, t_s: float) -> None:
        """Advance to ``t_s`` and apply the command timeout (between samples)."""
        self.advance_to(t_s)
        self._check_timeout(t_s)

    def _check_timeout(self, t_s: float) -> None:
        if (
            self.armed
            and not self.motor_cut
            and t_s - self.last_cmd_t_s > self.config.command_timeout_s + 1e-9
        ):
            self.motor_cut = True
            self.stats.motor_cuts += 1
            self.events.append((t_s, "motor_cut", self.last_cmd_t_s))

    def sample(self, t_s: float, *, judge_timeout: bool = True) -> SensorFrame | None:
        """Advance to ``t_s``, apply the command timeout, measure.

        Returns the sensor frame, or None when the scenario's drop-out withholds it (the
        sensor still samples, so the noise sequence does not depend on drop-outs).
        ``judge_timeout=False``: the command timeout is not judged at this sample (a
        real-time rig catching up after its own stall, with the host's frames queued).
        """
        self.advance_to(t_s)
        if judge_timeout:
            self._check_timeout(t_s)
        m = self.sensors.measure(self.x)
        if self.scenario.in_dropout(t_s):
            self._was_dropout = True
            self.stats.withheld_frames += 1
            return None
        # plain floats on the wire side (the sensor model hands numpy scalars)
        values = [float(m.pitch_rad), float(m.yaw_rad), float(m.pitch_rate_rad_s),
                  float(m.yaw_rate_rad_s), float(m.main_rotor_rad_s), float(m.tail_rotor_rad_s)]  # fmt: skip
        a, r, w = ANGLE_MAX_RAD, RATE_MAX_RAD_S, ROTOR_MAX_RAD_S
        if not (-a <= values[0] <= a and -a <= values[1] <= a and -r <= values[2] <= r
                and -r <= values[3] <= r and -w <= values[4] <= w and -w <= values[5] <= w):  # fmt: skip
            # beyond what the wire (and the rig's sensors) can report, or NaN: clamped,
            # and a latched fault
            for i, lim in enumerate((a, a, r, r, w, w)):
                values[i] = _clamp(values[i], lim)[0]
            self._set_fault()
        if self.faults:
            self._stuck_values(t_s, values)
        self.seq = (self.seq + 1) & 0xFFFFFFFF
        frame = SensorFrame(
            self.seq,
            max(0, round((t_s - self._time_offset_s) * 1e6)),
            values[0],
            values[1],
            values[2],
            values[3],
            values[4],
            values[5],
            self.status,
        )
        self._was_dropout = False
        self.stats.sensor_frames += 1
        return frame

    # -- lockstep harness
    @property
    def t_s(self) -> float:
        """Lockstep rig time: the instant of the current sample, ``k·period_s``."""
        return self.k * self.period_s

    def _deliver_from(self, k: int) -> SensorFrame | None:
        """Sample at ``k·T``; while a drop-out withholds the frame, advance by itself.

        Sets :attr:`finished` (and returns None) when the next sample would lie past
        ``config.duration_s`` (0: no limit).
        """
        duration = self.config.duration_s
        while True:
            t_s = k * self.period_s
            if duration and t_s > duration + 1e-9:
                self.finished = True
                return None
            self.k = k
            frame = self.sample(t_s)
            if frame is not None:
                self.current = frame
                return frame
            k += 1

    def first_sample(self) -> SensorFrame | None:
        """Lockstep: the first sensor frame, at rig time 0 (or after a drop-out at 0).

        The plant harness of every single run: the rig process, the inproc link and the
        offline evaluation all drive a :class:`RigCore` by ``first_sample()`` then
        ``answer(actuator)`` per control period, so initial condition (rest), sensors,
        saturation, disturbances and drop-outs are the same everywhere.
        """
        self.finished = False
        return self._deliver_from(0)

    def answer(self, f: ActuatorFrame) -> SensorFrame | None:
        """Lockstep: apply ``f`` at the current sample time and return the next sample.

        ``f`` must echo the current sample's sequence number; otherwise it is stale
        (counted in ``stale_actuator_frames``), nothing advances and None is returned (a
        wire resends :attr:`current`). Otherwise the command is applied at :attr:`t_s`
        (refused while disarmed, as :meth:`on_actuator` says), the plant advances one
        period with it held (more while a drop-out withholds samples: the next frame's
        ``rig_time_us`` jumps) and the new current sample is returned; None with
        :attr:`finished` set when it would lie past ``config.duration_s``.
        """
        cur = self.current
        if cur is None or self.finished or f.sensor_seq_echo != cur.seq:
            self.stats.stale_actuator_frames += 1
            return None
        self.on_actuator(f, self.t_s)
        return self._deliver_from(self.k + 1)

    # -- commands
    def on_actuator(self, f: ActuatorFrame, t_s: float, *, judge_timeout: bool = True) -> bool:
        """Apply an actuator frame arriving at ``t_s``; return whether it was applied.

        The plant is first advanced to ``t_s`` with the old command, and the command
        timeout judged: a frame that comes too late finds the motors cut. While disarmed,
        faulted or cut, a non-zero command is refused: u stays 0 and COMMAND_REFUSED is
        set; after a motor cut only a fresh ARM (:meth:`on_arm`) lets commands through
        again. The order of the frames is the link's job (it delivers the host's stream
        in sequence, see ``firmware_iface.link``). ``judge_timeout=False``: the frame
        waited in the queue while this process stalled (it is not late).
        """
        self.advance_to(t_s)
        if judge_timeout:
            self._check_timeout(t_s)
        self.last_actuator_seq = f.seq
        self.stats.actuator_frames += 1
        if not self.armed or self.fault or self.motor_cut:
            nonzero = f.u1_v != 0.0 or f.u2_v != 0.0
            self.refused = nonzero
            if nonzero:
                self.stats.refused_commands += 1
            self.u_cmd = (0.0, 0.0)
            return False
        self.refused = False
        self.u_cmd = (f.u1_v, f.u2_v)
        self.last_cmd_t_s = t_s
        self.last_echo = f.sensor_seq_echo
        return True

    def on_arm(self, cmd: ArmCommand, t_s: float) -> CommandAck:
        """Arm or disarm; returns the acknowledgement to send.

        Arming is denied while a fault is latched and the measured angles are still out
        of range; otherwise arming clears the fault and restarts the command timeout.
        """
        self.stats.arm_commands += 1
        self.advance_to(t_s)
        target = self.config.host_system or 0
        if cmd.arm:
            if self.fault and (abs(self.x[0]) > ANGLE_MAX_RAD or abs(self.x[2]) > ANGLE_MAX_RAD):
                return CommandAck(ARM_DISARM_COMMAND, AckResult.DENIED, target, 0)
            self.fault = False
            self.armed = True
            self.motor_cut = False
            self.heartbeat_lost = False
            self.last_cmd_t_s = t_s
            self.u_cmd = (0.0, 0.0)
        else:
            if self.armed:
                self.events.append((t_s, "disarm:command", self.last_cmd_t_s))
            self.armed = False
            self.u_cmd = (0.0, 0.0)
        return CommandAck(ARM_DISARM_COMMAND, AckResult.ACCEPTED, target, 0)

    def cut_motors(self, t_s: float, why: str = "stop") -> None:
        """Disarm and hold u = 0 from ``t_s`` (used before the rig exits)."""
        self.advance_to(t_s)
        if self.armed:
            self.events.append((t_s, f"disarm:{why}", self.last_cmd_t_s))
        self.armed = False
        self.u_cmd = (0.0, 0.0)

    def lose_heartbeat(self, t_s: float, since_s: float | None = None) -> None:
        """The host went silent (since rig time ``since_s``): disarm, HEARTBEAT_LOST."""
        self.advance_to(t_s)
        if self.armed:
            self.events.append((t_s, "disarm:heartbeat_lost", t_s if since_s is None else since_s))
        self.armed = False
        self.u_cmd = (0.0, 0.0)
        self.heartbeat_lost = True
        self.stats.heartbeat_losses += 1

    def lose_host(self, t_s: float) -> None:
        """Another host took the link over: disarm (it must ARM itself)."""
        if self.armed:
            self.stats.host_changes += 1
        self.cut_motors(t_s, "host_changed")

    def heartbeat(self) -> Heartbeat:
        """The rig's heartbeat frame."""
        if self.fault or self.heartbeat_lost:
            state = NodeState.CRITICAL
        elif self.armed:
            state = NodeState.ACTIVE
        else:
            state = NodeState.STANDBY
        return Heartbeat(
            self.config.system_id,
            self.config.component_id,
            NodeRole.RIG,
            state,
            self.armed,
            self.status,
        )


# ---------------------------------------------------------------------- the runner
@dataclass(frozen=True)
class RigSummary:
    """Outcome of :meth:`RigRunner.run`.

    Attributes
    ----------
    exit_reason : str
        ``"idle"``, ``"startup_timeout"``, ``"duration"``, ``"stopped"`` or
        ``"parent_exited"``.
    rig_time_s : float
        Rig time reached.
    stats : dict
        :class:`RigStats` fields.
    wire : dict
        Link counters (peer lock, read budget, sequence) and codec counters.
    final_state : list of float
        Plant state at exit.
    events : list of (float, str, float)
        Motor cuts and disarms: (rig time, what, rig time of the last applied command).
    last_echo : int
        Sensor sequence echoed by the last applied actuator frame.
    """

    exit_reason: str
    rig_time_s: float
    stats: dict[str, int]
    wire: dict[str, int]
    final_state: list[float]
    events: list[tuple[float, str, float]] = field(default_factory=list)
    last_echo: int = -1
    #: real time: what was asked for and granted (:class:`sim.realtime.Privileges`)
    realtime: dict[str, Any] = field(default_factory=dict)

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready dict."""
        return {
            "exit_reason": self.exit_reason,
            "rig_time_s": self.rig_time_s,
            "stats": self.stats,
            "wire": self.wire,
            "final_state": self.final_state,
            "events": [{"t_s": t, "what": w, "last_command_s": c} for t, w, c in self.events],
            "last_echo": self.last_echo,
            "realtime": self.realtime,
        }


class RigRunner:
    """Runs a :class:`RigCore` on a rig-role :class:`~firmware_iface.link.Link` with lockstep
    or real-time pacing.

    Parameters
    ----------
    core : RigCore
    link : firmware_iface.link.Link
        The rig's end of the wire (:func:`open_rig_link`); closed by the caller.
    pacing : str
        ``"lockstep"`` or ``"realtime"`` (default: the core's config).
    clock : callable
        Monotonic wall clock in s (injected for tests).
    parent_alive : callable or None
        Checked about once per second; when it returns False the rig cuts its motors and
        exits (``--exit-with-parent``).
    spin_s : float
        Lockstep: after sending a sample, poll without blocking for at most this long
        before sleeping in the transport's wait, while the machine is not contended
        (:class:`~firmware_iface.link.spin.SpinPolicy`; 0, the default, disables it;
        ``trms-hil sim`` uses 2 ms: a rig process has a core to itself, a rig thread
        would only fight the host for the GIL).
    """

    def __init__(
        self,
        core: RigCore,
        link: Link,
        *,
        pacing: str | None = None,
        clock: Callable[[], float] = time.monotonic,
        parent_alive: Callable[[], bool] | None = None,
        spin_s: float = 0.0,
    ) -> None:
        self.core = core
        self.link = link
        self.pacing = pacing or core.config.pacing
        if self.pacing not in PACINGS:
            raise ConfigError(f"pacing {self.pacing!r} not one of {', '.join(PACINGS)}")
        core.lockstep = self.pacing == "lockstep"
        self.clock = clock
        self.parent_alive = parent_alive
        self.spin_s = spin_s
        self.spin = SpinPolicy(spin_s, clock=clock)
        self._stop = False
        self._next_hb = 0.0
        self._next_parent_check = 0.0
        self._epoch = link.peer_lock.epoch
        self._relocked = False
        self._host_epoch = link.peer_lock.epoch
        self._host_resyncs = link.seq_counters.resyncs
        self._host_dups = link.seq_counters.duplicates
        self._last_host_hb = -math.inf
        self._armed_wall = -math.inf
        self._t0 = 0.0
        self._k = 0
        self._t_exit = 0.0
        self._privileges: Privileges | None = None

    def stop(self) -> None:
        """Ask :meth:`run` to return (safe from a signal handler)."""
        self._stop = True

    def _housekeeping(self, wall: float) -> str | None:
        epoch = self.link.peer_lock.epoch
        if wall >= self._next_hb or epoch != self._epoch:  # at once to a newly locked host
            self._relocked = epoch != self._epoch
            self._epoch = epoch
            self.link.send(self.core.heartbeat())
            self._next_hb = wall + self.core.config.heartbeat_period_s
        if self.parent_alive is not None and wall >= self._next_parent_check:
            self._next_parent_check = wall + 1.0
            if not self.parent_alive():
                return "parent_exited"
        return None

    def _handle_common(self, f: Any, t_s: float, wall: float) -> None:
        core = self.core
        if isinstance(f, ArmCommand):
            was_armed = core.armed
            self.link.send(core.on_arm(f, t_s))
            if core.armed and not was_armed:
                self._armed_wall = wall  # the host's heartbeats are due from now on
        elif isinstance(f, Heartbeat) and f.role is NodeRole.HOST:
            core.stats.host_heartbeats += 1
            self._last_host_hb = wall

    def _watch_host(self, wall: float, t_s: float) -> None:
        """Disarm when the armed rig's host heartbeats stop, or another host locks."""
        core = self.core
        epoch = self.link.peer_lock.epoch
        if epoch != self._host_epoch:
            if self._host_epoch > 0:
                core.lose_host(t_s)
            self._host_epoch = epoch
        resyncs = self.link.seq_counters.resyncs
        if resyncs != self._host_resyncs:  # the host's stream restarted: a new process
            self._host_resyncs = resyncs
            core.lose_host(t_s)
        since = max(self._last_host_hb, self._armed_wall)
        if core.armed and not core.heartbeat_lost and wall - since > core.config.heartbeat_timeout_s:
            core.lose_heartbeat(t_s, t_s - (wall - since))

    def _finish(self, reason: str, t_s: float) -> RigSummary:
        core = self.core
        core.stats.spin_backoffs = self.spin.contended
        core.cut_motors(t_s, reason)
        self.link.send(core.heartbeat())
        return RigSummary(
            reason,
            core.t_plant_s,
            dict(core.stats.__dict__),
            {**self.link.all_counters(), **self.link.codec_counters()},
            list(core.x),
            list(core.events),
            core.last_echo,
            {} if self._privileges is None else {**self._privileges.to_json(),
                                                 "text": self._privileges.describe()},
        )

    def run(self) -> RigSummary:
        """Run until stopped, idle, past ``duration_s`` or the parent exits."""
        if self.pacing == "lockstep":
            return self._run_lockstep()
        return self._run_realtime()

    def _run_lockstep(self) -> RigSummary:
        core = self.core
        cfg = core.config
        wall = self.clock()
        self._next_hb = wall
        if core.armed:
            self._armed_wall = wall
        # the heartbeat first: a host locks to the rig on it, then takes its frames
        self._housekeeping(wall)
        frame = core.first_sample()
        if frame is None:  # the whole run lies in a drop-out (or duration 0 < first period)
            return self._finish("duration", core.t_s)
        last_heard: float | None = None
        started = wall
        last_sent = wall
        spin = self.spin
        spin_until = spin.until(wall)
        dup_resent = False
        self.link.send(frame)
        waiting = self.link.input_waiting
        while not self._stop:
            wall = self.clock()
            if wall < spin_until and not waiting():
                # polling for the host's answer: one poll of the sockets per turn (an
                # empty read costs more); timers and host checks resume when it comes or
                # the polling ends (spin_s is far below the heartbeat and resend periods)
                if not spin.pause():
                    spin_until = wall
                continue
            reason = self._housekeeping(wall)
            if reason:
                return self._finish(reason, core.t_s)
            self._watch_host(wall, core.t_s)
            if last_heard is None:
                if wall - started > cfg.startup_timeout_s:
                    return self._finish("startup_timeout", core.t_s)
            elif wall - last_heard > cfg.idle_timeout_s:
                return self._finish("idle", core.t_s)
            dups = self.link.seq_counters.duplicates
            dup_now = dups != self._host_dups and not dup_resent
            if wall - last_sent > cfg.resend_s or self._relocked or dup_now:
                # resend on our timer, to a new host, or at once (once per sample) when
                # the host repeated its answer to the previous sample (it never got ours)
                self._relocked = False
                dup_resent = dup_resent or dup_now
                self._host_dups = dups
                if self.link.peer is None:  # no host yet: announce ourselves with it
                    self.link.send(core.heartbeat())
                self.link.send(frame)
                core.stats.resent_frames += 1
                last_sent = wall
                spin_until = spin.until(wall)
            # poll without blocking for a moment after each answer (the host's next frame
            # usually comes within ~100 µs; an idle core's wake-up costs more), yielding
            # the core between polls; sleep in the kernel once a yield shows that another
            # task wanted the core (SpinPolicy)
            spinning = wall < spin_until
            frames = self.link.recv(0.0 if spinning else min(cfg.resend_s, cfg.heartbeat_period_s))
            if not frames:
                if spinning and not spin.pause():
                    spin_until = wall
                continue
            wall = self.clock()
            last_heard = wall
            self._watch_host(wall, core.t_s)  # a new host before its frames are applied
            for f in frames:
                if isinstance(f, ActuatorFrame):
                    nxt = core.answer(f)
                    if nxt is None:
                        if core.finished:
                            return self._finish("duration", core.t_s)
                        continue  # stale: the resend timer repeats the current sample
                    frame = nxt
                    self.link.send(frame)
                    last_sent = wall
                    spin_until = spin.until(wall)
                    dup_resent = False
                else:
                    self._handle_common(f, core.t_s, wall)
        return self._finish("stopped", core.t_s)

    def _run_realtime(self) -> RigSummary:
        cfg = self.core.config
        # SCHED_FIFO is per thread; locked memory is the process's: only a rig that is its
        # process's main thread asks for it
        main = threading.current_thread() is threading.main_thread()
        # the codec's dialect module is imported on first need (a stranger's message):
        # not inside the real-time loop, where it would be a stall of its own
        load = getattr(self.link.codec, "load_dialect", None)
        if load is not None:
            load()
        self._privileges = acquire(cfg.rt_priority, cfg.lock_memory and main)
        try:
            self.start_realtime(self.clock())
            t0 = self._t0
            while not self._stop:
                wall = self.clock()
                reason, wake = self.realtime_step(wall)
                if reason:
                    return self._finish(reason, self._t_exit)
                # wait for the next sample, or for the moment the command timeout runs
                # out between two samples (the motors are cut on time, not at the next)
                self._apply(self.link.recv(max(0.0, wake - self.clock())), t0)
                self.realtime_watchdog(self.clock())
            return self._finish("stopped", self.clock() - t0)
        finally:
            if self._privileges is not None:
                self._privileges.release()

    # The real-time rig as steps with the wall time passed in (``_run_realtime`` is the
    # loop around them; tests drive them with their own clock).
    def start_realtime(self, wall: float) -> None:
        """Real time: the rig clock's origin is ``wall``; the first heartbeat goes out."""
        core = self.core
        self._t0 = wall
        self._k = 0
        self._next_hb = wall
        if core.armed:
            self._armed_wall = wall
        self._housekeeping(wall)  # the heartbeat before the first sample

    def realtime_step(self, wall: float) -> tuple[str | None, float]:
        """Real time, at wall time ``wall``, without blocking: send every sample due.

        The rig keeps rig time: samples are due at ``t0 + k·T``. When this process was
        stalled past several deadlines, the plant is integrated through the stall with
        the command it held and every sample owed is sent at once, each stamped with its
        own rig time, as a real rig's transmit queue holds them (at most
        ``backlog_samples``, the newest; the older ones are counted in
        ``backlog_dropped``). What the host sent meanwhile is read first: if its actuator
        frames are queued, the host was not silent (this process was) and the command
        timeout is not judged across the stall; they are applied at its end.

        Returns (exit reason or None, the wall time to wake at).
        """
        core = self.core
        cfg = core.config
        period = core.period_s
        t0 = self._t0
        if wall >= t0 + self._k * period:
            due = max(self._k + 1, int((wall - t0) / period + 1e-9) + 1)
            pending: list[Any] = []
            for _ in range(1000):  # bounded: at most this many queued reads
                got = self.link.recv(0.0)
                if not got:
                    break
                pending.extend(got)
            stalled = due - self._k > 1
            heard = stalled and any(type(f) is ActuatorFrame for f in pending)
            if stalled:
                st = core.stats
                st.stalls += 1
                st.overruns += due - self._k - 1
                late = wall - (t0 + self._k * period)
                if late > st.max_stall_s:
                    st.max_stall_s = late
                    st.max_stall_at_s = self._k * period
                if late >= 2.0 * period:
                    if len(st.long_stalls) < STALL_LOG_LEN:
                        st.long_stalls.append([round(self._k * period, 6), round(late, 6)])
                    else:
                        st.long_stalls_dropped += 1
            first_sent = due - cfg.backlog_samples
            for k in range(self._k, due):
                t_s = k * period
                if cfg.duration_s and t_s > cfg.duration_s + 1e-9:
                    self._t_exit = t_s
                    return "duration", wall
                frame = core.sample(t_s, judge_timeout=not heard)
                if frame is None:
                    continue
                if k < first_sent:
                    core.stats.backlog_dropped += 1
                    continue
                if k < due - 1:
                    core.stats.late_samples += 1
                self.link.send(frame)
            self._k = due
            if pending:  # a new host before its frames are applied
                self._watch_host(wall, max(core.t_plant_s, wall - t0))
            for f in pending:
                self._apply_one(f, max(core.t_plant_s, wall - t0), wall, judge_timeout=not heard)
        reason = self._housekeeping(wall)
        if reason:
            self._t_exit = wall - t0
            return reason, wall
        self._watch_host(wall, max(core.t_plant_s, wall - t0))
        wake = t0 + self._k * period
        if core.armed and not core.motor_cut:
            wake = min(wake, t0 + core.last_cmd_t_s + cfg.command_timeout_s + 1e-6)
        return None, wake

    def realtime_watchdog(self, wall: float) -> None:
        """Real time: cut the motors when the command timeout ran out at ``wall``."""
        core = self.core
        now = wall - self._t0
        if core.armed and not core.motor_cut and now > core.last_cmd_t_s + core.config.command_timeout_s:
            core.watchdog(max(core.t_plant_s, now))

    def _apply(self, frames: list[Any], t0: float) -> None:
        """Real time: apply received frames at their arrival time on the rig clock."""
        core = self.core
        if frames:  # a new host before its frames are applied
            wall = self.clock()
            self._watch_host(wall, max(core.t_plant_s, wall - t0))
        for f in frames:
            wall = self.clock()
            self._apply_one(f, max(core.t_plant_s, wall - t0), wall)

    def _apply_one(self, f: Any, t_s: float, wall: float, *, judge_timeout: bool = True) -> None:
        if isinstance(f, ActuatorFrame):
            self.core.on_actuator(f, t_s, judge_timeout=judge_timeout)
        else:
            self._handle_common(f, t_s, wall)


# ---------------------------------------------------------------------- assembly
def open_rig_link(url: str, config: RigConfig, faults: Sequence[Fault] = (), **options: Any) -> Link:
    """Open the rig's side of ``url`` (a MAVLink or CAN link URL) for ``config``: the
    shared :mod:`firmware_iface.link` backends in the ``rig`` role, with the config's ids,
    host lock, signing key and wire faults (the config's ``[faults]`` and the wire kinds
    of ``faults``, seen from the rig: ``tx`` its frames, ``rx`` the host's).

    Raises
    ------
    firmware_iface.errors.WireError
        Bad URL, key file or transport.
    """
    from firmware_iface.link import open_link, resolve_signing
    from firmware_iface.transport import parse_link_url

    parsed = parse_link_url(url)
    wire = list(faults)
    fs = config.faults
    if fs.drop_probability:
        wire.append(Fault("loss", (("p", fs.drop_probability), ("dir", "tx"))))
    if fs.corrupt_probability:
        wire.append(Fault("corrupt", (("p", fs.corrupt_probability), ("dir", "tx"))))
    tx, rx = wire_filters(wire, fs.seed)
    opts: dict[str, Any] = {"tx_filter": tx, "rx_filter": rx, "peer_timeout_s": config.host_timeout_s}
    if parsed.protocol == "can":
        opts.update(node_id=config.system_id, peer_node=config.host_system,
                    component_id=config.component_id)  # fmt: skip
    else:
        signing = resolve_signing(url, config.signing, config.signing_key_file, name="rig")
        opts.update(system_id=config.system_id, component_id=config.component_id,
                    peer_system=config.host_system, signing=signing)  # fmt: skip
    opts.update(options)
    return open_link(url, "rig", **opts)


__all__ = [
    "RigConfig",
    "RigCore",
    "RigRunner",
    "RigStats",
    "RigSummary",
    "load_rig_config",
    "open_rig_link",
    "parse_rig_config",
]
