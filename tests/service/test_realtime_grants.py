"""Real-time privileges and the live status line, on real processes.

- ``sim.realtime.acquire`` in a process that may not have SCHED_FIFO or locked memory
  (CAP_SYS_NICE and CAP_IPC_LOCK dropped from its capability bounding set before exec,
  RLIMIT_RTPRIO 0, RLIMIT_MEMLOCK 64 KiB): refused, with the reason, never raised;
- a real-time demo in such a process runs to the end, exit 0, and says what was not
  granted in summary.json and in its end-of-run text;
- on a terminal (a pseudo-terminal here) the demo draws its status line, at most 4
  times a second; with --quiet, or when stdout is not a terminal, it does not.
"""

from __future__ import annotations

import ctypes
import fcntl
import json
import os
import pty
import re
import resource
import struct
import subprocess
import sys
import termios
from pathlib import Path

from support.runs import assert_never_armed, reached_running
from trms_hil.runtime.status import Snapshot, StatusLine, render_text

CLI = [sys.executable, "-m", "trms_hil"]
ROOT = Path(__file__).resolve().parents[2]
PR_CAPBSET_DROP, CAP_IPC_LOCK, CAP_SYS_NICE = 24, 14, 23


def _unprivileged() -> None:  # preexec_fn: runs in the child before exec
    libc = ctypes.CDLL(None, use_errno=True)
    for cap in (CAP_SYS_NICE, CAP_IPC_LOCK):
        libc.prctl(PR_CAPBSET_DROP, cap, 0, 0, 0)  # not permitted for a non-root user: fine
    resource.setrlimit(resource.RLIMIT_RTPRIO, (0, 0))
    resource.setrlimit(resource.RLIMIT_MEMLOCK, (65536, 65536))


def test_acquire_refused_is_reported_not_raised() -> None:
    code = "import json, sim.realtime as r; p = r.acquire(50, True); print(json.dumps(p.to_json())); print(p.describe())"
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          cwd=ROOT, preexec_fn=_unprivileged, timeout=60)  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    got = json.loads(proc.stdout.splitlines()[0])
    assert got["sched_fifo"] is False and got["priority"] == 50
    assert "RLIMIT_RTPRIO 0" in got["sched_error"]
    assert got["mlockall"] is False and "RLIMIT_MEMLOCK 65536" in got["mlock_error"]
    assert proc.stdout.splitlines()[1].startswith("SCHED_FIFO refused (")


def _scenario(tmp: Path, duration_s: float) -> Path:
    path = tmp / "sc.toml"
    path.write_text(f"[scenario]\nname='rt'\nduration_s={duration_s}\nrate_hz=100.0\nseed=5\n"
                    "[reference.pitch]\ntimes_s=[0.5]\nvalues_rad=[0.2]\n")  # fmt: skip
    return path


def _demo(tmp: Path, servo: Path, scenario: Path, *extra: str, tty: bool,
          run: str = "run") -> tuple[int, str]:  # fmt: skip
    # timeouts a loaded machine at normal priority keeps (the test is about what is said)
    (tmp / "svc.toml").write_text("[safety]\nsensor_timeout_periods = 100\n")
    (tmp / "rig.toml").write_text("[rig]\ncommand_timeout_s = 1.0\n")
    cmd = [*CLI, "demo", "--realtime", "--link", "can", "--controller", str(servo),
           "--scenario", str(scenario), "--no-rerun", "--out", str(tmp / run),
           "--config", str(tmp / "svc.toml"), "--rig-config", str(tmp / "rig.toml"), *extra]  # fmt: skip
    if not tty:
        proc = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, timeout=120,
                              preexec_fn=_unprivileged)  # fmt: skip
        return proc.returncode, proc.stdout
    master, slave = pty.openpty()
    fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 40, 200, 0, 0))  # 200 columns
    proc = subprocess.Popen(cmd, stdout=slave, stderr=subprocess.PIPE, cwd=ROOT,
                            env={**os.environ, "COLUMNS": "200"},
                            preexec_fn=_unprivileged)  # fmt: skip
    os.close(slave)
    chunks = []
    while True:
        try:
            data = os.read(master, 65536)
        except OSError:  # EIO: the child closed the terminal
            break
        if not data:
            break
        chunks.append(data)
    proc.wait(timeout=120)
    os.close(master)
    return proc.returncode, b"".join(chunks).decode(errors="replace")


