"""The service loop and its state machine, driven cycle by cycle with time passed in
(the in-process rig core answers every actuator frame; no sockets, no sleeps)."""

from __future__ import annotations

import dataclasses
import math

import pytest

from firmware_iface.frames import SensorFrame, StatusFlags
from sim.scenario import load_scenario
from trms_hil.links.inproc import InprocLink
from trms_hil.runtime.loop import LoopConfig, ServiceLoop
from trms_hil.runtime.service import ServiceConfig
from trms_hil.runtime.session import build_controller
from trms_hil.runtime.state import FailsafeReason, State


class ListRecorder:
    """A real in-memory recorder (rows and events kept in lists)."""

    def __init__(self):
        self.rows = []
        self.events = []

    def record(self, row):
        self.rows.append(row)
        return True

    def record_event(self, t_s, kind, text=""):
        self.events.append((t_s, kind, text))
        return True


def make_loop(servo_artifact, scenario="default"):
    sc = load_scenario(scenario)
    link = InprocLink(sc)
    ctrl, _ = build_controller(servo_artifact, ServiceConfig())
    rec = ListRecorder()
    loop = ServiceLoop(link, ctrl, sc.reference_at, LoopConfig(period_s=0.01), rec)
    return loop, link, rec


def step(loop, link, t, frames=None):
    loop.ingest(link.recv(0.0) if frames is None else frames)
    return loop.cycle(t)


def test_disarmed_commands_are_zero_and_arming_needs_the_rig(servo_artifact):
    loop, link, _ = make_loop(servo_artifact)
    f = step(loop, link, 0.0)
    assert loop.state == State.DISARMED
    assert (f.u1_v, f.u2_v) == (0.0, 0.0)
    loop.request_arm()
    # the arm request goes out only once the stream has been steady for 10 periods
    sent = []
    for k in range(1, 10):
        step(loop, link, k * 0.01)
        sent.append(link.core.stats.arm_commands)
    # the 10th cycle with a fresh frame (t = 0.09) sends the arm command
    assert sent == [0] * 8 + [1]
    assert loop.state == State.DISARMED
    step(loop, link, 0.10)  # the rig acked; its frame says ARMED
    assert loop.state == State.RUNNING
    assert [(a.name, b.name) for _, a, b, _ in loop.sm.transitions] == [
        ("DISARMED", "ARMED"),
        ("ARMED", "RUNNING"),
    ]


def test_runs_the_scenario_and_tracks(servo_artifact):
    loop, link, rec = make_loop(servo_artifact)
    loop.request_arm()
    for k in range(1000):  # 10 s: the pitch step at 2 s
        step(loop, link, k * 0.01)
    assert loop.state == State.RUNNING
    row = rec.rows[-1]
    assert row.ref_pitch_rad == 0.2 and abs(row.pitch_rad - 0.2) < 0.02
    assert link.seq_counters.duplicates + link.seq_counters.stale == 0


def test_bumpless_start_at_rest(servo_artifact):
    loop, link, rec = make_loop(servo_artifact)
    loop.request_arm()
    for k in range(14):
        step(loop, link, k * 0.01)
    first_running = next(r for r in rec.rows if r.state == State.RUNNING)
    assert abs(first_running.u1_v) < 0.05 and abs(first_running.u2_v) < 0.05  # near 0


def run_until_running(loop, link, t=0.0):
    loop.request_arm()
    for _ in range(30):
        step(loop, link, t)
        t += 0.01
        if loop.state == State.RUNNING:
            return t
    raise AssertionError("did not reach RUNNING in 30 periods")


