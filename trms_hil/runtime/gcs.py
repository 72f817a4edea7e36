"""Ground-station side over MAVLink (QGroundControl, MAVProxy, pymavlink scripts).

The service appears as a vehicle: HEARTBEAT at 1 Hz from component 1 of its system id
(MAV_TYPE_GENERIC, MAV_AUTOPILOT_GENERIC; ``custom_mode`` is the service state, see
:data:`MODE_NAMES`, with MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, SAFETY_ARMED while armed and
AUTO_ENABLED while RUNNING), ATTITUDE at a configurable rate (pitch θ, yaw φ and their
rates; roll 0), NAMED_VALUE_FLOAT at a configurable rate (:data:`NAMED_VALUES`: the
reference, the applied voltages, the state and failsafe reason, for a ground station's
graph), STATUSTEXT on every state change, COMMAND_LONG MAV_CMD_COMPONENT_ARM_DISARM
answered with COMMAND_ACK, and the PARAM protocol (PARAM_REQUEST_LIST / _READ /
PARAM_SET -> PARAM_VALUE) for the :class:`~trms_hil.runtime.state.Tunables`.
docs/ground-station.md shows MAVProxy and QGroundControl on it.

What a ground station may do is bounded:

- commands (ARM/DISARM, PARAM_SET, any COMMAND_LONG) are taken only from the configured
  ground-station system ids (default 255, the usual GCS id); with signing on, unsigned
  and wrong-key frames never get that far (the codec refuses them);
- an ARM is answered IN_PROGRESS, then ACCEPTED when the rig confirms, or DENIED with a
  STATUSTEXT when it expires (the rig was not ready in time) or no rig is there yet;
- PARAM_SET is range-checked (the same bounds as the configuration file) before anything
  else, and a safety limit cannot be loosened while armed; the answer is the value in
  force from the next cycle, as the PARAM protocol wants.

Heartbeat and ATTITUDE run on this object's own monotonic clock, so a ground station hears
the service from the start, whether or not a rig has appeared. All of this runs in the
loop thread, polled once per cycle without blocking; a poll decodes at most
``budget.frames`` datagrams and drops the rest of the queue unread.
"""

from __future__ import annotations

import dataclasses
import math
import struct
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

from firmware_iface.errors import LinkUrlError, WireError
from firmware_iface.frames import ARM_DISARM_COMMAND, ArmCommand
from firmware_iface.link import ReadBudget
from firmware_iface.mavlink.codec import MAV, MavlinkCodec
from firmware_iface.mavlink.signing import SigningConfig
from firmware_iface.transport import UdpInEndpoint, open_endpoint, parse_link_url
from sim.validate import spec_of
from trms_hil.core.errors import LinkError
from trms_hil.core.types import State
from trms_hil.runtime.state import Tunables, max_timeout_periods

DEFAULT_GCS_URL = "mavlink:udpout:127.0.0.1:14550"
#: The usual ground-station system id (QGroundControl, MAVProxy).
DEFAULT_GCS_IDS = (255,)
MAV_RESULT_IN_PROGRESS = 5
#: MAVLink FTP (FILE_TRANSFER_PROTOCOL payload): NAK opcode and "unknown command"; the
#: service has no file system, and a NAK makes a ground station that tries parameters over
#: FTP first (MAVProxy, QGroundControl) fall back to the PARAM protocol at once.
_FTP_NAK, _FTP_ERR_UNKNOWN_COMMAND = 129, 7
_FTP_HEADER = struct.Struct("<HBBBBBBI")  # seq, session, opcode, size, req_opcode, burst, pad, offset

#: HEARTBEAT ``custom_mode`` -> the name a ground station shows (the service state; the
#: MAVProxy module ``trms_hil.runtime.gcs_mavproxy`` registers this table).
MODE_NAMES: dict[int, str] = {int(s): s.name for s in State}

