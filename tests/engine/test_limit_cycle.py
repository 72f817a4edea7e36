"""The limit-cycle check of the engine's stability verdict (trms_hil.engine.evaluate).

Synthetic traces with a known answer: the paper's 0.1 deg sensor noise on a settled angle
is not an oscillation (the unsmoothed check called it one, so every loop of the
``experimental`` scenario was "unstable"); a 0.5 Hz oscillation of 6 mrad amplitude in
the same noise, and a 2 Hz one of 1 % of the step without noise, are.
"""

from __future__ import annotations

import numpy as np
import pytest

from sim.scenario import load_scenario
from trms_hil.engine.evaluate import LoopTrace, limit_cycle

PERIOD_S = 0.01
T_S = np.arange(0.0, 20.0, PERIOD_S)


def _trace(y_pitch: np.ndarray, scenario: str) -> LoopTrace:
    sc = load_scenario(scenario)
    ref = np.zeros((T_S.size, 2))
    ref[T_S >= 1.0, 0] = 0.2  # one step: the segment [1, 20) s is judged on its last 30 %
    y = np.column_stack([y_pitch, np.zeros(T_S.size)])
    n = T_S.size
    return LoopTrace(T_S, ref, y, np.zeros((n, 2)), np.zeros((n, 2)),
                     np.full(n, 2, dtype=np.int8), 0, sc)  # fmt: skip


def _measured(true: np.ndarray, sigma_rad: float, res_rad: float, seed: int) -> np.ndarray:
    """What the rig's sensor model reports: noise, then encoder quantization."""
    noisy = true + sigma_rad * np.random.default_rng(seed).standard_normal(true.size)
    return np.round(noisy / res_rad) * res_rad


@pytest.mark.parametrize("seed", range(5))
def test_sensor_noise_on_a_settled_angle_is_no_limit_cycle(seed: int) -> None:
    sc = load_scenario("experimental")
    sigma = sc.sensors.noise_std_rad[0]
    assert sigma == pytest.approx(np.deg2rad(0.1))
    settled = np.where(T_S >= 1.0, 0.2, 0.0)
    y = _measured(settled, sigma, sc.sensors.encoder_resolution_rad, seed)
    # the raw peak-to-peak of the noise (about 7 sigma) is above the 4-count threshold:
    tail = y[T_S >= 14.3]
    assert np.ptp(tail) > 4 * sc.sensors.encoder_resolution_rad
    assert not limit_cycle(_trace(y, "experimental"))


@pytest.mark.parametrize("seed", range(3))
def test_an_oscillation_in_that_noise_is_a_limit_cycle(seed: int) -> None:
    sc = load_scenario("experimental")
    true = np.where(T_S >= 1.0, 0.2 + 0.006 * np.sin(2 * np.pi * 0.5 * T_S), 0.0)
    y = _measured(true, sc.sensors.noise_std_rad[0], sc.sensors.encoder_resolution_rad, seed)
    assert limit_cycle(_trace(y, "experimental"))


def test_a_noise_free_oscillation_of_one_percent_is_a_limit_cycle() -> None:
    true = np.where(T_S >= 1.0, 0.2 + 0.004 * np.sin(2 * np.pi * 2.0 * T_S), 0.0)
    assert limit_cycle(_trace(true, "default"))
    assert not limit_cycle(_trace(np.where(T_S >= 1.0, 0.2, 0.0), "default"))
