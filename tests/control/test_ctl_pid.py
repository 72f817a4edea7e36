"""PID: step response, realization equivalence, back-calculation, bumpless start."""

from __future__ import annotations

import math

import numpy as np
import pytest

from trms_hil.control.pid import PID, PIDParams, PIDState, pid_realization
from trms_hil.control.statespace import DiscreteStateSpace

TS = 0.01


def _first_order_loop(pid: PID, n: int, limit: float = math.inf, r: float = 1.0):
    """PID on y' = (-y + u)/0.5, exact ZOH at TS; returns y and u histories."""
    a = math.exp(-TS / 0.5)
    y, s = 0.0, PIDState()
    ys, us = [], []
    for _ in range(n):
        st = pid.step(s, r, y, limit)
        s = st.state
        y = a * y + (1 - a) * st.u
        ys.append(y)
        us.append(st.u)
    return np.array(ys), np.array(us), s


def test_pid_step_response_reaches_setpoint_without_overshoot() -> None:
    pid = PID(PIDParams(kp=2.0, ki=4.0, kd=0.05, tf_s=0.02), TS)
    y, _u, _ = _first_order_loop(pid, 1000)
    assert y[-1] == pytest.approx(1.0, abs=1e-3)  # integral action: no steady-state error
    assert np.max(y) < 1.05
    k90 = int(np.argmax(y >= 0.9))
    assert 0 < k90 * TS < 2.0


def test_pid_matches_its_state_space_realization() -> None:
    pp = PIDParams(kp=1.5, ki=0.7, kd=0.3, tf_s=0.05, setpoint_weight=0.6)
    py = PIDParams(kp=0.8, ki=0.2, kd=0.1, tf_s=0.1)
    A, B, C, D = pid_realization(pp, py, TS)
    ss = DiscreteStateSpace(A, B, C, D)
    cp, cy = PID(pp, TS), PID(py, TS)
    rng = np.random.default_rng(0)
    x = np.zeros(4)
    sp, sy = PIDState(), PIDState()
    for _ in range(300):
        e = rng.standard_normal(4)
        up = cp.output(sp, e[0], e[2])
        uy = cy.output(sy, e[1], e[3])
        sp = cp.update(sp, e[0], e[2], up, up)
        sy = cy.update(sy, e[1], e[3], uy, uy)
        x, u = ss.step(x, e)
        assert u == pytest.approx([up, uy], rel=1e-9, abs=1e-12)


def test_back_calculation_limits_windup_and_overshoot() -> None:
    strong = PID(PIDParams(kp=1.0, ki=5.0, tt_s=0.05), TS)
    weak = PID(PIDParams(kp=1.0, ki=5.0, tt_s=1e6), TS)  # effectively no anti-windup
    y_s, _, _s_s = _first_order_loop(strong, 1500, limit=1.2)
    y_w, _, _s_w = _first_order_loop(weak, 1500, limit=1.2)
    assert np.max(y_w) > np.max(y_s) + 0.02
    assert y_s[-1] == pytest.approx(1.0, abs=1e-3) and y_w[-1] == pytest.approx(1.0, abs=1e-3)


def test_bumpless_initial_state() -> None:
    pid = PID(PIDParams(kp=2.0, ki=1.0, kd=0.5, tf_s=0.05), TS)
    s = pid.initial_state(r=0.3, y=0.25, u_target=0.7)
    assert pid.output(s, 0.3, 0.25) == pytest.approx(0.7)
    s2 = pid.update(s, 0.3, 0.25, 0.7, 0.7)
    # derivative filter at rest: only the small integral increment changes the output
    assert pid.output(s2, 0.3, 0.25) == pytest.approx(0.7 + 1.0 * TS * 0.05)


def test_pid_params_validation() -> None:
    with pytest.raises(ValueError, match="finite"):
        PIDParams(kp=math.nan, ki=0.0)
    with pytest.raises(ValueError, match=">= 0"):
        PIDParams(kp=1.0, ki=-1.0)
    with pytest.raises(ValueError, match="> 0"):
        PIDParams(kp=1.0, ki=1.0, tf_s=0.0)
