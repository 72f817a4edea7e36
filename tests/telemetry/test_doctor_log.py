"""``trms-hil doctor`` and ``trms-hil log``: probes with injected clocks, real sockets, a
real .tlog written by TlogWriter and a real candump .log, pymavlink's mavlogdump.py."""

from __future__ import annotations

import json
import os
import random
import socket
import subprocess
import sys
from pathlib import Path

import pytest

from firmware_iface.frames import (
    AckResult,
    ActuatorFrame,
    ArmCommand,
    CommandAck,
    Heartbeat,
    ModeFlags,
    NodeRole,
    NodeState,
    SensorFrame,
    StatusFlags,
)
from firmware_iface.mavlink.codec import MAV, MavlinkCodec
from trms_hil.cli import main
from trms_hil.cli.doctor import (
    check_port,
    kernel_info,
    lateness_stats,
    probe_lateness,
    recommend,
    socketcan_interfaces,
)
from trms_hil.telemetry.rawlog import CandumpWriter, TlogWriter


# ----------------------------------------------------------------------------- doctor
class FakeClock:
    """A clock whose sleeps overshoot by a scripted lateness (no real sleeping)."""

    def __init__(self, lateness_s: list[float]) -> None:
        self.t = 100.0
        self.late = list(lateness_s)

    def now(self) -> float:
        return self.t

    def sleep(self, d: float) -> None:
        self.t += d + (self.late.pop(0) if self.late else 0.0)


def test_probe_measures_lateness_and_skips_missed_deadlines():
    clock = FakeClock([0.0001, 0.0, 0.025, 0.0])  # the third wake-up misses two deadlines
    late = probe_lateness(100.0, 0.1, clock=clock.now, sleep=clock.sleep)
    assert late[:3] == pytest.approx([0.0001, 0.0, 0.025])
    # deadlines 4 and 5 were missed (25 ms late at 10 ms periods): the next wake-up is at 6
    assert len(late) == 10 - 2
    st = lateness_stats(late, 100.0, "SCHED_OTHER")
    assert st.max_us == pytest.approx(25000.0) and st.over_period == 1
    assert st.cycles == 8 and st.p50_us == pytest.approx(0.0)


def test_recommendations_follow_the_stated_formulas():
    # 100 Hz, 3 ms worst stall: ceil(0.3) + 2 = 3 periods (the floor), 0.1 s floor
    r = recommend(100.0, 0.003)
    assert r["sensor_timeout_periods"] == 3 and r["command_timeout_s"] == 0.1
    # 100 Hz, 75 ms stall (the worst): ceil(7.5) + 2 = 10 periods (a virtual rig
    # stalled with the host is silent that long; the service's own lateness is an
    # overrun), command timeout 2 * (10 + 75) ms = 0.17 s
    r = recommend(100.0, 0.075)
    assert r["sensor_timeout_periods"] == 10 and r["command_timeout_s"] == pytest.approx(0.17)
    # 1 kHz, 2.5 ms: ceil(2.5) + 2 = 5 periods; command 2 * 3.5 ms = 7 ms -> 0.1 floor
    r = recommend(1000.0, 0.0025)
    assert r["sensor_timeout_periods"] == 5 and r["command_timeout_s"] == 0.1
    # never more than 1 s of periods (the service's bound)
    assert recommend(100.0, 5.0)["sensor_timeout_periods"] == 100


