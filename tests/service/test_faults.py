"""Fault injection (``--fault SPEC``): for each fault its stated behaviour
(docs/reliability.md), asserted from the archive of a real demo run. The wire faults run
on the CAN link with the virtual rig in a thread of this process (python-can's virtual
bus; every frame goes through the link code, the filters and the codec); the rig faults
on the in-process rig; the service restart reopens the same bus. Lockstep: the runs are
deterministic for a seed, so a fault that only costs frames must leave the archive's
values identical to the fault-free run's. MAVLink corruption runs with the rig as a
process (its --fault on the command line); loss and delay also in real time. The fault
table of docs/reliability.md is checked against tools/reliability.py."""

from __future__ import annotations

import contextlib
import io
import json
from pathlib import Path

import numpy as np
import pytest

from sim.errors import ConfigError
from sim.faults import parse_fault
from support.runs import assert_never_armed, reached_running
from trms_hil.cli import main
from trms_hil.telemetry.archive import read_run

SCENARIO = """
[scenario]
name = "faults"
duration_s = 3.0
rate_hz = 100.0
seed = 2
[reference.pitch]
times_s = [0.5]
values_rad = [0.1]
[reference.yaw]
times_s = [1.0]
values_rad = [0.2]
[sensors]
noise_std_rad = [0.0003, 0.0003]
"""
VALUES = ("t_s", "pitch_rad", "yaw_rad", "u1_v", "u2_v", "state", "sensor_seq")
PERIOD = 0.01


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    d = tmp_path_factory.mktemp("faults")
    sc = d / "sc.toml"
    sc.write_text(SCENARIO)
    rig = d / "rig.toml"
    rig.write_text("[rig]\nresend_s = 0.005\n")  # lockstep: lost frames cost 5 ms, not 50
    cfg = d / "service.toml"
    cfg.write_text("[loop]\nlockstep_resend_s = 0.002\n")
    return d, sc, rig, cfg


def demo(files, servo_artifact, name, link, *faults, realtime=False):
    d, sc, rig, cfg = files
    out = d / name
    if realtime:  # a loss costs a sample here: ride out 20 of them in a row (as the table)
        cfg = d / "rt.toml"
        cfg.write_text("[safety]\nsensor_timeout_periods = 20\n")
    argv = ["demo", "--link", link, "--controller", str(servo_artifact), "--scenario", str(sc),
            "--config", str(cfg), "--no-rerun", "--out", str(out), "--json"]  # fmt: skip
    if realtime:
        argv += ["--realtime", "--quiet", "--gcs", "none"]
    if link != "inproc":
        argv += ["--rig-config", str(rig)]
    for f in faults:
        argv += ["--fault", f]
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        code = main(argv)
    return code, read_run(out), json.loads(buf.getvalue()), json.loads((out / "summary.json").read_text())


@pytest.fixture(scope="module")
def baseline(files, servo_artifact):
    code, run, _res, _ = demo(files, servo_artifact, "base", "can")
    assert code == 0 and run.n_rows == 301
    return run


@pytest.mark.parametrize(("spec", "counter"), [
    ("loss:p=0.1", "incomplete"),  # lost parts of samples (both directions)
    ("dup:p=0.2", "duplicates"),
    ("corrupt:p=0.05", "incomplete"),  # the bus CRC drops a corrupted CAN frame: a loss
])  # fmt: skip
def test_lockstep_frame_faults_leave_the_run_identical(files, servo_artifact, baseline, spec, counter):
    """Expected: keep controlling; in lockstep the archive's values are those of the
    fault-free run (the rig advances only on the answer to its current sample), and the
    fault shows in the counters."""
    code, run, res, summary = demo(files, servo_artifact, spec.split(":")[0], "can", spec)
    assert code == 0 and summary["failsafe_reason"] == "NONE"
    for name in VALUES:
        np.testing.assert_array_equal(run[name], baseline[name], err_msg=name)
    seen = res["counters"]["codec"].get(counter, 0) + res["counters"]["link"].get(counter, 0)
    assert seen > 0


def test_mavlink_corruption_is_dropped_by_the_crc_and_leaves_the_run_identical(files, servo_artifact):
    """The corrupt fault over MAVLink (the rig a process: `trms-hil sim --fault` through
    the command line): the service's decoder drops each corrupted frame on its CRC
    (bad_crc), the rig drops the host's likewise; in lockstep the archive's values are
    those of the fault-free MAVLink run."""
    code0, base, _, _ = demo(files, servo_artifact, "mav-base", "mavlink")
    code, run, res, summary = demo(files, servo_artifact, "mav-corrupt", "mavlink", "corrupt:p=0.05")
    assert code0 == 0 and code == 0 and summary["failsafe_reason"] == "NONE"
    for name in VALUES:
        np.testing.assert_array_equal(run[name], base[name], err_msg=name)
    assert res["counters"]["codec"]["bad_crc"] > 0


