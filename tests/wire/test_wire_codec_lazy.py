"""The codec's own constants for the link's messages, and its lazy dialect import.

The codec encodes and decodes the frames a rig and a service exchange (TRMS_SENSOR,
TRMS_ACTUATOR, HEARTBEAT, the ARM/DISARM COMMAND_LONG, COMMAND_ACK) without the generated
module, which is imported only when another message needs it (its compilation costs the
rig's start-up ~230 ms where no bytecode cache is written). The constants are checked here
against the generated module, and the direct encodings and decodings against the
generated module's own, byte for byte and frame for frame.
"""

from __future__ import annotations

import dataclasses
import itertools
import subprocess
import sys
import textwrap

import pytest

from firmware_iface.frames import (
    AckResult,
    ArmCommand,
    CommandAck,
    Heartbeat,
    NodeRole,
    NodeState,
)
from firmware_iface.mavlink import codec as C
from firmware_iface.mavlink.codec import MAV, MavlinkCodec


def test_the_link_constants_are_the_generated_modules():
    pairs = [
        (C.MSG_ID_SENSOR, C._SENSOR, C._SENSOR_EXTRA, MAV.MAVLink_trms_sensor_message),
        (C.MSG_ID_ACTUATOR, C._ACTUATOR, C._ACTUATOR_EXTRA, MAV.MAVLink_trms_actuator_message),
        (C.MSG_ID_HEARTBEAT, C._HEARTBEAT, C._HEARTBEAT_EXTRA, MAV.MAVLink_heartbeat_message),
        (C.MSG_ID_COMMAND_LONG, C._COMMAND_LONG, C._COMMAND_LONG_EXTRA,
         MAV.MAVLink_command_long_message),
        (C.MSG_ID_COMMAND_ACK, C._COMMAND_ACK, C._COMMAND_ACK_EXTRA,
         MAV.MAVLink_command_ack_message),
    ]  # fmt: skip
    for mid, st, extra, cls in pairs:
        assert mid == cls.id and st.format == cls.unpacker.format
        assert extra == bytes((cls.crc_extra,))
        assert C._TABLE[mid] == (extra, cls.unpacker.size)
    for name in ("MAV_TYPE_GENERIC", "MAV_TYPE_ONBOARD_CONTROLLER", "MAV_AUTOPILOT_GENERIC",
                 "MAV_MODE_FLAG_CUSTOM_MODE_ENABLED", "MAV_MODE_FLAG_SAFETY_ARMED",
                 "MAV_STATE_BOOT", "MAV_STATE_STANDBY", "MAV_STATE_ACTIVE",
                 "MAV_STATE_CRITICAL"):  # fmt: skip
        assert getattr(C, name) == getattr(MAV, name), name
    # the whole dialect is in the table once loaded
    assert all(C._TABLE[mid][0] == bytes((cls.crc_extra,)) for mid, cls in MAV.mavlink_map.items())


HEARTBEATS = [
    Heartbeat(sysid, comp, role, state, armed, status)
    for sysid, comp in ((1, 1), (200, 1), (255, 190))
    for role, state, armed, status in itertools.product(
        NodeRole, NodeState, (False, True), (0, 17, 2**32 - 1))
]  # fmt: skip


def _generated_heartbeat(codec: MavlinkCodec, hb: Heartbeat) -> bytes:
    """The generated module's encoding, through the codec's generic path."""
    base = C.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (C.MAV_MODE_FLAG_SAFETY_ARMED if hb.armed else 0)
    msg = MAV.MAVLink_heartbeat_message(C._ROLE_TO_TYPE[hb.role], MAV.MAV_AUTOPILOT_GENERIC, base,
                                        hb.status, C._STATE_TO_MAV[hb.state], 3)  # fmt: skip
    own = codec.system_id, codec.component_id
    codec.system_id, codec.component_id = hb.system_id, hb.component_id
    try:
        return codec.encode_message(msg)
    finally:
        codec.system_id, codec.component_id = own


def test_direct_encodings_equal_the_generated_modules_byte_for_byte():
    direct, generic = MavlinkCodec(1, 1), MavlinkCodec(1, 1)
    for hb in HEARTBEATS:
        assert direct.encode_heartbeat(hb) == _generated_heartbeat(generic, hb)
    for arm, ts, tc in itertools.product((False, True), (0, 1, 255), (0, 1, 190)):
        msg = MAV.MAVLink_command_long_message(ts, tc, 400, 0, 1.0 if arm else 0.0,
                                               0.0, 0.0, 0.0, 0.0, 0.0, 0.0)  # fmt: skip
        assert direct.encode_arm(ArmCommand(arm, ts, tc)) == generic.encode_message(msg)
    for result, ts, tc in itertools.product(AckResult, (0, 200), (0, 1)):
        msg = MAV.MAVLink_command_ack_message(400, int(result), 0, 0, ts, tc)
        assert direct.encode_ack(CommandAck(400, result, ts, tc)) == generic.encode_message(msg)


