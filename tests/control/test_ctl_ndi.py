"""NDI: exact cancellation on the nominal plant (derivative check), guard, design models."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from sim.model import Plant, TRMSParams, linearize
from trms_hil.control.ndi import (
    NDI,
    design_coordinates,
    guarded_inverse,
    linear_design_model,
    ndi_design_model,
)

finite = st.floats(-1.0, 1.0)


def _compensated_derivative_error(p: TRMSParams, x: np.ndarray, v: np.ndarray) -> float:
    """|d/dt T(x) - (A_d T(x) + B_d v)| with u = NDI(x, v) on the nominal plant.

    d/dt T(x) is the directional derivative of the design coordinates along the plant's
    vector field, by a central difference (step 1e-7). Returned relative to
    ``1 + |dx|^2``: across the kink of ``tau*|tau|`` at tau = 0 the central difference is
    off by ``(a/b)*h*tau_dot^2`` (~1e-8 * tau_dot^2), everywhere else by rounding.
    """
    ndi = NDI(p)
    o = ndi.voltages(x[0], x[1], x[3], x[4], x[5], v[0], v[1])
    xd = np.array(Plant(p, 6).deriv(x.tolist(), [o.u1, o.u2]))
    h = 1e-7
    zd = (design_coordinates(p, x + h * xd) - design_coordinates(p, x - h * xd)) / (2 * h)
    dm = ndi_design_model(p)
    err = np.max(np.abs(zd - (dm.A @ design_coordinates(p, x) + dm.B @ v)))
    return float(err / (1.0 + xd @ xd))


@settings(max_examples=60, deadline=None)
@given(
    th=st.floats(-1.2, 1.2),
    thd=st.floats(-2.0, 2.0),
    phd=st.floats(-3.0, 3.0),
    t1=st.floats(-1.5, 1.5),
    t2=st.floats(-1.5, 1.5),
    v1=st.floats(-3.0, 3.0),
    v2=st.floats(-3.0, 3.0),
)
def test_ndi_compensated_plant_equals_design_model(th, thd, phd, t1, t2, v1, v2) -> None:
    p = TRMSParams()
    x = np.array([th, thd, 0.3, phd, t1, t2])
    assert _compensated_derivative_error(p, x, np.array([v1, v2])) < 1e-6


def test_ndi_exact_for_other_parameter_sets() -> None:
    rng = np.random.default_rng(0)
    for _ in range(5):
        p = TRMSParams().perturbed(rng, 0.3)
        x = rng.uniform(-1, 1, 6)
        assert _compensated_derivative_error(p, x, rng.uniform(-2, 2, 2)) < 1e-7


def test_without_ndi_the_plant_is_not_the_design_model() -> None:
    # the same check with u = v fails: the test above can fail
    p = TRMSParams()
    x = np.array([0.4, 0.2, 0.0, 1.0, 0.5, 0.2])
    v = np.array([0.5, 0.5])
    xd = np.array(Plant(p, 6).deriv(x.tolist(), v.tolist()))
    h = 1e-6
    zd = (design_coordinates(p, x + h * xd) - design_coordinates(p, x - h * xd)) / (2 * h)
    dm = ndi_design_model(p)
    assert np.max(np.abs(zd - (dm.A @ design_coordinates(p, x) + dm.B @ v))) > 0.1


@given(
    th=st.floats(-1.2, 1.2),
    thd=finite,
    phd=finite,
    t1=finite,
    t2=finite,
    v1=st.floats(-3.0, 3.0),
    v2=st.floats(-3.0, 3.0),
)
def test_realized_v_inverts_voltages(th, thd, phd, t1, t2, v1, v2) -> None:
    ndi = NDI()
    o = ndi.voltages(th, thd, phd, t1, t2, v1, v2)
    assert not o.guarded
    vr = ndi.realized_v(th, thd, phd, t1, t2, o.u1, o.u2)
    assert vr == pytest.approx((v1, v2), abs=1e-9)


def test_design_model_is_linearization_without_gravity_and_reaction_coupling() -> None:
    p = TRMSParams()
    lin = linearize(p)
    dm = ndi_design_model(p)
    expected = lin.A.copy()
    expected[1, 0] = 0.0
    expected[3, 4] = 0.0
    np.testing.assert_allclose(dm.A, expected, atol=1e-12)
    np.testing.assert_allclose(dm.B, lin.B)
    np.testing.assert_allclose(dm.C, lin.C)
    # MODEL.md's printed entries: b1/I1 = 1.3588, b2/I2 = 4.5
    assert dm.A[1, 4] == pytest.approx(1.3588, abs=1e-4)
    assert dm.A[3, 5] == pytest.approx(4.5)
    plain = linear_design_model(p)
    np.testing.assert_allclose(plain.A, lin.A)
    assert plain.u0.tolist() == [0.0, 0.0]


def test_guarded_inverse_properties() -> None:
    eps = 0.1
    ds = np.linspace(-0.3, 0.3, 6001)
    vals = np.array([guarded_inverse(float(d), eps) if d != 0 else 0.0 for d in ds])
    assert np.all(np.isfinite(vals))
    assert np.max(np.abs(vals)) <= 1.09 / eps + 1e-9
    assert guarded_inverse(0.0, eps) == 0.0
    assert guarded_inverse(0.2, eps) == 1.0 / 0.2  # exact outside the guard band
    # continuity at the band edge
    assert guarded_inverse(eps * (1 - 1e-9), eps) == pytest.approx(1.0 / eps, rel=1e-6)
    # odd
    assert guarded_inverse(-0.05, eps) == -guarded_inverse(0.05, eps)


def test_guard_engaged_near_gyroscopic_singularity_gives_finite_bounded_output() -> None:
    p = TRMSParams()
    ndi = NDI(p)
    th = 0.1
    phd_sing = 1.0 / (p.kgy * math.cos(th))  # g = 1 - kgy cos(th) phd = 0
    outs = []
    for phd in np.linspace(phd_sing - 1.0, phd_sing + 1.0, 201):
        o = ndi.voltages(th, 0.0, float(phd), 0.2, 0.0, 1.0, 0.0)
        outs.append((o.u1, o.scale1, o.guarded))
    u1 = np.array([o[0] for o in outs])
    scale = np.array([o[1] for o in outs])
    assert np.all(np.isfinite(u1))
    assert any(o[2] for o in outs)
    assert np.min(scale) == pytest.approx(0.0, abs=1e-6)  # passes through the singularity
    assert np.all(scale <= 1.09)
    # smooth: no jump larger than a small fraction of the range between neighbours
    assert np.max(np.abs(np.diff(u1))) < 0.2 * (np.max(u1) - np.min(u1)) + 1e-9
    # the unguarded formula would blow up right next to the singularity
    g = 1e-6
    o = ndi.voltages(th, 0.0, (1.0 - g) / (p.kgy * math.cos(th)), 0.2, 0.0, 1.0, 0.0)
    assert math.isfinite(o.u1) and abs(o.u1) < 1e3


def test_guard_for_zero_thrust_slope() -> None:
    # a model whose linear thrust coefficient is tiny (the paper's tau^2 map): slope 0 at tau=0
    p = TRMSParams().replace(b1=1e-6)
    ndi = NDI(p, guard_fraction=0.25)
    o = ndi.voltages(0.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0)
    assert o.guarded and math.isfinite(o.u1) and math.isfinite(o.u2)


def test_batch_equals_scalar() -> None:
    rng = np.random.default_rng(1)
    ndi = NDI()
    S = rng.uniform(-1, 1, (7, 50))
    u1, u2 = ndi.voltages_batch(*S)
    vr1, vr2 = ndi.realized_v_batch(*S[:5], u1, u2)
    for i in range(50):
        o = ndi.voltages(*S[:, i])
        assert (u1[i], u2[i]) == pytest.approx((o.u1, o.u2), rel=1e-12, abs=1e-12)
    np.testing.assert_allclose(vr1, S[5], atol=1e-9)
    np.testing.assert_allclose(vr2, S[6], atol=1e-9)


def test_predict_rotors_matches_plant_motor_lag() -> None:
    p = TRMSParams()
    ndi = NDI(p)
    x = [0.0, 0.0, 0.0, 0.0, 0.3, -0.2]
    xn = Plant(p, 6).step(x, (1.0, -0.5), 0.01, substeps=10)
    t1, t2 = ndi.predict_rotors(0.3, -0.2, 1.0, -0.5, 0.01)
    assert (t1, t2) == pytest.approx((xn[4], xn[5]), rel=1e-9)


def test_saturation_aware_decoupling_keeps_yaw_exact_when_pitch_saturates() -> None:
    """u1 clipped to the limit: the yaw design coordinate still follows v2 exactly."""
    p = TRMSParams()
    ndi = NDI(p)
    x = np.array([0.1, 0.2, 0.0, 0.3, 0.4, -0.1])
    v = np.array([6.0, 0.7])  # v1 far beyond what 2.5 V can deliver
    o = ndi.voltages(x[0], x[1], x[3], x[4], x[5], v[0], v[1], limit=2.5)
    assert o.u1 > 2.5
    u = [2.5, o.u2]
    xd = np.array(Plant(p, 6).deriv(x.tolist(), u))
    h = 1e-7
    zd = (design_coordinates(p, x + h * xd) - design_coordinates(p, x - h * xd)) / (2 * h)
    dm = ndi_design_model(p)
    z = design_coordinates(p, x)
    assert zd[5] == pytest.approx((dm.A @ z + dm.B @ v)[5], abs=1e-6)  # yaw: exact
    # and the realized v2 is v2 (anti-windup leaves the yaw controller alone)
    vr = ndi.realized_v(x[0], x[1], x[3], x[4], x[5], *u)
    assert vr[1] == pytest.approx(v[1], abs=1e-9) and vr[0] < v[0] - 1.0
    # without the limit the yaw compensation assumes the unsaturated u1: wrong
    o_naive = ndi.voltages(x[0], x[1], x[3], x[4], x[5], v[0], v[1])
    vr_naive = ndi.realized_v(x[0], x[1], x[3], x[4], x[5], 2.5, o_naive.u2)
    assert abs(vr_naive[1] - v[1]) > 0.1
