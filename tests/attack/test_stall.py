"""Stalls, with real processes on UDP loopback in real time (``trms-hil serve`` and
``trms-hil sim``), SIGSTOP/SIGCONT standing in for a loaded host:

- the service stalled for 3x its sensor timeout while the rig keeps sending: no
  SENSOR_TIMEOUT (the late cycle drains the link first, then judges), the lateness is an
  overrun, counted;
- the host stalls both (the service resumes first, the rig a moment later): no failsafe;
  the rig sends the samples it owed, stamped with its own rig time;
- the rig really silent (stopped): SENSOR_TIMEOUT on the 3rd on-time cycle that finds
  nothing, within 3 periods plus what those cycles were late;
- the service stalled past the rig's command timeout: the rig cuts the motors (the guard
  of a stalled service) and the service fails safe with MOTOR_CUT, not SENSOR_TIMEOUT.

The stall durations are the attack (a sleep between SIGSTOP and SIGCONT of another
process); waits for the result read the live archive."""

from __future__ import annotations

import json
import os
import signal
import time
from pathlib import Path

import numpy as np

from support.procs import PERIOD, start, stop, wait_running
from trms_hil.telemetry.archive import read_run

TIMEOUT_PERIODS = 3  # the service's default sensor timeout: 30 ms at 100 Hz


def _stall(*pids: int, seconds: float) -> None:
    for p in pids:
        os.kill(p, signal.SIGSTOP)
    time.sleep(seconds)  # the stall itself (of the other processes)
    for p in pids:
        os.kill(p, signal.SIGCONT)


def _rig_config(tmp: Path, command_timeout_s: float) -> tuple[str, ...]:
    cfg = tmp / "rig.toml"
    cfg.write_text(f"[rig]\ncommand_timeout_s = {command_timeout_s}\n")
    return ("--config", str(cfg))


def _wait_more(out: Path, proc, n: int) -> None:
    wait_running(out, proc, int(np.sum(read_run(out)["state"] == 2)) + n)


def test_stalls_of_the_service_or_the_host_are_overruns_a_silent_rig_fails_safe(
    tmp_path, servo_artifact
):
    stall_s = 3 * TIMEOUT_PERIODS * PERIOD  # 90 ms, 3x the sensor timeout
    service, rig, out = start(tmp_path, servo_artifact,
                              rig_extra=_rig_config(tmp_path, 0.5))  # fmt: skip
    try:
        wait_running(out, service, 100)
        _stall(service.pid, seconds=stall_s)  # the rig keeps sending meanwhile
        _wait_more(out, service, 20)
        run = read_run(out)
        assert not np.any(run["state"] == 3), "a stall of the service was judged as rig silence"
        assert int(run["overruns"][-1]) >= 1
        assert float(np.nanmax(run["period_s"])) >= 0.8 * stall_s
        _stall(service.pid, rig.pid, seconds=stall_s)  # the host stalls both
        _wait_more(out, service, 20)
        assert not np.any(read_run(out)["state"] == 3), "a host stall failed safe"
        # the rig really silent: the service keeps time and finds nothing
        os.kill(rig.pid, signal.SIGSTOP)
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline and read_run(out)["state"][-1] != 3:
            time.sleep(0.02)  # polling another process's archive
        os.kill(rig.pid, signal.SIGCONT)
    finally:
        outs = stop(service, rig)
    run = read_run(out)
    state = run["state"]
    i = int(np.flatnonzero(state == 3)[0])
    seq = run["sensor_seq"]
    j = int(np.flatnonzero(np.diff(seq[: i + 1]) != 0)[-1] + 1)  # the last new sample
    late = float(np.sum(np.clip(run["period_s"][j + 1 : i + 1] - PERIOD, 0.0, None)))
    print(f"\nsilent rig: FAILSAFE {i - j} cycles, {(run['t_s'][i] - run['t_s'][j]) * 1e3:.1f} ms "
          f"after the last sample ({late * 1e3:.1f} ms of it the service's own lateness)")
    assert int(run["failsafe_reason"][i]) == 1  # SENSOR_TIMEOUT
    assert i - j == TIMEOUT_PERIODS
    assert run["t_s"][i] - run["t_s"][j] <= TIMEOUT_PERIODS * PERIOD + late + 0.002
    summary = json.loads((out / "summary.json").read_text())
    assert [t["to"] for t in summary["transitions"]].count("FAILSAFE") == 1
    assert summary["counters"]["pacing"]["overruns"] >= 2
    assert "SCHED_FIFO" in summary["realtime"]["text"]  # what was granted, said either way
    rig_summary = json.loads(outs[1][0].strip().splitlines()[-1])
    assert "SCHED_FIFO" in rig_summary["realtime"]["text"]
    rig_stats = rig_summary["stats"]
    assert rig_stats["stalls"] >= 1 and rig_stats["late_samples"] >= 1  # owed, sent late
    assert rig_stats["motor_cuts"] == 0


def test_a_service_stalled_past_the_rigs_command_timeout_is_cut_by_the_rig(
    tmp_path, servo_artifact
):
    service, rig, out = start(tmp_path, servo_artifact, rig_extra=_rig_config(tmp_path, 0.1))
    try:
        wait_running(out, service, 100)
        _stall(service.pid, seconds=0.3)  # 3x the rig's 100 ms command timeout
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline and read_run(out)["state"][-1] != 3:
            time.sleep(0.02)
    finally:
        outs = stop(service, rig)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["failsafe_reason"] == "MOTOR_CUT", summary["transitions"]
    rig_summary = json.loads(outs[1][0].strip().splitlines()[-1])
    cut = next(e for e in rig_summary["events"] if e["what"] == "motor_cut")
    assert 0.1 <= cut["t_s"] - cut["last_command_s"] <= 0.1 + 0.01