def test_sensor_timeout_latches_failsafe_and_safe_command_every_period(servo_artifact):
    loop, link, rec = make_loop(servo_artifact)
    t = run_until_running(loop, link)
    for _ in range(30):  # the pitch step gives non-zero commands
        f = step(loop, link, t)
        t += 0.01
    link._queue.clear()  # the rig's answer is lost on the wire, before the link sees it
    outs = []
    for _ in range(5):
        outs.append((loop.state, step(loop, link, t, frames=[])))
        t += 0.01
    # periods 1, 2 without a frame: still running; the 3rd (default timeout) trips
    assert [s for s, _ in outs[:3]] == [State.RUNNING] * 3
    assert loop.state == State.FAILSAFE
    assert loop.sm.reason == FailsafeReason.SENSOR_TIMEOUT
    assert all((f.u1_v, f.u2_v) == (0.0, 0.0) for _, f in outs[2:])
    # frames resume: FAILSAFE stays latched, the safe command keeps going out
    for _ in range(10):
        f = step(loop, link, t)
        t += 0.01
        assert (f.u1_v, f.u2_v) == (0.0, 0.0)
    assert loop.state == State.FAILSAFE
    assert rec.events[-1][1] == "state" and "FAILSAFE" in rec.events[-1][2]
    # re-arm needs a disarm first
    loop.request_arm()
    step(loop, link, t)
    assert loop.state == State.FAILSAFE
    loop.request_disarm()
    step(loop, link, t + 0.01)
    assert loop.state == State.DISARMED
    run_until_running(loop, link, t + 0.02)


def _frame(seq, **kw):
    base = dict(seq=seq, rig_time_us=seq * 10_000, pitch_rad=0.0, yaw_rad=0.0,
                pitch_rate_rad_s=0.0, yaw_rate_rad_s=0.0, main_rotor_rad_s=0.0,
                tail_rotor_rad_s=0.0, status=StatusFlags.ARMED)  # fmt: skip
    base.update(kw)
    return SensorFrame(**base)


@pytest.mark.parametrize(
    ("kw", "reason"),
    [
        ({"pitch_rad": math.nan}, FailsafeReason.NON_FINITE),
        ({"pitch_rad": 1.2}, FailsafeReason.ANGLE_LIMIT),
        ({"yaw_rate_rad_s": 30.0}, FailsafeReason.OUT_OF_RANGE),
        ({"status": StatusFlags.ARMED | StatusFlags.FAULT}, FailsafeReason.RIG_FAULT),
        ({"status": StatusFlags.ARMED | StatusFlags.MOTOR_CUT_TIMEOUT}, FailsafeReason.MOTOR_CUT),
        ({"status": StatusFlags.NONE}, FailsafeReason.RIG_FAULT),
    ],
)
def test_bad_measurements_trip_failsafe(servo_artifact, kw, reason):
    loop, link, _ = make_loop(servo_artifact)
    run_until_running(loop, link)
    last = loop.last_sensor
    bad = dataclasses.replace(_frame(last.seq + 1, **kw), rig_time_us=last.rig_time_us + 10_000)
    f = step(loop, link, 0.5, frames=[bad])
    assert loop.state == State.FAILSAFE
    assert loop.sm.reason == reason
    assert (f.u1_v, f.u2_v) == (0.0, 0.0)


def test_a_second_sender_is_a_failsafe_with_its_reason(servo_artifact):
    """Finding: a second sender with a higher sequence number and a fake pitch of 0.6 rad
    became "the rig". Its frames are the link's to drop; a conflict is a FAILSAFE."""
    loop, link, _ = make_loop(servo_artifact)
    run_until_running(loop, link)
    link.counters.peer_conflicts += 1  # what the link counts for such a frame
    f = step(loop, link, 0.5)
    assert loop.sm.reason == FailsafeReason.PEER_CONFLICT
    assert (f.u1_v, f.u2_v) == (0.0, 0.0)


def test_a_resynchronised_rig_stream_is_a_failsafe(servo_artifact):
    loop, link, _ = make_loop(servo_artifact)
    run_until_running(loop, link)
    link.seq_counters.resyncs += 1  # the rig restarted its sequence (a reboot)
    step(loop, link, 0.5)
    assert loop.sm.reason == FailsafeReason.RIG_RESYNC


