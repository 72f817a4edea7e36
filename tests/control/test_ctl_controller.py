"""Runtime Controller: bumpless start, saturation, held inputs, linear structure, PID."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sim.model import Plant, TRMSParams, trim
from sim.sensors import Measurement
from trms_hil.control.artifact import ControllerArtifact
from trms_hil.control.controller import Controller
from trms_hil.control.pid import PIDParams, pid_realization


def _meas(p: TRMSParams, x) -> Measurement:
    return Measurement(x[0], x[2], x[1], x[3], x[4] * p.omega1_per_tau, x[5] * p.omega2_per_tau)


def test_bumpless_start_at_trim(params: TRMSParams, lqi_ndi: ControllerArtifact) -> None:
    ctl = Controller(lqi_ndi, params)
    tr = trim(params, 0.15)
    x = tr.x0.tolist()
    plant = Plant(params)
    state = ctl.initial_state(_meas(params, x), (0.15, 0.0))
    us = []
    for _ in range(50):
        state, out = ctl.step(state, _meas(params, x), (0.15, 0.0))
        us.append(out.u)
        x = plant.step(x, out.u, 0.01, 4)
    us_a = np.array(us)
    # the first command is the trim voltage: no step at arm, and then only a slow drift
    # (the leaky integrators of the servo bleed 1e-4 per cycle)
    np.testing.assert_allclose(us_a[0], tr.u0, atol=1e-9)
    assert np.max(np.abs(np.diff(us_a, axis=0))) < 5e-4
    assert abs(x[0] - 0.15) < 1e-3
    # (with NDI a zero controller state would also start at trim: v = 0 is the trim)


def test_bumpless_start_linear_structure(
    params: TRMSParams, lqi_linear: ControllerArtifact
) -> None:
    ctl = Controller(lqi_linear, params)
    tr = trim(params, 0.15)
    m = _meas(params, tr.x0.tolist())
    state = ctl.initial_state(m, (0.15, 0.0))
    _, out = ctl.step(state, m, (0.15, 0.0))
    np.testing.assert_allclose(out.u, tr.u0, atol=1e-9)
    # a zero controller state would jump (no NDI feedforward on this route)
    naive = state.__class__(np.zeros_like(state.x), 0.0, 0.0, (0.0, 0.0))
    _, out0 = ctl.step(naive, m, (0.15, 0.0))
    assert np.max(np.abs(np.array(out0.u) - tr.u0)) > 0.1


def test_bumpless_start_reproduces_given_voltage(
    params: TRMSParams, lqi_ndi: ControllerArtifact
) -> None:
    ctl = Controller(lqi_ndi, params)
    m = _meas(params, [0.05, 0.1, 0.2, -0.1, 0.3, 0.1])
    state = ctl.initial_state(m, (0.2, 0.3), u_start=(0.8, -0.4))
    _, out = ctl.step(state, m, (0.2, 0.3))
    assert out.u == pytest.approx((0.8, -0.4), abs=1e-9)


def test_non_finite_measurement_is_held(params: TRMSParams, lqi_ndi: ControllerArtifact) -> None:
    ctl = Controller(lqi_ndi, params)
    m = _meas(params, [0.0] * 6)
    state = ctl.initial_state(m, (0.1, 0.0))
    state, out = ctl.step(state, m, (0.1, 0.0))
    bad = Measurement(math.nan, 0.0, 0.0, 0.0, 0.0, 0.0)
    state2, out2 = ctl.step(state, bad, (0.1, 0.0))
    assert out2.held and out2.u == out.u and state2 is state
    _, out3 = ctl.step(state, m, (math.inf, 0.0))
    assert out3.held


def test_missing_rotor_speed_uses_motor_model(
    params: TRMSParams, lqi_ndi: ControllerArtifact
) -> None:
    ctl = Controller(lqi_ndi, params)
    x = trim(params, 0.1).x0.tolist()
    m_full = _meas(params, x)
    m_none = Measurement(x[0], x[2], x[1], x[3], math.nan, math.nan)
    s_full = ctl.initial_state(m_full, (0.1, 0.0))
    s_none = ctl.initial_state(m_none, (0.1, 0.0))
    # at trim the motor model's default (trim rotor state) equals the measurement
    _, o_full = ctl.step(s_full, m_full, (0.1, 0.0))
    _, o_none = ctl.step(s_none, m_none, (0.1, 0.0))
    assert o_none.u == pytest.approx(o_full.u, abs=1e-9)
    assert not o_none.held


def test_saturation_flags_and_limits(params: TRMSParams, lqi_ndi: ControllerArtifact) -> None:
    ctl = Controller(lqi_ndi, params, saturation_v=2.5)
    m = _meas(params, [0.0] * 6)
    state = ctl.initial_state(m, (0.0, 0.0))
    # a huge reference step saturates within a few cycles
    sats = []
    for _ in range(200):
        state, out = ctl.step(state, m, (1.2, -1.5))
        assert abs(out.u[0]) <= 2.5 and abs(out.u[1]) <= 2.5
        sats.append(out.saturated)
        if out.saturated[0]:
            assert abs(out.u_cmd[0]) > 2.5
    assert any(s[0] for s in sats) and any(s[1] for s in sats)
    assert np.all(np.isfinite(state.x)) and np.max(np.abs(state.x)) < 1e3


def test_linear_structure_adds_u0(lqi_linear: ControllerArtifact) -> None:
    art = lqi_linear.replace(u0=(0.3, -0.1))
    ctl = Controller(art)
    m = Measurement(0.01, 0.02, 0.0, 0.0, 0.0, 0.0)
    state = ctl.initial_state(m, (0.0, 0.0), u_start=(0.3, -0.1))
    state, out = ctl.step(state, m, (0.1, 0.1))
    assert out.u_cmd == pytest.approx((out.v[0] + 0.3, out.v[1] - 0.1))


def test_pid_artifact_runs_with_back_calculation(lqi_ndi: ControllerArtifact) -> None:
    pp = py = PIDParams(1.0, 0.2, 2.0)
    A, B, C, D = pid_realization(pp, py, 0.01)
    art = lqi_ndi.replace(kind="pid", A=A, B=B, C=C, D=D, pid=(pp, py))
    ctl = Controller(art)
    m = Measurement(0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    state = ctl.initial_state(m, (0.0, 0.0))
    state, out = ctl.step(state, m, (0.2, 0.0))
    # P and setpoint weight 1 on the pitch step (kp*r) through NDI at rest: v1 = 0.2
    assert out.v == pytest.approx((0.2, 0.0), abs=1e-12)
    assert state.x.shape == (4,)
