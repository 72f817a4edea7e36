"""Ground-station side in process, over real UDP loopback sockets: arm/disarm with expiring
requests, the PARAM protocol with its bounds, heartbeats from the start, refusal of
unsigned commands when signing is on and of commands from other than the ground-station
ids. The loop is stepped by hand on the in-process rig (time passed in)."""

from __future__ import annotations

import math
import os
import socket
import time

import pytest

from firmware_iface.frames import ArmCommand
from firmware_iface.mavlink.codec import MAV, MavlinkCodec
from firmware_iface.mavlink.signing import SigningConfig, write_key
from sim.scenario import load_scenario
from trms_hil.links.inproc import InprocLink
from trms_hil.runtime.gcs import GroundStation, standard_params
from trms_hil.runtime.loop import LoopConfig, ServiceLoop
from trms_hil.runtime.service import ServiceConfig
from trms_hil.runtime.session import build_controller
from trms_hil.runtime.state import State


@pytest.fixture
def loop(servo_artifact):
    sc = load_scenario("default")
    ctrl, _ = build_controller(servo_artifact, ServiceConfig())
    return ServiceLoop(InprocLink(sc), ctrl, sc.reference_at, LoopConfig(arm_timeout_s=0.5))


class Clock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


def step(loop, n=1):
    """n loop cycles on the in-process rig (lockstep: its sample time is the clock)."""
    for _ in range(n):
        frames = loop.link.recv(0.0)
        loop.ingest(frames)
        t = loop.last_sensor.rig_time_us * 1e-6 if loop.last_sensor else 0.0
        loop.cycle(t)


class Client:
    """A ground station: a UDP socket and a codec (replies parsed by pymavlink itself)."""

    def __init__(self, port: int, sysid: int = 255, signing: SigningConfig | None = None):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.port = port
        self.codec = MavlinkCodec(sysid, 190, signing=signing)
        self.parser = MAV.MAVLink(None, sysid, 190)

    def send(self, data: bytes) -> None:
        self.sock.sendto(data, ("127.0.0.1", self.port))

    def param_set(self, name: str, value: float) -> None:
        self.send(self.codec.encode_message(MAV.MAVLink_param_set_message(1, 1, name.encode(),
                                                                          value, 9)))  # fmt: skip

    def recv_all(self, timeout_s: float = 0.2) -> list:
        out = []
        self.sock.settimeout(timeout_s)
        try:
            while True:
                out.extend(self.parser.parse_buffer(self.sock.recv(65535)) or [])
        except TimeoutError:
            pass
        return out

    def close(self) -> None:
        self.sock.close()


def kinds(msgs, kind):
    return [m for m in msgs if getattr(m, "get_type", lambda: "")() == kind]


