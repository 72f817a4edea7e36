"""The shipped baselines (loop shaping, mixed sensitivity, PID) have the robustness every
controller must have (docs/baselines.md): stable over the ±10 % box and a simultaneous disk
margin α >= 0.4 at the motors and at the sensors on the loop the runtime closes.

The disk margin is checked independently of the μ computation that produced it: complex
gains on the disk it guarantees, (1 + δ/2)/(1 − δ/2) with |δ| = 0.95·α, are put on both
motor voltages at once (``u_p = F·u_c``) and the perturbed closed loop's eigenvalues are
computed directly. The delay margin likewise: the loop is re-sampled with the delay
injected just inside and just outside it."""

from __future__ import annotations

import cmath
import math
from pathlib import Path

import numpy as np
import pytest

from trms_hil.control.artifact import load_artifact
from trms_hil.design.margins import box_stability, robustness, runtime_loop

CONTROLLERS = Path(__file__).resolve().parents[2] / "trms_hil" / "controllers"
BASELINES = ("lsc", "mixsyn", "pid")


@pytest.fixture(scope="module", params=BASELINES)
def shipped(request: pytest.FixtureRequest) -> tuple[str, object, object]:
    art = load_artifact(CONTROLLERS / f"{request.param}.json", expected_Ts=0.01)
    return request.param, art, robustness(art)


def _perturbed_radius(art: object, f: tuple[complex, complex]) -> float:
    loop = runtime_loop(art)
    c = loop.closed
    B_du = c.B[:, 2:4]
    C_uc = c.C[4:6]
    assert np.all(c.D[4:6, 2:4] == 0)  # u_c does not feed through from d_u
    F = np.diag(np.asarray(f, dtype=complex)) - np.eye(2)
    return float(np.max(np.abs(np.linalg.eigvals(c.A + B_du @ F @ C_uc))))


def test_disk_margin_at_least_04_and_its_disk_is_stable(shipped) -> None:
    name, art, r = shipped
    assert r.stable
    a_in = r.simultaneous_at("input").alpha
    assert a_in >= 0.4, name
    assert r.simultaneous_at("sensor").alpha >= 0.4, name
    rho = 0.95 * a_in
    for th1 in np.linspace(0, 2 * math.pi, 9)[:-1]:
        for th2 in np.linspace(0, 2 * math.pi, 9)[:-1]:
            d1, d2 = rho * cmath.exp(1j * th1), rho * cmath.exp(1j * th2)
            f = ((1 + d1 / 2) / (1 - d1 / 2), (1 + d2 / 2) / (1 - d2 / 2))
            assert _perturbed_radius(art, f) < 1.0, (name, th1, th2)


def test_delay_margin_by_injection(shipped) -> None:
    name, art, r = shipped
    dm = r.common_delay_margin_s
    assert 0 < dm < 1.0
    assert runtime_loop(art, delay_s=0.9 * dm).spectral_radius() < 1.0, name
    assert runtime_loop(art, delay_s=1.1 * dm).spectral_radius() >= 1.0, name


def test_stable_over_the_box(shipped) -> None:
    name, art, _ = shipped
    for variant in (6, 7):
        b = box_stability(art, 0.1, n_interior=100, max_corners=1024, seed=3, variant=variant)
        assert b.n_unstable == 0, (name, variant, b.worst_factors)
        assert b.worst_radius < 1.0