def test_a_realtime_run_without_privileges_runs_says_so_and_draws_its_status_line(
    tmp_path, servo_artifact
):
    # Arming needs 10 fresh periods in a row within 3 s: a heavily loaded machine (6 busy
    # processes on 2 cores: 77 of 341 periods missed) can keep the rig thread from that,
    # and the demo then exits 1, "the rig was never armed". Such a run is repeated (at
    # most 3 runs); what this test is about is said in every run.
    for attempt in range(3):
        rc, out = _demo(tmp_path, servo_artifact, _scenario(tmp_path, 4.0), tty=True,
                        run=f"run{attempt}")  # fmt: skip
        summary = json.loads((tmp_path / f"run{attempt}" / "summary.json").read_text())
        if reached_running(summary):
            break
        assert_never_armed(rc, summary, out[-2000:])
    assert rc == 0, out[-2000:]
    rt = summary["realtime"]
    assert rt["sched_fifo"] is False and rt["mlockall"] is False
    assert "SCHED_FIFO refused" in out and "memory not locked" in out  # end-of-run text
    assert summary["final_state"] == "RUNNING"
    draws = re.findall(r"  t +(\d+\.\d\d) s  late ", out)
    assert len(draws) >= 4  # 4 s of run
    # at most 4 per second of the run (plus the final one)
    assert len(draws) <= 4 * float(summary["wall_s"]) + 2
    pitch = [float(v) for v in re.findall(r"pitch ([+-]\d\.\d{3}) yaw", out)]
    # at rest, then moving to the 0.2 rad step (a late arm on a loaded machine: 0.144 at the end)
    assert pitch[0] == 0.0 and pitch[-1] > 0.05
    assert re.search(r"rx \d+ tx \d+ bad 0 dropped \d+", out)


def test_no_status_line_with_quiet_or_without_a_terminal(tmp_path, servo_artifact):
    rc, out = _demo(tmp_path, servo_artifact, _scenario(tmp_path, 1.0), "--quiet", tty=True)
    assert rc == 0 and "overruns)" not in out, out[-2000:]
    with open(os.devnull, "w") as devnull:
        assert not StatusLine.wanted(False, devnull)


def test_the_status_text() -> None:
    s = Snapshot(t_s=12.345, state="FAILSAFE", reason="SENSOR_TIMEOUT", lateness_s=8e-5,
                 max_lateness_s=0.0031, overruns=2, pitch_rad=0.1984, yaw_rad=-0.4021,
                 rx_frames=1234, tx_frames=1235, rx_bad=1, rx_dropped=3)  # fmt: skip
    assert render_text(s) == (
        "FAILSAFE SENSOR_TIMEOUT  t   12.35 s  late  0.08 ms (max 3.1, 2 overruns)  "
        "pitch +0.198 yaw -0.402 rad  rx 1234 tx 1235 bad 1 dropped 3"
    )


def test_helper_threads_follow_the_loop_thread_and_are_released() -> None:
    """In a child process: the main thread asks for SCHED_FIFO; a helper thread is raised
    to SCHED_FIFO 1 only if that was granted, and back to SCHED_OTHER on release."""
    code = (
        "import os, threading, json, sim.realtime as r\n"
        "ev = threading.Event(); t = threading.Thread(target=ev.wait); t.start()\n"
        "p = r.acquire(50, False).raise_helpers([t.native_id])\n"
        "during = os.sched_getscheduler(t.native_id)\n"
        "p.release(); after = os.sched_getscheduler(t.native_id); ev.set(); t.join()\n"
        "print(json.dumps([p.sched_fifo, list(p.helper_threads) == [t.native_id], during,"
        " after, os.sched_getscheduler(0)]))\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          cwd=ROOT, timeout=60)  # fmt: skip
    granted, raised, during, after, main = json.loads(proc.stdout)
    assert raised == granted
    assert during == (os.SCHED_FIFO if granted else os.SCHED_OTHER)
    assert after == main == os.SCHED_OTHER
