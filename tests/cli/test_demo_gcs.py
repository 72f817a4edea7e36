"""``demo --realtime`` serves the ground station on the configuration's ``[gcs] url`` by
default; ``--gcs none`` turns it off; a lockstep demo serves one only on request.

In process (the CAN demo: rig thread on a python-can virtual bus), 1 s runs; the ground
station is a real UDP socket on 127.0.0.1 standing in for MAVProxy's ``udpin:...:14550``
(the configuration points the default there, so that the test never takes port 14550).
"""

from __future__ import annotations

import json
import socket
from pathlib import Path

import pytest

from firmware_iface.mavlink.codec import MAV
from trms_hil.cli import main


@pytest.fixture()
def listener():
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    s.settimeout(0.05)
    yield s
    s.close()


def _heard(sock: socket.socket) -> list:
    parser = MAV.MAVLink(None)
    msgs: list = []
    try:
        while True:
            msgs.extend(parser.parse_buffer(sock.recv(65535)) or [])
    except TimeoutError:
        pass
    return msgs


def _demo(tmp_path: Path, port: int, *extra: str) -> dict:
    cfg = tmp_path / "service.toml"
    cfg.write_text(f'[gcs]\nurl = "mavlink:udpout:127.0.0.1:{port}"\nvalues_rate_hz = 20\n'
                   "[safety]\nsensor_timeout_periods = 50\n")  # fmt: skip
    out = tmp_path / f"run{len(list(tmp_path.iterdir()))}"
    code = main(["demo", "--link", "can", "--no-rerun", "--config", str(cfg), "--out", str(out),
                 "--duration", "1", "--json", *extra])  # fmt: skip
    assert code in (0, 1)  # 1: a FAILSAFE of a loaded machine does not matter here
    return json.loads((out / "summary.json").read_text())


def test_realtime_serves_the_configured_url_by_default(tmp_path, listener, capsys):
    summary = _demo(tmp_path, listener.getsockname()[1], "--realtime")
    capsys.readouterr()
    heard = _heard(listener)
    kinds = {m.get_type() for m in heard}
    assert {"HEARTBEAT", "ATTITUDE", "NAMED_VALUE_FLOAT", "STATUSTEXT"} <= kinds
    # whether or not a loaded machine let the rig arm within the 1 s, the operator is told
    # the vehicle came up and why it stopped (first and last STATUSTEXT)
    texts = [m.text for m in heard if m.get_type() == "STATUSTEXT"]
    assert texts[0] == "TRMS up: DISARMED"
    assert texts[-1] == f"TRMS stopped: {summary['exit_reason']}"
    gcs = summary["counters"]["gcs"]
    assert gcs["statustexts"] == len(texts)
    assert gcs["heartbeats"] >= 1 and gcs["named_values"] >= 6 * 10  # 20 Hz sets over ~1 s


@pytest.mark.parametrize("extra", [["--realtime", "--gcs", "none"], []],
                         ids=["realtime-gcs-none", "lockstep-default"])  # fmt: skip
def test_none_turns_it_off_and_lockstep_asks_for_it(tmp_path, listener, capsys, extra):
    summary = _demo(tmp_path, listener.getsockname()[1], *extra)
    capsys.readouterr()
    assert _heard(listener) == []
    assert "gcs" not in summary["counters"]
