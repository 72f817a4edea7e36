"""The ``experimental`` scenario (issue 10, deliverable 4): what the issue asks of it, read
from the loaded file, and a run of the shipped MOI on it through the engine."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from sim.scenario import load_scenario
from trms_hil.control.artifact import load_artifact
from trms_hil.engine.batch import simulate_batch
from trms_hil.metrics import compute_metrics
from trms_hil.runtime.session import DEFAULT_CONTROLLER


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

def _true_metrics(art, sc, p):  # type: ignore[no-untyped-def]
    """Table 5 figures of the true angles (the measured ones carry 0.1° noise, 2.3σ of
    which is the 2 % band of a 0.2 rad step: a noisy sample leaves it every ~50 samples)."""
    b = simulate_batch([art], sc, [p])
    run = b.state[0] == 2
    k = np.flatnonzero(run)[0]
    return compute_metrics(b.t_s[k:], b.ref[k:, 0], b.y_true[0, k:, 0], b.ref[k:, 1],
                           b.y_true[0, k:, 1], b.u[0, k:, 0], b.u[0, k:, 1],
                           state=b.state[0, k:], end_s=sc.duration_s), b  # fmt: skip


def test_shipped_moi_holds_the_experimental_scenario() -> None:
    """The shipped MOI on the scenario's own perturbed plant (first 30 s: the pitch steps to
    0.2 rad and back, the yaw step to 0.4 rad): no failsafe, the true angles settle (2 %) within 10 s with
    overshoot below 6 % (the paper's rig: 13.16/12.43 s); and the delays and the filter act (the trajectory differs from
    the same run without them)."""
    sc = dataclasses.replace(load_scenario("experimental"), duration_s=30.0)
    plain = dataclasses.replace(
        sc,
        actuators=dataclasses.replace(sc.actuators, delay_s=0.0, filter_cutoff_hz=0.0),
        sensors=dataclasses.replace(sc.sensors, delay_s=0.0),
    )
    art = load_artifact(DEFAULT_CONTROLLER)
    p = sc.plant_params()
    m, b = _true_metrics(art, sc, p)
    assert b.failsafe_reason[0] == 0 and np.all(b.state[0, -100:] == 2)
    for ax in ("pitch", "yaw"):
        steps = m.axis(ax).steps
        assert len(steps) >= 1
        for st in steps:
            assert st.settling_time_s is not None and st.settling_time_s < 10.0, ax
            assert st.overshoot_pct < 6.0, ax
    _, b0 = _true_metrics(art, plain, p)
    assert np.max(np.abs(b.y_true[0] - b0.y_true[0])) > 1e-3