def test_kernel_preemption_model_from_a_proc_tree(tmp_path: Path):
    """A fake /proc tree (the probe reads the kernel's version string and RT budget)."""
    (tmp_path / "sys" / "kernel").mkdir(parents=True)
    (tmp_path / "sys/kernel/version").write_text("#1 SMP PREEMPT_RT Debian 6.1.0-rt\n")
    (tmp_path / "sys/kernel/sched_rt_runtime_us").write_text("950000\n")
    (tmp_path / "sys/kernel/sched_rt_period_us").write_text("1000000\n")
    k = kernel_info(tmp_path)
    assert (k["preempt"], k["rt_runtime_us"], k["rt_period_us"]) == ("PREEMPT_RT", 950000, 1000000)
    (tmp_path / "sys/kernel/version").write_text("#1 SMP PREEMPT_DYNAMIC Debian\n")
    assert kernel_info(tmp_path)["preempt"] == "PREEMPT_DYNAMIC"
    (tmp_path / "sys/kernel/version").write_text("#1 SMP Debian\n")
    assert kernel_info(tmp_path)["preempt"] == "none"


def test_a_held_port_names_its_holder():
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        busy = check_port(s.getsockname()[1], "udp")
    assert busy["free"] is False and busy["holder"].endswith(f"(pid {os.getpid()})")


@pytest.mark.parametrize("proto", ["udp", "tcp"])
def test_a_busy_port_is_reported(proto):
    kind = socket.SOCK_DGRAM if proto == "udp" else socket.SOCK_STREAM
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        if proto == "tcp":
            s.listen(1)
        port = s.getsockname()[1]
        busy = check_port(port, proto)
        assert busy["free"] is False and "in use" in busy["error"].lower()
    assert check_port(port, proto)["free"] is True


def test_socketcan_listing_reads_sys_class_net(tmp_path: Path):
    """A fake /sys/class/net tree (kernel SocketCAN cannot run on this machine)."""
    for name, kind, state in (("lo", 772, "unknown"), ("vcan0", 280, "up"), ("can1", 280, "down")):
        d = tmp_path / name
        d.mkdir()
        (d / "type").write_text(f"{kind}\n")
        (d / "operstate").write_text(f"{state}\n")
    assert socketcan_interfaces(tmp_path) == [
        {"name": "can1", "operstate": "down"},
        {"name": "vcan0", "operstate": "up"},
    ]
    assert socketcan_interfaces(tmp_path / "missing") == []


def test_doctor_json_is_one_object_with_every_check(capsys, monkeypatch):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        try:  # hold the Rerun gRPC port if nobody else does: it must be reported
            s.bind(("127.0.0.1", 9876))
            s.listen(1)
        except OSError:
            pass
        code = main(["doctor", "--json", "--duration", "0.05", "--rate", "250"])
    out = capsys.readouterr().out
    r = json.loads(out)
    assert code == 1  # no DISPLAY and a held port at least
    assert {lt["rate_hz"] for lt in r["latency"]} == {100.0, 1000.0}
    assert all(lt["cycles"] > 0 and lt["max_us"] >= lt["p50_us"] for lt in r["latency"])
    assert {p["port"] for p in r["ports"]} == {14550, 14560, 9876, 9090}
    assert next(p for p in r["ports"] if p["port"] == 9876)["free"] is False
    assert "sched_fifo" in r["privileges"] and "mlockall" in r["privileges"]
    assert r["recommended"]["rate_hz"] == 250.0 and r["recommended"]["measured_at_hz"] == 100.0
    assert r["recommended"]["sensor_timeout_periods"] >= 3
    assert any("no DISPLAY" in f for f in r["findings"])
    assert any("9876" in f for f in r["findings"])
    assert r["viewer"]["found"] is True


@pytest.mark.parametrize(("argv", "msg"), [(["--rate", "0"], "--rate"),
                                           (["--rate", "nan"], "--rate"),
                                           (["--duration", "-1"], "--duration")])  # fmt: skip
def test_doctor_bad_input(capsys, argv, msg):
    assert main(["doctor", *argv]) == 2
    err = capsys.readouterr().err
    assert msg in err and err.count("\n") == 1


# ----------------------------------------------------------------------------- log dump
T0 = 1_700_000_000.0


def _sensor(k: int) -> SensorFrame:
    return SensorFrame(k, 10_000 * k, 0.1 + 0.001 * k, -0.2, 0.01, 0.02, 100.0, -50.0,
                       StatusFlags.ARMED)  # fmt: skip