def _frames() -> list[bytes]:
    """The link's messages and their odd forms: any role's heartbeat, a ground station's
    heartbeat (another MAV_TYPE), ARM/DISARM, another command, a param1 of 0.5, targets
    of others, an ACK with a result the frames do not model, and truncated payloads."""
    gcs = MavlinkCodec(255, 190)
    out = [gcs.encode_heartbeat(hb) for hb in HEARTBEATS[::7]]
    out.append(gcs.encode_message(MAV.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3)))  # a GCS
    for target in (0, 1, 7):
        out.append(gcs.encode_arm(ArmCommand(True, target, 1)))
        out.append(gcs.encode_message(MAV.MAVLink_command_long_message(
            target, 1, 400, 0, 0.5, 0, 0, 0, 0, 0, 0)))  # fmt: skip
        out.append(gcs.encode_message(MAV.MAVLink_command_long_message(
            target, 1, 246, 0, 1.0, 0, 0, 0, 0, 0, 0)))  # reboot: not ours  # fmt: skip
        out.append(gcs.encode_ack(CommandAck(400, AckResult.DENIED, target, 0)))
        out.append(gcs.encode_message(MAV.MAVLink_command_ack_message(400, 99, 0, 0, target, 0)))
    return out


@pytest.mark.parametrize("own_system", [1, 200])
def test_direct_decodings_equal_the_generated_decoders(own_system):
    frames = _frames()
    assert len(frames) > 20
    for raw in frames:
        fast, generic = MavlinkCodec(own_system, 1), MavlinkCodec(own_system, 1)
        got = fast.decode(raw)
        want: list = []
        generic._decode_other(raw, want)
        generic.counters.frames_ok += 0
        assert [type(f).__name__ if not dataclasses.is_dataclass(f) else f for f in got] == [
            type(f).__name__ if not dataclasses.is_dataclass(f) else f for f in want]
        fc, gc = dataclasses.asdict(fast.counters), dataclasses.asdict(generic.counters)
        assert fc == gc, raw.hex()


def test_the_rig_and_the_service_exchange_frames_without_the_generated_module():
    """A lockstep exchange through the real links, in a fresh interpreter: the generated
    module is not imported; a ground station's message imports it."""
    script = textwrap.dedent("""
        import sys
        from firmware_iface.frames import *
        from firmware_iface.link import open_link
        import sim.rig, trms_hil.runtime.pacing
        host = open_link("mavlink:udpin:127.0.0.1:0")
        port = host.endpoint.local_address[1]
        rig = open_link(f"mavlink:udpout:127.0.0.1:{port}", "rig")
        rig.send(Heartbeat(1, 1, NodeRole.RIG, NodeState.STANDBY, False))
        assert any(isinstance(f, Heartbeat) for f in host.recv(2.0))
        host.send(host.heartbeat(NodeState.STANDBY, False))
        host.send(ArmCommand(True))
        got = rig.recv(2.0)
        got += [] if len(got) > 1 else rig.recv(2.0)
        assert [type(f).__name__ for f in got] == ["Heartbeat", "ArmCommand"], got
        rig.send(CommandAck(400, AckResult.ACCEPTED, 200, 0))
        rig.send(SensorFrame(0, 0, 0.1, 0.2, 0.0, 0.0, 1.0, 1.0, 1))
        got = host.recv(2.0)
        got += [] if len(got) > 1 else host.recv(2.0)
        assert [type(f).__name__ for f in got] == ["CommandAck", "SensorFrame"], got
        host.send(ActuatorFrame(1, 0, 0.5, -0.5, ModeFlags.ARMED))
        assert [type(f).__name__ for f in rig.recv(2.0)] == ["ActuatorFrame"]
        assert "firmware_iface.mavlink.generated.trms" not in sys.modules
        from firmware_iface.mavlink.codec import MavlinkCodec
        gcs = MavlinkCodec(255, 190)
        from firmware_iface.mavlink.codec import MAV
        assert "firmware_iface.mavlink.generated.trms" in sys.modules
        print("ok")
    """)
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                          timeout=60)  # fmt: skip
    assert proc.returncode == 0 and proc.stdout.strip() == "ok", proc.stderr[-2000:]
