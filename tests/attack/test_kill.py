"""Killed processes and floods, with real processes on UDP loopback, in real time:
``trms-hil serve`` (the service) and ``trms-hil sim`` (the virtual rig) as two processes.

- SIGKILL of the service: the rig cuts its motors when its command timeout runs out and
  disarms when the service's heartbeats have been missing for its host timeout; the
  archive loses at most 200 ms (what the writer had not yet handed to the kernel).
- SIGKILL and SIGTERM of the rig: the service fails safe within 3 periods of the rig's
  last sample (its sensor timeout), or at once when the rig says it disarmed.
- A flood of 10^5 datagrams on every port that listens (the rig link, the ground
  station): the loop keeps its period, no failsafe.

The figures are printed (pytest -s) and asserted against the issue's targets; waits are
bounded by reading the live archive, never by a fixed sleep."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from trms_hil.telemetry.archive import read_run

CLI = [sys.executable, "-m", "trms_hil"]
ROOT = Path(__file__).resolve().parents[2]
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
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT)  # fmt: skip
    service = subprocess.Popen([*CLI, "serve", "--link", host_url, "--controller", str(servo),
                                "--config", str(cfg), "--arm", "--gcs", gcs, "--out", str(out),
                                "--json"],
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT)  # fmt: skip
    return service, rig, out


def wait_running(out: Path, proc: subprocess.Popen, rows: int, timeout_s: float = 60.0) -> int:
    """Wait until the live archive holds ``rows`` RUNNING rows; returns the row count."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        assert proc.poll() is None, proc.communicate()[1][-2000:]
        try:
            run = read_run(out)
            if int(np.sum(run["state"] == 2)) >= rows:
                return run.n_rows
        except Exception:  # not written yet
            pass
        time.sleep(0.05)  # a real process we poll from outside, not a test clock
    raise AssertionError(f"no {rows} RUNNING rows in {timeout_s} s")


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


def test_sigkill_of_the_service(tmp_path, servo_artifact):
    """The rig's command timeout (100 ms) and host timeout (3 s) are its defaults (its 9 s
    leave room for the service's start-up on a loaded machine, ~2 s, before the kill)."""
    service, rig, out = start(tmp_path, servo_artifact,
                              service_cfg="[safety]\nsensor_timeout_periods = 50\n",
                              rig_extra=("--duration", "9"))  # fmt: skip
    try:
        wait_running(out, service, 150)
        os.kill(service.pid, signal.SIGKILL)
        service.wait(timeout=10)
        rout, _rerr = rig.communicate(timeout=40)
    finally:
        stop(service, rig)
    summary = json.loads(rout.strip().splitlines()[-1])
    events = summary["events"]
    cut = next(e for e in events if e["what"] == "motor_cut")
    disarm = next(e for e in events if e["what"] == "disarm:heartbeat_lost")
    cut_after = cut["t_s"] - cut["last_command_s"]
    disarm_after = disarm["t_s"] - disarm["last_command_s"]
    run = read_run(out)
    lost_s = (summary["last_echo"] - int(run["sensor_seq"][-1])) * PERIOD
    print(f"\nSIGKILL service: motors cut {cut_after * 1e3:.1f} ms after the last command "
          f"(timeout 100 ms), disarmed {disarm_after:.3f} s after the last heartbeat "
          f"(timeout 3 s), archive lost {lost_s * 1e3:.0f} ms")
    assert 0.1 <= cut_after <= 0.1 + 0.005  # on time: between samples, not at the next one
    assert 3.0 <= disarm_after <= 3.0 + 0.05
    assert run.truncated and 0.0 <= lost_s <= 0.2


