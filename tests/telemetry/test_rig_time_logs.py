"""Lockstep traffic logs carry rig time (``tap_time="rig"``), real time ones the wall clock.

A lockstep run goes ~100x faster than real time; stamped with ``time.time()``, its .tlog
or candump log squeezed 80 s of samples into a second. With the rig's clock, each sample
is stamped with the log's start plus its own ``time_us``, and a frame of ours with the
sample it answers. Real UDP sockets, the real codec, a real python-can virtual bus.
"""

from __future__ import annotations

import itertools
import time
from pathlib import Path

import can
import pytest

from firmware_iface.errors import WireError
from firmware_iface.frames import ActuatorFrame, NodeState, SensorFrame
from firmware_iface.link.mavlink import MavlinkLink
from trms_hil.cli import main
from trms_hil.cli.log import dump_tlog
from trms_hil.telemetry.rawlog import TlogWriter


def _sample(k: int, t_us: int) -> SensorFrame:
    return SensorFrame(k, t_us, 0.01 * k, 0.0, 0.0, 0.0, 10.0, 5.0, 1)


def _pump(host: MavlinkLink, want: int, timeout_s: float = 5.0) -> list:
    got: list = []
    deadline = time.monotonic() + timeout_s
    while len(got) < want and time.monotonic() < deadline:
        got.extend(f for f in host.recv(0.05) if isinstance(f, SensorFrame))
    return got


def test_a_mavlink_tlog_in_rig_time(tmp_path: Path):
    path = tmp_path / "rig.tlog"
    t_before = time.time()
    host = MavlinkLink("mavlink:udpin:127.0.0.1:0", "host", tap=TlogWriter(path), tap_time="rig")
    port = host.endpoint.local_address[1]
    rig = MavlinkLink(f"mavlink:udpout:127.0.0.1:{port}", "rig")
    try:
        rig.send(rig.heartbeat(NodeState.STANDBY, False))
        _pump(host, 0, 0.2)
        times_us = [3_000_000 + 10_000 * k for k in range(20)]  # rig time 3.00 .. 3.19 s
        for k, t_us in enumerate(times_us):
            rig.send(_sample(k, t_us))
            assert len(_pump(host, 1)) == 1
            host.send(ActuatorFrame(k + 1, k, 0.1, 0.0, 0))  # answers sample k
    finally:
        host.close()
        rig.close()
    res = dump_tlog(path, None, None)
    t0 = next(m["t_unix_s"] for m in res.messages if m["type"] == "HEARTBEAT")
    assert t_before <= t0 <= time.time()  # the log's start: the Unix time it was opened
    sensors = [m for m in res.messages if m["type"] == "TRMS_SENSOR"]
    actuators = [m for m in res.messages if m["type"] == "TRMS_ACTUATOR"]
    assert len(sensors) == len(actuators) == 20
    for m, t_us in zip(sensors, times_us):  # each sample at the log's start + its rig time
        assert m["fields"]["time_us"] == t_us
        assert m["t_unix_s"] == pytest.approx(t0 + t_us * 1e-6, abs=2e-6)
    for a, s in zip(actuators, sensors):  # our answer: the time of the sample it answers
        assert a["t_unix_s"] == s["t_unix_s"]
    # a real-time (wall clock) log could not have these exact 10 ms steps
    steps = [b["t_unix_s"] - a["t_unix_s"] for a, b in itertools.pairwise(sensors)]
    assert steps == pytest.approx([0.01] * 19, abs=2e-6)


def test_an_unknown_tap_time_is_one_line():
    with pytest.raises(WireError, match="tap time 'rig2'"):
        MavlinkLink("mavlink:udpin:127.0.0.1:0", "host", tap=None, tap_time="rig2")


def test_a_lockstep_demo_candump_is_in_rig_time(tmp_path: Path, capsys):
    """The demo on CAN (rig thread, python-can virtual bus) in lockstep with raw logs:
    every TRMS_SENSOR_C record (it carries time_us) is stamped with the log's start plus
    that time, over 3 s of rig time that took far less wall time."""
    cfg = tmp_path / "service.toml"
    cfg.write_text("[link]\nraw_log = true\n")
    out = tmp_path / "run"
    wall0 = time.time()
    assert main(["demo", "--link", "can", "--config", str(cfg), "--no-rerun", "--duration", "3",
                 "--out", str(out), "--json"]) == 0  # fmt: skip
    wall_s = time.time() - wall0
    capsys.readouterr()
    from firmware_iface.can.codec import load_database

    db = load_database()
    c_msg = db.get_message_by_name("TRMS_SENSOR_C")
    stamps: list[tuple[float, int]] = []
    for m in can.CanutilsLogReader(str(out / "traffic.log")):
        if m.arbitration_id == c_msg.frame_id:
            stamps.append((m.timestamp, int(c_msg.decode(bytes(m.data))["time_us"])))
    assert len(stamps) >= 300
    t0 = stamps[0][0] - stamps[0][1] * 1e-6
    assert all(t == pytest.approx(t0 + us * 1e-6, abs=2e-6) for t, us in stamps)
    span = stamps[-1][0] - stamps[0][0]
    assert span == pytest.approx(3.0, abs=0.011)
    if wall_s < 2.5:  # (on a quiet machine: about 0.7 s) the wall clock could not give this
        assert span > wall_s
