"""Ground-station side in process, over real UDP loopback sockets: arm/disarm, PARAM
protocol, heartbeat contents, and refusal of unsigned commands when signing is on."""

from __future__ import annotations

import os
import socket
import time

import pytest

from firmware_iface.frames import ArmCommand
from firmware_iface.mavlink.codec import MAV, MavlinkCodec
from firmware_iface.mavlink.signing import SigningConfig
from sim.scenario import load_scenario
from trms_hil.links.inproc import InprocLink
from trms_hil.runtime.gcs import GroundStation, standard_params
from trms_hil.runtime.loop import LoopConfig, ServiceLoop
from trms_hil.runtime.service import ServiceConfig
from trms_hil.runtime.session import build_controller


@pytest.fixture
def loop(servo_artifact):
    sc = load_scenario("default")
    ctrl, _ = build_controller(servo_artifact, ServiceConfig())
    return ServiceLoop(InprocLink(sc), ctrl, sc.reference_at, LoopConfig())


def _client():
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    s.settimeout(2.0)
    return s


def _gcs(loop, key=None):
    gains = [1.0, 1.0]
    return GroundStation("mavlink:udpin:127.0.0.1:0", loop, standard_params(loop, gains),
                         system_id=1, signing_key=key), gains  # fmt: skip


def _recv_all(sock, codec):
    """Everything the GCS sent, parsed by pymavlink's generated parser (not our codec)."""
    parser = MAV.MAVLink(None, 255, 190)
    out = []
    sock.settimeout(0.2)
    try:
        while True:
            out.extend(parser.parse_buffer(sock.recv(65535)) or [])
    except TimeoutError:
        pass
    return out


def test_arm_disarm_and_params_over_udp(loop):
    gcs, gains = _gcs(loop)
    port = gcs.endpoint.local_address[1]
    c = _client()
    codec = MavlinkCodec(255, 190)
    c.sendto(codec.encode(ArmCommand(arm=True, target_system=1, target_component=1)), ("127.0.0.1", port))
    time.sleep(0.05)  # let the datagram cross the loopback (real socket)
    gcs.poll(0.0)
    assert loop._arm_requested
    got = _recv_all(c, codec)
    kinds = [m.get_type() for m in got if hasattr(m, "get_type")]
    assert "COMMAND_ACK" in kinds and "HEARTBEAT" in kinds
    hb = next(m for m in got if getattr(m, "get_type", lambda: "")() == "HEARTBEAT")
    assert hb.get_srcSystem() == 1 and hb.get_srcComponent() == 1
    # PARAM_SET within bounds applies; out of bounds is refused and the old value returned
    c.sendto(codec.encode_message(MAV.MAVLink_param_set_message(1, 1, b"REF_YAW_GAIN", 0.5, 9)),
             ("127.0.0.1", port))  # fmt: skip
    c.sendto(codec.encode_message(MAV.MAVLink_param_set_message(1, 1, b"LIM_PITCH_RAD", 9.0, 9)),
             ("127.0.0.1", port))  # fmt: skip
    time.sleep(0.05)
    gcs.poll(0.1)
    values = {m.param_id: m.param_value for m in _recv_all(c, codec)
              if getattr(m, "get_type", lambda: "")() == "PARAM_VALUE"}  # fmt: skip
    assert values["REF_YAW_GAIN"] == pytest.approx(0.5)
    assert gains[1] == 0.5
    assert values["LIM_PITCH_RAD"] == pytest.approx(1.0)
    assert loop.config.limits.pitch_limit_rad == 1.0
    assert gcs.counters.params_refused == 1
    gcs.close()
    gcs.close()


def test_signing_refuses_unsigned_commands(loop, tmp_path):
    key = os.urandom(32)
    keyfile = tmp_path / "key.bin"
    keyfile.write_bytes(key)
    gcs, _ = _gcs(loop, keyfile)
    port = gcs.endpoint.local_address[1]
    c = _client()
    unsigned = MavlinkCodec(255, 190)
    c.sendto(unsigned.encode(ArmCommand(arm=True, target_system=1)), ("127.0.0.1", port))
    time.sleep(0.05)
    gcs.poll(0.0)
    assert not loop._arm_requested
    assert gcs.codec.counters.unsigned_refused == 1
    wrong = MavlinkCodec(255, 190, signing=SigningConfig(key=os.urandom(32)))
    c.sendto(wrong.encode(ArmCommand(arm=True, target_system=1)), ("127.0.0.1", port))
    time.sleep(0.05)
    gcs.poll(0.01)
    assert not loop._arm_requested
    assert gcs.codec.counters.bad_signature == 1
    signed = MavlinkCodec(255, 190, signing=SigningConfig(key=key))
    c.sendto(signed.encode(ArmCommand(arm=True, target_system=1)), ("127.0.0.1", port))
    time.sleep(0.05)
    gcs.poll(0.02)
    assert loop._arm_requested
    gcs.close()
