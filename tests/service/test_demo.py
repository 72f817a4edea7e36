"""The demo end to end: virtual rig + service over each link, Table 5 from the archive;
a ground-station client in another process; the rig cuts its motors when the service dies."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from trms_hil.telemetry.archive import read_run

CLI = [sys.executable, "-m", "trms_hil"]


@pytest.mark.slow
@pytest.mark.parametrize("link", ["mavlink", "can", "inproc"])
def test_demo_over_each_link(tmp_path, link, servo_artifact, short_scenario):
    out = tmp_path / "run"
    proc = subprocess.run(
        [*CLI, "demo", "--link", link, "--controller", str(servo_artifact), "--scenario",
         str(short_scenario), "--out", str(out), "--json"],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-2000:]
    res = json.loads(proc.stdout)
    assert set(res) == {"run_dir", "metrics", "counters", "wall_s"}
    assert set(res["metrics"]["pitch"]) >= {"rise_time_s", "settling_time_s", "overshoot_pct", "worst", "steps"}
    for f in ("telemetry.arrows", "telemetry.rrd", "summary.json"):
        assert (out / f).exists(), f
    run = read_run(out)
    assert run.n_rows == 801  # 8 s at 100 Hz, both ends included
    assert np.all(np.diff(run["t_s"]) > 0)
    # the servo tracks: pitch near 0.2 rad at the end, yaw near 0.4 rad
    assert abs(run["pitch_rad"][-1] - 0.2) < 0.02
    assert abs(run["yaw_rad"][-1] - 0.4) < 0.05
    assert np.max(np.abs(run["u1_v"])) <= 2.5
    assert res["counters"]["link"]["send_errors"] == 0
    assert res["counters"]["telemetry"]["rows_dropped"] == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["failsafe_reason"] == "NONE"
    if link == "mavlink":
        assert res["counters"]["rig"]["exit_reason"] in ("idle", "stopped", "parent_exited")


def _free_udp_port():
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _serve_with_rig(out, controller):
    """`trms-hil serve` (lockstep, armed at start) and `trms-hil sim` as two processes
    over UDP loopback; returns (service, rig) Popen objects."""
    port = _free_udp_port()
    service = subprocess.Popen(
        [*CLI, "serve", "--link", f"mavlink:udpin:127.0.0.1:{port}", "--controller",
         str(controller), "--lockstep", "--arm", "--gcs", "", "--out", str(out), "--json",
         "--duration", "3600"],  # lockstep stops at the scenario's end unless told: until killed
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    rig = subprocess.Popen(
        [*CLI, "sim", "--link", f"mavlink:udpout:127.0.0.1:{port}", "--lockstep",
         "--idle-timeout", "1.0", "--json"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    return service, rig


def _wait_for_rows(run_dir, n_rows, proc, timeout_s=60.0):
    """Wait until the live archive of a running service holds ``n_rows`` rows (the
    archive is flushed every <= 200 ms and readable while written)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        assert proc.poll() is None, proc.communicate()[1][-2000:]
        try:
            if read_run(run_dir).n_rows >= n_rows:
                return
        except Exception:  # not created yet
            pass
        time.sleep(0.1)
    raise AssertionError(f"service did not record {n_rows} rows in {timeout_s} s")


