"""CAN codec for ``trms.dbc`` (cantools) on python-can messages.

All frames are classic CAN, 11-bit identifiers, little-endian (Intel) signals. The sensor
sample is split over three 8-byte frames TRMS_SENSOR_A/B/C sent in that order and
reassembled here by sequence number. Sequence numbers and rig time are carried modulo
2**16 / 2**32 and unwrapped by the decoder into running counters (exact as long as fewer
than 2**15 frames or 35 minutes pass between two received frames).

Values are encoded to raw integer counts by :mod:`firmware_iface.units` (range-checked) and
packed by cantools with ``scaling=False``, so no float rounding happens inside cantools.

``decode`` never raises on input: bad frames are counted in :class:`CodecCounters`.
"""

from __future__ import annotations

import functools
from pathlib import Path
from typing import Any

import can
import cantools

from firmware_iface.counters import CodecCounters
from firmware_iface.errors import EncodeRangeError, WireError
from firmware_iface.frames import (
    AckResult,
    ActuatorFrame,
    ArmCommand,
    CommandAck,
    Frame,
    Heartbeat,
    NodeRole,
    NodeState,
    SensorFrame,
)
from firmware_iface.units import (
    ANGLE_MAX_RAD,
    RATE_MAX_RAD_S,
    ROTOR_MAX_RAD_S,
    VOLTAGE_MAX_V,
    check_uint,
    to_counts,
    unwrap,
)

DBC_PATH = Path(__file__).with_name("trms.dbc")

ID_ARM = 0x100
ID_ACK = 0x101
ID_ACTUATOR = 0x108
ID_SENSOR_A = 0x110
ID_SENSOR_B = 0x111
ID_SENSOR_C = 0x112
ID_HEARTBEAT_RIG = 0x130
ID_HEARTBEAT_HOST = 0x131

_ANGLE_MAX = round(ANGLE_MAX_RAD * 1e6)
_RATE_MAX = round(RATE_MAX_RAD_S * 1e3)
_ROTOR_MAX = round(ROTOR_MAX_RAD_S * 2)
_VOLT_MAX = round(VOLTAGE_MAX_V * 1e3)
#: Incomplete sensor samples kept for reassembly before the oldest is dropped.
MAX_PENDING = 4
#: A pending sample this many sequence numbers older than a completed one is dropped.
REORDER_WINDOW = 2


@functools.cache
def load_database() -> Any:
    """Load ``trms.dbc`` with cantools (a ``cantools.database.can.Database``).

    Parsed once per process and shared (codecs only read it).
    """
    return cantools.database.load_file(str(DBC_PATH))


