"""Garbage and forged frames from a stranger never redirect a udpin endpoint's replies
(the issue's finding: 1-byte garbage at 4.5 kHz redirected the replies to the attacker,
signing or not). Real UDP loopback sockets; the ground station's heartbeat clock is
injected, so replies are provoked after the garbage: heartbeats, ATTITUDE, PARAM_VALUE
(ground station), heartbeats and actuator frames (rig link). Each test asserts that the
replies reach the genuine peer and that the stranger receives nothing at all.

Before the fix (an endpoint that answered its last sender) every one of these fails on the
stranger's socket; the plain ground-station case also with signing off."""

from __future__ import annotations

import os
import socket
import time

import pytest

from firmware_iface.frames import ActuatorFrame, Heartbeat, NodeRole, NodeState, SensorFrame
from firmware_iface.link import open_link
from firmware_iface.mavlink.codec import MAV, MavlinkCodec
from firmware_iface.mavlink.signing import SigningConfig
from sim.scenario import load_scenario
from trms_hil.links.inproc import InprocLink
from trms_hil.runtime.gcs import GroundStation, standard_params
from trms_hil.runtime.loop import LoopConfig, ServiceLoop
from trms_hil.runtime.service import ServiceConfig
from trms_hil.runtime.session import build_controller

N_JUNK = 500


class Clock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


class Peer:
    """A UDP socket on 127.0.0.1 with a codec, sending to ``port``; what it receives is
    parsed by pymavlink's own parser."""

    def __init__(self, port: int, sysid: int, signing: SigningConfig | None = None):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.port = port
        self.codec = MavlinkCodec(sysid, 190 if sysid == 255 else 1, signing=signing)
        self.parser = MAV.MAVLink(None, sysid, 190)
        self.parser.robust_parsing = True
        self.inbox: list[bytes] = []

    def collect(self) -> None:
        """Read what has arrived, without waiting (so that the socket never overflows)."""
        try:
            while True:
                self.inbox.append(self.sock.recv(65535, socket.MSG_DONTWAIT))
        except (BlockingIOError, TimeoutError):
            pass

    def send(self, data: bytes) -> None:
        self.sock.sendto(data, ("127.0.0.1", self.port))

    def message(self, msg) -> None:
        self.send(self.codec.encode_message(msg))

    def datagrams(self, timeout_s: float = 0.1) -> list[bytes]:
        """Everything received so far (and within ``timeout_s`` more)."""
        out, self.inbox = self.inbox, []
        self.sock.settimeout(timeout_s)
        try:
            while True:
                out.append(self.sock.recv(65535))
        except TimeoutError:
            pass
        return out

    def messages(self, timeout_s: float = 0.1) -> list:
        msgs = []
        for d in self.datagrams(timeout_s):
            msgs.extend(self.parser.parse_buffer(d) or [])
        return [m for m in msgs if m.get_type() != "BAD_DATA"]

    def close(self) -> None:
        self.sock.close()


def kinds(msgs, kind: str) -> list:
    return [m for m in msgs if m.get_type() == kind]


def junk(stranger: Peer, forged: list[bytes]) -> None:
    """1-byte and random garbage, then the stranger's forged frames, last."""
    for k in range(N_JUNK):
        stranger.send(b"\x01" if k % 2 else os.urandom(1 + k % 60))
    for f in forged:
        stranger.send(f)


@pytest.fixture
def loop(servo_artifact):
    sc = load_scenario("default")
    ctrl, _ = build_controller(servo_artifact, ServiceConfig())
    lp = ServiceLoop(InprocLink(sc), ctrl, sc.reference_at, LoopConfig())
    lp.ingest(lp.link.recv(0.0))
    lp.cycle(0.0)  # a measurement: ATTITUDE has something to say
    return lp


def poll_for(gcs: GroundStation, clock: Clock, seconds: int, *peers: Peer) -> None:
    """``seconds`` of the ground station's clock, polled every 50 ms (a heartbeat each
    second, ATTITUDE at 20 Hz), with a moment for the kernel between polls; the peers
    collect what reached them."""
    for _ in range(seconds * 20):
        clock.t += 0.05
        gcs.poll(0.0)
        time.sleep(0.0005)  # real sockets: let the datagrams cross (no test clock here)
        for p in peers:
            p.collect()


