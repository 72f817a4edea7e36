"""Ground-station side over MAVLink (QGroundControl, MAVProxy, pymavlink scripts).

The service appears as a vehicle: HEARTBEAT at 1 Hz from component 1 of its system id
(MAV_TYPE_GENERIC, MAV_AUTOPILOT_GENERIC, armed flag from the state machine),
ATTITUDE at a configurable rate (pitch θ, yaw φ and their rates; roll 0), STATUSTEXT on
every state change, COMMAND_LONG MAV_CMD_COMPONENT_ARM_DISARM answered with COMMAND_ACK,
and the PARAM protocol (PARAM_REQUEST_LIST / _READ / PARAM_SET -> PARAM_VALUE) for the
tunable values. With signing on, frames from unsigned peers are refused by the codec, so
their commands are never seen.

All of this runs in the loop thread, polled once per cycle without blocking (one
``recv`` syscall when nothing arrived).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from firmware_iface.errors import WireError
from firmware_iface.frames import ARM_DISARM_COMMAND, ArmCommand
from firmware_iface.mavlink.codec import MAV, MavlinkCodec
from firmware_iface.mavlink.signing import SigningConfig
from firmware_iface.transport import open_endpoint
from trms_hil.core.errors import LinkError
from trms_hil.runtime.state import State

DEFAULT_GCS_URL = "mavlink:udpout:127.0.0.1:14550"


@dataclass
class Param:
    """One tunable value: name (<= 16 chars), value, bounds, and how to apply it."""

    name: str
    value: float
    lo: float
    hi: float
    apply: Callable[[float], None]
    integer: bool = False


@dataclass
class GcsCounters:
    heartbeats: int = 0
    attitudes: int = 0
    statustexts: int = 0
    commands: int = 0
    params_sent: int = 0
    params_set: int = 0
    params_refused: int = 0
    send_errors: int = 0


class GroundStation:
    """MAVLink ground-station endpoint of the service.

    Parameters
    ----------
    url : str
        Link URL (default ``mavlink:udpout:127.0.0.1:14550``; ``udpin`` waits for the GCS).
    loop : ServiceLoop
        For arm/disarm requests and the current state and measurement.
    params : list of Param
        The PARAM protocol's table.
    system_id : int
        Our system id (not 0 or 255).
    attitude_rate_hz : float
        ATTITUDE rate (default 20 Hz).
    signing_key : path or None
        Sign everything and refuse unsigned frames.
    """

    def __init__(
        self,
        url: str,
        loop: Any,
        params: list[Param],
        *,
        system_id: int = 1,
        attitude_rate_hz: float = 20.0,
        signing_key: str | Path | None = None,
    ) -> None:
        if system_id in (0, 255):
            raise LinkError(f"ground-station system id must not be 0 or 255, got {system_id}")
        try:
            signing = None if signing_key is None else SigningConfig.from_file(signing_key)
            self.codec = MavlinkCodec(system_id, 1, signing=signing)
            self.endpoint = open_endpoint(url)
        except WireError as exc:
            raise LinkError(f"ground station {url}: {exc}") from None
        self.url = url
        self.loop = loop
        self.params = {p.name: p for p in params}
        self._order = [p.name for p in params]
        self.attitude_period_s = 1.0 / attitude_rate_hz if attitude_rate_hz > 0 else math.inf
        self.counters = GcsCounters()
        self._next_hb = -math.inf
        self._next_att = -math.inf
        self._closed = False
        self._t = 0.0
        loop.listeners.append(self._on_transition)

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
            int(t_s * 1000) & 0xFFFFFFFF, 0.0, m.pitch_rad, m.yaw_rad,
            0.0, m.pitch_rate_rad_s, m.yaw_rate_rad_s,
        ))  # fmt: skip
        self.counters.attitudes += 1

    def statustext(self, text: str, severity: int = 6) -> None:
        """Send a STATUSTEXT (severity 6 = INFO, 2 = CRITICAL)."""
        self._send(MAV.MAVLink_statustext_message(severity, text[:50].encode(), 0, 0))
        self.counters.statustexts += 1

    def _on_transition(self, t_s: float, old: State, new: State, why: str) -> None:
        sev = 2 if new == State.FAILSAFE else 6
        self.statustext(f"TRMS {new.name}: {why}", sev)

    def _param_value(self, name: str) -> None:
        p = self.params[name]
        mav_type = MAV.MAV_PARAM_TYPE_INT32 if p.integer else MAV.MAV_PARAM_TYPE_REAL32
        self._send(MAV.MAVLink_param_value_message(
            name.encode(), float(p.value), mav_type, len(self._order), self._order.index(name)
        ))  # fmt: skip
        self.counters.params_sent += 1

    # ------------------------------------------------------------------ receiving
    def _handle(self, msg: Any, t_s: float) -> None:
        if isinstance(msg, ArmCommand):
            self.counters.commands += 1
            if msg.arm:
                self.loop.request_arm()
            else:
                self.loop.request_disarm()
            self._send(MAV.MAVLink_command_ack_message(ARM_DISARM_COMMAND, 0, 0, 0, 0, 0))
            return
        mtype = msg.get_type() if hasattr(msg, "get_type") else ""
        if mtype == "PARAM_REQUEST_LIST":
            for name in self._order:
                self._param_value(name)
        elif mtype == "PARAM_REQUEST_READ":
            name = msg.param_id if isinstance(msg.param_id, str) else msg.param_id.decode()
            name = name.rstrip("\x00")
            if not name and 0 <= msg.param_index < len(self._order):
                name = self._order[msg.param_index]
            if name in self.params:
                self._param_value(name)
        elif mtype == "PARAM_SET":
            name = msg.param_id if isinstance(msg.param_id, str) else msg.param_id.decode()
            name = name.rstrip("\x00")
            p = self.params.get(name)
            if p is None:
                self.counters.params_refused += 1
                return
            value = float(msg.param_value)
            if p.integer:
                value = float(round(value))
            if math.isfinite(value) and p.lo <= value <= p.hi:
                p.value = value
                p.apply(value)
                self.counters.params_set += 1
                self.statustext(f"param {name} = {value:g}")
            else:
                self.counters.params_refused += 1
            self._param_value(name)  # the current value either way (PARAM protocol)
        elif mtype == "COMMAND_LONG":
            self.counters.commands += 1
            self._send(MAV.MAVLink_command_ack_message(msg.command, 3, 0, 0, 0, 0))  # UNSUPPORTED

    def poll(self, t_s: float) -> None:
        """Non-blocking: handle what arrived, send heartbeat/attitude when due."""
        if self._closed:
            return
        try:
            data = self.endpoint.recv(0.0)
            while data:
                for msg in self.codec.decode(data):
                    self._handle(msg, t_s)
                data = self.endpoint.recv(0.0)
        except (OSError, WireError):
            pass
        if t_s >= self._next_hb:
            self._heartbeat()
            self._next_hb = t_s + 1.0
        if t_s >= self._next_att:
            self._attitude(t_s)
            self._next_att = t_s + self.attitude_period_s

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            self.endpoint.close()


def standard_params(loop: Any, ref_gains: list[float]) -> list[Param]:
    """The tunable values: reference amplitudes (as gains on the scenario's steps), angle
    limits and the failsafe timeout."""

    def set_limit(field: str) -> Callable[[float], None]:
        def apply(v: float) -> None:
            new = dataclasses.replace(loop.config.limits, **{field: v})
            loop.config = dataclasses.replace(loop.config, limits=new)
            loop.safety.limits = new

        return apply

    def set_gain(i: int) -> Callable[[float], None]:
        def apply(v: float) -> None:
            ref_gains[i] = v

        return apply

    lim = loop.config.limits
    return [
        Param("REF_PITCH_GAIN", ref_gains[0], 0.0, 2.0, set_gain(0)),
        Param("REF_YAW_GAIN", ref_gains[1], 0.0, 2.0, set_gain(1)),
        Param("LIM_PITCH_RAD", lim.pitch_limit_rad, 0.05, 1.5, set_limit("pitch_limit_rad")),
        Param("LIM_YAW_RAD", lim.yaw_limit_rad, 0.05, 3.2, set_limit("yaw_limit_rad")),
        Param("FS_TIMEOUT_PER", float(lim.sensor_timeout_periods), 1, 1000,
              lambda v: set_limit("sensor_timeout_periods")(int(v)), integer=True),
    ]