GCS_CLIENT = r"""
import os, sys, time
os.environ["MAVLINK20"] = "1"
from pymavlink import mavutil
port = int(sys.argv[1])
m = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=255)
hb = m.wait_heartbeat(timeout=10)
assert hb is not None, "no heartbeat"
print("HB", m.target_system, m.target_component, hb.type, flush=True)
def cmd(arm):
    m.mav.command_long_send(m.target_system, m.target_component, 400, 0, 1.0 if arm else 0.0, 0, 0, 0, 0, 0, 0)
    ack = m.recv_match(type="COMMAND_ACK", blocking=True, timeout=5)
    print("ACK", ack.command, ack.result, flush=True)
def wait_armed(want, timeout=5):
    t0 = time.time()
    while time.time() - t0 < timeout:
        h = m.recv_match(type="HEARTBEAT", blocking=True, timeout=1)
        if h is not None and bool(h.base_mode & 128) == want:
            return True
    return False
cmd(True)
print("ARMED", wait_armed(True), flush=True)
m.mav.param_set_send(m.target_system, m.target_component, b"LIM_PITCH_RAD", 0.8, 9)
pv = m.recv_match(type="PARAM_VALUE", blocking=True, timeout=5)
print("PARAM", pv.param_id, round(pv.param_value, 3), flush=True)
m.mav.param_request_list_send(m.target_system, m.target_component)
names = set()
t0 = time.time()
while time.time() - t0 < 5 and len(names) < 5:
    p = m.recv_match(type="PARAM_VALUE", blocking=True, timeout=1)
    if p is not None:
        names.add(p.param_id)
print("PARAMS", len(names), flush=True)
att = m.recv_match(type="ATTITUDE", blocking=True, timeout=5)
print("ATT", att is not None, flush=True)
cmd(False)
print("DISARMED", wait_armed(False), flush=True)
"""