def test_lockstep_rig_time_jump_counts_as_missed_periods(servo_artifact):
    loop, link, _ = make_loop(servo_artifact)
    run_until_running(loop, link)
    last = loop.last_sensor
    jump = dataclasses.replace(last, seq=last.seq + 1, rig_time_us=last.rig_time_us + 50_000)
    step(loop, link, 0.5, frames=[jump])  # 4 samples missing > 3-period timeout
    assert loop.sm.reason == FailsafeReason.SENSOR_TIMEOUT


def test_controller_never_sees_more_than_the_saturation(servo_artifact):
    loop, link, rec = make_loop(servo_artifact)
    loop.request_arm()
    for k in range(400):
        step(loop, link, k * 0.01)
    assert max(max(abs(r.u1_v), abs(r.u2_v)) for r in rec.rows) <= 2.5


def test_link_error_trips_failsafe(servo_artifact):
    loop, link, _ = make_loop(servo_artifact)
    run_until_running(loop, link)
    link.counters.send_errors += 1  # what Link.send counts when the transport refuses
    f = step(loop, link, 0.5)
    assert loop.sm.reason == FailsafeReason.LINK_ERROR
    assert (f.u1_v, f.u2_v) == (0.0, 0.0)


def test_a_rig_clock_gap_does_not_shorten_the_next_timeout(servo_artifact):
    """Real time: a frame after a rig overrun (its clock jumped 2 samples) is fresh; the
    count of periods without a frame starts again from it."""
    loop, link, _ = make_loop(servo_artifact)
    t = run_until_running(loop, link)
    last = loop.last_sensor
    jump = dataclasses.replace(last, seq=last.seq + 1, rig_time_us=last.rig_time_us + 30_000)
    step(loop, link, t, frames=[jump])  # 2 samples missing < 3-period timeout
    assert loop.state == State.RUNNING
    step(loop, link, t + 0.01, frames=[])
    step(loop, link, t + 0.02, frames=[])
    assert loop.state == State.RUNNING  # 2 periods since the fresh frame, not 2 + 2
    step(loop, link, t + 0.03, frames=[])
    assert loop.sm.reason == FailsafeReason.SENSOR_TIMEOUT


def test_config_for_scenario_keeps_the_rest_of_the_configuration():
    from trms_hil.runtime.service import parse_service_config
    from trms_hil.runtime.session import config_for_scenario

    cfg = parse_service_config({"loop": {"startup_timeout_s": 5.0, "lockstep_timeout_s": 2.0},
                                "safety": {"sensor_timeout_periods": 7}})  # fmt: skip
    sc = load_scenario("default")
    out = config_for_scenario(cfg, sc, pacing="lockstep", rerun=False, spin=False)
    assert (out.loop.rate_hz, out.loop.pacing, out.loop.lockstep_spin_s) == (100.0, "lockstep", 0.0)
    assert (out.loop.startup_timeout_s, out.loop.lockstep_timeout_s) == (5.0, 2.0)
    assert out.safety.sensor_timeout_periods == 7
    assert out.telemetry.rerun is False
    assert out.saturation_v == sc.actuators.saturation_v


def test_rows_are_typed_records_of_the_schema(servo_artifact):
    """Telemetry rows are the generated LoopRow (by keyword, in column order), and the
    committed module is the generator's output for the current schema."""
    import subprocess
    import sys

    from trms_hil.telemetry.rows import LoopRow
    from trms_hil.telemetry.schema import LOOP_SCHEMA

    loop, link, rec = make_loop(servo_artifact)
    step(loop, link, 0.0)
    row = rec.rows[-1]
    assert type(row) is LoopRow and row._fields == LOOP_SCHEMA.names
    assert row.t_s == 0.0 and row.state == State.DISARMED and row.sensor_seq == 0
    cols = LOOP_SCHEMA.rows_to_columns(rec.rows)
    assert cols["pitch_rad"][0] == row.pitch_rad
    check = subprocess.run([sys.executable, "tools/gen_telemetry_rows.py", "--check"],
                           capture_output=True, text=True)  # fmt: skip
    assert check.returncode == 0, check.stderr


