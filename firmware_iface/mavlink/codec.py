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

The generated module (1.8 MB of Python, ~230 ms to compile where no bytecode cache is
written) is imported on first need only: the frames a rig and a service exchange
(TRMS_SENSOR, TRMS_ACTUATOR, HEARTBEAT of either role, the ARM/DISARM COMMAND_LONG,
COMMAND_ACK) are encoded and decoded with the constants below, which tests/wire checks
against the generated module; any other message (a ground station's) loads it. ``MAV``
stays this module's attribute (loaded when first read).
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


STX_V2 = 0xFD
HEADER_LEN = 10
#: Longest MAVLink 2 frame: header, 255 payload bytes, CRC, signature.
MAX_FRAME_LEN = HEADER_LEN + 255 + 2 + 13
IFLAG_SIGNED = 0x01

# The link's own messages, as the generated module has them (message id, payload struct
# in wire order, CRC extra); tests/wire/test_wire_codec_lazy.py checks every constant
# here against the generated module and trms.xml.
MSG_ID_SENSOR = 42100  # TRMS_SENSOR
MSG_ID_ACTUATOR = 42101  # TRMS_ACTUATOR
MSG_ID_HEARTBEAT = 0
MSG_ID_COMMAND_LONG = 76
MSG_ID_COMMAND_ACK = 77
_HEADER = struct.Struct("<BBBBBBBHB")
_SENSOR = struct.Struct("<QIiiiiiiH")  # time_us, seq, pitch, yaw, rates, rotors, status
_ACTUATOR = struct.Struct("<IIhhBBB")  # seq, sensor_seq, u1, u2, target sys/comp, flags
_HEARTBEAT = struct.Struct("<IBBBBB")  # custom_mode, type, autopilot, base_mode, status, ver
_COMMAND_LONG = struct.Struct("<fffffffHBBB")  # param1..7, command, target sys/comp, conf.
_COMMAND_ACK = struct.Struct("<HBBiBB")  # command, result, progress, param2, target sys/comp
_SENSOR_LEN = _SENSOR.size
_ACTUATOR_LEN = _ACTUATOR.size
_SENSOR_EXTRA = bytes((21,))
_ACTUATOR_EXTRA = bytes((124,))
_HEARTBEAT_EXTRA = bytes((50,))
_COMMAND_LONG_EXTRA = bytes((152,))
_COMMAND_ACK_EXTRA = bytes((143,))
# enum values (common.xml / minimal.xml)
MAV_TYPE_GENERIC = 0
MAV_TYPE_ONBOARD_CONTROLLER = 18
MAV_AUTOPILOT_GENERIC = 0
MAV_MODE_FLAG_CUSTOM_MODE_ENABLED = 1
MAV_MODE_FLAG_SAFETY_ARMED = 128
MAV_STATE_BOOT = 1
MAV_STATE_STANDBY = 3
MAV_STATE_ACTIVE = 4
MAV_STATE_CRITICAL = 5

# msgid -> (crc extra as a 1-byte bytes, full payload length): the link's own messages
# now, every message of the dialect once the generated module is loaded
_TABLE: dict[int, tuple[bytes, int]] = {
    MSG_ID_SENSOR: (_SENSOR_EXTRA, _SENSOR_LEN),
    MSG_ID_ACTUATOR: (_ACTUATOR_EXTRA, _ACTUATOR_LEN),
    MSG_ID_HEARTBEAT: (_HEARTBEAT_EXTRA, _HEARTBEAT.size),
    MSG_ID_COMMAND_LONG: (_COMMAND_LONG_EXTRA, _COMMAND_LONG.size),
    MSG_ID_COMMAND_ACK: (_COMMAND_ACK_EXTRA, _COMMAND_ACK.size),
}
_DIALECT: list[Any] = []


def load_dialect() -> Any:
    """The generated dialect module (imported on first call; the table of every message
    completed then)."""
    if not _DIALECT:
        from firmware_iface.mavlink.generated import trms

        for mid, cls in trms.mavlink_map.items():
            _TABLE.setdefault(mid, (bytes((cls.crc_extra,)), cls.unpacker.size))
        _DIALECT.append(trms)
    return _DIALECT[0]


def __getattr__(name: str) -> Any:
    if name == "MAV":  # ``from firmware_iface.mavlink.codec import MAV``: load it now
        return load_dialect()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


_ANGLE_MAX = round(ANGLE_MAX_RAD * 1e6)
_RATE_MAX = round(RATE_MAX_RAD_S * 1e6)
_ROTOR_MAX = round(ROTOR_MAX_RAD_S * 1e3)
_VOLT_MAX = round(VOLTAGE_MAX_V * 1e3)

_ROLE_TO_TYPE = {NodeRole.RIG: MAV_TYPE_GENERIC, NodeRole.HOST: MAV_TYPE_ONBOARD_CONTROLLER}
_TYPE_TO_ROLE = {v: k for k, v in _ROLE_TO_TYPE.items()}
_STATE_TO_MAV = {
    NodeState.BOOT: MAV_STATE_BOOT,
    NodeState.STANDBY: MAV_STATE_STANDBY,
    NodeState.ACTIVE: MAV_STATE_ACTIVE,
    NodeState.CRITICAL: MAV_STATE_CRITICAL,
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
        self._mav_scratch: Any = None
        self._mav_decoder: Any = None

    @property
    def _scratch(self) -> Any:
        """The generated module's MAVLink object that packs other messages (lazy)."""
        if self._mav_scratch is None:
            self._mav_scratch = load_dialect().MAVLink(None, self.system_id, self.component_id)
        return self._mav_scratch

    @property
    def _decoder(self) -> Any:
        """The generated module's decoder of other messages (lazy)."""
        if self._mav_decoder is None:
            self._mav_decoder = load_dialect().MAVLink(None, 0, 0)
        return self._mav_decoder

    @staticmethod
    def load_dialect() -> Any:
        """Import the generated dialect module now (see the module docstring)."""
        return load_dialect()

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
        base_mode = MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        if hb.armed:
            base_mode |= MAV_MODE_FLAG_SAFETY_ARMED
        check_uint(hb.system_id, 8, "system_id")
        check_uint(hb.component_id, 8, "component_id")
        payload = _HEARTBEAT.pack(
            check_uint(int(hb.status), 32, "status"),
            _ROLE_TO_TYPE[NodeRole(hb.role)],
            MAV_AUTOPILOT_GENERIC,
            base_mode,
            _STATE_TO_MAV[NodeState(hb.state)],
            3,
        )
        own = (self.system_id, self.component_id)
        self.system_id, self.component_id = hb.system_id, hb.component_id
        try:
            return self._frame(MSG_ID_HEARTBEAT, _HEARTBEAT_EXTRA, payload)
        finally:
            self.system_id, self.component_id = own

    def encode_arm(self, cmd: ArmCommand) -> bytes:
        """Encode an :class:`ArmCommand` as COMMAND_LONG MAV_CMD_COMPONENT_ARM_DISARM."""
        payload = _COMMAND_LONG.pack(
            1.0 if cmd.arm else 0.0,
            0.0,
            0.0,
            0.0,
            0.0,
            0.0,
            0.0,
            ARM_DISARM_COMMAND,
            check_uint(cmd.target_system, 8, "target_system"),
            check_uint(cmd.target_component, 8, "target_component"),
            0,
        )
        return self._frame(MSG_ID_COMMAND_LONG, _COMMAND_LONG_EXTRA, payload)

    def encode_ack(self, ack: CommandAck) -> bytes:
        """Encode a :class:`CommandAck` as COMMAND_ACK."""
        payload = _COMMAND_ACK.pack(
            check_uint(ack.command, 16, "command"),
            int(AckResult(ack.result)),
            0,
            0,
            check_uint(ack.target_system, 8, "target_system"),
            check_uint(ack.target_component, 8, "target_component"),
        )
        return self._frame(MSG_ID_COMMAND_ACK, _COMMAND_ACK_EXTRA, payload)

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
            if info is None and not _DIALECT:
                load_dialect()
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
            if not self._decode_link_message(msgid, buf, start, plen, sysid, compid, out):
                self._decode_other(buf[start:total_end], out)
            if src is not None and len(out) > n_out:
                src.append(sysid << 8 | compid)
        return n

    def _decode_link_message(
        self, msgid: int, buf: bytes, start: int, plen: int, sysid: int, compid: int,
        out: list[Decoded],
    ) -> bool:  # fmt: skip
        """The link's own HEARTBEAT, ARM/DISARM and COMMAND_ACK without the generated
        module, as :meth:`_decode_other` decodes them; False: not one of them (or a form
        only the generated decoder judges), decode it there."""
        if msgid == MSG_ID_HEARTBEAT:
            st = _HEARTBEAT
        elif msgid == MSG_ID_COMMAND_LONG:
            st = _COMMAND_LONG
        elif msgid == MSG_ID_COMMAND_ACK:
            st = _COMMAND_ACK
        else:
            return False
        if plen > st.size:
            return False
        p = HEADER_LEN + start
        v = st.unpack(buf[p : p + plen].ljust(st.size, b"\0"))
        c = self.counters
        if msgid == MSG_ID_HEARTBEAT:
            role = _TYPE_TO_ROLE.get(v[1])
            if role is None:
                return False  # another vehicle's or a ground station's: a message object
            out.append(Heartbeat(sysid, compid, role,
                                 _MAV_TO_STATE.get(v[4], NodeState.CRITICAL),
                                 bool(v[3] & MAV_MODE_FLAG_SAFETY_ARMED), v[0]))  # fmt: skip
            c.frames_ok += 1
            return True
        if msgid == MSG_ID_COMMAND_LONG:
            if v[7] != ARM_DISARM_COMMAND:
                return False
            if v[8] not in (0, self.system_id):
                c.wrong_system += 1
                return True
            if v[0] not in (0.0, 1.0):
                c.out_of_range += 1
                return True
            out.append(ArmCommand(v[0] == 1.0, v[8], v[9]))
            c.frames_ok += 1
            return True
        if v[4] not in (0, self.system_id):
            c.wrong_system += 1
            return True
        try:
            result = AckResult(v[1])
        except ValueError:  # a MAV_RESULT we do not model
            c.out_of_range += 1
            return True
        out.append(CommandAck(v[0], result, v[4], v[5]))
        c.frames_ok += 1
        return True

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
            if mid == MSG_ID_HEARTBEAT:
                role = _TYPE_TO_ROLE.get(msg.type)
                if role is not None:
                    out.append(
                        Heartbeat(
                            msg.get_srcSystem(),
                            msg.get_srcComponent(),
                            role,
                            _MAV_TO_STATE.get(msg.system_status, NodeState.CRITICAL),
                            bool(msg.base_mode & MAV_MODE_FLAG_SAFETY_ARMED),
                            int(msg.custom_mode),
                        )
                    )
                    c.frames_ok += 1
                    return
            elif mid == MSG_ID_COMMAND_LONG and msg.command == ARM_DISARM_COMMAND:
                if msg.param1 not in (0.0, 1.0):
                    c.out_of_range += 1
                    return
                out.append(ArmCommand(msg.param1 == 1.0, msg.target_system, msg.target_component))
                c.frames_ok += 1
                return
            elif mid == MSG_ID_COMMAND_ACK:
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