#: NAMED_VALUE_FLOAT names (upper case, <= 10 characters, as MAVProxy's ``graph
#: NAMED_VALUE_FLOAT[NAME].value`` wants them) and their units.
NAMED_VALUES: dict[str, str] = {
    "REF_PITCH": "rad",  # pitch reference (after the REF_PITCH_GAIN parameter)
    "REF_YAW": "rad",  # yaw reference
    "U1_V": "V",  # main-rotor voltage sent (after saturation)
    "U2_V": "V",  # tail-rotor voltage sent
    "STATE": "",  # MODE_NAMES' number
    "FS_REASON": "",  # failsafe reason number (0: none; docs/service.md)
}


@dataclass(frozen=True)
class Param:
    """One PARAM-protocol value: its name (<= 16 chars), the Tunables field it sets, its
    bounds, and whether it is an integer."""

    name: str
    field: str
    lo: float
    hi: float
    integer: bool = False


@dataclass
class GcsCounters:
    heartbeats: int = 0
    attitudes: int = 0
    named_values: int = 0
    statustexts: int = 0
    commands: int = 0
    commands_refused: int = 0
    params_sent: int = 0
    params_set: int = 0
    params_refused: int = 0
    not_allowed: int = 0
    ftp_refused: int = 0
    #: datagrams read and decoded (each one counted once; beyond a poll's budget: budget_dropped)
    datagrams: int = 0
    budget_dropped: int = 0
    send_errors: int = 0