def _write_tlog(path: Path, n: int = 20) -> None:
    rig = MavlinkCodec(1, 1)
    host = MavlinkCodec(255, 190, peer_system=1)
    with TlogWriter(path) as w:
        w.write(rig.encode_heartbeat(Heartbeat(1, 1, NodeRole.RIG, NodeState.STANDBY, False)), T0)
        w.write(host.encode_arm(ArmCommand(True, 1, 1)), T0 + 0.001)
        w.write(rig.encode_ack(CommandAck(400, AckResult.ACCEPTED, 255, 190)), T0 + 0.002)
        text = MAV.MAVLink_statustext_message(MAV.MAV_SEVERITY_INFO, b"TRMS armed", 0, 0)
        w.write(rig.encode_message(text), T0 + 0.003)
        for k in range(n):
            w.write(rig.encode_sensor(_sensor(k)), T0 + 0.01 * (k + 1))
            w.write(host.encode_actuator(ActuatorFrame(k, k, 1.25, -0.5, ModeFlags(3))),
                    T0 + 0.01 * (k + 1) + 0.0005)  # fmt: skip


@pytest.fixture()
def tlog(tmp_path: Path) -> Path:
    p = tmp_path / "traffic.tlog"
    _write_tlog(p)
    return p


def _dump_json(capsys, *argv) -> dict:
    assert main(["log", "dump", *argv, "--json"]) == 0
    return json.loads(capsys.readouterr().out)


def test_dump_decodes_every_message_with_the_dialect(tlog: Path, capsys):
    r = _dump_json(capsys, str(tlog))
    assert r["counts"] == {"COMMAND_ACK": 1, "COMMAND_LONG": 1, "HEARTBEAT": 1,
                           "STATUSTEXT": 1, "TRMS_ACTUATOR": 20, "TRMS_SENSOR": 20}  # fmt: skip
    assert r["bad_records"] == 0 and r["truncated_tail"] is False
    sensors = [m for m in r["messages"] if m["type"] == "TRMS_SENSOR"]
    assert [m["fields"]["seq"] for m in sensors] == list(range(20))
    assert sensors[3]["fields"]["pitch"] == 103_000  # µrad on the wire
    assert sensors[3]["si"]["pitch_rad"] == pytest.approx(0.103)
    assert sensors[3]["t_unix_s"] == pytest.approx(T0 + 0.04)
    assert sensors[3]["units"]["time_us"] == "us"
    act = next(m for m in r["messages"] if m["type"] == "TRMS_ACTUATOR")
    assert act["si"] == {"u1_v": 1.25, "u2_v": -0.5} and act["src_system"] == 255
    st = next(m for m in r["messages"] if m["type"] == "STATUSTEXT")
    assert st["fields"]["text"] == "TRMS armed"
    only = _dump_json(capsys, str(tlog), "--type", "TRMS_ACTUATOR", "--limit", "5")
    assert [m["type"] for m in only["messages"]] == ["TRMS_ACTUATOR"] * 5
    assert only["counts"]["TRMS_SENSOR"] == 20  # counts cover the whole file
    assert main(["log", "dump", str(tlog)]) == 0
    cap = capsys.readouterr()
    line = next(ln for ln in cap.out.splitlines() if " TRMS_SENSOR " in ln)
    assert "pitch=100000" in line and "| pitch_rad=0.1 " in line and "time_us=0 us" in line
    assert "-- 44 message(s)" in cap.err


