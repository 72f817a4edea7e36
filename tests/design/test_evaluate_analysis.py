"""Evaluation helpers and loop margins."""

from __future__ import annotations

import math

import numpy as np
import pytest

from trms_hil.design.analysis import _classic, _disk
from trms_hil.design.evaluate import corner_params, perturbed_params, u_noise


def test_u_noise_measures_the_steady_part_of_each_segment() -> None:
    t = np.arange(3000) * 0.01
    ref = np.zeros((3000, 2))
    ref[1000:, 0] = 0.2  # one step at 10 s
    rng = np.random.default_rng(0)
    u = np.zeros((3000, 2))
    u[:, 0] = 0.1 * rng.standard_normal(3000)
    u[1000:1500, 0] += 2.0  # the transient right after the step is ignored (first 5 s)
    u[:, 1] = 0.02 * rng.standard_normal(3000)
    n1, n2 = u_noise(t, ref, u)
    assert n1 == pytest.approx(0.1, rel=0.15)
    assert n2 == pytest.approx(0.02, rel=0.15)


def test_perturbed_params_seeded_and_corners() -> None:
    from sim.model import TRMSParams

    a = perturbed_params(3, 0.1, 5)
    b = perturbed_params(3, 0.1, 5)
    assert [p.as_dict() for p in a] == [p.as_dict() for p in b]
    base = TRMSParams()
    for p in a:
        for k, v in p.as_dict().items():
            ref = getattr(base, k)
            if ref != 0:
                assert abs(v / ref - 1) <= 0.1 + 1e-12
    slow, fast = corner_params(0.1)
    assert slow.I1 == pytest.approx(1.1 * base.I1) and fast.I1 == pytest.approx(0.9 * base.I1)
    assert slow.b1 == pytest.approx(0.9 * base.b1) and fast.k2 == pytest.approx(1.1 * base.k2)
    c = perturbed_params(4, 0.1, 5, corners=True)
    assert c[0].as_dict() == slow.as_dict() and len(c) == 4


def test_classic_margins_of_a_known_loop() -> None:
    """L(s) = 4/(s (s+1)(s+2)): phase crossover at sqrt(2) rad/s with |L| = 4/6 -> GM =
    20 log10(1.5) = 3.52 dB (Routh: K_max = 6); gain crossover where |L| = 1."""
    w = np.logspace(-2, 2, 200001)
    s = 1j * w
    L = 4.0 / (s * (s + 1) * (s + 2))
    gm, pm = _classic(L, w)
    assert gm == pytest.approx(20 * math.log10(1.5), abs=1e-3)
    k = np.argmin(np.abs(np.abs(L) - 1))
    assert pm == pytest.approx(180 - abs(math.degrees(np.angle(L[k]))), abs=0.05)
    assert 0 < pm < 30  # 4/(s(s+1)(s+2)) is lightly damped


def test_disk_margin_formula() -> None:
    gm, pm = _disk(0.5)
    assert gm == pytest.approx(20 * math.log10(1.25 / 0.75))
    assert pm == pytest.approx(math.degrees(2 * math.atan(0.25)))
    assert _disk(0.0) == (0.0, 0.0)