def test_realtime_loss_and_delay_keep_controlling(files, servo_artifact, baseline):
    """Real time (the rig a thread, CAN): 5 % of the frames lost each way and 15 ± 5 ms
    of delay. Expected: keep controlling (no failsafe: at most 20 samples in a row may be
    missing); a lost sample is a missed period; the run still tracks its references."""
    # Arming needs 10 fresh periods in a row within 3 s: with 5 % loss each way on a heavily
    # loaded machine that may not come (the demo exits 1, "the rig was never armed"); such
    # a run is repeated (at most 3 runs): this test is about controlling through the faults.
    for attempt in range(3):
        code, run, res, summary = demo(files, servo_artifact, f"rt-lossy{attempt}", "can",
                                       "loss:p=0.05", "delay:ms=15,jitter_ms=5", realtime=True)  # fmt: skip
        if reached_running(summary):
            break
        assert_never_armed(code, summary, summary)
    assert code == 0 and summary["failsafe_reason"] == "NONE", summary["transitions"]
    assert summary["final_state"] == "RUNNING"
    assert res["counters"]["loop"]["missed_periods"] > 0  # the lost samples
    assert np.all(np.diff(run["t_s"]) > 0) and np.all(np.diff(run["sensor_seq"]) >= 0)
    assert abs(run["pitch_rad"][-1] - baseline["pitch_rad"][-1]) < 0.03
    assert abs(run["yaw_rad"][-1] - baseline["yaw_rad"][-1]) < 0.05


@pytest.mark.parametrize("spec", ["reorder:p=0.2,depth=2", "delay:ms=3,jitter_ms=2"])
def test_lockstep_reordering_keeps_controlling(files, servo_artifact, baseline, spec):
    """Expected: keep controlling, no failsafe; reordered frames are dropped as stale; the
    trajectory may move by the sample at which the ARM lands, so it is compared to the
    fault-free run's end, not sample by sample."""
    code, run, _res, summary = demo(files, servo_artifact, spec.split(":")[0], "can", spec)
    assert code == 0 and summary["failsafe_reason"] == "NONE" and run.n_rows == 301
    assert np.all(np.diff(run["t_s"]) > 0)
    assert abs(run["pitch_rad"][-1] - baseline["pitch_rad"][-1]) < 0.01
    assert abs(run["yaw_rad"][-1] - baseline["yaw_rad"][-1]) < 0.01


def test_a_stuck_sensor_degrades_without_failsafe(files, servo_artifact):
    """Expected: the rig's pitch reading freezes for 1 s; the service keeps controlling
    on the frozen value (no failsafe: a constant reading is a valid reading) and tracks
    again once it moves."""
    code, run, _, summary = demo(files, servo_artifact, "stuck", "inproc",
                                 "stuck:sensor=pitch,at=1.0,for=1.0")  # fmt: skip
    assert code == 0 and summary["failsafe_reason"] == "NONE"
    t, p = run["t_s"], run["pitch_rad"]
    window = (t >= 1.0 - 1e-9) & (t < 2.0 - 1e-9)
    assert np.ptp(p[window]) == 0.0 and np.ptp(p[t >= 2.0]) > 0.0
    err = np.abs(p - 0.1)
    assert err[-1] < np.max(err[(t >= 2.0) & (t < 2.5)])  # tracking again


def test_a_reported_rotor_failure_fails_safe_in_the_next_cycle(files, servo_artifact):
    """Expected: the motor driver reports it, the rig cuts both motors and sets FAULT; the
    service latches FAILSAFE (RIG_FAULT) in the cycle of that sample and sends 0 V."""
    code, run, _, summary = demo(files, servo_artifact, "rotor", "inproc",
                                 "rotor:which=main,at=1.5")  # fmt: skip
    assert code == 1 and summary["failsafe_reason"] == "RIG_FAULT"
    i = int(np.flatnonzero(run["state"] == 3)[0])
    assert run["t_s"][i] - 1.5 <= PERIOD + 1e-9 and run["failsafe_reason"][i] == 5
    assert np.all(run["u1_v"][i:] == 0.0) and np.all(run["u2_v"][i:] == 0.0)


def test_an_unreported_rotor_failure_degrades(files, servo_artifact):
    """Expected (report=no, a broken propeller): the service does not see it (no
    failsafe) and loses pitch; the measured main rotor speed shows it."""
    code, run, _, summary = demo(files, servo_artifact, "rotor-silent", "inproc",
                                 "rotor:which=main,at=1.5,report=no")  # fmt: skip
    assert code == 0 and summary["failsafe_reason"] == "NONE"
    after = run["t_s"] > 2.5
    assert np.max(np.abs(run["pitch_rad"][after] - 0.1)) > 0.05
    w = np.abs(run["main_rotor_rad_s"])  # the unpowered rotor runs down (1.1 s lag)
    assert w[-1] < 0.5 * w[np.searchsorted(run["t_s"], 1.5)]