@pytest.mark.slow
def test_ground_station_client_arms_sets_param_and_disarms(tmp_path, servo_artifact):
    gcs_port = _free_udp_port()
    client = subprocess.Popen([sys.executable, "-c", GCS_CLIENT, str(gcs_port)],
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)  # fmt: skip
    time.sleep(0.5)  # the client binds its udpin port (a real process start-up, not a test clock)
    service = subprocess.Popen(
        [*CLI, "demo", "--link", "mavlink", "--realtime", "--controller", str(servo_artifact),
         "--gcs", f"mavlink:udpout:127.0.0.1:{gcs_port}", "--no-rerun", "--scenario",
         "default", "--out", str(tmp_path / "run"), "--json"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        out, err = client.communicate(timeout=40)
    finally:
        service.send_signal(signal.SIGINT)
        service.communicate(timeout=30)
    lines = dict(line.split(" ", 1) for line in out.strip().splitlines())
    assert client.returncode == 0, err[-2000:]
    assert lines["HB"].split()[0] == "1"  # system id 1 as a vehicle
    assert lines["ARMED"] == "True"
    assert lines["PARAM"] == "LIM_PITCH_RAD 0.8"
    assert int(lines["PARAMS"]) == 5
    assert lines["ATT"] == "True"
    assert lines["DISARMED"] == "True"


@pytest.mark.slow
def test_rig_cuts_motors_and_exits_when_the_service_is_killed(tmp_path, servo_artifact):
    out = tmp_path / "run"
    service, rig = _serve_with_rig(out, servo_artifact)
    _wait_for_rows(out, 200, service)  # running, armed, exchanging frames
    assert rig.poll() is None
    os.kill(service.pid, signal.SIGKILL)
    service.wait(timeout=10)
    out, err = rig.communicate(timeout=20)
    assert rig.returncode == 0, err
    summary = json.loads(out.strip().splitlines()[-1])
    # "idle": no frame for the idle timeout -> the rig cut its motors (RigRunner._finish)
    # and exited by itself, after having been armed and commanded by the service
    assert summary["exit_reason"] == "idle"
    assert summary["stats"]["arm_commands"] >= 1
    assert summary["stats"]["actuator_frames"] > 50


@pytest.mark.slow
def test_failsafe_on_a_scheduled_sensor_dropout_realtime(tmp_path, servo_artifact):
    """Real time over UDP: the rig's sensor goes silent at 2.0 s; the service must send the
    safe command within one period after its deadline and stay latched. The deadline is
    20 periods here (the default is 3): two unsynchronised processes on a shared 2-core CI
    machine can stall for 30 ms, and this test is about the dropout, not the stalls."""
    timeout_periods = 20
    cfg = tmp_path / "service.toml"
    cfg.write_text(f"[safety]\nsensor_timeout_periods = {timeout_periods}\n")
    # and the rig's own command timeout at 0.5 s: its 100 ms default would cut the motors
    # at the first descheduling of either process on this VM, before the drop-out
    rig_cfg = tmp_path / "rig.toml"
    rig_cfg.write_text("[rig]\ncommand_timeout_s = 0.5\n")
    sc = tmp_path / "drop.toml"
    sc.write_text(
        "[scenario]\nname='drop'\nduration_s=4.0\nrate_hz=100.0\n"
        "[reference.pitch]\ntimes_s=[0.5]\nvalues_rad=[0.2]\n"
        "[[dropout]]\nstart_s=2.0\nend_s=2.5\n"
    )
    out = tmp_path / "run"
    proc = subprocess.run(
        [*CLI, "demo", "--realtime", "--controller", str(servo_artifact), "--scenario", str(sc),
         "--config", str(cfg), "--rig-config", str(rig_cfg), "--no-rerun", "--out", str(out),
         "--json"],
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert proc.returncode == 1, proc.stderr[-2000:]  # the demo reports the failsafe
    run = read_run(out)
    why = json.loads((out / "summary.json").read_text())["transitions"]
    state = run["state"]
    fs = np.flatnonzero(state == 3)
    assert fs.size > 0
    i = fs[0]
    assert np.all(state[i:] == 3)  # latched to the end
    assert np.all(run["u1_v"][i:] == 0.0) and np.all(run["u2_v"][i:] == 0.0)
    seq = run["sensor_seq"]
    new = np.flatnonzero(np.diff(seq[: i + 1]) != 0) + 1
    t_last = run["t_s"][new[-1]]
    period = 0.01
    # the silence is the scheduled one: it lasts 0.5 s, then the rig's frames come back
    # (service and rig clocks are offset by the rig's start-up, so compare durations)
    resumed = np.flatnonzero(np.diff(seq[i:]) != 0)
    assert resumed.size > 0
    t_resume = run["t_s"][i + resumed[0] + 1]
    assert abs((t_resume - t_last) - 0.5) < 0.15, why
    # FAILSAFE (and 0 V) on the timeout_periods-th cycle that found no new frame (the
    # silence is counted in the cycles that looked, a late cycle counts one), within one
    # period after the deadline plus what those cycles were late (their measured periods
    # beyond nominal: the VM descheduling the process, an overrun, not rig silence)
    t_fs = run["t_s"][i]
    late = float(np.sum(np.clip(run["period_s"][new[-1] + 1 : i + 1] - period, 0.0, None)))
    assert i - new[-1] == timeout_periods, why
    # not early either (cycle start times jitter by a fraction of a period around the
    # deadlines, so 20 cycles can span 19.98 periods)
    assert (timeout_periods - 0.5) * period <= t_fs - t_last, why
    assert t_fs - t_last <= (timeout_periods + 1) * period + late + 0.002, (why, late)
    assert run["failsafe_reason"][i] == 1  # SENSOR_TIMEOUT
    assert any("FAILSAFE" in e.text for e in run.events)


@pytest.mark.slow
def test_sigterm_sends_safe_command_flushes_and_exits_0(tmp_path, servo_artifact):
    out = tmp_path / "run"
    service, rig = _serve_with_rig(out, servo_artifact)
    _wait_for_rows(out, 200, service)
    service.send_signal(signal.SIGTERM)
    sout, serr = service.communicate(timeout=20)
    assert service.returncode == 0, serr[-2000:]
    summary = json.loads(sout)
    assert summary["exit_reason"] == "SIGTERM"
    run = read_run(out)
    assert not run.truncated
    assert run.n_rows == summary["cycles"]
    rout, _ = rig.communicate(timeout=20)
    rig_summary = json.loads(rout.strip().splitlines()[-1])
    # the last command the rig applied was the safe one, then it was disarmed
    assert rig_summary["stats"]["arm_commands"] >= 2


@pytest.mark.slow
@pytest.mark.parametrize("link", ["mavlink", "can"])
def test_raw_traffic_logs_on_request(tmp_path, link, servo_artifact, short_scenario):
    cfg = tmp_path / "service.toml"
    cfg.write_text("[link]\nraw_log = true\n")
    out = tmp_path / "run"
    proc = subprocess.run(
        [*CLI, "demo", "--link", link, "--controller", str(servo_artifact), "--scenario",
         str(short_scenario), "--config", str(cfg), "--no-rerun", "--out", str(out), "--json"],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-2000:]
    if link == "mavlink":
        os.environ["MAVLINK20"] = "1"
        from pymavlink import mavutil

        from firmware_iface.mavlink import generated

        log = mavutil.mavlink_connection(str(out / "traffic.tlog"), dialect="common")
        log.mav = generated.trms.MAVLink(None)  # our dialect, pymavlink's own tlog reader
        kinds: dict[str, int] = {}
        while (m := log.recv_match()) is not None:
            kinds[m.get_type()] = kinds.get(m.get_type(), 0) + 1
        assert kinds.get("TRMS_SENSOR", 0) >= 800 and kinds.get("TRMS_ACTUATOR", 0) >= 800
        assert kinds.get("COMMAND_LONG", 0) >= 1  # the arm command
    else:
        import can

        msgs = list(can.LogReader(str(out / "traffic.log")))
        assert len(msgs) >= 4 * 800  # 3 sensor frames + 1 actuator frame per period


@pytest.mark.slow
def test_demo_with_the_shipped_moi_controller_meets_its_spec(tmp_path):
    """The main job as `make demo` runs it (MAVLink, default scenario, shipped MOI): every
    step of the archive meets the artifact's nonlinear-plant inequalities."""
    from trms_hil.runtime.session import DEFAULT_CONTROLLER

    spec = json.loads(DEFAULT_CONTROLLER.read_text())["spec"]["inequality"]
    bounds = {
        tuple(i["metric"].split(".")[1:]): i["bound"]
        for i in spec
        if i["metric"].startswith("nonlinear.")
        and i["metric"].rsplit(".", 1)[1] in ("settling_time_s", "overshoot_pct", "rise_time_s")
        and i.get("priority", "must") == "must"  # aims (issue 10's 1.4/1.5 s) are not promises
    }
    assert len(bounds) >= 4
    out = tmp_path / "run"
    proc = subprocess.run([*CLI, "demo", "--no-rerun", "--out", str(out), "--json"],
                          capture_output=True, text=True, timeout=180)  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-2000:]
    metrics = json.loads(proc.stdout)["metrics"]
    for (axis, name), bound in bounds.items():
        worst = metrics[axis]["worst"][name]
        assert worst is not None and worst <= bound, (axis, name, worst, bound)
    # and the target (the paper's Table 4, beaten): means from the archive
    assert metrics["pitch"]["settling_time_s"] <= 2.0
    assert metrics["yaw"]["settling_time_s"] <= 2.5
    assert metrics["pitch"]["overshoot_pct"] <= 2.0 and metrics["yaw"]["overshoot_pct"] <= 2.0


def test_serve_without_a_rig_exits_3_with_one_line(tmp_path, servo_artifact):
    cfg = tmp_path / "service.toml"
    cfg.write_text("[loop]\nstartup_timeout_s = 0.5\n")
    proc = subprocess.run(
        [*CLI, "serve", "--link", "mavlink:udpin:127.0.0.1:0", "--controller",
         str(servo_artifact), "--config", str(cfg), "--gcs", "", "--out", str(tmp_path / "run")],
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert proc.returncode == 3
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "no sensor frame from the rig" in lines[0]
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert summary["exit_reason"].startswith("link error")


def test_lockstep_with_30_percent_loss_keeps_time_monotone(tmp_path, servo_artifact):
    """Finding: lockstep with 30 % loss wrote backwards t_s and crashed the demo. The rig
    drops 30 % of its frames (seeded); every cycle runs on a new sample, once."""
    rig_cfg = tmp_path / "rig.toml"
    rig_cfg.write_text("[rig]\nresend_s = 0.005\n[faults]\ndrop_probability = 0.3\nseed = 3\n")
    sc = tmp_path / "sc.toml"
    sc.write_text("[scenario]\nname='loss'\nduration_s=2.0\nrate_hz=100.0\n"
                  "[reference.pitch]\ntimes_s=[0.5]\nvalues_rad=[0.1]\n")  # fmt: skip
    out = tmp_path / "run"
    proc = subprocess.run(
        [*CLI, "demo", "--controller", str(servo_artifact), "--scenario", str(sc),
         "--rig-config", str(rig_cfg), "--no-rerun", "--out", str(out), "--json"],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-2000:]
    run = read_run(out)
    assert run.n_rows == 201 and np.all(np.diff(run["t_s"]) > 0)
    assert np.all(np.diff(run["sensor_seq"]) == 1)  # one cycle per sample, none repeated
    res = json.loads(proc.stdout)
    assert res["counters"]["rig"]["stats"]["resent_frames"] > 20


def _rigs_of(pid: int) -> list[int]:
    """Processes started as the virtual rig of the demo process ``pid`` (its command line
    names the parent it exits with)."""
    out = []
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            with open(f"/proc/{entry}/cmdline", "rb") as f:
                argv = f.read().split(b"\0")
        except OSError:
            continue
        if b"--exit-with-parent" in argv and argv[argv.index(b"--exit-with-parent") + 1 :][:1] == [str(pid).encode()]:
            out.append(int(entry))
    return out


@pytest.mark.parametrize("bad", ["controller", "scenario", "fault"])
def test_a_refused_mavlink_demo_leaves_no_rig_running(tmp_path, bad):
    """The MAVLink demo starts its rig process first (its start-up overlaps the demo's);
    input refused after that still gives one line and exit 2, and the rig is stopped
    before the demo exits, with no run directory left behind."""
    args = {"controller": ["--controller", str(tmp_path / "broken.json")],
            "scenario": ["--scenario", str(tmp_path / "broken.toml")],
            "fault": ["--fault", "loss:p=2"]}[bad]  # fmt: skip
    (tmp_path / "broken.json").write_text('{"schema": 1, ')
    (tmp_path / "broken.toml").write_text("duration_s = [")
    proc = subprocess.Popen([*CLI, "demo", "--no-rerun", "--out", str(tmp_path / "run"), *args],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)  # fmt: skip
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err
    assert _rigs_of(proc.pid) == []
    assert not (tmp_path / "run").exists()


def test_the_early_rig_waits_for_a_config_judged_at_the_scenarios_rate(tmp_path):
    """A configuration whose limits hold only at the scenario's rate (1000 periods is 1 s
    at 1 kHz, 10 s at the default 100 Hz) is not refused by the early read of ``[link]``:
    the rig then starts at its usual place, after the checks at the run's rate (the
    bench's 1 kHz runs failed before)."""
    import argparse

    from trms_hil.cli.demo import _EarlyRig

    cfg = tmp_path / "service.toml"
    cfg.write_text("[safety]\nsensor_timeout_periods = 1000\n")
    args = argparse.Namespace(config=str(cfg), fault=[], scenario="default", realtime=False,
                              rig_config=None)  # fmt: skip
    assert _EarlyRig.start(args) is None
    args.config = None
    early = _EarlyRig.start(args)
    assert early is not None and early.proc.poll() is None  # started at once
    early.abort()
    early.abort()  # idempotent
    assert early.proc.returncode is not None and early.link.closed


def test_a_real_time_demo_that_fails_after_starting_its_rig_stops_it(tmp_path, servo_artifact):
    """Real time starts the rig at its usual place (after the checks); a failure after
    that (here: the ground-station port is taken, exit 3) still stops the rig before
    the demo exits."""
    import socket

    busy = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    busy.bind(("127.0.0.1", 0))
    try:
        port = busy.getsockname()[1]
        proc = subprocess.Popen(
            [*CLI, "demo", "--realtime", "--no-rerun", "--controller", str(servo_artifact),
             "--gcs", f"mavlink:udpin:127.0.0.1:{port}", "--out", str(tmp_path / "run")],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        )  # fmt: skip
        _, err = proc.communicate(timeout=60)
    finally:
        busy.close()
    assert proc.returncode == 3, err  # a port it cannot bind: unreachable, as documented
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1
    assert "cannot bind" in err
    assert _rigs_of(proc.pid) == []