@pytest.mark.parametrize("signed", [False, True], ids=["plain", "signed"])
def test_garbage_and_forgeries_never_redirect_the_ground_station(loop, signed):
    key = os.urandom(32)
    signing = SigningConfig(key) if signed else None
    clock = Clock()
    gcs = GroundStation("mavlink:udpin:127.0.0.1:0", loop, standard_params(loop), clock=clock,
                        signing=signing)  # fmt: skip
    port = gcs.endpoint.local_address[1]
    genuine = Peer(port, 255, signing=SigningConfig(key) if signed else None)
    stranger = Peer(port, 42)
    # what a stranger can forge: another id; with signing also the ground station's id,
    # unsigned or signed with another key (without signing, id 255 from a stranger is a
    # ground station by the rules: see docs/threat-model.md)
    forged = [stranger.codec.encode_message(MAV.MAVLink_param_request_list_message(1, 1))]
    if signed:
        for s in (None, SigningConfig(os.urandom(32))):
            fake = MavlinkCodec(255, 190, signing=s)
            forged.append(fake.encode_message(MAV.MAVLink_param_request_list_message(1, 1)))
    try:
        junk(stranger, forged)  # before any ground station: nobody is locked by it
        poll_for(gcs, clock, 2, genuine, stranger)
        assert stranger.datagrams(0.05) == []  # a request from a stranger: answered to no one
        p0 = gcs.counters.params_sent
        genuine.message(MAV.MAVLink_param_request_list_message(1, 1))
        poll_for(gcs, clock, 1, genuine, stranger)
        assert gcs.counters.params_sent - p0 == 5
        first = genuine.messages()
        assert len(kinds(first, "PARAM_VALUE")) == 5

        hb0, att0 = gcs.counters.heartbeats, gcs.counters.attitudes
        junk(stranger, forged)  # after the lock: the stranger's frames come last
        poll_for(gcs, clock, 5, genuine, stranger)  # replies provoked after the garbage
        genuine.message(MAV.MAVLink_param_request_read_message(1, 1, b"LIM_PITCH_RAD", -1))
        junk(stranger, forged)
        poll_for(gcs, clock, 1, genuine, stranger)
        got = genuine.messages()
        assert gcs.counters.heartbeats - hb0 >= 5 and gcs.counters.attitudes - att0 >= 50
        assert len(kinds(got, "HEARTBEAT")) == gcs.counters.heartbeats - hb0
        assert len(kinds(got, "ATTITUDE")) == gcs.counters.attitudes - att0
        assert [m.param_id for m in kinds(got, "PARAM_VALUE")] == ["LIM_PITCH_RAD"]
        assert stranger.datagrams(0.2) == []  # nothing, ever, went to the stranger
        assert gcs.counters.params_sent - p0 == 6  # the stranger's requests: never answered
    finally:
        gcs.close()
        genuine.close()
        stranger.close()


def test_garbage_and_forgeries_never_redirect_a_signed_rig_link():
    """The service's rig link (udpin, signed): a stranger's garbage, unsigned and
    wrong-key heartbeats with the rig's ids, before and after the genuine rig locks it;
    the service's heartbeats and actuator frames go to the genuine rig alone."""
    key = os.urandom(32)
    host = open_link("mavlink:udpin:127.0.0.1:0", "host", signing=SigningConfig(key))
    port = host.endpoint.local_address[1]
    rig = Peer(port, 1, signing=SigningConfig(key))
    stranger = Peer(port, 42)
    rig_hb = Heartbeat(1, 1, NodeRole.RIG, NodeState.STANDBY, False)
    forged = [MavlinkCodec(1, 1).encode_heartbeat(rig_hb),
              MavlinkCodec(1, 1, signing=SigningConfig(os.urandom(32))).encode_heartbeat(rig_hb)]  # fmt: skip
    decoder = MavlinkCodec(1, 1, peer_system=200, signing=SigningConfig(key))

    def pump(n: int = 20) -> None:
        for _ in range(n):
            host.recv(0.001)

    try:
        for f in forged:
            stranger.send(f)
        junk(stranger, forged)
        pump()
        assert host.peer is None  # neither garbage nor a forgery locks it
        assert host.codec.counters.unsigned_refused >= 1 and host.codec.counters.bad_signature >= 1
        host.send(host.heartbeat(NodeState.ACTIVE, False))
        assert stranger.datagrams(0.05) == []  # no one to answer yet
        rig.send(rig.codec.encode_heartbeat(rig_hb))
        for k in range(5):
            rig.send(rig.codec.encode_sensor(SensorFrame(k, k * 10_000, 0, 0, 0, 0, 0, 0, 0)))
        pump()
        assert host.peer is not None and host.peer.address == rig.sock.getsockname()
        sent = 0
        for k in range(10):
            junk(stranger, forged)  # the stranger's frames come last, every time
            pump(2)
            assert host.send(host.heartbeat(NodeState.ACTIVE, False))
            assert host.send(ActuatorFrame(k, 4, 0.0, 0.0, 0))
            sent += 2
        frames = [f for d in rig.datagrams(0.2) for f in decoder.decode(d)]
        assert sum(isinstance(f, Heartbeat) for f in frames) >= 10
        assert [f.seq for f in frames if isinstance(f, ActuatorFrame)] == list(range(10))
        assert stranger.datagrams(0.2) == []
        assert host.counters.peer_conflicts == 0  # the forgeries never passed the codec
    finally:
        host.close()
        rig.close()
        stranger.close()
