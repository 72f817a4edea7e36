"""Single runs on the harness: determinism, NDI exactness against the linear design loop,
disturbance rejection, saturation-aware decoupling, anti-windup, the 7-state plant, and
the effect of NDI on coupling."""

from __future__ import annotations

import numpy as np
import pytest

from sim.model import TRMSParams
from sim.scenario import load_scenario, parse_scenario
from trms_hil.control.artifact import ControllerArtifact
from trms_hil.design.loops import linear_step_response
from trms_hil.engine.coupling import compare_ndi_coupling, coupling_peaks
from trms_hil.engine.harness import run_harness


def _scenario(duration_s: float, pitch=(), yaw=(), **sections):
    data = {
        "scenario": {"duration_s": duration_s, "seed": 7, "substeps": 4},
        "reference": {
            "pitch": {"times_s": [t for t, _ in pitch], "values_rad": [v for _, v in pitch]},
            "yaw": {"times_s": [t for t, _ in yaw], "values_rad": [v for _, v in yaw]},
        },
    }
    data.update(sections)
    return parse_scenario(data)


QUIET = {"encoder_resolution_rad": 0.0}


def test_deterministic_for_a_seed(params: TRMSParams, lqi_ndi: ControllerArtifact) -> None:
    sc = _scenario(
        6.0,
        pitch=[(0.5, 0.2)],
        yaw=[(3.0, 0.3)],
        sensors={"noise_std_rad": [0.002, 0.002], "rate_noise_std_rad_s": [0.01, 0.01]},
    )
    a = run_harness(lqi_ndi, sc)
    b = run_harness(lqi_ndi, sc)
    c = run_harness(lqi_ndi, sc, seed=8)
    for name in ("y", "y_true", "u", "u_cmd", "v", "x"):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name
    assert not np.array_equal(a.y, c.y)


@pytest.mark.parametrize(("axis", "amplitude"), [(0, 0.2), (1, 0.4)])
def test_ndi_loop_on_nominal_plant_matches_linear_design_loop(
    params: TRMSParams, lqi_ndi: ControllerArtifact, axis: int, amplitude: float
) -> None:
    # noise-free, unquantized sensors, no saturation reached: with exact NDI the nonlinear
    # loop is the linear design loop up to the intra-sample effect of sample-and-hold
    # (NDI evaluated at the sample instants), measured 0.45 % of the step. The plant
    # rests until the step at 0.5 s (the controller runs from 0.1 s, bumplessly at rest).
    step = [(0.5, amplitude)]
    sc = _scenario(
        10.5, pitch=step if axis == 0 else [], yaw=step if axis == 1 else [], sensors=QUIET
    )
    res = run_harness(lqi_ndi, sc)
    lin = linear_step_response(lqi_ndi, 10.0, axis, amplitude)
    assert not res.saturated.any()
    assert np.max(np.abs(res.y_true[50:1050] - lin.y)) < 0.01 * amplitude
    assert abs(lin.y[-1, axis] / amplitude - 1.0) < 0.05  # the servo tracks


def test_input_disturbance_is_rejected(params: TRMSParams, lqi_ndi: ControllerArtifact) -> None:
    sc = _scenario(
        40.0,
        sensors=QUIET,
        disturbance=[{"kind": "input_voltage", "start_s": 1.0, "pitch": 0.2, "yaw": 0.1}],
    )
    res = run_harness(lqi_ndi, sc)
    assert np.max(np.abs(res.y_true[100:200])) > 1e-3  # it does push the plant
    assert np.max(np.abs(res.y_true[-100:])) < 0.1 * np.max(np.abs(res.y_true))


def test_coupling_peaks_definition() -> None:
    t = np.arange(6.0)
    ref = np.array([[0, 0], [1, 0], [1, 0], [1, 1], [1, 1], [1, 1]], dtype=float)
    y = np.array([[0, 0], [0.5, 0.1], [1, -0.3], [1.2, 0.5], [0.9, 1], [1, 1]])
    c = coupling_peaks(t, ref, y)
    assert c.yaw_during_pitch_rad == pytest.approx(0.3)  # |y_yaw - 0| over k = 1..2
    assert c.pitch_during_yaw_rad == pytest.approx(0.2)  # |y_pitch - 1.0| over k = 3..5