def test_dump_survives_corruption_and_truncation(tlog: Path, tmp_path: Path, capsys):
    data = bytearray(tlog.read_bytes())
    mid = len(data) // 2
    data[mid : mid + 7] = b"\x00garbag"  # inside some record: that record is lost
    cut = tmp_path / "cut.tlog"
    cut.write_bytes(bytes(data[:-5]))  # and the last frame cut short
    r = _dump_json(capsys, str(cut))
    n = sum(r["counts"].values())
    assert 40 <= n < 44 and r["bad_records"] >= 1 and r["truncated_tail"] is True
    # every frame after the damage was recovered: the last sensor frame is there
    assert max(m["fields"]["seq"] for m in r["messages"] if m["type"] == "TRMS_SENSOR") == 19


@pytest.mark.parametrize(
    ("name", "content", "msg"),
    [
        ("noise.tlog", random.Random(12).randbytes(64) * 4, "nothing decodable"),
        ("x.bin", b"abc", "unknown log type"),
        ("missing.tlog", None, "no such file"),
    ],
)
def test_dump_bad_input_one_line_exit_2(tmp_path: Path, capsys, name, content, msg):
    p = tmp_path / name
    if content is not None:
        p.write_bytes(content)
    assert main(["log", "dump", str(p)]) == 2
    err = capsys.readouterr().err
    assert msg in err and err.count("\n") == 1 and "Traceback" not in err


def test_dump_candump_log_with_the_dbc(tmp_path: Path, capsys):
    from firmware_iface.can.codec import CanCodec

    rig, host = CanCodec(1), CanCodec(2, peer_node=1)
    p = tmp_path / "traffic.log"
    with CandumpWriter(p, channel="vcan0") as w:
        for k in range(3):
            for m in rig.encode_sensor(_sensor(k)):
                w.write_message(m)
            w.write_message(host.encode_actuator(ActuatorFrame(k, k, 1.25, -0.5, ModeFlags(3))))
    r = _dump_json(capsys, str(p))
    assert r["counts"] == {"TRMS_ACTUATOR": 3, "TRMS_SENSOR_A": 3, "TRMS_SENSOR_B": 3,
                           "TRMS_SENSOR_C": 3}  # fmt: skip
    a = next(m for m in r["messages"] if m["type"] == "TRMS_SENSOR_A" and m["fields"]["seq"] == 2)
    assert a["fields"]["pitch"] == pytest.approx(0.102) and a["units"]["pitch"] == "rad"
    assert a["channel"] == "vcan0"
    u = next(m for m in r["messages"] if m["type"] == "TRMS_ACTUATOR")
    assert u["fields"]["u1"] == pytest.approx(1.25) and u["units"]["u1"] == "V"


def test_mavlogdump_decodes_the_trms_messages_after_dialect_install(tlog: Path, capsys):
    """pymavlink's own tool, as the docs tell a user to run it."""
    assert main(["log", "dialect", "--install", "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["installed"] is True and Path(info["pymavlink_target"]).exists()
    tool = Path(sys.executable).with_name("mavlogdump.py")
    proc = subprocess.run(
        [sys.executable, str(tool), "--dialect", "trms", "--types", "TRMS_SENSOR",
         "--format", "json", str(tlog)],
        capture_output=True, text=True, timeout=60, env={**os.environ, "MAVLINK20": "1"},
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-500:]
    rows = [json.loads(ln) for ln in proc.stdout.splitlines() if ln.startswith("{")]
    assert len(rows) == 20 and rows[5]["data"]["pitch"] == 105_000
    assert rows[0]["meta"]["type"] == "TRMS_SENSOR"


def test_random_bytes_never_dump_as_messages(tmp_path: Path) -> None:
    """Random bytes used to pass as ``UNKNOWN_<id>`` frames (pymavlink cannot check the CRC
    of an id outside the dialect): 3 of 7 runs of the noise case above failed that way."""
    from trms_hil.cli.log import dump_tlog

    for seed in range(200):
        p = tmp_path / f"n{seed}.tlog"
        p.write_bytes(random.Random(seed).randbytes(64) * 4)
        res = dump_tlog(p, None, None)
        assert sum(res.counts.values()) == 0, (seed, dict(res.counts))
