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

from firmware_iface.frames import (
    AckResult,
    ActuatorFrame,
    ArmCommand,
    CommandAck,
    Heartbeat,
    StatusFlags,
)
from firmware_iface.mavlink.codec import MavlinkCodec
from support.net import udp_drops
from support.procs import (
    CLI,
    PERIOD,
    ROOT,
    FailedSafeEarly,
    child_priority,
    free_port,
    start,
    stop,
    wait_running,
)
from trms_hil.telemetry.archive import read_run


def rig_heartbeats_until_disarmed(port: int, timeout_s: float = 30.0) -> Heartbeat:
    """Listen on the killed service's port (the rig still sends there) until the rig's
    heartbeat says it disarmed; returns that heartbeat. The precondition of reading the
    rig's summary, waited for instead of guessed with a fixed rig duration."""
    codec = MavlinkCodec(200, 1, peer_system=1)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", port))
        s.settimeout(0.5)
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            try:
                data = s.recv(65535)
            except TimeoutError:
                continue
            for f in codec.decode(data):
                if isinstance(f, Heartbeat) and not f.armed:
                    return f
    raise AssertionError(f"the rig did not disarm within {timeout_s} s of the kill")


def test_sigkill_of_the_service(tmp_path, servo_artifact):
    """The rig's command timeout (100 ms) and host timeout (3 s) are its defaults. The rig
    runs until it has disarmed (its heartbeats say so), then is stopped: no rig duration
    to outlast the service's start-up on a loaded machine."""
    service, rig, out = start(tmp_path, servo_artifact,
                              service_cfg="[safety]\nsensor_timeout_periods = 50\n",
                              rig_extra=("--duration", "120"))  # fmt: skip
    port = int(service.args[service.args.index("--link") + 1].rsplit(":", 1)[1])
    try:
        wait_running(out, service, 150)
        os.kill(service.pid, signal.SIGKILL)
        service.wait(timeout=10)
        hb = rig_heartbeats_until_disarmed(port)
        assert hb.status & StatusFlags.HEARTBEAT_LOST, hb
        assert rig.poll() is None  # the rig disarmed on its own, while running
        rig.send_signal(signal.SIGINT)
        rout, _rerr = rig.communicate(timeout=40)
    finally:
        stop(service, rig)
    summary = json.loads(rout.strip().splitlines()[-1])
    events = summary["events"]
    cut = next(e for e in events if e["what"] == "motor_cut")
    disarm = next(e for e in events if e["what"] == "disarm:heartbeat_lost")
    assert cut["t_s"] < disarm["t_s"]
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
    disarmed on its way out: the failsafe then comes with that sample.

    The precondition is a RUNNING service at the kill. A failsafe before it (a stall of
    this loaded machine: the rig's stream went on after the failsafe) is not the test's
    subject; the run is repeated, at most 3 times, and fails when it never holds."""
    early = []
    for attempt in range(3):
        tmp = tmp_path / f"a{attempt}"
        tmp.mkdir()
        service, rig, out = start(tmp, servo_artifact)
        try:
            try:
                wait_running(out, service, 100)
            except FailedSafeEarly as exc:
                early.append(str(exc))
                continue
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
        state, seq = run["state"], run["sensor_seq"]
        fs = np.flatnonzero(state == 3)
        assert fs.size, "no failsafe"
        i = int(fs[0])
        reason = int(run["failsafe_reason"][i])
        j = int(np.flatnonzero(np.diff(seq) != 0)[-1] + 1)  # the rig's last new sample
        if j > i:  # the stream went on after the failsafe: it came before the kill
            early.append(f"FAILSAFE (reason {reason}) at row {i}, rig's last sample {j}")
            continue
        cycles = i - j
        periods = (run["t_s"][i] - run["t_s"][j]) / PERIOD
        late = int(run["overruns"][i] - run["overruns"][j])  # the service's own lateness
        print(f"\n{sig.name} rig: FAILSAFE (reason {reason}) {cycles} cycles, "
              f"{periods:.2f} periods after the last sample ({late} late cycles), "
              f"attempt {attempt + 1}")
        assert cycles <= 3  # the sensor timeout counts cycles without a new sample
        assert periods <= 3.0 + 0.5 or late > 0  # cycle starts jitter by < half a period
        assert reason in (1, 5)  # SENSOR_TIMEOUT, or RIG_FAULT (the rig disarmed)
        assert np.all(run["u1_v"][i:] == 0.0) and np.all(run["u2_v"][i:] == 0.0)
        return
    pytest.fail(f"failed safe before the kill in every attempt: {early}")


FLOOD = (
    "import os, socket, sys\n"
    "n = int(sys.argv[1])\n"
    "ports = [int(p) for p in sys.argv[2:]]\n"
    "s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)\n"
    "junk = [os.urandom(m) for m in (1, 17, 40, 280)] + [b'\\xfd' + os.urandom(40)]\n"
    "sent = [0] * len(ports)\n"
    "for k in range(n * len(ports)):\n"
    "    i = k % len(ports)\n"
    "    try:\n"
    "        s.sendto(junk[(k // len(ports)) % 5], ('127.0.0.1', ports[i]))\n"
    "        sent[i] += 1\n"
    "    except OSError:\n"
    "        pass\n"
    "print(*sent, flush=True)\n"
)
N_FLOOD = 100_000
#: before the service locks to the rig (on the rig's first heartbeat, 1 Hz), the rig's
#: samples are counted as not_peer too: about a second of them, up to two on a loaded
#: machine (seen: 165-190 in make test beside three other suites). A double count of the
#: flood would exceed N by thousands, an uncounted datagram fall short of N.
PRE_LOCK = 220
#: A bare 100 Hz timer at the loop's priority (SCHED_FIFO 50 where permitted, as the
#: service's loop thread asks for; else nice -10) beside the flood: its worst lateness
#: is printed with the service's, what this machine did to any process meanwhile.
REFERENCE = (
    "import os, signal, sys, time\n"
    "try:\n"
    "    os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(50))\n"
    "except OSError:\n"
    "    try: os.nice(-10)\n"
    "    except OSError: pass\n"
    "stop = []\n"
    "signal.signal(signal.SIGTERM, lambda *a: stop.append(1))\n"
    "print('ready', flush=True)\n"
    "t0 = time.monotonic(); k = 0; worst = 0.0\n"
    "while not stop:\n"
    "    k += 1\n"
    "    d = t0 + k * 0.01\n"
    "    r = d - time.monotonic()\n"
    "    if r > 0: time.sleep(r)\n"
    "    late = time.monotonic() - d\n"
    "    worst = max(worst, late)\n"
    "    if late > 0.01: k += int(late // 0.01)\n"
    "print(worst, flush=True)\n"
)


@pytest.mark.parametrize("rig_listens", [False, True], ids=["service-listens", "rig-listens"])
def test_a_flood_on_every_listening_port_changes_nothing(tmp_path, servo_artifact, rig_listens):
    """10^5 datagrams in a burst at each listening port: the listening end of the rig link
    (the service's udpin port, or the rig's) and the ground station's udpin port. Once
    locked, the rig link's socket is connected to its peer: the flood lands on the
    sentinel socket, 16 decoded per read, the rest dropped unread. Every flood datagram is
    accounted for: counted by the link (not_peer) or the ground station (datagrams,
    budget_dropped), or dropped by the kernel (its socket buffer full, /proc/net/udp).
    The loop keeps its period (no cycle later than 2 periods), no failsafe, the rig no
    motor cut."""
    early: list[str] = []
    stalls: list[str] = []
    for attempt in range(3):
        tmp = tmp_path / f"a{attempt}"
        tmp.mkdir()
        try:
            verdict = _flood_run(tmp, servo_artifact, rig_listens)
        except FailedSafeEarly as exc:  # before the flood: not the test's subject
            early.append(str(exc))
            continue
        if verdict is None:
            return
        stalls.append(verdict)
    pytest.fail(f"the loop lost its period under the flood in every attempt: {stalls}; "
                f"failed safe before it: {early}")


def _flood_run(tmp: Path, servo: Path, rig_listens: bool) -> str | None:
    """One flood run. Asserts the accounting; returns None when the timing held too, or
    what went late (the caller runs it again: a flood that costs the loop its period does
    so every time, a stall of this loaded machine does not; the bare timer's figure is
    printed beside it)."""
    gcs_port = free_port()
    service, rig, out = start(tmp, servo, rig_listens=rig_listens,
                              gcs=f"mavlink:udpin:127.0.0.1:{gcs_port}")  # fmt: skip
    rig_port = int(service.args[service.args.index("--link") + 1].rsplit(":", 1)[1])
    ref = None
    try:
        n0 = wait_running(out, service, 100)
        drops0 = udp_drops(rig_port), udp_drops(gcs_port)
        ref = subprocess.Popen([sys.executable, "-c", REFERENCE], stdout=subprocess.PIPE,
                               text=True)  # fmt: skip
        assert ref.stdout is not None and ref.stdout.readline().strip() == "ready"
        f = subprocess.run([sys.executable, "-c", FLOOD, str(N_FLOOD), str(rig_port),
                            str(gcs_port)], capture_output=True, text=True, timeout=300)  # fmt: skip
        sent_rig, sent_gcs = (int(x) for x in f.stdout.split())
        n1 = read_run(out).n_rows
        wait_running(out, service, (n1 - n0) + 200)  # and a while after it
        drops = udp_drops(rig_port) - drops0[0], udp_drops(gcs_port) - drops0[1]
        ref.terminate()
        ref_late = float(ref.communicate(timeout=30)[0].strip())
    finally:
        if ref is not None and ref.poll() is None:
            ref.kill()
            ref.communicate()
        outs = stop(service, rig)
    run = read_run(out)
    sl = slice(n0, None)
    summary = json.loads((out / "summary.json").read_text())
    rig_summary = json.loads(outs[1][0].strip().splitlines()[-1])
    pacing = summary["counters"]["pacing"]
    late = pacing["max_lateness_s"]  # the latest cycle start after its deadline, whole run
    worst = float(np.nanmax(run["period_s"][sl]))
    listener = rig_summary["wire"] if rig_listens else summary["counters"]["link"]
    got_rig = listener["not_peer"] + listener["budget_dropped"]
    g = summary["counters"]["gcs"]
    got_gcs = g["datagrams"] + g["budget_dropped"]
    print(
        f"\nflood: {sent_rig} + {sent_gcs} datagrams in {n1 - n0} cycles; rig link "
        f"counted {got_rig}, kernel dropped {drops[0]}; ground station counted "
        f"{got_gcs} ({g['datagrams']} read, {g['budget_dropped']} dropped unread), kernel "
        f"dropped {drops[1]}; worst lateness {late * 1e3:.1f} ms (a bare timer beside it: "
        f"{ref_late * 1e3:.1f} ms), worst period {worst * 1e3:.1f} ms, overruns "
        f"{pacing['overruns']}"
    )
    # the accounting, always: every datagram in exactly one counter (a double count
    # would exceed N, an uncounted one fall short)
    assert sent_rig == sent_gcs == N_FLOOD  # loopback never refused a send
    assert N_FLOOD <= got_rig + drops[0] <= N_FLOOD + PRE_LOCK
    assert got_gcs + drops[1] == N_FLOOD
    assert summary["counters"]["link"]["peer_conflicts"] == 0
    # the timing: the loop kept its period, no failsafe, no motor cut
    reason = summary["failsafe_reason"]
    timing_ok = (reason == "NONE" and late <= 2 * PERIOD and np.all(run["state"][sl] == 2)
                 and rig_summary["stats"]["motor_cuts"] == 0)  # fmt: skip
    if timing_ok:
        return None
    return (f"service late {late * 1e3:.0f} ms, {reason}, {rig_summary['stats']['motor_cuts']} "
            f"motor cuts; bare timer late {ref_late * 1e3:.0f} ms")


RELAY = (
    "import select, socket, sys, time\n"
    "front = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)\n"
    "front.bind(('127.0.0.1', 0))\n"
    "back = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)\n"
    "back.bind(('127.0.0.1', 0))\n"
    "back.connect(('127.0.0.1', int(sys.argv[1])))\n"
    "log = open(sys.argv[2], 'w')\n"
    "print(front.getsockname()[1], flush=True)\n"
    "host = None\n"
    "while True:\n"
    "    for s in select.select([front, back], [], [], 0.5)[0]:\n"
    "        try:\n"
    "            data, addr = s.recvfrom(65535)\n"
    "            if s is front:\n"
    "                host = addr\n"
    "                back.send(data)\n"
    "            elif host is not None:\n"
    "                front.sendto(data, host)\n"
    "        except OSError:\n"
    "            continue\n"
    "        log.write(f'{time.monotonic()} {int(s is front)} {data.hex()}\\n')\n"
    "        log.flush()\n"
)


def relayed(log: Path) -> tuple[list[tuple[float, object]], list[tuple[float, object]]]:
    """What the relay passed, decoded: (to the rig, to the host), with the times."""
    to_rig: list[tuple[float, object]] = []
    to_host: list[tuple[float, object]] = []
    rig_side, host_side = MavlinkCodec(1, 1, peer_system=200), MavlinkCodec(200, 1, peer_system=1)
    for line in log.read_text().splitlines():
        t, front, data = line.split()
        if front == "1":
            to_rig.extend((float(t), f) for f in rig_side.decode(bytes.fromhex(data)))
        else:
            to_host.extend((float(t), f) for f in host_side.decode(bytes.fromhex(data)))
    return to_rig, to_host


def test_sigterm_of_the_service_sends_0_v_and_a_disarm_that_reach_the_rig(tmp_path, servo_artifact):
    """SIGTERM: the service's last frames are the safe command (0 V) and a DISARM, and the
    rig gets them (a relay between the two sees them pass, the rig's ACK come back and
    its heartbeat report disarmed); the rig's summary says it was disarmed by command
    (not by its heartbeat timeout 3 s later)."""
    rig_port = free_port()
    log = tmp_path / "relay.log"
    relay = subprocess.Popen([sys.executable, "-c", RELAY, str(rig_port), str(log)],
                             stdout=subprocess.PIPE, text=True, preexec_fn=child_priority)  # fmt: skip
    relay_port = int(relay.stdout.readline())
    cfg = tmp_path / "service.toml"
    cfg.write_text("")
    out = tmp_path / "run"
    rig = subprocess.Popen([*CLI, "sim", "--link", f"mavlink:udpin:127.0.0.1:{rig_port}",
                            "--realtime", "--json", "--duration", "120"],
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT,
                           preexec_fn=child_priority)  # fmt: skip
    service = subprocess.Popen([*CLI, "serve", "--link", f"mavlink:udpout:127.0.0.1:{relay_port}",
                                "--controller", str(servo_artifact), "--config", str(cfg), "--arm",
                                "--gcs", "", "--out", str(out), "--json"],
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT,
                               preexec_fn=child_priority)  # fmt: skip
    try:
        wait_running(out, service, 100)
        t_term = time.monotonic()
        service.send_signal(signal.SIGTERM)
        sout, serr = service.communicate(timeout=30)
        end = time.monotonic() + 10
        while time.monotonic() < end and not any(  # the rig's heartbeat: disarmed
            isinstance(f, Heartbeat) and not f.armed for t, f in relayed(log)[1] if t > t_term
        ):
            time.sleep(0.2)  # a real process we wait for
        rig.send_signal(signal.SIGINT)
        rout, _ = rig.communicate(timeout=30)
    finally:
        stop(service, rig)
        relay.kill()
        relay.communicate()
    to_rig, to_host = relayed(log)
    assert service.returncode == 0, serr[-2000:]
    assert json.loads(sout)["exit_reason"] == "SIGTERM"
    after = [f for t, f in to_rig if t > t_term]
    acts = [f for f in after if isinstance(f, ActuatorFrame)]
    arms = [i for i, f in enumerate(after) if isinstance(f, ArmCommand)]
    assert acts and acts[-1].u1_v == 0.0 and acts[-1].u2_v == 0.0, acts[-3:]
    assert arms and not after[arms[-1]].arm  # a DISARM ...
    assert after.index(acts[-1]) < arms[-1]  # ... after the safe command
    acks = [f for t, f in to_host if t > t_term and isinstance(f, CommandAck)]
    assert acks and acks[-1].result == AckResult.ACCEPTED  # the rig took the DISARM
    rig_summary = json.loads(rout.strip().splitlines()[-1])
    whats = [e["what"] for e in rig_summary["events"]]
    assert "disarm:command" in whats and "disarm:heartbeat_lost" not in whats, whats
    assert "motor_cut" not in whats[: whats.index("disarm:command")]  # no cut came first