@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGTERM], ids=["SIGKILL", "SIGTERM"])
def test_killing_the_rig_fails_safe_within_3_periods(tmp_path, servo_artifact, sig):
    """The service's sensor timeout is its default (3 periods). A SIGTERM'd rig says it
    disarmed on its way out: the failsafe then comes with that sample."""
    for attempt in range(2):  # a VM stall of > 30 ms before the kill is not the test's
        tmp = tmp_path / f"a{attempt}"
        tmp.mkdir()
        service, rig, out = start(tmp, servo_artifact)
        try:
            n0 = wait_running(out, service, 100)
            os.kill(rig.pid, sig)
            rig.wait(timeout=10)
            deadline = time.monotonic() + 10
            while time.monotonic() < deadline:
                run = read_run(out)
                if run.n_rows and run["state"][-1] == 3:
                    break
                time.sleep(0.05)
        finally:
            stop(service, rig)
        run = read_run(out)
        state = run["state"]
        fs = np.flatnonzero(state == 3)
        assert fs.size, "no failsafe"
        i = int(fs[0])
        if i < n0 - 1 and attempt == 0:
            continue  # failed safe before the kill: a stall of this machine; once more
        seq = run["sensor_seq"]
        j = int(np.flatnonzero(np.diff(seq[: i + 1]) != 0)[-1] + 1)  # the last new sample
        periods = (run["t_s"][i] - run["t_s"][j]) / PERIOD
        reason = int(run["failsafe_reason"][i])
        print(f"\n{sig.name} rig: FAILSAFE (reason {reason}) {i - j} cycles, "
              f"{periods:.2f} periods after the last sample")
        assert i - j <= 3 and periods <= 3.0 + 0.5  # cycle starts jitter by < half a period
        assert reason in (1, 5)  # SENSOR_TIMEOUT, or RIG_FAULT (the rig disarmed)
        assert np.all(run["u1_v"][i:] == 0.0)
        return
    pytest.fail("failed safe before the kill twice")


@pytest.mark.parametrize("rig_listens", [False, True], ids=["service-listens", "rig-listens"])
def test_a_flood_on_every_listening_port_changes_nothing(tmp_path, servo_artifact, rig_listens):
    """10^5 datagrams in a burst at the listening end of the rig link (the service's
    udpin port, or the rig's) and at the ground station's udpin port: once locked, the
    sockets are connected to their peer and the kernel drops the flood; the loop keeps
    its period (no cycle later than 2 periods), no failsafe, the rig no motor cut."""
    gcs_port = free_port()
    service, rig, out = start(tmp_path, servo_artifact, rig_listens=rig_listens,
                              gcs=f"mavlink:udpin:127.0.0.1:{gcs_port}")  # fmt: skip
    rig_port = int(service.args[service.args.index("--link") + 1].rsplit(":", 1)[1])
    flood = (
        "import os, socket, sys\n"
        "s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)\n"
        "ports = [int(p) for p in sys.argv[1:]]\n"
        "junk = [os.urandom(n) for n in (1, 17, 40, 280)] + [b'\\xfd' + os.urandom(40)]\n"
        "for k in range(100000):\n"
        "    try: s.sendto(junk[k % 5], ('127.0.0.1', ports[k % len(ports)]))\n"
        "    except OSError: pass\n"
        "print('sent', flush=True)\n"
    )
    try:
        n0 = wait_running(out, service, 100)
        f = subprocess.run([sys.executable, "-c", flood, str(rig_port), str(gcs_port)],
                           capture_output=True, text=True, timeout=120)  # fmt: skip
        assert "sent" in f.stdout
        n1 = read_run(out).n_rows
        wait_running(out, service, (n1 - n0) + 200)  # and a while after it
    finally:
        outs = stop(service, rig)
    run = read_run(out)
    sl = slice(n0, None)
    summary = json.loads((out / "summary.json").read_text())
    pacing = summary["counters"]["pacing"]
    late = pacing["max_lateness_s"]  # the latest cycle start after its deadline, whole run
    worst = float(np.nanmax(run["period_s"][sl]))
    print(f"\nflood: {n1 - n0} cycles during the 10^5 datagrams; worst lateness "
          f"{late * 1e3:.1f} ms, worst period {worst * 1e3:.1f} ms, overruns {pacing['overruns']}")
    assert summary["failsafe_reason"] == "NONE", summary["transitions"]
    assert np.all(run["state"][sl] == 2)
    assert late <= 2 * PERIOD, late  # no cycle later than 2 periods
    assert summary["counters"]["link"]["peer_conflicts"] == 0
    rig_summary = json.loads(outs[1][0].strip().splitlines()[-1])
    assert rig_summary["stats"]["motor_cuts"] == 0
