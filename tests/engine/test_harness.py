"""The single-run harness is the service's own path: its rows equal the archive of
``trms-hil demo --link inproc`` (run_service + InprocLink + RigCore), start-up,
drop-outs and failsafe included."""

from __future__ import annotations

import json

import numpy as np
import pytest

from sim.scenario import load_scenario
from trms_hil.control.artifact import load_artifact
from trms_hil.core.errors import ConfigError
from trms_hil.engine.harness import run_harness
from trms_hil.runtime.session import DEFAULT_CONTROLLER
from trms_hil.telemetry.archive import read_run

SHORT = """
[scenario]
name = "harness"
duration_s = {duration}
seed = 11
plant_variant = 7
[reference.pitch]
times_s = [1.0, 4.0]
values_rad = [0.2, 0.0]
[reference.yaw]
times_s = [2.5]
values_rad = [0.4]
[sensors]
noise_std_rad = [0.0003, 0.0003]
rate_noise_std_rad_s = [0.003, 0.003]
rotor_speed_noise_std_rad_s = 0.5
[[disturbance]]
kind = "input_voltage"
start_s = 0.0
end_s = 3.0
pitch = 0.1
yaw = -0.05
[[disturbance]]
kind = "torque"
start_s = 3.0
end_s = 3.5
yaw = 0.01
{dropout}
[perturbation]
relative = 0.1
seed = 4
"""


@pytest.fixture(scope="module")
def moi():
    return load_artifact(DEFAULT_CONTROLLER)


@pytest.mark.parametrize(
    ("dropout", "reason"),
    [
        ("[[dropout]]\nstart_s = 2.0\nend_s = 2.02\n", "NONE"),  # 2 samples: no failsafe
        ("[[dropout]]\nstart_s = 3.0\nend_s = 3.2\n", "SENSOR_TIMEOUT"),
    ],
)
def test_harness_rows_equal_the_inproc_demo_archive(tmp_path, moi, dropout, reason):
    from trms_hil.cli import main

    path = tmp_path / "s.toml"
    path.write_text(SHORT.format(duration=5.0, dropout=dropout))
    out = tmp_path / "run"
    argv = ["demo", "--link", "inproc", "--scenario", str(path), "--out", str(out),
            "--no-rerun", "--json"]  # fmt: skip
    code = main(argv)
    assert code == (0 if reason == "NONE" else 1)
    archive = read_run(out)
    h = run_harness(moi, load_scenario(path))
    assert h.failsafe_reason == reason
    assert len(h.t_s) == archive.n_rows
    pairs = {
        "t_s": h.t_s, "ref_pitch_rad": h.ref[:, 0], "ref_yaw_rad": h.ref[:, 1],
        "pitch_rad": h.y[:, 0], "yaw_rad": h.y[:, 1], "u1_cmd_v": h.u_cmd[:, 0],
        "u2_cmd_v": h.u_cmd[:, 1], "u1_v": h.u[:, 0], "u2_v": h.u[:, 1], "state": h.state,
    }  # fmt: skip
    for name, ours in pairs.items():
        np.testing.assert_array_equal(ours, archive[name], err_msg=name)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["failsafe_reason"] == reason
    # the start-up the engine models: DISARMED for the arming handshake (10 fresh
    # periods), RUNNING from the 11th cycle with the bumpless start
    assert h.k_running == 10
    assert np.all(h.u[:10] == 0.0)
    assert h.transitions[0][1:3] == ("DISARMED", "ARMED")


def test_harness_refuses_a_period_mismatch(moi):
    import dataclasses

    sc = dataclasses.replace(load_scenario("default"), rate_hz=200.0)
    with pytest.raises(ConfigError, match="period"):
        run_harness(moi, sc)
