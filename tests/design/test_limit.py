"""The minimum-time settling bound (trms_hil.design.limit).

Golden value: 0.94 s for the scenario's 0.2 rad pitch step under ±2.5 V on the nominal
6-state plant at Ts = 10 ms, computed independently for issue 10 ("settles a 0.2 rad
pitch step in about 0.94 s") and reproduced here; the returned input is re-simulated on
the nonlinear plant and measured with trms_hil.metrics.
"""

from __future__ import annotations

import numpy as np
import pytest

from sim.model import Plant, TRMSParams, linearize
from trms_hil.design import limit as L


@pytest.fixture(scope="module")
def pitch() -> L.MinimumTime:
    return L.minimum_time_settling("pitch")


def test_pitch_bound_reproduces_issue_10(pitch: L.MinimumTime) -> None:
    assert pitch.settling_time_s == pytest.approx(0.94, abs=1e-9)
    assert pitch.verified_settling_time_s == pytest.approx(pitch.settling_time_s, abs=1e-9)
    assert pitch.infeasible_below
    # the nonlinear rotors have more thrust than their linearization at the origin
    assert pitch.linear_settling_time_s == pytest.approx(0.97, abs=1e-9)


def test_pitch_input_is_admissible_and_reproduces_the_trajectory(pitch: L.MinimumTime) -> None:
    assert np.max(np.abs(pitch.u)) <= 2.5 + 1e-12
    plant = Plant(TRMSParams(), 6)
    x = [0.0] * 6
    for k in range(len(pitch.u)):
        x = plant.step(x, tuple(pitch.u[k]), 0.01, 4)
        np.testing.assert_allclose(x, pitch.x[k + 1], atol=1e-12)
    K = round(pitch.settling_time_s / 0.01)
    assert np.all(np.abs(pitch.x[K:, 0] - 0.2) < 0.02 * 0.2)
    assert np.abs(pitch.x[K - 1, 0] - 0.2) >= 0.02 * 0.2 * 0.99  # it enters the band at K
    assert abs(pitch.x[-1, 1]) < 1e-6 and abs(pitch.x[-1, 3]) < 1e-6  # at rest


def test_linear_lp_is_a_certificate_on_the_linearization() -> None:
    """At K_lin − 1 the LP on the linearization at the origin has no admissible input (its
    least violation is positive), at K_lin it has one."""
    lin = linearize(TRMSParams())
    x_rest = L._linear_rest(lin.A, lin.B, 0, 0.2)
    assert x_rest[4] == pytest.approx(TRMSParams().Mg * 0.2 / TRMSParams().b1)  # Mg·θ = b1·τ1
    out = []
    for K in (96, 97):
        pr = L._Problem("pitch", 0.2, 2.5, 0.01, 0.02, TRMSParams(), 6, 4, K + 100)
        pr.jacobians = L._linear_jacobians(lin.A, lin.B, 0.01, pr.N)  # type: ignore[method-assign]
        pr.x_end = x_rest
        u0 = np.zeros((pr.N, 2))
        st = pr.lp_step(L._linear_sim(lin.A, lin.B, 0.01, u0, pr.x0), u0, K, 5.0)
        assert st is not None
        out.append(st[1])
    assert out[0] > 1e-6 and out[1] <= 1e-9


def test_bad_axis() -> None:
    with pytest.raises(ValueError, match="axis"):
        L.minimum_time_settling("roll")


def test_yaw_bound_with_pitch_held() -> None:
    """Yaw 0.4 rad with pitch within the spec's 0.02 rad coupling limit: 0.97 s (issue 10's
    figure, reproduced); the input is admissible, the nonlinear re-simulation settles at
    the same instant, pitch never leaves its band, and the LP on the linearization needs
    longer (1.02 s) than the nonlinear rotors."""
    r = L.minimum_time_settling("yaw", 0.4, 2.5, other_band_rad=0.02)
    assert r.settling_time_s == pytest.approx(0.97, abs=1e-9)
    assert r.verified_settling_time_s == pytest.approx(r.settling_time_s, abs=1e-9)
    assert r.linear_settling_time_s == pytest.approx(1.02, abs=1e-9)
    assert np.max(np.abs(r.u)) <= 2.5 + 1e-12
    assert np.max(np.abs(r.x[:, 0])) <= 0.02 + 1e-9
    plant = Plant(TRMSParams(), 6)
    x = [0.0] * 6
    for k in range(len(r.u)):
        x = plant.step(x, tuple(r.u[k]), 0.01, 4)
    np.testing.assert_allclose(x, r.x[-1], atol=1e-12)