class GroundStation:
    """MAVLink ground-station endpoint of the service.

    Parameters
    ----------
    url : str
        Link URL (default ``mavlink:udpout:127.0.0.1:14550``; ``udpin`` waits for the GCS
        and then answers only the first allowed one).
    loop : ServiceLoop
        For arm/disarm requests, the tunables and the current state and measurement.
    params : list of Param
        The PARAM protocol's table (:func:`standard_params`).
    system_id : int
        Our system id (not 0 or 255).
    attitude_rate_hz : float
        ATTITUDE rate (default 20 Hz; 0: none).
    values_rate_hz : float
        Rate of the :data:`NAMED_VALUES` set (default 10 Hz; 0: none).
    signing : SigningConfig or None
        Sign everything and refuse unsigned frames.
    allowed_ids : sequence of int
        Ground-station system ids whose commands are taken (default 255).
    clock : callable
        Monotonic clock for heartbeat and ATTITUDE timing (injected in tests).
    clock_unix_s : callable or None
        Wall clock for signing timestamps (injected in tests).
    budget : ReadBudget
        Datagrams decoded per poll.
    """

    def __init__(
        self,
        url: str,
        loop: Any,
        params: list[Param],
        *,
        system_id: int = 1,
        attitude_rate_hz: float = 20.0,
        values_rate_hz: float = 10.0,
        signing: SigningConfig | None = None,
        allowed_ids: Sequence[int] = DEFAULT_GCS_IDS,
        clock: Callable[[], float] = time.monotonic,
        clock_unix_s: Callable[[], float] | None = None,
        budget: ReadBudget | None = None,
    ) -> None:
        if system_id in (0, 255) or not 1 <= system_id <= 254:
            raise LinkError(f"ground-station system id must be in 1..254, got {system_id}")
        try:
            self.codec = MavlinkCodec(system_id, 1, signing=signing, clock_unix_s=clock_unix_s)
            parsed = parse_link_url(url)
            kw = {"auto_peer": False, "drop_without_peer": True} if parsed.transport == "udpin" else {}
            self.endpoint = open_endpoint(parsed, **kw)
        except LinkUrlError as exc:  # a malformed URL is bad input (exit 2) everywhere
            raise LinkUrlError(f"ground station: {exc}") from None
        except WireError as exc:
            raise LinkError(f"ground station {url}: {exc}") from None
        self.url = url
        self.loop = loop
        self.params = {p.name: p for p in params}
        self._order = [p.name for p in params]
        self.allowed_ids = frozenset(allowed_ids)
        self.attitude_period_s = 1.0 / attitude_rate_hz if attitude_rate_hz > 0 else math.inf
        self.values_period_s = 1.0 / values_rate_hz if values_rate_hz > 0 else math.inf
        self._names = [n.encode() for n in NAMED_VALUES]
        self.clock = clock
        self.budget = budget if budget is not None else ReadBudget()
        self.counters = GcsCounters()
        self._next_hb = -math.inf
        self._next_att = -math.inf
        self._next_values = -math.inf
        self._closed = False
        self._announced = False
        self._udpin = isinstance(self.endpoint, UdpInEndpoint)
        self._src: list[int] = []
        self._arm_waiting: list[tuple[int, int]] = []  # who asked, answered when it settles
        loop.listeners.append(self._on_transition)
        loop.arm_listeners.append(self._on_arm_result)

    # ------------------------------------------------------------------ sending
    def _send(self, msg: Any) -> None:
        try:
            self.endpoint.send(self.codec.encode_message(msg))
        except (OSError, WireError):
            self.counters.send_errors += 1

    def _heartbeat(self) -> None:
        st = self.loop.state
        base = MAV.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        if st in (State.ARMED, State.RUNNING, State.FAILSAFE):
            base |= MAV.MAV_MODE_FLAG_SAFETY_ARMED
        if st == State.RUNNING:  # the scenario's reference program drives the rig
            base |= MAV.MAV_MODE_FLAG_AUTO_ENABLED
        status = {
            State.DISARMED: MAV.MAV_STATE_STANDBY,
            State.ARMED: MAV.MAV_STATE_ACTIVE,
            State.RUNNING: MAV.MAV_STATE_ACTIVE,
            State.FAILSAFE: MAV.MAV_STATE_CRITICAL,
        }[st]
        self._send(MAV.MAVLink_heartbeat_message(
            MAV.MAV_TYPE_GENERIC, MAV.MAV_AUTOPILOT_GENERIC, base, int(st), status, 3
        ))  # fmt: skip
        self.counters.heartbeats += 1

    def _attitude(self, t_s: float) -> None:
        m = self.loop.last_sensor
        if m is None:
            return
        self._send(MAV.MAVLink_attitude_message(
            int(max(0.0, t_s) * 1000) & 0xFFFFFFFF, 0.0, m.pitch_rad, m.yaw_rad,
            0.0, m.pitch_rate_rad_s, m.yaw_rate_rad_s,
        ))  # fmt: skip
        self.counters.attitudes += 1

    def _named_values(self, t_s: float) -> None:
        loop = self.loop
        ref = loop.last_ref
        u = loop.last_u
        ms = int(max(0.0, t_s) * 1000) & 0xFFFFFFFF
        values = (ref[0], ref[1], u[0], u[1], float(int(loop.state)), float(int(loop.sm.reason)))
        msg = MAV.MAVLink_named_value_float_message
        for name, value in zip(self._names, values):
            self._send(msg(ms, name, float(value)))
        self.counters.named_values += len(values)

    def statustext(self, text: str, severity: int = 6) -> None:
        """Send a STATUSTEXT (severity 6 = INFO, 4 = WARNING, 2 = CRITICAL)."""
        self._send(MAV.MAVLink_statustext_message(severity, text[:50].encode(), 0, 0))
        self.counters.statustexts += 1

    def _ack(self, command: int, result: int, src: int) -> None:
        self._send(MAV.MAVLink_command_ack_message(command, result, 0, 0, src >> 8, src & 0xFF))

    def _on_transition(self, t_s: float, old: State, new: State, why: str) -> None:
        sev = 2 if new == State.FAILSAFE else 6
        self.statustext(f"TRMS {new.name}: {why}", sev)

    def _on_arm_result(self, t_s: float, accepted: bool, why: str) -> None:
        waiting, self._arm_waiting = self._arm_waiting, []
        for sysid, compid in waiting:
            self._ack(ARM_DISARM_COMMAND, MAV.MAV_RESULT_ACCEPTED if accepted else
                      MAV.MAV_RESULT_DENIED, sysid << 8 | compid)  # fmt: skip
        if not accepted:
            self.statustext(f"arm denied: {why}", 4)

    def _param_value(self, name: str) -> None:
        p = self.params[name]
        value = getattr(self.loop.next_tunables, p.field)
        mav_type = MAV.MAV_PARAM_TYPE_INT32 if p.integer else MAV.MAV_PARAM_TYPE_REAL32
        self._send(MAV.MAVLink_param_value_message(
            name.encode(), float(value), mav_type, len(self._order), self._order.index(name)
        ))  # fmt: skip
        self.counters.params_sent += 1

    # ------------------------------------------------------------------ receiving
    def _allowed(self, src: int) -> bool:
        if (src >> 8) in self.allowed_ids:
            return True
        self.counters.not_allowed += 1
        return False

    def _handle(self, msg: Any, src: int, addr: Any) -> None:
        if isinstance(msg, ArmCommand):
            self.counters.commands += 1
            if not self._allowed(src):
                return
            self._arm_command(msg.arm, src)
            return
        mtype = msg.get_type() if hasattr(msg, "get_type") else ""
        if mtype == "PARAM_REQUEST_LIST":
            for name in self._order:
                self._param_value(name)
        elif mtype == "PARAM_REQUEST_READ":
            name = _param_name(msg.param_id)
            if not name and 0 <= msg.param_index < len(self._order):
                name = self._order[msg.param_index]
            if name in self.params:
                self._param_value(name)
        elif mtype == "PARAM_SET":
            if self._allowed(src):
                self._param_set(_param_name(msg.param_id), msg.param_value)
        elif mtype == "FILE_TRANSFER_PROTOCOL":
            self._ftp_nak(msg, src)
        elif mtype == "COMMAND_LONG":
            self.counters.commands += 1
            if self._allowed(src):
                self._ack(msg.command, MAV.MAV_RESULT_UNSUPPORTED, src)

    def _ftp_nak(self, msg: Any, src: int) -> None:
        if msg.target_system not in (0, self.codec.system_id):
            return
        raw = bytes(msg.payload)
        if len(raw) < _FTP_HEADER.size:
            return
        seq, session, opcode = _FTP_HEADER.unpack_from(raw)[:3]
        reply = _FTP_HEADER.pack((seq + 1) & 0xFFFF, session, _FTP_NAK, 1, opcode, 0, 0, 0)
        reply += bytes([_FTP_ERR_UNKNOWN_COMMAND])
        self._send(MAV.MAVLink_file_transfer_protocol_message(
            0, src >> 8, src & 0xFF, reply.ljust(251, b"\0")
        ))  # fmt: skip
        self.counters.ftp_refused += 1

    def _arm_command(self, arm: bool, src: int) -> None:
        loop = self.loop
        if not arm:
            loop.request_disarm()
            self._ack(ARM_DISARM_COMMAND, MAV.MAV_RESULT_ACCEPTED, src)
            return
        if not loop.started:
            self.counters.commands_refused += 1
            self._ack(ARM_DISARM_COMMAND, MAV.MAV_RESULT_DENIED, src)
            self.statustext("arm denied: no rig yet", 4)
            return
        loop.request_arm()
        self._arm_waiting.append((src >> 8, src & 0xFF))
        self._ack(ARM_DISARM_COMMAND, MAV_RESULT_IN_PROGRESS, src)

    def _param_set(self, name: str, raw: Any) -> None:
        p = self.params.get(name)
        if p is None:
            self.counters.params_refused += 1
            return
        ok, why = False, ""
        try:
            value = float(raw)
        except (TypeError, ValueError):
            value = math.nan
        if not math.isfinite(value):  # before any rounding: NaN and inf are refused
            why = "not a finite number"
        elif not p.lo <= value <= p.hi:
            why = f"outside {p.lo:g}..{p.hi:g}"
        else:
            v: float | int = int(round(value)) if p.integer else value
            change = self.loop.propose(dataclasses.replace(self.loop.next_tunables,
                                                           **{p.field: v}))  # fmt: skip
            ok, why = change.accepted, change.reason
        if ok:
            self.counters.params_set += 1
            self.statustext(f"param {name} = {value:g}")
        else:
            self.counters.params_refused += 1
            self.statustext(f"{name} refused: {why}", 4)
        self._param_value(name)  # the value in force either way (PARAM protocol)

    def poll(self, t_s: float) -> None:
        """Non-blocking: handle what arrived, send heartbeat/attitude when due.

        ``t_s`` is the loop time (ATTITUDE's time stamp); the timing is this object's
        clock.
        """
        if self._closed:
            return
        if not self._announced:  # the operator learns the vehicle is up, whatever follows
            self._announced = True
            self.statustext(f"TRMS up: {self.loop.state.name}")
        ep = self.endpoint
        src = self._src
        n = 0
        try:
            while n < self.budget.frames:
                if self._udpin:
                    data, addr = ep.recv_from(0.0)
                else:
                    data, addr = ep.recv(0.0), None
                if not data:
                    break
                n += 1
                self.counters.datagrams += 1
                src.clear()
                msgs = self.codec.decode(data, src)
                for msg, s in zip(msgs, src):
                    if self._udpin and not ep.locked and (s >> 8) in self.allowed_ids:
                        ep.lock_peer(addr)  # answer this ground station only
                    self._handle(msg, s, addr)
            else:
                self.counters.budget_dropped += ep.discard(self.budget.drain)
        except (OSError, WireError):
            pass
        now = self.clock()
        if now >= self._next_hb:
            self._heartbeat()
            self._next_hb = now + 1.0
        if now >= self._next_att:
            self._attitude(t_s)
            self._next_att = now + self.attitude_period_s
        if now >= self._next_values:
            self._named_values(t_s)
            self._next_values = now + self.values_period_s

    def farewell(self, why: str) -> None:
        """The last word to the ground station: the run is over and why (NOTICE), with a
        final heartbeat so that it shows the state the service left in."""
        if self._closed:
            return
        self._heartbeat()
        self.statustext(f"TRMS stopped: {why}", 5)

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            self.endpoint.close()
            self.codec.close()


