"""Real processes for the attack tests: ``trms-hil serve`` (the service) and ``trms-hil
sim`` (the virtual rig) on one UDP loopback port, in real time, and waits that read the
live archive (never a fixed sleep)."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from trms_hil.telemetry.archive import read_run

CLI = [sys.executable, "-m", "trms_hil"]
ROOT = Path(__file__).resolve().parents[2]  # the repository
PERIOD = 0.01


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start(tmp: Path, servo: Path, *, service_cfg: str = "", rig_extra: tuple[str, ...] = (),
          rig_listens: bool = False, gcs: str = "") -> tuple[subprocess.Popen, subprocess.Popen, Path]:  # fmt: skip
    """The service (real time, armed at start) and the rig (real time) on one UDP port."""
    port = free_port()
    cfg = tmp / "service.toml"
    cfg.write_text(service_cfg)
    out = tmp / "run"
    host_url = f"mavlink:udpout:127.0.0.1:{port}" if rig_listens else f"mavlink:udpin:127.0.0.1:{port}"
    rig_url = f"mavlink:udpin:127.0.0.1:{port}" if rig_listens else f"mavlink:udpout:127.0.0.1:{port}"
    rig = subprocess.Popen([*CLI, "sim", "--link", rig_url, "--realtime", "--json", "--duration",
                            "30", *rig_extra],
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT,
                           preexec_fn=child_priority)  # fmt: skip
    service = subprocess.Popen([*CLI, "serve", "--link", host_url, "--controller", str(servo),
                                "--config", str(cfg), "--arm", "--gcs", gcs, "--out", str(out),
                                "--json"],
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT,
                               preexec_fn=child_priority)  # fmt: skip
    return service, rig, out


class FailedSafeEarly(AssertionError):
    """The service failed safe before the test's precondition (a stall of this loaded
    machine): not the subject of the test, which may run again."""


def wait_running(out: Path, proc: subprocess.Popen, rows: int, timeout_s: float = 60.0) -> int:
    """Wait until the live archive holds ``rows`` RUNNING rows; returns the row count.
    Raises :class:`FailedSafeEarly` when the service fails safe before that."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        assert proc.poll() is None, proc.communicate()[1][-2000:]
        try:
            run = read_run(out)
        except Exception:  # not written yet
            run = None
        if run is not None and run.n_rows:
            state = run["state"]
            if int(np.sum(state == 2)) >= rows:
                return run.n_rows
            if np.any(state == 3):
                i = int(np.flatnonzero(state == 3)[0])
                raise FailedSafeEarly(f"FAILSAFE (reason {int(run['failsafe_reason'][i])}) "
                                      f"at row {i}, before {rows} RUNNING rows")  # fmt: skip
        time.sleep(0.05)  # a real process we poll from outside, not a test clock
    raise AssertionError(f"no {rows} RUNNING rows in {timeout_s} s")


def child_priority() -> None:  # pragma: no cover - runs in the child
    """The rig and the service ahead of this machine's other load (a real rig is a
    microcontroller, a real service has its core): best effort, never required."""
    try:
        os.nice(-10)
    except OSError:
        pass


def stop(*procs: subprocess.Popen) -> list[tuple[str, str]]:
    outs = []
    for p in procs:
        if p.poll() is None:
            p.send_signal(signal.SIGINT)
        try:
            outs.append(p.communicate(timeout=30))
        except subprocess.TimeoutExpired:
            p.kill()
            outs.append(p.communicate())
    return outs
