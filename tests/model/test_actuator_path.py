"""The actuator path after the rig's firmware (``[actuators] delay_s``,
``filter_cutoff_hz``): a transport delay of the commands in whole periods and a
first-order low-pass solved exactly per RK4 step; off by default."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest

from firmware_iface.frames import ActuatorFrame, ArmCommand, ModeFlags
from sim.errors import ConfigError
from sim.model import ActuatorPath, Plant, lowpass_coefficients, lowpass_step
from sim.rig import RigCore
from sim.scenario import Scenario, dump_scenario, load_scenario, parse_scenario

T = 0.01


def _scenario(**actuators: Any) -> Scenario:
    return parse_scenario({
        "scenario": {"name": "t", "duration_s": 5.0, "rate_hz": 100.0, "plant_variant": 7},
        "sensors": {"encoder_resolution_rad": 0.0},
        "actuators": actuators,
    }, "test")  # fmt: skip


def _run(sc: Scenario, commands: list[tuple[float, float]]) -> list[list[float]]:
    """An armed rig core driven by hand: command k at k·T; the states at every sample."""
    core = RigCore(sc)
    core.sample(0.0)
    core.on_arm(ArmCommand(True, 1, 1), 0.0)
    xs = []
    for k, (u1, u2) in enumerate(commands):
        core.on_actuator(ActuatorFrame(k, k, u1, u2, ModeFlags.ARMED | ModeFlags.RUNNING), k * T)
        core.sample((k + 1) * T)
        xs.append(list(core.x))
    return xs


def _commands(n: int) -> list[tuple[float, float]]:
    rng = np.random.default_rng(4)
    return [(float(a), float(b)) for a, b in rng.uniform(-3.0, 3.0, (n, 2))]  # some saturate


def test_off_by_default_everywhere() -> None:
    for name in ("default", "perturbed", "paper_disturbances"):
        a = load_scenario(name).actuators
        assert a.delay_s == 0.0 and a.filter_cutoff_hz == 0.0
    assert not RigCore(load_scenario("default")).actuator_path.active


def test_transport_delay_applies_commands_whole_periods_late() -> None:
    """With delay_s = 0.03 the plant sees exactly the undelayed plant's response to the
    commands shifted by three periods (0 V before the first)."""
    cmds = _commands(200)
    late = _run(_scenario(delay_s=0.03), cmds)
    shifted = _run(_scenario(), [(0.0, 0.0)] * 3 + cmds[:-3])
    assert late == shifted  # bitwise
    assert late != _run(_scenario(), cmds)
    # rounded to whole periods, as the sensor delay is
    assert ActuatorPath(0.014, 0.0, T, T / 4).delay_periods == 1
    assert ActuatorPath(0.016, 0.0, T, T / 4).delay_periods == 2
    assert not ActuatorPath(0.004, 0.0, T, T / 4).active


def test_a_cut_acts_at_once_on_the_delayed_path() -> None:
    """The rig's own gating (disarm, motor cut) is not delayed: after a disarm the rotors
    spin down at once although commands are still in the delay line."""
    sc = _scenario(delay_s=0.05)
    core = RigCore(sc)
    core.sample(0.0)
    core.on_arm(ArmCommand(True, 1, 1), 0.0)
    for k in range(100):
        core.on_actuator(ActuatorFrame(k, k, 2.0, 2.0, ModeFlags.ARMED | ModeFlags.RUNNING), k * T)
        core.sample((k + 1) * T)
    tau = core.x[4]
    core.on_arm(ArmCommand(False), 100 * T)
    core.sample(101 * T)
    assert abs(core.x[4]) < abs(tau)  # decaying already: no 2 V from the delay line


def test_lowpass_step_is_the_exact_first_order_response() -> None:
    """Against the closed form of ω/(s + ω) for a held unit step: the state after j steps
    and the mean over each step (the integral of the output)."""
    fc, h = 8.0, T / 4
    a, m = lowpass_coefficients(fc, h)
    w = 2 * math.pi * fc
    y = 0.0
    integral = 0.0
    for j in range(1, 200):
        mean, y = lowpass_step(y, 1.0, a, m)
        integral += mean * h
        t = j * h
        assert y == pytest.approx(1.0 - math.exp(-w * t), abs=1e-13)
        assert integral == pytest.approx(t - (1.0 - math.exp(-w * t)) / w, abs=1e-13)
    assert lowpass_coefficients(0.0, h) == (0.0, 0.0)
    assert lowpass_step(0.3, 1.2, 0.0, 0.0) == (1.2, 1.2)  # no filter: the input


def test_filtered_rig_equals_the_plant_driven_by_the_closed_form() -> None:
    """The rig with an 8 Hz filter equals the plant stepped one RK4 step at a time with the
    exact mean of the continuous filter's output over each step (closed form, not the
    recursion), to rounding."""
    fc = 8.0
    cmds = _commands(150)
    got = _run(_scenario(filter_cutoff_hz=fc), cmds)
    sc = _scenario()
    plant = Plant(sc.plant_params(), 7)
    w = 2 * math.pi * fc
    h = T / sc.substeps
    x = plant.x0()
    y = np.zeros(2)
    worst = 0.0
    for k, (u1, u2) in enumerate(cmds):
        u = np.clip([u1, u2], -2.5, 2.5)
        for _ in range(sc.substeps):
            mean = u + (y - u) * (1.0 - math.exp(-w * h)) / (w * h)
            y = u + (y - u) * math.exp(-w * h)
            x = plant.step(x, (float(mean[0]), float(mean[1])), h, 1)
        worst = max(worst, max(abs(p - q) for p, q in zip(x, got[k], strict=True)))
    assert worst < 1e-9
    assert got != _run(_scenario(), cmds)


@pytest.mark.parametrize(
    ("actuators", "match"),
    [
        ({"delay_s": -0.01}, r"actuators\.delay_s: must be in \[0, 1\] s"),
        ({"delay_s": 5.0}, r"actuators\.delay_s"),
        ({"filter_cutoff_hz": -1.0}, r"actuators\.filter_cutoff_hz: must be in \[0, 10000\] Hz"),
        ({"filter_cutoff_hz": float("inf")}, r"filter_cutoff_hz: not a finite number"),
        ({"filter_cutoff_hz": "8"}, r"filter_cutoff_hz: expected a number"),
        ({"filter_hz": 8.0}, r"actuators: unknown field 'filter_hz'"),
    ],
)
def test_bad_fields_are_one_line_errors(actuators: dict[str, Any], match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        _scenario(**actuators)


def test_fields_round_trip_through_dump_scenario() -> None:
    import tomllib

    sc = _scenario(delay_s=0.01, filter_cutoff_hz=8.0)
    again = parse_scenario(tomllib.loads(dump_scenario(sc)), "again")
    assert again.actuators == sc.actuators


def test_delay_line_between_samples() -> None:
    """A command that arrives between samples (the real-time rig) reaches the motors
    delay_s later, inside an interval: the interval is split there."""
    p = ActuatorPath(0.02, 0.0, T, T / 4)
    p.record(0.0, (1.0, 1.0))
    assert p.arriving(0.0, 0.01) == [(0.0, 0.01, (0.0, 0.0))]  # nothing arrived yet
    p.record(0.013, (2.0, -2.0))
    p.record(0.02, (3.0, 3.0))
    assert p.arriving(0.02, 0.03) == [(0.02, 0.03, (1.0, 1.0))]
    pieces = p.arriving(0.03, 0.04)
    assert [c for _a, _b, c in pieces] == [(1.0, 1.0), (2.0, -2.0)]
    assert pieces[0][1] == pytest.approx(0.033) and pieces[1][0] == pytest.approx(0.033)
    assert p.arriving(0.04, 0.05) == [(0.04, 0.05, (3.0, 3.0))]
    p.record(0.05, (3.0, 3.0))
    assert len(p._hist) == 1  # older commands are dropped once superseded at the motors