def _param_name(raw: Any) -> str:
    name = raw if isinstance(raw, str) else bytes(raw).decode("ascii", "replace")
    return name.rstrip("\x00")


def standard_params(loop: Any) -> list[Param]:
    """The PARAM table: reference amplitudes (gains on the scenario's steps), angle limits
    and the failsafe timeout. The bounds are the Tunables' field specs, i.e. those of the
    configuration file; the timeout is also held to 1 s of loop time at this rate."""

    def param(name: str, field: str, hi: float | None = None, integer: bool = False) -> Param:
        spec = spec_of(Tunables, field)
        assert spec.lo is not None and spec.hi is not None
        return Param(name, field, spec.lo, spec.hi if hi is None else hi, integer)

    return [
        param("REF_PITCH_GAIN", "ref_pitch_gain"),
        param("REF_YAW_GAIN", "ref_yaw_gain"),
        param("LIM_PITCH_RAD", "pitch_limit_rad"),
        param("LIM_YAW_RAD", "yaw_limit_rad"),
        param("FS_TIMEOUT_PER", "sensor_timeout_periods",
              hi=max_timeout_periods(loop.config.period_s), integer=True),
    ]


__all__ = ["DEFAULT_GCS_IDS", "DEFAULT_GCS_URL", "MODE_NAMES", "NAMED_VALUES", "GroundStation",
           "Param", "Tunables", "standard_params"]  # fmt: skip
