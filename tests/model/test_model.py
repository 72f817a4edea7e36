"""The nonlinear TRMS model: linearization, RK4 accuracy, batching, trim, pendulum period."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sim.model import (
    BatchPlant,
    Plant,
    TRMSParams,
    inverse_thrust,
    jacobians,
    linearize,
    thrust_moment,
    trim,
)

# The paper's Eq. 20 evaluated by hand with the corrected Table 2 of MODEL.md
# (b2 = 0.09, T11 = 1.1, kc = -0.2): -Mg/I1 = -4.7059, -B1θ/I1 = -0.0882, b1/I1 = 1.3588,
# -B1φ/I2 = -5, -1.75·kc·b1/I2 = 1.6170, b2/I2 = 4.5, -T10/T11 = -0.9091, -T20/T21 = -1.
A_EQ20 = np.array(
    [
        [0, 1, 0, 0, 0, 0],
        [-4.7059, -0.0882, 0, 0, 1.3588, 0],
        [0, 0, 0, 1, 0, 0],
        [0, 0, 0, -5, 1.6170, 4.5],
        [0, 0, 0, 0, -0.9091, 0],
        [0, 0, 0, 0, 0, -1],
    ]
)
B_EQ21 = np.array([[0, 0], [0, 0], [0, 0], [0, 0], [1, 0], [0, 0.8]])

# The paper's Eq. 25 as printed, row by row (strings keep the printed precision).
EQ25 = [
    "1 0 0 0 0 0",
    "0 0 1 0 0 0",
    "0 1 0 0 0 0",
    "0 0 0 1 0 0",
    "-4.7059 -0.0882 0 1.3588 0 0",
    "0 0 0 -5 1.6170 4.5",
    "0.4151 -4.6534 0 0 -1.3543 0",
    "0 0 0 25 -9.5532 -27",
    "22.1089 0.8294 0 0 -8.6574 0",
    "0 0 0 -125 49.1258 139",
    "-3.9032 22.0356 0 0 5.8103 0",
    "0 0 0 663 -246 -702",
]
# Entries of Eq. 25 that are typos in the paper (row, column), with the consistent value:
EQ25_TYPOS = {
    (4, 3): 0.0,  # 1.3588 printed in the φ̇ column; it belongs to τ1 (column 4), see A[1, 4]
    (4, 4): 1.3588,
    (6, 1): -4.6981,  # printed -4.6534; CA² = row(A²) gives (-Mg/I1) + (B1θ/I1)² = -4.6981
    (8, 4): -5.1519,  # printed -8.6574; inconsistent with the other rows of the same model
    (11, 3): 625.0,  # printed 663; (-B1φ/I2)^4 = 625
}


def _printed_tolerance(text: str) -> float:
    """Half a unit of the last printed digit, or 1 for integers (printed truncated)."""
    if "." not in text:
        return 1.0
    return 0.5 * 10.0 ** -len(text.split(".")[1])


def test_linearization_at_origin_matches_eq20_21():
    lin = linearize(TRMSParams(), 0.0, 0.0)
    np.testing.assert_allclose(lin.A, A_EQ20, atol=6e-5)
    np.testing.assert_allclose(lin.B, B_EQ21, atol=1e-12)
    np.testing.assert_array_equal(lin.C, [[1, 0, 0, 0, 0, 0], [0, 0, 1, 0, 0, 0]])
    np.testing.assert_array_equal(lin.D, np.zeros((2, 2)))
    np.testing.assert_allclose(lin.u0, [0.0, 0.0], atol=1e-15)


def test_table2_as_printed_does_not_reproduce_eq25():
    """The motivation for the corrections: Table 2's b2 = 0.9 gives 45, not 4.5."""
    lin = linearize(TRMSParams(b2=0.9, kc=2.0, T11=1.0))
    assert lin.A[3, 5] == pytest.approx(45.0)
    assert lin.A[3, 4] != pytest.approx(1.6170, abs=0.01)


def test_observability_matrix_reproduces_eq25_except_typos():
    lin = linearize()
    O = np.vstack([lin.C @ np.linalg.matrix_power(lin.A, k) for k in range(6)])
    # Eq. 25 interleaves the outputs: rows C0, C1, (C0 A), (C1 A), ...
    assert O.shape == (12, 6)
    for i, row in enumerate(EQ25):
        for j, text in enumerate(row.split()):
            if (i, j) in EQ25_TYPOS:
                assert O[i, j] == pytest.approx(EQ25_TYPOS[(i, j)], abs=1e-3)
                assert abs(O[i, j] - float(text)) > 0.01, "a listed typo now matches"
                continue
            tol = _printed_tolerance(text) + 1e-3 * abs(float(text))
            assert abs(O[i, j] - float(text)) <= tol, (i, j, O[i, j], text)
    assert np.linalg.matrix_rank(O) == 6


