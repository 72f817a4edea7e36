"""Raw traffic logs read back with the real pymavlink and python-can readers."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from trms_hil.telemetry.rawlog import CandumpWriter, TlogWriter


def _mavlink2():
    # the v20 dialect module speaks MAVLink 2 whatever MAVLINK20 says
    from pymavlink.dialects.v20 import common as mav

    m = mav.MAVLink(None, srcSystem=1, srcComponent=1)
    return mav, m


def test_tlog_is_read_by_pymavlink(tmp_path: Path):
    mav, m = _mavlink2()
    path = tmp_path / "link.tlog"
    t0 = 1_700_000_000.0
    with TlogWriter(path) as w:
        for i in range(20):
            hb = m.heartbeat_encode(mav.MAV_TYPE_GENERIC, mav.MAV_AUTOPILOT_INVALID, 0, i, 4)
            w.write(hb.pack(m), t0 + 0.1 * i)
            st = m.statustext_encode(mav.MAV_SEVERITY_INFO, f"cycle {i}".encode())
            w.write(st.pack(m), t0 + 0.1 * i + 0.05)
    assert path.stat().st_size > 0
    from pymavlink import mavutil

    conn = mavutil.mavlink_connection(str(path), dialect="common")
    got = []
    while (msg := conn.recv_match(blocking=False)) is not None:
        got.append((msg.get_type(), round(msg._timestamp, 6)))
    hbs = [g for g in got if g[0] == "HEARTBEAT"]
    texts = [g for g in got if g[0] == "STATUSTEXT"]
    assert len(hbs) == 20 and len(texts) == 20
    assert hbs[3][1] == pytest.approx(t0 + 0.3, abs=1e-6)
    assert texts[0][1] == pytest.approx(t0 + 0.05, abs=1e-6)


def test_tlog_is_readable_by_mavlogdump(tmp_path: Path):
    _, m = _mavlink2()
    path = tmp_path / "x.tlog"
    with TlogWriter(path) as w:
        for i in range(3):
            w.write(m.heartbeat_encode(2, 3, 0, i, 4).pack(m), 1_700_000_000.0 + i)
    exe = Path(sys.executable).with_name("mavlogdump.py")
    if not exe.exists():
        pytest.skip("mavlogdump.py not installed")
    out = subprocess.run(
        [sys.executable, str(exe), "--types", "HEARTBEAT", str(path)],
        capture_output=True,
        text=True,
        timeout=60,
        check=True,
    )
    assert out.stdout.count("HEARTBEAT") == 3


def test_candump_lines_and_python_can_reader(tmp_path: Path):
    import can

    path = tmp_path / "can.log"
    with CandumpWriter(path, channel="can0") as w:
        w.write(0x123, bytes.fromhex("DEADBEEF"), 1700000000.123456)
        w.write(0x1ABCDE12, b"\x01", 1700000000.2, is_extended_id=True)
        w.write(0x7FF, b"", 1700000000.3, is_remote_frame=True)
        w.write_message(
            can.Message(
                arbitration_id=0x10,
                data=bytes(range(12)),
                is_fd=True,
                bitrate_switch=True,
                timestamp=1700000000.4,
                is_extended_id=False,
            )
        )
    lines = path.read_text().splitlines()
    assert lines[0] == "(1700000000.123456) can0 123#DEADBEEF"
    assert lines[1] == "(1700000000.200000) can0 1ABCDE12#01"
    msgs = list(can.LogReader(str(path)))
    assert [m.arbitration_id for m in msgs] == [0x123, 0x1ABCDE12, 0x7FF, 0x10]
    assert bytes(msgs[0].data) == bytes.fromhex("DEADBEEF")
    assert msgs[0].timestamp == pytest.approx(1700000000.123456)
    assert msgs[1].is_extended_id and not msgs[0].is_extended_id
    assert msgs[2].is_remote_frame
    assert msgs[3].is_fd and msgs[3].bitrate_switch and bytes(msgs[3].data) == bytes(range(12))
    assert {m.channel for m in msgs} == {"can0"}


def test_candump_is_flushed_per_line(tmp_path: Path):
    import can

    path = tmp_path / "open.log"
    w = CandumpWriter(path)
    for i in range(5):
        w.write(0x100 + i, bytes([i]), 1.0 + i)
        # readable from another handle while still open: nothing sits in a buffer
        assert len(list(can.LogReader(str(path)))) == i + 1
    w.close()


def test_candump_rejects_bad_frames(tmp_path: Path):
    with CandumpWriter(tmp_path / "b.log") as w:
        with pytest.raises(ValueError, match="out of range"):
            w.write(0x800, b"")
        with pytest.raises(ValueError, match="too long"):
            w.write(0x1, bytes(9))
    with pytest.raises(ValueError, match="channel"):
        CandumpWriter(tmp_path / "c.log", channel="can 0")


def test_background_writer_keeps_order_times_and_counts_bad_frames(tmp_path: Path):
    import can

    from trms_hil.telemetry.rawlog import BackgroundWriter

    path = tmp_path / "bg.log"
    bg = BackgroundWriter(CandumpWriter(path), start=False)
    for i in range(50):
        assert bg.write(0x200 + i, bytes([i]), t_unix_s=1000.0 + i)
    bg.write(0x900, b"")  # invalid standard id: counted, not raised in the writer
    bg.write_message(
        can.Message(arbitration_id=0x7, data=b"\x01\x02", timestamp=2000.0, is_extended_id=False)
    )
    assert path.read_text() == ""  # nothing written by the producer itself
    bg.close()
    msgs = list(can.LogReader(str(path)))
    assert [m.arbitration_id for m in msgs] == [*range(0x200, 0x232), 0x7]
    assert [m.timestamp for m in msgs[:3]] == [1000.0, 1001.0, 1002.0]
    assert bg.errors == 1 and "out of range" in bg.last_error


def test_background_tlog_with_thread(tmp_path: Path):
    from pymavlink import mavutil

    from trms_hil.telemetry.rawlog import BackgroundWriter

    _, m = _mavlink2()
    path = tmp_path / "bg.tlog"
    with BackgroundWriter(TlogWriter(path), flush_period_s=0.01) as bg:
        for i in range(200):
            bg.write(m.heartbeat_encode(2, 3, 0, i, 4).pack(m), t_unix_s=1.7e9 + i)
    conn = mavutil.mavlink_connection(str(path), dialect="common")
    n = 0
    while (msg := conn.recv_match(type="HEARTBEAT", blocking=False)) is not None:
        assert msg.custom_mode == n
        n += 1
    assert n == 200 and bg.dropped == 0