def serve_until(gcs, pred, t=0.0, timeout_s=2.0):
    """Poll the ground station until ``pred()`` holds (the datagram crossed the loopback)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        gcs.poll(t)
        if pred():
            return True
        time.sleep(0.001)  # a real socket: give the kernel a moment (no test clock here)
    return pred()


def make_gcs(loop, **kw):
    gcs = GroundStation("mavlink:udpin:127.0.0.1:0", loop, standard_params(loop), **kw)
    return gcs, gcs.endpoint.local_address[1]


def test_arm_is_in_progress_then_accepted_and_params_apply_next_cycle(loop):
    gcs, port = make_gcs(loop)
    c = Client(port)
    step(loop)
    c.send(c.codec.encode(ArmCommand(arm=True, target_system=1, target_component=1)))
    assert serve_until(gcs, lambda: loop._arm_requested)
    acks = kinds(c.recv_all(), "COMMAND_ACK")
    assert [a.result for a in acks] == [5]  # MAV_RESULT_IN_PROGRESS
    step(loop, 15)  # the stream is steady, the rig arms
    assert loop.state == State.RUNNING
    acks = kinds(c.recv_all(), "COMMAND_ACK")
    assert [a.result for a in acks] == [0]  # ACCEPTED once the rig confirmed
    # PARAM_SET: within bounds it applies from the next cycle
    c.param_set("REF_YAW_GAIN", 0.5)
    assert serve_until(gcs, lambda: gcs.counters.params_set == 1)
    assert loop.tunables.ref_yaw_gain == 1.0 and loop.next_tunables.ref_yaw_gain == 0.5
    step(loop)
    assert loop.tunables.ref_yaw_gain == 0.5
    values = {m.param_id: m.param_value for m in kinds(c.recv_all(), "PARAM_VALUE")}
    assert values["REF_YAW_GAIN"] == pytest.approx(0.5)
    gcs.close()
    gcs.close()
    c.close()


@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf])
def test_a_non_finite_param_set_is_refused_not_a_crash(loop, value):
    """Finding: one PARAM_SET FS_TIMEOUT_PER = NaN (or inf) ended the service in ~60 ms
    (round() before the finiteness check)."""
    gcs, port = make_gcs(loop)
    c = Client(port)
    step(loop)
    c.param_set("FS_TIMEOUT_PER", value)
    assert serve_until(gcs, lambda: gcs.counters.params_refused == 1)
    step(loop)
    assert loop.tunables.sensor_timeout_periods == 3
    values = {m.param_id: m.param_value for m in kinds(c.recv_all(), "PARAM_VALUE")}
    assert values["FS_TIMEOUT_PER"] == 3  # the value in force is answered
    gcs.close()
    c.close()


def test_param_bounds_are_the_file_bounds_and_no_loosening_while_armed(loop):
    """Finding: a ground station could set the sensor timeout to 1000 periods (10 s at
    100 Hz). The bound is at most 1 s of loop time; while armed, limits only tighten."""
    gcs, port = make_gcs(loop)
    c = Client(port)
    step(loop)
    c.param_set("FS_TIMEOUT_PER", 1000)
    c.param_set("LIM_PITCH_RAD", 9.0)
    assert serve_until(gcs, lambda: gcs.counters.params_refused == 2)
    loop.request_arm()
    step(loop, 15)
    assert loop.state == State.RUNNING
    c.param_set("LIM_PITCH_RAD", 1.2)  # looser than 1.0 while armed
    c.param_set("FS_TIMEOUT_PER", 5)  # looser than 3
    c.param_set("LIM_YAW_RAD", 2.0)  # tighter: fine
    assert serve_until(gcs, lambda: gcs.counters.params_refused + gcs.counters.params_set == 5)
    step(loop)
    t = loop.tunables
    assert (t.pitch_limit_rad, t.sensor_timeout_periods, t.yaw_limit_rad) == (1.0, 3, 2.0)
    texts = [m.text for m in kinds(c.recv_all(), "STATUSTEXT")]
    assert any("no loosening while armed" in x for x in texts)
    gcs.close()
    c.close()


def test_an_arm_with_no_rig_is_denied_and_a_pending_one_expires(loop):
    """Finding: an ARM sent with no rig connected was ACKed ACCEPTED and fired 16 s later,
    when a rig appeared."""
    gcs, port = make_gcs(loop)
    c = Client(port)
    c.send(c.codec.encode(ArmCommand(arm=True, target_system=1)))  # the loop has not started
    assert serve_until(gcs, lambda: gcs.counters.commands == 1)
    msgs = c.recv_all()
    assert [a.result for a in kinds(msgs, "COMMAND_ACK")] == [2]  # DENIED
    assert any("no rig" in m.text for m in kinds(msgs, "STATUSTEXT"))
    assert not loop._arm_requested
    # a request the rig does not confirm in time expires: DENIED, never armed later
    step(loop)
    c.send(c.codec.encode(ArmCommand(arm=True, target_system=1)))
    assert serve_until(gcs, lambda: loop._arm_requested)
    for k in range(1, 81):  # the rig goes silent: 0.8 s of cycles > arm_timeout_s = 0.5 s
        loop.ingest([])
        loop.cycle(k * 0.01)
    assert not loop._arm_requested and loop.state == State.DISARMED
    step(loop, 30)  # the rig is back: nothing arms it now
    assert loop.state == State.DISARMED and not loop.link.core.armed
    msgs = c.recv_all()
    assert [a.result for a in kinds(msgs, "COMMAND_ACK")] == [5, 2]  # IN_PROGRESS, DENIED
    assert any("not ready" in m.text for m in kinds(msgs, "STATUSTEXT"))
    gcs.close()
    c.close()


def test_unsigned_commands_only_from_ground_station_ids(loop):
    """Finding: without signing (the default) ARM was accepted from any system id."""
    gcs, port = make_gcs(loop)
    stranger = Client(port, sysid=42)
    step(loop)
    stranger.send(stranger.codec.encode(ArmCommand(arm=True, target_system=1)))
    stranger.param_set("REF_PITCH_GAIN", 2.0)
    assert serve_until(gcs, lambda: gcs.counters.not_allowed == 2)
    assert not loop._arm_requested and loop.next_tunables.ref_pitch_gain == 1.0
    gcs.close()
    stranger.close()


def test_heartbeat_from_the_start_on_its_own_clock(loop):
    """Finding: the ground station heard no heartbeat for 13 s after a late rig appeared
    (heartbeats ran on loop time, which starts with the rig)."""
    clock = Clock()
    gcs = GroundStation("mavlink:udpout:127.0.0.1:1", loop, standard_params(loop), clock=clock)
    gcs.poll(0.0)
    clock.t = 13.0  # 13 s of waiting for a rig; loop time is still 0
    gcs.poll(0.0)
    clock.t = 13.5
    gcs.poll(0.0)
    assert gcs.counters.heartbeats == 2
    gcs.close()


def test_signing_refuses_unsigned_and_wrong_key_commands(loop, tmp_path):
    key = os.urandom(32)
    keyfile = tmp_path / "key.bin"
    write_key(keyfile, key)
    gcs, port = make_gcs(loop, signing=SigningConfig.from_file(keyfile, name="gcs"))
    step(loop)
    unsigned = Client(port)
    unsigned.send(unsigned.codec.encode(ArmCommand(arm=True, target_system=1)))
    assert serve_until(gcs, lambda: gcs.codec.counters.unsigned_refused == 1)
    wrong = Client(port, signing=SigningConfig(key=os.urandom(32)))
    wrong.send(wrong.codec.encode(ArmCommand(arm=True, target_system=1)))
    assert serve_until(gcs, lambda: gcs.codec.counters.bad_signature == 1)
    assert not loop._arm_requested
    signed = Client(port, signing=SigningConfig(key=key))
    signed.send(signed.codec.encode(ArmCommand(arm=True, target_system=1)))
    assert serve_until(gcs, lambda: loop._arm_requested)
    gcs.close()
    for c in (unsigned, wrong, signed):
        c.close()


def test_named_values_at_their_rate_carry_reference_voltages_and_state(loop):
    """NAMED_VALUE_FLOAT (what MAVProxy's graph and QGroundControl's analyze view plot):
    the set of NAMED_VALUES at values_rate_hz of the ground station's own clock, each value
    the loop's own (reference after the gains, applied voltages, state, failsafe reason);
    the heartbeat names the state in custom_mode and flags RUNNING as AUTO."""
    from trms_hil.runtime.gcs import MODE_NAMES, NAMED_VALUES

    clock = Clock()
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    port = sock.getsockname()[1]
    gcs = GroundStation(f"mavlink:udpout:127.0.0.1:{port}", loop, standard_params(loop),
                        clock=clock, values_rate_hz=4.0, attitude_rate_hz=0.0)  # fmt: skip
    loop.request_arm()
    step(loop, 230)  # the rig arms, RUNNING; the pitch step of the scenario is at 2 s
    assert loop.state == State.RUNNING
    for k in range(9):  # 2 s of the ground station's clock at 4 Hz: 9 sets (t = 0 .. 2)
        clock.t = 0.25 * k
        gcs.poll(1.2)
    parser = MAV.MAVLink(None)
    sock.settimeout(0.5)
    msgs: list = []
    while len(kinds(msgs, "NAMED_VALUE_FLOAT")) < 9 * len(NAMED_VALUES):
        msgs.extend(parser.parse_buffer(sock.recv(65535)) or [])
    nv = kinds(msgs, "NAMED_VALUE_FLOAT")
    assert len(nv) == 9 * len(NAMED_VALUES) == gcs.counters.named_values
    last = {m.name: m.value for m in nv[-len(NAMED_VALUES):]}
    assert list(last) == list(NAMED_VALUES)  # names in order, <= 10 chars, upper case
    assert all(len(n) <= 10 and n == n.upper() for n in last)
    assert last["REF_PITCH"] == pytest.approx(loop.last_ref[0], abs=1e-7) and last["REF_PITCH"] > 0
    assert last["U1_V"] == pytest.approx(loop.last_u[0], abs=1e-6)
    assert last["U2_V"] == pytest.approx(loop.last_u[1], abs=1e-6)
    assert last["STATE"] == int(State.RUNNING) and last["FS_REASON"] == 0
    assert {m.time_boot_ms for m in nv} == {1200}  # stamped with loop time
    hb = kinds(msgs, "HEARTBEAT")[-1]
    assert MODE_NAMES[hb.custom_mode] == "RUNNING"
    assert hb.base_mode & MAV.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    assert hb.base_mode & MAV.MAV_MODE_FLAG_SAFETY_ARMED and hb.base_mode & MAV.MAV_MODE_FLAG_AUTO_ENABLED
    gcs.close()
    sock.close()


def test_a_parameter_download_over_ftp_is_nakked_so_the_gcs_falls_back(loop):
    """MAVProxy and QGroundControl try MAVLink FTP (@PARAM/param.pck) first; the service has
    no files and answers NAK (UnknownCommand) to the request's sequence + 1, addressed to
    the asker, so the ground station falls back to PARAM_REQUEST_LIST at once."""
    gcs, port = make_gcs(loop)
    c = Client(port)
    step(loop)
    header = bytes([7, 0, 3, 4, 20, 0, 0, 0, 0, 0, 0, 0])  # seq 7, session 3, OpenFileRO, 20 B
    payload = (header + b"@PARAM/param.pck".ljust(20, b"\0")).ljust(251, b"\0")
    c.send(c.codec.encode_message(MAV.MAVLink_file_transfer_protocol_message(0, 1, 1, payload)))
    assert serve_until(gcs, lambda: gcs.counters.ftp_refused == 1)
    (reply,) = kinds(c.recv_all(), "FILE_TRANSFER_PROTOCOL")
    assert (reply.target_system, reply.target_component) == (255, 190)
    raw = bytes(reply.payload)
    assert raw[0] | raw[1] << 8 == 8 and raw[2] == 3  # seq + 1, same session
    assert (raw[3], raw[4], raw[5], raw[12]) == (129, 1, 4, 7)  # NAK, size 1, OpenFileRO, UnknownCommand
    # to another system: not ours to answer
    c.send(c.codec.encode_message(MAV.MAVLink_file_transfer_protocol_message(0, 42, 1, payload)))
    for k in range(5):
        gcs.poll(0.01 * k)
    assert gcs.counters.ftp_refused == 1
    gcs.close()
    c.close()