def test_controllability_and_poles():
    lin = linearize()
    Cc = np.hstack([np.linalg.matrix_power(lin.A, k) @ lin.B for k in range(6)])
    assert np.linalg.matrix_rank(Cc) == 6
    poles = np.sort_complex(np.linalg.eigvals(lin.A))
    expected = np.sort_complex(np.array([-0.0441 + 2.1689j, -0.0441 - 2.1689j, 0, -5, -0.9091, -1]))
    np.testing.assert_allclose(poles, expected, atol=2e-4)


@pytest.mark.parametrize("variant", [6, 7])
@pytest.mark.parametrize("theta0", [0.0, 0.3, -0.5])
def test_analytic_jacobian_equals_central_differences(variant, theta0):
    p = TRMSParams()
    rng = np.random.default_rng(42)
    plant = Plant(p, variant)
    x = trim(p, theta0, 0.1, variant).x0.copy()
    # away from zero rates (Coulomb friction is not differentiable there) and with spin
    x[1] += 0.3
    x[3] += 0.4
    x[4] += rng.uniform(-0.5, 0.5)
    x[5] += rng.uniform(-0.5, 0.5)
    u = np.array([0.7, -0.4])
    A, B = jacobians(p, x.tolist(), u.tolist(), variant)
    eps = 1e-6
    A_fd = np.zeros_like(A)
    for j in range(variant):
        dx = np.zeros(variant)
        dx[j] = eps
        A_fd[:, j] = (np.array(plant.deriv(x + dx, u)) - np.array(plant.deriv(x - dx, u))) / (2 * eps)
    B_fd = np.zeros_like(B)
    for j in range(2):
        du = np.zeros(2)
        du[j] = eps
        B_fd[:, j] = (np.array(plant.deriv(x, u + du)) - np.array(plant.deriv(x, u - du))) / (2 * eps)
    np.testing.assert_allclose(A, A_fd, atol=1e-6, rtol=1e-6)
    np.testing.assert_allclose(B, B_fd, atol=1e-8)


@pytest.mark.parametrize("variant", [6, 7])
@pytest.mark.parametrize("theta0", [0.0, 0.2, -0.35, 0.9])
def test_trim_is_an_equilibrium(variant, theta0):
    p = TRMSParams()
    tr = trim(p, theta0, 0.5, variant)
    f = Plant(p, variant).deriv(tr.x0.tolist(), tr.u0.tolist())
    np.testing.assert_allclose(f, 0.0, atol=1e-12)
    # and it stays there when simulated for 2 s
    plant = Plant(p, variant)
    x = tr.x0.tolist()
    for _ in range(200):
        x = plant.step(x, tr.u0.tolist(), 0.01)
    np.testing.assert_allclose(x, tr.x0, atol=1e-9)


def test_trim_outside_range_is_refused():
    from sim.errors import ConfigError

    with pytest.raises(ConfigError, match="outside"):
        trim(TRMSParams(), 1.7)


def test_inverse_thrust_is_the_inverse():
    for a, b in ((0.0135, 0.0924), (0.02, 0.09), (0.0, 0.09)):
        for tau in (-2.3, -0.4, 0.0, 1e-9, 0.7, 3.1):
            assert inverse_thrust(a, b, thrust_moment(a, b, tau)) == pytest.approx(tau, abs=1e-12)


def _simulate(plant, dt, t_end, u=(0.9, -0.6)):
    x = [0.1, 0.0, 0.0, 0.2, 0.3, -0.2] + ([0.0] if plant.n_states == 7 else [])
    for _ in range(int(round(t_end / dt))):
        x = plant.step(x, u, dt)
    return np.array(x)


@pytest.mark.parametrize("variant", [6])
def test_rk4_global_error_falls_16x_when_step_halves(variant):
    plant = Plant(TRMSParams(), variant)
    t_end = 4.0
    ref = _simulate(plant, 0.0025, t_end)
    e1 = np.linalg.norm(_simulate(plant, 0.08, t_end) - ref)
    e2 = np.linalg.norm(_simulate(plant, 0.04, t_end) - ref)
    ratio = e1 / e2
    assert 12.0 < ratio < 20.0, ratio  # 2**4 = 16 for a fourth-order method