def test_a_rig_reboot_fails_safe_on_its_first_sample(files, servo_artifact):
    """Expected: the rebooted rig numbers its samples and its clock from 0 again, disarmed;
    the link resynchronises to it (RIG_RESYNC) and the service latches FAILSAFE in the
    first cycle on its stream; the loop's clock goes on (no backwards time)."""
    code, run, res, summary = demo(files, servo_artifact, "reboot", "inproc", "reboot:at=1.5")
    assert code == 1 and summary["failsafe_reason"] == "RIG_RESYNC"
    i = int(np.flatnonzero(run["state"] == 3)[0])
    assert run["sensor_seq"][i] < 5 and run["sensor_seq"][i - 1] >= 149  # the first samples
    assert np.all(np.diff(run["t_s"]) > 0) and np.all(run["u1_v"][i:] == 0.0)
    assert res["counters"]["link"]["resyncs"] == 1


def test_a_service_restart_rearms_afresh(files, servo_artifact):
    """Expected: the first service dies at 1.5 s (no safe command, no disarm); the rig
    runs on; a new service takes the link over, the rig disarms on its restarted stream
    (a host never inherits an armed rig), the new service arms afresh and controls."""
    code, run, res, summary = demo(files, servo_artifact, "restart", "can", "restart:at=1.5")
    assert code == 0 and summary["failsafe_reason"] == "NONE"
    first = read_run(files[0] / "restart" / "before-restart")
    assert first["state"][-1] == 2 and first["t_s"][-1] == pytest.approx(1.5)
    st = run["state"]
    assert st[0] == 0 and st[-1] == 2  # starts DISARMED: armed again, not taken over
    running = np.flatnonzero(st == 2)[0]
    assert run["t_s"][running] - run["t_s"][0] < 0.5
    assert res["counters"]["before_restart"]["final_state"] == "RUNNING"


@pytest.mark.parametrize(("spec", "match"), [
    ("warp:p=1", "unknown kind"),
    ("loss:p=2", "p must be in"),
    ("loss:q=1", "'q' is not a key"),
    ("stuck:sensor=knee", "sensor must be"),
    ("delay:ms=x", "not a number"),
])  # fmt: skip
def test_bad_fault_specs_are_one_line(spec, match):
    with pytest.raises(ConfigError, match=match) as info:
        parse_fault(spec)
    assert "\n" not in str(info.value)


def test_wire_faults_need_a_wire(files, servo_artifact, capsys):
    d, sc, _, _ = files
    code = main(["demo", "--link", "inproc", "--controller", str(servo_artifact), "--scenario",
                 str(sc), "--out", str(d / "nowire"), "--fault", "loss:p=0.1"])  # fmt: skip
    err = capsys.readouterr().err
    assert code == 2 and "no wire" in err and err.count("\n") == 1
    assert not Path(d / "nowire").exists()


def _reliability():
    import importlib.util

    path = Path(__file__).resolve().parents[2] / "tools" / "reliability.py"
    spec = importlib.util.spec_from_file_location("reliability_tool", path)
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_the_reliability_table_is_what_its_script_makes(tmp_path):
    """docs/reliability.md's fault table has one row per run of tools/reliability.py, in
    its order, and its fault-free lockstep row is what a run makes now (lockstep is
    deterministic: outcome and Table 5 cells equal). A changed cell or a missing run is
    found (``--check``)."""
    rel = _reliability()
    fresh = rel.fault_free_row()
    assert rel.check(rel.DOC, fresh) == [], "regenerate it: python tools/reliability.py"
    doc = rel.DOC.read_text()
    row = next(ln for ln in doc.splitlines() if ln.startswith("| lockstep | `(none)` |"))
    cells = row.split("|")
    cells[4] = " 9.99 / 9.99 / 9.99 "  # the pitch cell
    bad = tmp_path / "reliability.md"
    bad.write_text(doc.replace(row, "|".join(cells)))
    assert len(rel.check(bad, fresh)) == 1
    bad.write_text(doc.replace(next(ln for ln in doc.splitlines() if "`reboot:at=45`" in ln) + "\n", ""))
    assert "not this script's" in rel.check(bad, fresh)[0]


@pytest.mark.parametrize("spec", ["stuck:sensor=pitch,at=12.3456789", "loss:p=0.1234567",
                                  "reboot:at=1234567", "delay:ms=12.5,jitter_ms=0.1"])  # fmt: skip
def test_a_fault_written_back_as_spec_text_is_the_same_fault(spec):
    """``Fault.spec`` (run metadata, the rig's command line) parses back to the same values:
    it kept 6 digits before (12.3456789 -> 12.3457, 1234567 -> 1.23457e+06)."""
    f = parse_fault(spec)
    assert parse_fault(f.spec) == f
