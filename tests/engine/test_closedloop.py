"""In-process closed loop: determinism, NDI exactness vs the linear loop, drop-outs,
disturbances, the batched path and the effect of NDI on coupling."""

from __future__ import annotations

import numpy as np
import pytest

from sim.model import TRMSParams
from sim.scenario import load_scenario, parse_scenario
from trms_hil.control.artifact import ControllerArtifact
from trms_hil.control.controller import Controller
from trms_hil.core.errors import ConfigError
from trms_hil.engine.closedloop import (
    compare_ndi_coupling,
    coupling_peaks,
    linear_step_response,
    simulate,
    simulate_batch,
)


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
    a = simulate(Controller(lqi_ndi, params), sc)
    b = simulate(Controller(lqi_ndi, params), sc)
    c = simulate(Controller(lqi_ndi, params), sc, seed=8)
    for name in ("y", "y_true", "u", "u_cmd", "v", "x"):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name
    assert not np.array_equal(a.y, c.y)


@pytest.mark.parametrize(("axis", "amplitude"), [(0, 0.2), (1, 0.4)])
def test_ndi_loop_on_nominal_plant_matches_linear_design_loop(
    params: TRMSParams, lqi_ndi: ControllerArtifact, axis: int, amplitude: float
) -> None:
    # noise-free, unquantized sensors, no saturation reached: with exact NDI the nonlinear
    # loop is the linear design loop up to the intra-sample effect of sample-and-hold
    # (NDI evaluated at the sample instants), measured 0.45 % of the step.
    step = [(0.5, amplitude)]
    sc = _scenario(
        10.5, pitch=step if axis == 0 else [], yaw=step if axis == 1 else [], sensors=QUIET
    )
    res = simulate(Controller(lqi_ndi, params), sc)
    lin = linear_step_response(lqi_ndi, 10.0, axis, amplitude)
    assert not res.saturated.any()
    assert np.max(np.abs(res.y_true[50:] - lin.y)) < 0.01 * amplitude
    assert abs(lin.y[-1, axis] / amplitude - 1.0) < 0.05  # the servo tracks


def test_dropout_holds_last_measurement(params: TRMSParams, lqi_ndi: ControllerArtifact) -> None:
    sc = _scenario(
        3.0,
        pitch=[(0.2, 0.2)],
        dropout=[{"start_s": 1.0, "end_s": 1.5}],
        sensors={"noise_std_rad": [0.001, 0.001]},
    )
    res = simulate(Controller(lqi_ndi, params), sc)
    k0, k1 = 100, 150
    assert res.held[k0:k1].all() and not res.held[:k0].any() and not res.held[k1:].any()
    assert np.all(res.y[k0:k1] == res.y[k0 - 1])
    assert np.ptp(res.y_true[k0:k1, 0]) > 0  # the plant keeps moving meanwhile


def test_input_disturbance_is_rejected(params: TRMSParams, lqi_ndi: ControllerArtifact) -> None:
    sc = _scenario(
        40.0,
        sensors=QUIET,
        disturbance=[{"kind": "input_voltage", "start_s": 1.0, "pitch": 0.2, "yaw": 0.1}],
    )
    res = simulate(Controller(lqi_ndi, params), sc)
    assert np.max(np.abs(res.y_true[100:200])) > 1e-3  # it does push the plant
    assert np.max(np.abs(res.y_true[-100:])) < 0.1 * np.max(np.abs(res.y_true))


def test_period_mismatch_is_refused(params: TRMSParams, lqi_ndi: ControllerArtifact) -> None:
    sc = parse_scenario({"scenario": {"duration_s": 1.0, "rate_hz": 200.0}})
    with pytest.raises(ConfigError, match="period"):
        simulate(Controller(lqi_ndi, params), sc)


def test_batch_path_equals_single_runs(params: TRMSParams, lqi_ndi: ControllerArtifact) -> None:
    sc = _scenario(5.0, pitch=[(0.5, 0.2)], yaw=[(2.5, -0.4)], sensors=QUIET)
    rng = np.random.default_rng(3)
    plants = [params, params.perturbed(rng, 0.1)]
    b = simulate_batch(lqi_ndi, sc, plants)
    for i, p in enumerate(plants):
        single = simulate(Controller(lqi_ndi, params), sc, p)
        np.testing.assert_allclose(b.y_true[i], single.y_true, atol=1e-9)
        np.testing.assert_allclose(b.u[i], single.u, atol=1e-9)
    assert not b.diverged.any()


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
    sc = _scenario(6.0, pitch=[(0.5, 0.8)], sensors=QUIET)
    res = simulate(Controller(fast_servo, params), sc)
    assert res.saturated[:, 0].any()  # the pitch motor does saturate
    assert np.max(np.abs(res.y_true[:, 1])) < 1e-3


def test_antiwindup_on_the_nonlinear_plant(
    params: TRMSParams, fast_servo: ControllerArtifact
) -> None:
    """Large simultaneous steps (0.8 rad pitch, 1.6 rad yaw) that saturate both motors:
    observer anti-windup overshoots less than the plain update on both axes."""
    from trms_hil.control.artifact import AntiWindupSpec

    sc = _scenario(30.0, pitch=[(1.0, 0.8)], yaw=[(1.0, 1.6)], sensors=QUIET)
    with_aw = simulate(Controller(fast_servo, params), sc)
    without = simulate(
        Controller(fast_servo.replace(antiwindup=AntiWindupSpec(method="none")), params), sc
    )
    assert with_aw.saturated.any(axis=0).all()
    over_aw = with_aw.y_true.max(axis=0) - [0.8, 1.6]
    over_no = without.y_true.max(axis=0) - [0.8, 1.6]
    assert np.all(over_aw < over_no)
    assert over_no[1] > 0.5 and over_aw[1] < 0.1  # yaw: 75 % vs ~0 % measured
    assert np.abs(with_aw.y_true[-1] - [0.8, 1.6]).max() < 0.02


def test_variant7_truth_plant_runs(params: TRMSParams, lqi_ndi: ControllerArtifact) -> None:
    sc = _scenario(20.0, pitch=[(0.5, 0.2)], yaw=[(10.0, 0.4)])
    res = simulate(Controller(lqi_ndi, params), sc, variant=7)
    assert res.x.shape[1] == 7 and not res.diverged
    assert abs(res.y_true[-1, 0] - 0.2) < 0.02
