"""MAVProxy (the pip package, a real ground station) against a real-time demo on 127.0.0.1.

The demo runs the service and the virtual rig (a thread on a python-can virtual bus) in
one process and serves the ground station with ``--gcs mavlink:udpout:127.0.0.1:PORT``;
MAVProxy listens there (``--master udpin:127.0.0.1:PORT``) with this project's MAVProxy
module loaded, and is driven through its stdin as a person types. Asserted from
MAVProxy's own output: the vehicle is detected, its parameters are listed (MAVProxy tries
MAVLink FTP first; the service's NAK makes it fall back to the PARAM protocol), the mode
is shown by name, disarm and arm are ACKed, and MAVProxy holds a NAMED_VALUE_FLOAT.
Bounded: every wait has a timeout; the whole test takes about 10 s.
"""

from __future__ import annotations

import os
import queue
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

MAVPROXY = Path(sys.executable).with_name("mavproxy.py")


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class Console:
    """A process's stdout, line by line on a thread. ``expect`` waits for a pattern in the
    lines printed since the last command typed (in any order among them)."""

    def __init__(self, proc: subprocess.Popen[str]) -> None:
        self.proc = proc
        self.lines: list[str] = []
        self._q: queue.Queue[str | None] = queue.Queue()
        self._mark = 0
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self._q.put(line.rstrip("\n"))
        self._q.put(None)

    def expect(self, pattern: str, timeout_s: float = 8.0) -> re.Match[str]:
        rx = re.compile(pattern)
        for line in self.lines[self._mark :]:
            if m := rx.search(line):
                return m
        deadline = time.monotonic() + timeout_s
        while (left := deadline - time.monotonic()) > 0:
            try:
                line = self._q.get(timeout=left)
            except queue.Empty:
                break
            if line is None:
                break
            self.lines.append(line)
            if m := rx.search(line):
                return m
        tail = "\n".join(self.lines[-25:])
        raise AssertionError(f"MAVProxy never printed /{pattern}/ within {timeout_s} s:\n{tail}")

    def until(self, command: str, pattern: str, timeout_s: float = 8.0) -> re.Match[str]:
        """Type ``command`` until its answer matches (MAVProxy reads the heartbeat at 1 Hz,
        and announces a mode change at most every 2 s: its ``Mode X`` lines can skip one)."""
        deadline = time.monotonic() + timeout_s
        while True:
            self.type(command)
            try:
                return self.expect(pattern, min(1.0, max(0.1, deadline - time.monotonic())))
            except AssertionError:
                if time.monotonic() >= deadline:
                    raise

    def type(self, command: str) -> None:
        while True:  # what has arrived so far belongs to before the command
            try:
                line = self._q.get_nowait()
            except queue.Empty:
                break
            if line is not None:
                self.lines.append(line)
        self._mark = len(self.lines)
        assert self.proc.stdin is not None
        self.proc.stdin.write(command + "\n")
        self.proc.stdin.flush()


@pytest.mark.timeout(60)
def test_mavproxy_detects_lists_params_arms_disarms_and_sees_named_values(tmp_path):
    assert MAVPROXY.exists(), "MAVProxy is a test dependency (pyproject [test], constraints.txt)"
    port = _free_udp_port()
    # this test is about the ground station: timeouts that a loaded 2-core machine does not
    # trip (the rig's 100 ms command timeout, the service's 3 periods), as tests/service do
    cfg = tmp_path / "service.toml"
    cfg.write_text("[safety]\nsensor_timeout_periods = 50\n")
    rig_cfg = tmp_path / "rig.toml"
    rig_cfg.write_text("[rig]\ncommand_timeout_s = 0.5\n")
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    mavproxy = subprocess.Popen(
        [sys.executable, str(MAVPROXY), "--master", f"udpin:127.0.0.1:{port}", "--nowait",
         "--load-module", "trms_hil.runtime.gcs_mavproxy", "--logfile", str(tmp_path / "mp.tlog")],
        cwd=tmp_path, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
        text=True, env=env,
    )  # fmt: skip
    demo = subprocess.Popen(
        [sys.executable, "-m", "trms_hil", "demo", "--realtime", "--link", "can", "--no-rerun",
         "--gcs", f"mavlink:udpout:127.0.0.1:{port}", "--duration", "40",
         "--config", str(cfg), "--rig-config", str(rig_cfg),
         "--out", str(tmp_path / "run")],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    con = Console(mavproxy)
    try:
        t0 = time.monotonic()
        con.expect(r"Loaded module trms_hil\.runtime\.gcs_mavproxy")
        con.expect(r"Detected vehicle 1:1 on link 0", 15.0)
        # the mode by name (the module's table), not "Mode(2)"
        con.expect(r"Mode (DISARMED|ARMED|RUNNING|FAILSAFE)\b")
        con.expect(r"Received 5 parameters", 10.0)  # MAVProxy's own fetch at connection
        con.type("param show LIM_PITCH_RAD")
        con.expect(r"LIM_PITCH_RAD\s+1(\.0+)?\b")
        con.type("disarm")
        con.expect(r"Got COMMAND_ACK: COMPONENT_ARM_DISARM: ACCEPTED")
        con.until("trms", r"trms: mode DISARMED,")  # the heartbeat, as MAVProxy names it
        con.type("arm throttle")
        con.expect(r"Got COMMAND_ACK: COMPONENT_ARM_DISARM: IN_PROGRESS")
        con.expect(r"Got COMMAND_ACK: COMPONENT_ARM_DISARM: ACCEPTED")
        con.until("trms", r"trms: mode (ARMED|RUNNING|FAILSAFE),")  # armed again
        con.type("status NAMED_VALUE_FLOAT")  # MAVProxy's own message store
        con.expect(r"NAMED_VALUE_FLOAT \{time_boot_ms : \d+, name : [A-Z0-9_]+, value : ")
        con.type("trms")  # the module: every named value and the state by name
        m = con.expect(r"trms: mode \w+, state (\w+), failsafe reason (\w+); (.*)")
        assert m.group(1) in ("DISARMED", "ARMED", "RUNNING", "FAILSAFE"), m.group(0)
        names = dict(kv.split("=") for kv in m.group(3).split())
        assert set(names) == {"REF_PITCH", "REF_YAW", "U1_V", "U2_V", "STATE", "FS_REASON"}
        print(f"MAVProxy session: {time.monotonic() - t0:.1f} s")
    finally:
        if demo.poll() is None:
            demo.send_signal(signal.SIGINT)  # the service stops cleanly: safe command, disarm
        try:
            _out, err = demo.communicate(timeout=15)
        except subprocess.TimeoutExpired:
            demo.kill()
            _out, err = demo.communicate()
        mavproxy.kill()
        mavproxy.wait(timeout=10)
    assert "Traceback" not in err, err
    assert demo.returncode in (0, 1), err  # 1: a FAILSAFE of the real-time run (issue 12 #1)
    counters = (tmp_path / "run" / "summary.json").read_text()
    assert '"named_values"' in counters and '"ftp_refused": 0' not in counters