class CanCodec:
    """Encode frames to python-can messages and decode them back, for one node.

    Parameters
    ----------
    node_id : int
        Our node id (CAN equivalent of the MAVLink system id, 1..255): targeted frames
        (TRMS_ARM, TRMS_ACK) naming another node are dropped as ``wrong_system``.
    peer_node : int or None
        If set, heartbeats from another node are dropped as ``wrong_system``.
    database : cantools Database or None
        Defaults to :func:`load_database`.

    Attributes
    ----------
    counters : CodecCounters
        Live decoder counters.
    """

    def __init__(self, node_id: int, *, peer_node: int | None = None, database: Any = None):
        if not 1 <= node_id <= 255:
            raise WireError(f"CAN node_id {node_id} not in 1..255")
        self.node_id = node_id
        self.peer_node = peer_node
        self.db = database if database is not None else load_database()
        self.counters = CodecCounters()
        m = self.db.get_message_by_frame_id
        self._msg = {
            fid: m(fid)
            for fid in (
                ID_ARM,
                ID_ACK,
                ID_ACTUATOR,
                ID_SENSOR_A,
                ID_SENSOR_B,
                ID_SENSOR_C,
                ID_HEARTBEAT_RIG,
                ID_HEARTBEAT_HOST,
            )
        }
        self._pending: dict[int, dict[int, dict[str, int]]] = {}
        self._last_sensor_seq: int | None = None
        self._last_time_us: int | None = None
        self._last_act_seq: int | None = None
        self._last_echo: int | None = None

    # ------------------------------------------------------------------ encoding
    def _message(self, frame_id: int, raw: dict[str, int]) -> can.Message:
        data = self._msg[frame_id].encode(raw, scaling=False, strict=False)
        return can.Message(arbitration_id=frame_id, data=data, is_extended_id=False)

    def encode_sensor(self, f: SensorFrame) -> list[can.Message]:
        """Encode a :class:`SensorFrame` as TRMS_SENSOR_A, _B, _C (send in this order).

        Raises
        ------
        EncodeRangeError
            If a value is not finite or outside the wire table's range.
        """
        seq = check_uint(f.seq, 32, "seq")
        time_us = check_uint(f.rig_time_us, 64, "rig_time_us")
        try:
            a = {
                "seq": seq & 0xFFFF,
                "pitch": to_counts(f.pitch_rad, 1e6, ANGLE_MAX_RAD, "pitch_rad"),
                "yaw": to_counts(f.yaw_rad, 1e6, ANGLE_MAX_RAD, "yaw_rad"),
            }
            b = {
                "seq8": seq & 0xFF,
                "pitch_rate": to_counts(
                    f.pitch_rate_rad_s, 1e3, RATE_MAX_RAD_S, "pitch_rate_rad_s"
                ),
                "yaw_rate": to_counts(f.yaw_rate_rad_s, 1e3, RATE_MAX_RAD_S, "yaw_rate_rad_s"),
                "main_rotor": to_counts(
                    f.main_rotor_rad_s, 2.0, ROTOR_MAX_RAD_S, "main_rotor_rad_s"
                ),
                "tail_rotor": to_counts(
                    f.tail_rotor_rad_s, 2.0, ROTOR_MAX_RAD_S, "tail_rotor_rad_s"
                ),
            }
        except TypeError as exc:
            raise EncodeRangeError(f"sensor frame: {exc}") from None
        c = {
            "seq": seq & 0xFFFF,
            "time_us": time_us & 0xFFFFFFFF,
            "status": check_uint(int(f.status), 16, "status"),
        }
        return [
            self._message(ID_SENSOR_A, a),
            self._message(ID_SENSOR_B, b),
            self._message(ID_SENSOR_C, c),
        ]

    def encode_actuator(self, f: ActuatorFrame) -> can.Message:
        """Encode an :class:`ActuatorFrame` as TRMS_ACTUATOR.

        Raises
        ------
        EncodeRangeError
            If a value is not finite or outside the wire table's range.
        """
        try:
            raw = {
                "seq": check_uint(f.seq, 32, "seq") & 0xFFFF,
                "sensor_seq": check_uint(f.sensor_seq_echo, 32, "sensor_seq_echo") & 0xFFFF,
                "u1": to_counts(f.u1_v, 1e3, VOLTAGE_MAX_V, "u1_v"),
                "u2": to_counts(f.u2_v, 1e3, VOLTAGE_MAX_V, "u2_v"),
                "flags": check_uint(int(f.flags), 4, "flags"),
            }
        except TypeError as exc:
            raise EncodeRangeError(f"actuator frame: {exc}") from None
        return self._message(ID_ACTUATOR, raw)

    def encode_heartbeat(self, hb: Heartbeat) -> can.Message:
        """Encode a :class:`Heartbeat` as TRMS_HEARTBEAT_RIG or _HOST (by ``hb.role``)."""
        fid = ID_HEARTBEAT_RIG if NodeRole(hb.role) is NodeRole.RIG else ID_HEARTBEAT_HOST
        raw = {
            "node_id": check_uint(hb.system_id, 8, "system_id"),
            "component_id": check_uint(hb.component_id, 8, "component_id"),
            "state": int(NodeState(hb.state)),
            "armed": 1 if hb.armed else 0,
            "status": check_uint(int(hb.status), 16, "status"),
        }
        return self._message(fid, raw)

    def encode_arm(self, cmd: ArmCommand) -> can.Message:
        """Encode an :class:`ArmCommand` as TRMS_ARM."""
        raw = {
            "target_system": check_uint(cmd.target_system, 8, "target_system"),
            "target_component": check_uint(cmd.target_component, 8, "target_component"),
            "arm": 1 if cmd.arm else 0,
        }
        return self._message(ID_ARM, raw)

    def encode_ack(self, ack: CommandAck) -> can.Message:
        """Encode a :class:`CommandAck` as TRMS_ACK."""
        raw = {
            "command": check_uint(ack.command, 16, "command"),
            "result": int(AckResult(ack.result)),
            "target_system": check_uint(ack.target_system, 8, "target_system"),
            "target_component": check_uint(ack.target_component, 8, "target_component"),
        }
        return self._message(ID_ACK, raw)

    def encode(self, frame: Frame) -> list[can.Message]:
        """Encode any frame as a list of CAN messages (three for a sensor frame, else one)."""
        if isinstance(frame, SensorFrame):
            return self.encode_sensor(frame)
        if isinstance(frame, ActuatorFrame):
            return [self.encode_actuator(frame)]
        if isinstance(frame, Heartbeat):
            return [self.encode_heartbeat(frame)]
        if isinstance(frame, ArmCommand):
            return [self.encode_arm(frame)]
        if isinstance(frame, CommandAck):
            return [self.encode_ack(frame)]
        raise WireError(f"cannot encode {type(frame).__name__}")

    # ------------------------------------------------------------------ decoding
    def decode(self, msg: can.Message) -> Frame | None:
        """Decode one CAN message; return a frame, or None (a sensor part, or a bad frame).

        Never raises on input.
        """
        c = self.counters
        if msg.is_error_frame or msg.is_remote_frame or msg.is_extended_id:
            c.unknown_id += 1
            return None
        fid = msg.arbitration_id
        spec = self._msg.get(fid)
        if spec is None:
            c.unknown_id += 1
            return None
        data = bytes(msg.data)
        if len(data) < spec.length:
            c.truncated += 1
            return None
        if len(data) > spec.length:
            c.bad_length += 1
            return None
        try:
            raw = spec.decode(data, decode_choices=False, scaling=False)
        except Exception:  # cantools raises its own DecodeError on junk
            c.out_of_range += 1
            return None
        try:
            if fid == ID_SENSOR_A or fid == ID_SENSOR_B or fid == ID_SENSOR_C:
                return self._sensor_part(fid, raw)
            if fid == ID_ACTUATOR:
                return self._actuator(raw)
            if fid == ID_HEARTBEAT_RIG or fid == ID_HEARTBEAT_HOST:
                return self._heartbeat(fid, raw)
            if fid == ID_ARM:
                return self._arm(raw)
            return self._ack(raw)
        except ValueError:  # an enum value we do not model
            c.out_of_range += 1
            return None

    def decode_all(self, msgs: list[can.Message]) -> list[Frame]:
        """Decode several messages; return the complete frames in order."""
        out = []
        for m in msgs:
            f = self.decode(m)
            if f is not None:
                out.append(f)
        return out

    def _sensor_part(self, fid: int, raw: dict[str, int]) -> SensorFrame | None:
        c = self.counters
        key = raw["seq8"] if fid == ID_SENSOR_B else raw["seq"] & 0xFF
        entry = self._pending.get(key)
        if entry is not None:
            seq16 = raw.get("seq")
            other = entry.get(ID_SENSOR_C if fid == ID_SENSOR_A else ID_SENSOR_A)
            if fid in entry or (seq16 is not None and other is not None and other["seq"] != seq16):
                # a stale part from 256 samples ago (or a repeat): drop the old sample
                c.incomplete += 1
                entry = None
        if entry is None:
            entry = {}
            self._pending.pop(key, None)
            self._pending[key] = entry
            while len(self._pending) > MAX_PENDING:
                oldest = next(iter(self._pending))
                del self._pending[oldest]
                c.incomplete += 1
        entry[fid] = raw
        if len(entry) < 3:
            return None
        del self._pending[key]
        # parts of samples more than REORDER_WINDOW older than this one will never complete
        for old in [k for k in self._pending if REORDER_WINDOW < ((key - k) & 0xFF) < 128]:
            del self._pending[old]
            c.incomplete += 1
        a = entry[ID_SENSOR_A]
        b = entry[ID_SENSOR_B]
        cc = entry[ID_SENSOR_C]
        if not (
            -_ANGLE_MAX <= a["pitch"] <= _ANGLE_MAX
            and -_ANGLE_MAX <= a["yaw"] <= _ANGLE_MAX
            and -_RATE_MAX <= b["pitch_rate"] <= _RATE_MAX
            and -_RATE_MAX <= b["yaw_rate"] <= _RATE_MAX
            and -_ROTOR_MAX <= b["main_rotor"] <= _ROTOR_MAX
            and -_ROTOR_MAX <= b["tail_rotor"] <= _ROTOR_MAX
        ):
            c.out_of_range += 1
            return None
        seq = unwrap(self._last_sensor_seq, a["seq"], 16)
        t_us = unwrap(self._last_time_us, cc["time_us"], 32)
        if seq < 0 or t_us < 0:
            c.out_of_range += 1
            return None
        self._last_sensor_seq = seq
        self._last_time_us = t_us
        c.frames_ok += 1
        return SensorFrame(
            seq,
            t_us,
            a["pitch"] / 1e6,
            a["yaw"] / 1e6,
            b["pitch_rate"] / 1e3,
            b["yaw_rate"] / 1e3,
            b["main_rotor"] / 2.0,
            b["tail_rotor"] / 2.0,
            cc["status"],
        )

    def _actuator(self, raw: dict[str, int]) -> ActuatorFrame | None:
        c = self.counters
        if not (-_VOLT_MAX <= raw["u1"] <= _VOLT_MAX and -_VOLT_MAX <= raw["u2"] <= _VOLT_MAX):
            c.out_of_range += 1
            return None
        seq = unwrap(self._last_act_seq, raw["seq"], 16)
        echo = unwrap(self._last_echo, raw["sensor_seq"], 16)
        if seq < 0 or echo < 0:
            c.out_of_range += 1
            return None
        self._last_act_seq = seq
        self._last_echo = echo
        c.frames_ok += 1
        return ActuatorFrame(seq, echo, raw["u1"] / 1e3, raw["u2"] / 1e3, raw["flags"])

    def _heartbeat(self, fid: int, raw: dict[str, int]) -> Heartbeat | None:
        c = self.counters
        if self.peer_node is not None and raw["node_id"] != self.peer_node:
            c.wrong_system += 1
            return None
        if raw["armed"] > 1:
            c.out_of_range += 1
            return None
        c.frames_ok += 1
        return Heartbeat(
            raw["node_id"],
            raw["component_id"],
            NodeRole.RIG if fid == ID_HEARTBEAT_RIG else NodeRole.HOST,
            NodeState(raw["state"]),
            bool(raw["armed"]),
            raw["status"],
        )

    def _arm(self, raw: dict[str, int]) -> ArmCommand | None:
        c = self.counters
        if raw["target_system"] not in (0, self.node_id):
            c.wrong_system += 1
            return None
        if raw["arm"] > 1:
            c.out_of_range += 1
            return None
        c.frames_ok += 1
        return ArmCommand(bool(raw["arm"]), raw["target_system"], raw["target_component"])

    def _ack(self, raw: dict[str, int]) -> CommandAck | None:
        c = self.counters
        if raw["target_system"] not in (0, self.node_id):
            c.wrong_system += 1
            return None
        result = AckResult(raw["result"])
        c.frames_ok += 1
        return CommandAck(raw["command"], result, raw["target_system"], raw["target_component"])