def test_tunables_apply_at_the_start_of_a_cycle(servo_artifact):
    from trms_hil.runtime.state import Tunables

    loop, link, rec = make_loop(servo_artifact)
    loop.request_arm()
    t = 0.0
    while loop.state != State.RUNNING:
        step(loop, link, t)
        t += 0.01
    for _ in range(200):  # past the pitch step at 2 s
        step(loop, link, t)
        t += 0.01
    assert rec.rows[-1].ref_pitch_rad == 0.2
    change = loop.propose(Tunables(ref_pitch_gain=0.5, sensor_timeout_periods=2))
    assert change.accepted
    assert loop.tunables.ref_pitch_gain == 1.0  # not before the next cycle
    step(loop, link, t)
    assert rec.rows[-1].ref_pitch_rad == 0.1 and loop.tunables.sensor_timeout_periods == 2
    assert loop.config.limits.sensor_timeout_periods == 3  # the configuration is frozen
    # looser while armed: refused, nothing changes
    refused = loop.propose(Tunables(ref_pitch_gain=0.5, sensor_timeout_periods=3))
    assert not refused.accepted and loop.next_tunables.sensor_timeout_periods == 2


def test_the_service_refuses_an_artifact_for_other_plant_parameters(servo_artifact, tmp_path):
    import json

    from trms_hil.core.errors import ArtifactError

    data = json.loads(servo_artifact.read_text())
    for value, match in (("0" * 64, "is not the runtime's plant parameters"),
                         ("", "plant_hash' is empty")):  # fmt: skip
        data["plant_hash"] = value
        path = tmp_path / "other.json"
        path.write_text(json.dumps(data))
        with pytest.raises(ArtifactError, match=match):
            build_controller(path, ServiceConfig())


def _burst(last, n, skip=0):
    """The ``n`` samples a rig sends after ``last`` (``skip`` of them lost first)."""
    return [dataclasses.replace(last, seq=last.seq + skip + k,
                                rig_time_us=last.rig_time_us + (skip + k) * 10_000)
            for k in range(1, n + 1)]  # fmt: skip


def test_a_late_cycle_is_the_services_overrun_not_the_rigs_silence(servo_artifact):
    """The host stalled both processes for 9 periods; the service wakes first and finds
    nothing yet (the rig has not sent what it owes): one period of silence, not nine. The
    rig's owed samples come in the next cycle, fresh. A rig that is really silent fails
    safe on the 3rd on-time cycle that finds nothing."""
    loop, link, _ = make_loop(servo_artifact)
    t = run_until_running(loop, link)
    last = loop.last_sensor
    step(loop, link, t + 0.09, frames=[])  # 9 periods late, the link drained: empty
    assert loop.state == State.RUNNING
    burst = _burst(last, 10)
    step(loop, link, t + 0.10, frames=burst)
    assert loop.state == State.RUNNING and loop.last_sensor == burst[-1]
    for k in range(1, 3):
        step(loop, link, t + 0.10 + k * 0.01, frames=[])
        assert loop.state == State.RUNNING
    step(loop, link, t + 0.13, frames=[])
    assert loop.sm.reason == FailsafeReason.SENSOR_TIMEOUT


def test_a_gap_before_a_burst_counts_though_the_burst_itself_is_contiguous(servo_artifact):
    """Samples lost on the wire before a burst: the largest rig-clock gap of the cycle's
    frames counts, not the last pair's."""
    loop, link, _ = make_loop(servo_artifact)
    t = run_until_running(loop, link)
    step(loop, link, t, frames=_burst(loop.last_sensor, 3, skip=3))  # 3 samples lost
    assert loop.sm.reason == FailsafeReason.SENSOR_TIMEOUT
