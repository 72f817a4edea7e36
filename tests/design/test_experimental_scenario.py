"""The ``experimental`` scenario (issue 10, deliverable 4): what the issue asks of it, read
from the loaded file."""

from __future__ import annotations

import math

import pytest

from sim.scenario import load_scenario


def test_experimental_scenario_is_what_the_issue_asks() -> None:
    """7-state truth plant, seeded +-10 % perturbation, 0.1 deg angle noise, the paper's
    input disturbance (0.2/0.1 V), 10 ms transport delay each way, a first-order actuator
    filter; the default steps."""
    sc = load_scenario("experimental")
    default = load_scenario("default")
    assert sc.plant_variant == 7
    assert sc.perturbation.relative == 0.1
    a, b = sc.plant_params(), sc.plant_params()
    assert a == b  # seeded
    nominal = default.plant_params()
    ratios = [getattr(a, f) / getattr(nominal, f) for f in nominal.physical_fields()]
    assert all(0.9 <= r <= 1.1 for r in ratios) and max(abs(r - 1) for r in ratios) > 0.05
    assert sc.sensors.noise_std_rad == pytest.approx((math.radians(0.1),) * 2)
    assert sc.disturbance_at(30.0).voltage_v == (0.2, 0.1)
    assert sc.sensors.delay_s == 0.01 and sc.actuators.delay_s == 0.01
    assert sc.actuators.filter_cutoff_hz > 0
    assert sc.reference == default.reference
    assert sc.actuators.saturation_v == 2.5
