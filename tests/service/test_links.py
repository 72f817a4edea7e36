"""One contract test class run against every Link: inproc, MAVLink over real UDP
loopback sockets, CAN over python-can's virtual bus. The far end is the real virtual rig
(sim.rig.RigRunner in a thread, lockstep)."""

from __future__ import annotations

import threading
import time

import pytest

from firmware_iface.frames import (
    AckResult,
    ActuatorFrame,
    ArmCommand,
    CommandAck,
    ModeFlags,
    SensorFrame,
    StatusFlags,
)
from sim.rig import RigConfig, RigCore, RigRunner, open_rig_wire
from sim.scenario import load_scenario
from trms_hil.core.errors import ConfigError, LinkError
from trms_hil.links import open_link


@pytest.fixture(params=["inproc", "mavlink-udp", "can-virtual"])
def link(request):
    sc = load_scenario("default")
    runner = None
    if request.param == "inproc":
        lk = open_link("inproc", scenario=sc)
    elif request.param == "mavlink-udp":
        lk = open_link("mavlink:udpin:127.0.0.1:0")
        port = lk.endpoint.local_address[1]
        cfg = RigConfig(idle_timeout_s=5.0)
        runner = RigRunner(RigCore(sc, cfg), open_rig_wire(f"mavlink:udpout:127.0.0.1:{port}", cfg))
    else:
        channel = f"contract-{id(request)}"
        lk = open_link(f"can:virtual:{channel}")
        cfg = RigConfig(idle_timeout_s=5.0)
        runner = RigRunner(RigCore(sc, cfg), open_rig_wire(f"can:virtual:{channel}", cfg))
    thread = None
    if runner is not None:
        thread = threading.Thread(target=runner.run, daemon=True)
        thread.start()
    yield lk
    lk.close()
    if runner is not None:
        runner.stop()
        thread.join(timeout=5)
        runner.wire.close()


def wait_for(link, cls, timeout_s=3.0, pred=lambda f: True):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        for f in link.recv(0.05):
            if isinstance(f, cls) and pred(f):
                return f
    raise AssertionError(f"no {cls.__name__} within {timeout_s} s")


class TestLinkContract:
    def test_first_sample_arrives_unprompted(self, link):
        f = wait_for(link, SensorFrame)
        assert f.rig_time_us == 0
        assert f.status & StatusFlags.LOCKSTEP
        assert not f.status & StatusFlags.ARMED

    def test_lockstep_one_period_per_actuator_frame(self, link):
        f0 = wait_for(link, SensorFrame)
        assert link.send(ActuatorFrame(1, f0.seq, 0.0, 0.0, ModeFlags.NONE))
        f1 = wait_for(link, SensorFrame, pred=lambda f: f.seq > f0.seq)
        assert f1.seq == f0.seq + 1
        assert f1.rig_time_us - f0.rig_time_us == 10_000

    def test_arm_is_acknowledged_and_reported(self, link):
        f0 = wait_for(link, SensorFrame)
        link.send(ArmCommand(arm=True))
        ack = wait_for(link, CommandAck)
        assert ack.result == AckResult.ACCEPTED
        link.send(ActuatorFrame(1, f0.seq, 0.5, 0.0, ModeFlags.ARMED))
        f1 = wait_for(link, SensorFrame, pred=lambda f: f.seq > f0.seq)
        assert f1.status & StatusFlags.ARMED

    def test_counters_count(self, link):
        f0 = wait_for(link, SensorFrame)
        link.send(ActuatorFrame(1, f0.seq, 0.0, 0.0, ModeFlags.NONE))
        wait_for(link, SensorFrame, pred=lambda f: f.seq > f0.seq)
        assert link.counters.tx_frames == 1
        assert link.counters.rx_frames >= 2
        assert link.bad_frames() == 0

    def test_close_is_idempotent_and_final(self, link):
        link.close()
        link.close()
        assert link.closed
        with pytest.raises(LinkError):
            link.send(ArmCommand(arm=False))
        with pytest.raises(LinkError):
            link.recv(0.0)


def test_unknown_scheme_is_a_config_error():
    with pytest.raises(ConfigError, match="unknown link"):
        open_link("carrier-pigeon:coo")


def test_backends_are_imported_lazily():
    import subprocess
    import sys

    code = ("import sys; from trms_hil.links import open_link; l = open_link('inproc'); "
            "print('can' in sys.modules, 'trms_hil.links.mavlink' in sys.modules)")  # fmt: skip
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["False", "False"]


def test_context_manager_closes():
    with open_link("inproc") as lk:
        assert not lk.closed
    assert lk.closed


def test_tlog_frame_splitter_cuts_streams_into_frames():
    """The .tlog gets one record per frame whatever the transport delivered at once."""
    from firmware_iface.frames import SensorFrame, StatusFlags
    from firmware_iface.mavlink.codec import MavlinkCodec
    from trms_hil.links.mavlink import FrameSplitter

    codec = MavlinkCodec(1, 1)
    frames = [
        codec.encode_sensor(SensorFrame(k, k * 10_000, 0.1, 0.2, 0.0, 0.0, 1.0, 2.0, StatusFlags.NONE))
        for k in range(3)
    ]
    stream = b"\x00junk" + b"".join(frames)
    sp = FrameSplitter()
    got = sp.feed(stream[:20]) + sp.feed(stream[20:50]) + sp.feed(stream[50:])
    assert got == frames
