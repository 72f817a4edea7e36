"""MAVLink 2 codec for the TRMS dialect on plain bytes (no mavutil, no file object).

Encoding builds frames directly (header, payload trimmed of trailing zeros as MAVLink 2
requires, CRC-16/MCRF4XX with the message's CRC extra, optional signature). Decoding scans a
whole buffer at once: ``bytes.find`` for the start marker, one CRC call and one
``struct.unpack_from`` per frame; the two hot messages (TRMS_SENSOR, TRMS_ACTUATOR) go
straight to :mod:`firmware_iface.frames`, every other dialect message is handed to the
generated module's decoder and returned as a pymavlink message object (HEARTBEAT,
COMMAND_LONG arm/disarm and COMMAND_ACK become frames). Measured against pymavlink's
``parse_buffer`` in ``tools/bench_wire.py``; this direct path is ~10x faster.

Decoding never raises on input bytes: bad frames are counted in :class:`CodecCounters`
and dropped, and the scan resynchronizes one byte after a bad start so the frame after a
corrupt or truncated one survives.
"""

from __future__ import annotations

import struct
from collections.abc import Callable
from typing import Any

from firmware_iface.counters import CodecCounters
from firmware_iface.errors import EncodeRangeError, WireError
from firmware_iface.frames import (
    ARM_DISARM_COMMAND,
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
from firmware_iface.mavlink import generated
from firmware_iface.mavlink.signing import SIGNATURE_LEN, SigningConfig, SigningState
from firmware_iface.units import (
    ANGLE_MAX_RAD,
    RATE_MAX_RAD_S,
    ROTOR_MAX_RAD_S,
    VOLTAGE_MAX_V,
    check_uint,
    to_counts,
)

try:  # pymavlink depends on fastcrc; keep a stdlib fallback anyway
    from fastcrc.crc16 import mcrf4xx as _crc
except ImportError:  # pragma: no cover - exercised only without fastcrc
    import binascii

    _REV8 = bytes(int(f"{i:08b}"[::-1], 2) for i in range(256))

    def _crc(data: Any, initial: int | None = None) -> int:  # type: ignore[misc]
        # CRC-16/MCRF4XX is the bit-reflected CRC-CCITT: reflect the input bytes, run the
        # non-reflected crc_hqx (initial value reflected too), reflect the 16-bit result.
        init = 0xFFFF if initial is None else initial
        init_r = (_REV8[init & 0xFF] << 8) | _REV8[init >> 8]
        r = binascii.crc_hqx(bytes(data).translate(_REV8), init_r)
        return (_REV8[r & 0xFF] << 8) | _REV8[r >> 8]


MAV = generated.trms
STX_V2 = 0xFD
HEADER_LEN = 10
#: Longest MAVLink 2 frame: header, 255 payload bytes, CRC, signature.
MAX_FRAME_LEN = HEADER_LEN + 255 + 2 + 13
IFLAG_SIGNED = 0x01
MSG_ID_SENSOR = MAV.MAVLINK_MSG_ID_TRMS_SENSOR
MSG_ID_ACTUATOR = MAV.MAVLINK_MSG_ID_TRMS_ACTUATOR

_HEADER = struct.Struct("<BBBBBBBHB")
_SENSOR = MAV.MAVLink_trms_sensor_message.unpacker  # <QIiiiiiiH (time_us, seq, ...)
_ACTUATOR = (
    MAV.MAVLink_trms_actuator_message.unpacker
)  # <IIhhBBB (seq, sensor_seq, u1, u2, ts, tc, flags)
_SENSOR_LEN = _SENSOR.size
_ACTUATOR_LEN = _ACTUATOR.size
_SENSOR_EXTRA = bytes((MAV.MAVLink_trms_sensor_message.crc_extra,))
_ACTUATOR_EXTRA = bytes((MAV.MAVLink_trms_actuator_message.crc_extra,))

# msgid -> (crc extra as a 1-byte bytes, full payload length)
_TABLE: dict[int, tuple[bytes, int]] = {
    mid: (bytes((cls.crc_extra,)), cls.unpacker.size) for mid, cls in MAV.mavlink_map.items()
}

_ANGLE_MAX = round(ANGLE_MAX_RAD * 1e6)
_RATE_MAX = round(RATE_MAX_RAD_S * 1e6)
_ROTOR_MAX = round(ROTOR_MAX_RAD_S * 1e3)
_VOLT_MAX = round(VOLTAGE_MAX_V * 1e3)

_ROLE_TO_TYPE = {NodeRole.RIG: MAV.MAV_TYPE_GENERIC, NodeRole.HOST: MAV.MAV_TYPE_ONBOARD_CONTROLLER}
_TYPE_TO_ROLE = {v: k for k, v in _ROLE_TO_TYPE.items()}
_STATE_TO_MAV = {
    NodeState.BOOT: MAV.MAV_STATE_BOOT,
    NodeState.STANDBY: MAV.MAV_STATE_STANDBY,
    NodeState.ACTIVE: MAV.MAV_STATE_ACTIVE,
    NodeState.CRITICAL: MAV.MAV_STATE_CRITICAL,
}
_MAV_TO_STATE = {v: k for k, v in _STATE_TO_MAV.items()}

Decoded = Frame | Any  # a frame, or a generated pymavlink MAVLink_message for other messages


class MavlinkCodec:
    """Encode and decode TRMS MAVLink 2 frames for one end of a link.

    Parameters
    ----------
    system_id, component_id : int
        Our identity: source of every outgoing frame, and the target that incoming targeted
        messages (TRMS_ACTUATOR, COMMAND_LONG, ...) must name (or 0 for broadcast).
    peer_system : int or None
        If set, frames from any other source system are dropped (``wrong_system``).
    target_system, target_component : int
        Written into outgoing TRMS_ACTUATOR frames (default: ``peer_system`` or 0, and 0).
    signing : SigningConfig or None
        MAVLink 2 signing; with it, outgoing frames are signed and unsigned, wrong-key and
        replayed incoming frames are refused and counted.
    clock_unix_s : callable
        Wall clock for signing timestamps (injected in tests).

    Attributes
    ----------
    counters : CodecCounters
        Live decoder counters.
    """

    def __init__(
        self,
        system_id: int,
        component_id: int = 1,
        *,
        peer_system: int | None = None,
        target_system: int | None = None,
        target_component: int = 0,
        signing: SigningConfig | None = None,
        clock_unix_s: Callable[[], float] | None = None,
    ) -> None:
        if not 1 <= system_id <= 255 or not 0 <= component_id <= 255:
            raise WireError(f"system_id {system_id} / component_id {component_id} out of range")
        self.system_id = system_id
        self.component_id = component_id
        self.peer_system = peer_system
        self.target_system = (peer_system or 0) if target_system is None else target_system
        self.target_component = target_component
        self.counters = CodecCounters()
        self._seq = 0
        self._pending = b""
        self._signing: SigningState | None = None
        if signing is not None:
            self._signing = (
                SigningState(signing, clock_unix_s)
                if clock_unix_s is not None
                else SigningState(signing)
            )
        self._scratch = MAV.MAVLink(None, system_id, component_id)
        self._decoder = MAV.MAVLink(None, 0, 0)

    def close(self) -> None:
        """Persist the signing timestamps (if any) and stop their writer (idempotent)."""
        if self._signing is not None:
            self._signing.close()

    # ------------------------------------------------------------------ encoding
    def _frame(self, msgid: int, extra: bytes, payload: bytes) -> bytes:
        plen = len(payload)
        while plen > 1 and payload[plen - 1] == 0:
            plen -= 1
        signing = self._signing
        signed = signing is not None and signing.config.sign_outgoing
        hdr = _HEADER.pack(
            STX_V2,
            plen,
            IFLAG_SIGNED if signed else 0,
            0,
            self._seq,
            self.system_id,
            self.component_id,
            msgid & 0xFFFF,
            msgid >> 16,
        )
        self._seq = (self._seq + 1) & 0xFF
        body = hdr + payload[:plen]
        crc = _crc(extra, _crc(body[1:]))
        frame = body + crc.to_bytes(2, "little")
        if signed:
            assert signing is not None
            frame += signing.sign(frame)
        return frame

    def encode_sensor(self, f: SensorFrame) -> bytes:
        """Encode a :class:`SensorFrame` as TRMS_SENSOR.

        Raises
        ------
        EncodeRangeError
            If a value is not finite or outside the wire table's range.
        """
        try:
            payload = _SENSOR.pack(
                check_uint(f.rig_time_us, 64, "rig_time_us"),
                check_uint(f.seq, 32, "seq"),
                to_counts(f.pitch_rad, 1e6, ANGLE_MAX_RAD, "pitch_rad"),
                to_counts(f.yaw_rad, 1e6, ANGLE_MAX_RAD, "yaw_rad"),
                to_counts(f.pitch_rate_rad_s, 1e6, RATE_MAX_RAD_S, "pitch_rate_rad_s"),
                to_counts(f.yaw_rate_rad_s, 1e6, RATE_MAX_RAD_S, "yaw_rate_rad_s"),
                to_counts(f.main_rotor_rad_s, 1e3, ROTOR_MAX_RAD_S, "main_rotor_rad_s"),
                to_counts(f.tail_rotor_rad_s, 1e3, ROTOR_MAX_RAD_S, "tail_rotor_rad_s"),
                check_uint(int(f.status), 16, "status"),
            )
        except TypeError as exc:
            raise EncodeRangeError(f"sensor frame: {exc}") from None
        return self._frame(MSG_ID_SENSOR, _SENSOR_EXTRA, payload)

    def encode_actuator(self, f: ActuatorFrame) -> bytes:
        """Encode an :class:`ActuatorFrame` as TRMS_ACTUATOR to ``target_system``.

        Raises
        ------
        EncodeRangeError
            If a value is not finite or outside the wire table's range.
        """
        try:
            payload = _ACTUATOR.pack(
                check_uint(f.seq, 32, "seq"),
                check_uint(f.sensor_seq_echo, 32, "sensor_seq_echo"),
                to_counts(f.u1_v, 1e3, VOLTAGE_MAX_V, "u1_v"),
                to_counts(f.u2_v, 1e3, VOLTAGE_MAX_V, "u2_v"),
                self.target_system,
                self.target_component,
                check_uint(int(f.flags), 8, "flags"),
            )
        except TypeError as exc:
            raise EncodeRangeError(f"actuator frame: {exc}") from None
        return self._frame(MSG_ID_ACTUATOR, _ACTUATOR_EXTRA, payload)

    def encode_message(self, msg: Any) -> bytes:
        """Encode any generated pymavlink message (e.g. ``MAV.MAVLink_statustext_message``)
        with our ids, sequence number and signing."""
        try:
            plain = msg.pack(self._scratch)
        except (struct.error, TypeError, ValueError) as exc:
            raise EncodeRangeError(f"{msg.get_type()}: {exc}") from None
        payload = plain[HEADER_LEN : HEADER_LEN + plain[1]]
        return self._frame(msg.get_msgId(), bytes((msg.crc_extra,)), payload)

    def encode_heartbeat(self, hb: Heartbeat) -> bytes:
        """Encode a :class:`Heartbeat` as HEARTBEAT (custom_mode carries the status bits).

        The header's source ids are ``hb.system_id``/``hb.component_id``.
        """
        base_mode = MAV.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        if hb.armed:
            base_mode |= MAV.MAV_MODE_FLAG_SAFETY_ARMED
        check_uint(hb.system_id, 8, "system_id")
        check_uint(hb.component_id, 8, "component_id")
        msg = MAV.MAVLink_heartbeat_message(
            _ROLE_TO_TYPE[NodeRole(hb.role)],
            MAV.MAV_AUTOPILOT_GENERIC,
            base_mode,
            check_uint(int(hb.status), 32, "status"),
            _STATE_TO_MAV[NodeState(hb.state)],
            3,
        )
        own = (self.system_id, self.component_id)
        self.system_id, self.component_id = hb.system_id, hb.component_id
        try:
            return self.encode_message(msg)
        finally:
            self.system_id, self.component_id = own

    def encode_arm(self, cmd: ArmCommand) -> bytes:
        """Encode an :class:`ArmCommand` as COMMAND_LONG MAV_CMD_COMPONENT_ARM_DISARM."""
        msg = MAV.MAVLink_command_long_message(
            check_uint(cmd.target_system, 8, "target_system"),
            check_uint(cmd.target_component, 8, "target_component"),
            ARM_DISARM_COMMAND,
            0,
            1.0 if cmd.arm else 0.0,
            0.0,
            0.0,
            0.0,
            0.0,
            0.0,
            0.0,
        )
        return self.encode_message(msg)

    def encode_ack(self, ack: CommandAck) -> bytes:
        """Encode a :class:`CommandAck` as COMMAND_ACK."""
        msg = MAV.MAVLink_command_ack_message(
            check_uint(ack.command, 16, "command"),
            int(AckResult(ack.result)),
            0,
            0,
            check_uint(ack.target_system, 8, "target_system"),
            check_uint(ack.target_component, 8, "target_component"),
        )
        return self.encode_message(msg)

    def encode(self, frame: Frame) -> bytes:
        """Encode any frame of :mod:`firmware_iface.frames` (dispatch on its type)."""
        if isinstance(frame, SensorFrame):
            return self.encode_sensor(frame)
        if isinstance(frame, ActuatorFrame):
            return self.encode_actuator(frame)
        if isinstance(frame, Heartbeat):
            return self.encode_heartbeat(frame)
        if isinstance(frame, ArmCommand):
            return self.encode_arm(frame)
        if isinstance(frame, CommandAck):
            return self.encode_ack(frame)
        raise WireError(f"cannot encode {type(frame).__name__}")

    # ------------------------------------------------------------------ decoding
    def decode(
        self, buf: bytes | bytearray | memoryview, src: list[int] | None = None
    ) -> list[Decoded]:
        """Decode every frame in one whole datagram.

        A frame cut off by the end of the buffer is counted as ``truncated``. Never raises
        on input bytes. If ``src`` is given, the source of every returned frame is appended
        to it as ``system_id << 8 | component_id`` (same order as the frames).
        """
        out: list[Decoded] = []
        self._scan(bytes(buf), out, False, src)
        return out

    def feed(
        self, chunk: bytes | bytearray | memoryview, src: list[int] | None = None
    ) -> list[Decoded]:
        """Decode a chunk of a byte stream (TCP, serial).

        An incomplete frame at the end is kept (at most one frame's worth) and completed by
        the next chunk. ``src`` as in :meth:`decode`.
        """
        out: list[Decoded] = []
        data = self._pending + bytes(chunk) if self._pending else bytes(chunk)
        end = self._scan(data, out, True, src)
        self._pending = data[end:][-MAX_FRAME_LEN:]
        return out

    def _scan(
        self, buf: bytes, out: list[Decoded], stream: bool, src: list[int] | None = None
    ) -> int:
        """Decode frames in ``buf``; return the index where an incomplete tail starts."""
        n = len(buf)
        i = 0
        c = self.counters
        while i < n:
            j = buf.find(b"\xfd", i)
            if j < 0:
                c.garbage_bytes += n - i
                return n
            if j > i:
                c.garbage_bytes += j - i
                i = j
            if n - i < HEADER_LEN:
                if stream:
                    return i
                c.truncated += 1
                c.garbage_bytes += n - i - 1
                return n
            plen = buf[i + 1]
            iflags = buf[i + 2]
            if iflags & ~IFLAG_SIGNED:
                c.bad_header += 1
                i += 1
                continue
            signed = iflags & IFLAG_SIGNED
            end_crc = i + HEADER_LEN + plen + 2
            total_end = end_crc + (SIGNATURE_LEN if signed else 0)
            if total_end > n:
                if stream:
                    return i
                c.truncated += 1
                i += 1
                continue
            msgid = buf[i + 7] | (buf[i + 8] << 8) | (buf[i + 9] << 16)
            info = _TABLE.get(msgid)
            if info is None:
                c.unknown_id += 1
                i += 1
                continue
            extra, full_len = info
            crc = _crc(extra, _crc(memoryview(buf)[i + 1 : i + HEADER_LEN + plen]))
            if crc != buf[end_crc - 2] | (buf[end_crc - 1] << 8):
                c.bad_crc += 1
                i += 1
                continue
            if plen > full_len and (msgid == MSG_ID_SENSOR or msgid == MSG_ID_ACTUATOR):
                c.bad_length += 1
                i = total_end
                continue
            start = i
            i = total_end
            sysid = buf[start + 5]
            compid = buf[start + 6]
            signing = self._signing
            if signing is not None:
                if signed:
                    verdict = signing.check(memoryview(buf)[start:total_end], sysid, compid)
                    if verdict is not None:
                        if verdict == "replayed":
                            c.replayed += 1
                        else:
                            c.bad_signature += 1
                        continue
                elif not signing.config.allow_unsigned:
                    c.unsigned_refused += 1
                    continue
            if self.peer_system is not None and sysid != self.peer_system:
                c.wrong_system += 1
                continue
            n_out = len(out)
            if msgid == MSG_ID_SENSOR:
                if plen == _SENSOR_LEN:
                    t = _SENSOR.unpack_from(buf, start + HEADER_LEN)
                else:
                    t = _SENSOR.unpack(
                        buf[start + HEADER_LEN : start + HEADER_LEN + plen].ljust(
                            _SENSOR_LEN, b"\0"
                        )
                    )
                if (
                    -_ANGLE_MAX <= t[2] <= _ANGLE_MAX
                    and -_ANGLE_MAX <= t[3] <= _ANGLE_MAX
                    and -_RATE_MAX <= t[4] <= _RATE_MAX
                    and -_RATE_MAX <= t[5] <= _RATE_MAX
                    and -_ROTOR_MAX <= t[6] <= _ROTOR_MAX
                    and -_ROTOR_MAX <= t[7] <= _ROTOR_MAX
                ):
                    out.append(
                        SensorFrame(
                            t[1],
                            t[0],
                            t[2] / 1e6,
                            t[3] / 1e6,
                            t[4] / 1e6,
                            t[5] / 1e6,
                            t[6] / 1e3,
                            t[7] / 1e3,
                            t[8],
                        )
                    )
                    c.frames_ok += 1
                    if src is not None:
                        src.append(sysid << 8 | compid)
                else:
                    c.out_of_range += 1
                continue
            if msgid == MSG_ID_ACTUATOR:
                if plen == _ACTUATOR_LEN:
                    a = _ACTUATOR.unpack_from(buf, start + HEADER_LEN)
                else:
                    a = _ACTUATOR.unpack(
                        buf[start + HEADER_LEN : start + HEADER_LEN + plen].ljust(
                            _ACTUATOR_LEN, b"\0"
                        )
                    )
                if a[4] not in (0, self.system_id):
                    c.wrong_system += 1
                    continue
                if -_VOLT_MAX <= a[2] <= _VOLT_MAX and -_VOLT_MAX <= a[3] <= _VOLT_MAX:
                    out.append(ActuatorFrame(a[0], a[1], a[2] / 1e3, a[3] / 1e3, a[6]))
                    c.frames_ok += 1
                    if src is not None:
                        src.append(sysid << 8 | compid)
                else:
                    c.out_of_range += 1
                continue
            self._decode_other(buf[start:total_end], out)
            if src is not None and len(out) > n_out:
                src.append(sysid << 8 | compid)
        return n

    def _decode_other(self, frame: bytes, out: list[Decoded]) -> None:
        c = self.counters
        try:
            msg = self._decoder.decode(bytearray(frame))
        except Exception:  # the generated decoder raises MAVError/struct.error on junk
            c.out_of_range += 1
            return
        target = getattr(msg, "target_system", 0)
        if target not in (0, self.system_id):
            c.wrong_system += 1
            return
        mid = msg.get_msgId()
        try:
            if mid == MAV.MAVLINK_MSG_ID_HEARTBEAT:
                role = _TYPE_TO_ROLE.get(msg.type)
                if role is not None:
                    out.append(
                        Heartbeat(
                            msg.get_srcSystem(),
                            msg.get_srcComponent(),
                            role,
                            _MAV_TO_STATE.get(msg.system_status, NodeState.CRITICAL),
                            bool(msg.base_mode & MAV.MAV_MODE_FLAG_SAFETY_ARMED),
                            int(msg.custom_mode),
                        )
                    )
                    c.frames_ok += 1
                    return
            elif mid == MAV.MAVLINK_MSG_ID_COMMAND_LONG and msg.command == ARM_DISARM_COMMAND:
                if msg.param1 not in (0.0, 1.0):
                    c.out_of_range += 1
                    return
                out.append(ArmCommand(msg.param1 == 1.0, msg.target_system, msg.target_component))
                c.frames_ok += 1
                return
            elif mid == MAV.MAVLINK_MSG_ID_COMMAND_ACK:
                out.append(
                    CommandAck(
                        msg.command,
                        AckResult(msg.result),
                        msg.target_system,
                        msg.target_component,
                    )
                )
                c.frames_ok += 1
                return
        except ValueError:  # e.g. a MAV_RESULT we do not model
            c.out_of_range += 1
            return
        out.append(msg)
        c.frames_ok += 1