def test_ndi_reduces_coupling_on_the_nonlinear_plant(
    params: TRMSParams, lqi_ndi: ControllerArtifact
) -> None:
    """The same LQI matrices, with NDI and with u = v (default scenario, 80 s, twice)."""
    cmp = compare_ndi_coupling(lqi_ndi, load_scenario("default"), params)
    assert not cmp.diverged_with
    assert cmp.with_ndi.pitch_during_yaw_rad < 0.1 * cmp.without_ndi.pitch_during_yaw_rad
    assert cmp.with_ndi.yaw_during_pitch_rad < 0.1 * cmp.without_ndi.yaw_during_pitch_rad
    assert cmp.with_ndi.pitch_during_yaw_rad < 0.01  # rad
    assert cmp.with_ndi.yaw_during_pitch_rad < 0.01


@pytest.fixture(scope="module")
def fast_servo(params: TRMSParams) -> ControllerArtifact:
    """An aggressive LQ servo with reference feedforward: it saturates on large steps."""
    from trms_hil.control.ndi import ndi_design_model
    from trms_hil.design.lqi import lqi_artifact

    return lqi_artifact(
        ndi_design_model(params),
        0.01,
        q_angle=(300.0, 300.0),
        q_integral=(300.0, 300.0),
        feedforward=True,
    )


def test_pitch_saturation_does_not_leak_into_yaw(
    params: TRMSParams, fast_servo: ControllerArtifact
) -> None:
    # (0.5 rad: the servo overshoots a 0.8 rad step past the service's 1 rad pitch limit)
    sc = _scenario(6.0, pitch=[(0.5, 0.5)], sensors=QUIET)
    res = run_harness(fast_servo, sc)
    assert res.failsafe_reason == "NONE"
    assert res.saturated[:, 0].any()  # the pitch motor does saturate
    assert np.max(np.abs(res.y_true[:, 1])) < 1e-3


def test_antiwindup_on_the_nonlinear_plant(
    params: TRMSParams, fast_servo: ControllerArtifact
) -> None:
    """Large simultaneous steps (0.5 rad pitch, 1.6 rad yaw) that saturate both motors:
    observer anti-windup overshoots less than the plain update on both axes."""
    from trms_hil.control.artifact import AntiWindupSpec

    sc = _scenario(30.0, pitch=[(1.0, 0.5)], yaw=[(1.0, 1.6)], sensors=QUIET)
    with_aw = run_harness(fast_servo, sc)
    without = run_harness(fast_servo.replace(antiwindup=AntiWindupSpec(method="none")), sc)
    assert with_aw.saturated.any(axis=0).all()
    assert with_aw.failsafe_reason == without.failsafe_reason == "NONE"
    over_aw = with_aw.y_true.max(axis=0) - [0.5, 1.6]
    over_no = without.y_true.max(axis=0) - [0.5, 1.6]
    assert np.all(over_aw < over_no)
    assert over_no[1] > 0.5 and over_aw[1] < 0.1  # yaw: 73 % vs 0.2 % measured
    assert np.abs(with_aw.y_true[-1] - [0.5, 1.6]).max() < 0.02


def test_variant7_truth_plant_runs(params: TRMSParams, lqi_ndi: ControllerArtifact) -> None:
    sc = _scenario(20.0, pitch=[(0.5, 0.2)], yaw=[(10.0, 0.4)])
    import dataclasses

    res = run_harness(lqi_ndi, dataclasses.replace(sc, plant_variant=7))
    assert res.x.shape[1] == 7 and res.failsafe_reason == "NONE"
    assert abs(res.y_true[-1, 0] - 0.2) < 0.02
