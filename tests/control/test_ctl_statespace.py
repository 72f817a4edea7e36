"""DiscreteStateSpace: plain update vs scipy.signal.dlsim, anti-windup, bumpless start."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.signal

from trms_hil.control.statespace import DiscreteStateSpace, antiwindup_gain, spectral_radius


def _random_system(rng: np.random.Generator, n: int = 12, m: int = 4, p: int = 2):
    A = rng.standard_normal((n, n))
    A *= 0.95 / spectral_radius(A)
    return A, rng.standard_normal((n, m)), rng.standard_normal((p, n)), rng.standard_normal((p, m))


def test_step_matches_scipy_dlsim() -> None:
    rng = np.random.default_rng(3)
    A, B, C, D = _random_system(rng)
    u = rng.standard_normal((200, 4))
    x0 = rng.standard_normal(12)
    _, y_ref, x_ref = scipy.signal.dlsim((A, B, C, D, 0.01), u, x0=x0)
    ss = DiscreteStateSpace(A, B, C, D)
    x = x0
    ys = []
    for k in range(200):
        x, y = ss.step(x, u[k])
        ys.append(y)
    np.testing.assert_allclose(np.array(ys), y_ref, rtol=1e-10, atol=1e-10)
    # dlsim returns x[k] for k < N; ours is x[N] at the end: compare one step before
    assert np.allclose(x, A @ x_ref[-1] + B @ u[-1])


def test_step_returns_fresh_arrays() -> None:
    rng = np.random.default_rng(4)
    ss = DiscreteStateSpace(*_random_system(rng, 4))
    x1, _y1 = ss.step(np.ones(4), np.ones(4))
    keep = x1.copy()
    ss.step(np.zeros(4), np.zeros(4))
    assert np.array_equal(x1, keep)


def test_output_and_update_equal_step_without_saturation() -> None:
    rng = np.random.default_rng(5)
    A, B, C, D = _random_system(rng)
    L = antiwindup_gain(A, C)
    ss = DiscreteStateSpace(A, B, C, D, L)
    x = rng.standard_normal(12)
    e = rng.standard_normal(4)
    u = ss.output(x, e).copy()
    x_aw = ss.update(x, e, u)
    x_plain, y_plain = ss.step(x, e)
    np.testing.assert_allclose(u, y_plain, rtol=1e-12)
    np.testing.assert_allclose(x_aw, x_plain, rtol=1e-9, atol=1e-12)


def test_antiwindup_gain_is_stabilizing_for_integrating_controller() -> None:
    # two near-integrators (as an H∞ controller with Wp(0) large has) plus a filter
    A = np.diag([1.0 - 1e-5, 1.0 - 1e-5, 0.5])
    C = np.array([[1.0, 0.0, 1.0], [0.0, 1.0, 0.0]])
    L = antiwindup_gain(A, C)
    assert spectral_radius(A - L @ C) < 0.99


def test_antiwindup_gain_rejects_bad_weights() -> None:
    with pytest.raises(ValueError, match="must be > 0"):
        antiwindup_gain(np.eye(2) * 0.5, np.eye(2), q=0.0)


def _pi_controller():
    """A discrete PI (leaky integrator) e=[r, y] -> u, Ts = 0.01."""
    Ts, ki, kp = 0.01, 2.0, 1.0
    A = np.array([[1.0 - 1e-6]])
    B = np.array([[ki * Ts, -ki * Ts]])
    C = np.array([[1.0]])
    D = np.array([[kp, -kp]])
    return A, B, C, D


def _run_saturated_loop(ss: DiscreteStateSpace, n: int = 3000, limit: float = 0.5):
    """PI on the integrator plant y+ = y + 0.01 u with |u| <= limit; r = 1 for 15 s then 0."""
    x = np.zeros(1)
    y = 0.0
    ys, xs = [], []
    for k in range(n):
        r = 1.0 if k < 1500 else 0.0
        # plant pinned: during the first 15 s a stiff load keeps y at 0 (long saturation)
        e = np.array([r, y])
        u = ss.output(x, e).copy()
        u_sat = np.clip(u, -limit, limit)
        x = ss.update(x, e, u_sat)
        if k >= 1500:
            y = y + 0.01 * float(u_sat[0])
        ys.append(y)
        xs.append(float(x[0]))
    return np.array(ys), np.array(xs)


def test_antiwindup_bounds_state_and_recovers_faster() -> None:
    A, B, C, D = _pi_controller()
    with_aw = DiscreteStateSpace(A, B, C, D, antiwindup_gain(A, C))
    without = DiscreteStateSpace(A, B, C, D)
    y_aw, x_aw = _run_saturated_loop(with_aw)
    y_no, x_no = _run_saturated_loop(without)
    # 15 s of saturation: the plain integrator winds up to ki*t = 30, anti-windup stays
    # within a few times the limit
    assert np.max(np.abs(x_no)) > 25.0
    assert np.max(np.abs(x_aw)) < 2.0
    # after the reference returns to 0 (y starts at 0), the wound-up controller drives y
    # far away; the conditioned one barely moves it
    assert np.max(np.abs(y_no[1500:])) > 5 * np.max(np.abs(y_aw[1500:]))


def test_bumpless_state_reproduces_target_output() -> None:
    rng = np.random.default_rng(6)
    A, B, C, D = _random_system(rng)
    ss = DiscreteStateSpace(A, B, C, D)
    e = rng.standard_normal(4)
    start = ss.bumpless_state(e, [0.3, -0.2])
    np.testing.assert_allclose(C @ start.x + D @ e, [0.3, -0.2], atol=1e-10)
    # a stable A: the steady state exists; min-residual state is close to it
    assert start.residual < np.linalg.norm(B @ e) + 1e-9


def test_static_gain_controller() -> None:
    ss = DiscreteStateSpace(np.zeros((0, 0)), np.zeros((0, 4)), np.zeros((2, 0)), np.ones((2, 4)))
    x, y = ss.step(np.zeros(0), np.array([1.0, 2.0, 3.0, 4.0]))
    assert x.shape == (0,)
    np.testing.assert_allclose(y, [10.0, 10.0])