def test_substeps_equal_smaller_steps():
    plant = Plant()
    x = [0.1, 0.2, 0.0, 0.1, 0.5, 0.3]
    a = plant.step(x, (1.0, 0.5), 0.01, substeps=4)
    b = x
    for _ in range(4):
        b = plant.step(b, (1.0, 0.5), 0.0025)
    np.testing.assert_allclose(a, b, rtol=0, atol=1e-15)


def test_inlined_rk4_equals_generic_rk4():
    """The hot-path variant-6 step equals RK4 written over Plant.deriv."""
    plant = Plant()
    x = [0.1, 0.2, 0.05, 0.1, 0.5, 0.3]
    u = (1.0, 0.5)
    d = (0.01, -0.02)
    h = 0.01
    f = plant.deriv
    k1 = f(x, u, d)
    k2 = f([a + 0.5 * h * b for a, b in zip(x, k1)], u, d)
    k3 = f([a + 0.5 * h * b for a, b in zip(x, k2)], u, d)
    k4 = f([a + h * b for a, b in zip(x, k3)], u, d)
    expect = [a + h / 6 * (b + 2 * c + 2 * e + g) for a, b, c, e, g in zip(x, k1, k2, k3, k4)]
    np.testing.assert_allclose(plant.step(x, u, h, dist_torque=d), expect, rtol=1e-14, atol=1e-15)


@pytest.mark.parametrize("variant", [6, 7])
def test_batched_step_equals_n_single_steps(variant):
    rng = np.random.default_rng(5)
    params = [TRMSParams().perturbed(rng, 0.1) for _ in range(7)]
    X = rng.uniform(-0.5, 0.5, size=(7, variant))
    U = rng.uniform(-2.5, 2.5, size=(7, 2))
    Dt = rng.uniform(-0.01, 0.01, size=(7, 2))
    batch = BatchPlant(params, variant).step(X, U, 0.01, substeps=3, dist_torque=Dt)
    for i, p in enumerate(params):
        single = Plant(p, variant).step(X[i].tolist(), U[i].tolist(), 0.01, 3, Dt[i].tolist())
        np.testing.assert_allclose(batch[i], single, rtol=1e-12, atol=1e-14)


def test_batch_rejects_wrong_shapes():
    with pytest.raises(ValueError, match="expected X"):
        BatchPlant([TRMSParams()] * 2).step(np.zeros((3, 6)), np.zeros((3, 2)), 0.01)


def test_small_free_pitch_oscillation_has_the_linear_mode_period():
    """Released from 0.02 rad with the rotors off, pitch swings with the linear pitch mode:
    imag(eig) = 2.1689 rad/s, period 2π/2.1689 = 2.897 s."""
    lin = linearize()
    wd = max(abs(np.linalg.eigvals(lin.A).imag))
    period_lin = 2 * math.pi / wd
    plant = Plant()
    x = [0.02, 0.0, 0.0, 0.0, 0.0, 0.0]
    dt = 0.001
    crossings = []
    prev = x[0]
    for k in range(1, 12001):
        x = plant.step(x, (0.0, 0.0), dt)
        if prev < 0.0 <= x[0]:  # upward zero crossing, interpolated
            crossings.append((k - 1 + prev / (prev - x[0])) * dt)
        prev = x[0]
    periods = np.diff(crossings)
    assert len(periods) >= 3
    assert period_lin == pytest.approx(2.897, abs=0.002)
    np.testing.assert_allclose(periods, period_lin, rtol=2e-3)


def test_thrust_reverses_with_the_rotor():
    """tau*|tau| (not tau**2): a reversed rotor pushes the other way."""
    p = TRMSParams()
    assert thrust_moment(p.a1, p.b1, -1.0) == pytest.approx(-thrust_moment(p.a1, p.b1, 1.0))


def test_variant7_reaction_torque_lead_lag():
    """A step of main-rotor moment: the 7-state reaction torque starts at kc·T0/Tp·M1
    (same as variant 6) and settles at kc·M1 (unit DC gain of the lead-lag)."""
    p = TRMSParams()
    m1 = p.b1 * 1.0 + p.a1  # tau1 = 1
    x7 = [0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0]
    f7 = Plant(p, 7).deriv(x7, (0.0, 0.0))
    f6 = Plant(p, 6).deriv(x7[:6], (0.0, 0.0))
    assert f7[3] == pytest.approx(f6[3])
    assert f6[3] == pytest.approx(-1.75 * p.kc * m1 / p.I2)
    x7s = [0.0, 0.0, 0.0, 0.0, 1.0, 0.0, m1]
    assert Plant(p, 7).deriv(x7s, (0.0, 0.0))[3] == pytest.approx(-p.kc * m1 / p.I2)
