"""Step metrics against python-control's step_info on known responses.

python-control's step_info assumes a step from 0 and treats final_output=0 as unset,
so the references below are (a) step_info on the raw response for steps from 0 with
final_output = the new reference, (b) step_info on the normalised response
z = (y - r0)/(r1 - r0) with final_output=1 for steps from a non-zero level.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from telemetry_helpers import scenario_run, second_order_step

import control as ct
from trms_hil.metrics import MetricsParams, compute_metrics, metrics_from_columns

DT = 0.01


def _single_step(y_unit: np.ndarray, r0: float, r1: float, t_step: float = 1.0, noise=None):
    """A run of one pitch step at t_step from r0 to r1, yaw idle."""
    n_pre = int(round(t_step / DT))
    t = np.arange(n_pre + len(y_unit)) * DT
    ref = np.concatenate([np.full(n_pre, r0), np.full(len(y_unit), r1)])
    y = np.concatenate([np.full(n_pre, r0), r0 + (r1 - r0) * y_unit])
    if noise is not None:
        y = y + noise[: len(y)]
    zero = np.zeros_like(t)
    return t, ref, y, zero, n_pre


def _ct_info(y_seg, T, final):
    return ct.step_info(y_seg, T, final_output=final)


@pytest.mark.parametrize(
    ("zeta", "wn", "r0", "r1"),
    [
        (0.3, 2.0, 0.0, 0.2),  # underdamped, large overshoot
        (0.7, 1.5, 0.0, 0.4),
        (1.0, 2.0, 0.0, 0.2),  # critically damped
        (2.5, 3.0, 0.0, 0.2),  # overdamped
        (0.5, 1.0, 0.0, -0.2),  # negative step from 0
        (0.4, 2.0, 0.0, -0.4),
    ],
)
def test_matches_step_info_for_steps_from_zero(zeta, wn, r0, r1):
    T = np.arange(0, 15.0, DT)
    t, ref, y, zero, k = _single_step(second_order_step(T, zeta, wn), r0, r1)
    m = compute_metrics(t, ref, y, zero, zero).pitch
    (s,) = m.steps
    info = _ct_info(y[k:], T, r1)
    assert s.rise_time_s == pytest.approx(info["RiseTime"], abs=1e-12)
    assert s.settling_time_s == pytest.approx(info["SettlingTime"], abs=1e-12)
    assert s.overshoot_pct == pytest.approx(info["Overshoot"], abs=1e-9)
    assert s.undershoot_pct == pytest.approx(info["Undershoot"], abs=1e-9)
    # and the closed form: overshoot of a 2nd-order system is exp(-pi zeta / sqrt(1-zeta^2))
    if zeta < 1:
        expected = 100 * math.exp(-math.pi * zeta / math.sqrt(1 - zeta**2))
        assert s.overshoot_pct == pytest.approx(expected, rel=2e-3)
    else:
        assert s.overshoot_pct == 0.0


@pytest.mark.parametrize(("r0", "r1"), [(0.2, 0.0), (-0.2, 0.0), (0.4, -0.4), (-0.1, 0.3)])
def test_matches_step_info_on_normalised_response_from_nonzero_level(r0, r1):
    T = np.arange(0, 15.0, DT)
    t, ref, y, zero, k = _single_step(second_order_step(T, 0.45, 1.8), r0, r1)
    (s,) = compute_metrics(t, ref, y, zero, zero).pitch.steps
    info = _ct_info((y[k:] - r0) / (r1 - r0), T, 1.0)
    assert s.rise_time_s == pytest.approx(info["RiseTime"], abs=1e-12)
    assert s.settling_time_s == pytest.approx(info["SettlingTime"], abs=1e-12)
    assert s.overshoot_pct == pytest.approx(info["Overshoot"], abs=1e-9)
    assert s.initial_rad == r0 and s.final_rad == r1


def test_step_info_cannot_take_final_output_zero():
    """The documented python-control quirk: final_output=0 falls back to the last sample."""
    T = np.arange(0, 5.0, DT)
    y = 0.2 * (1 - second_order_step(T, 0.7, 1.0))  # 0.2 -> 0, not settled at the end
    info0 = ct.step_info(y, T, final_output=0.0)
    info_last = ct.step_info(y, T)
    assert info0 == info_last  # 0 was ignored


@settings(max_examples=60, deadline=None)
@given(
    zeta=st.floats(0.15, 3.0),
    wn=st.floats(0.5, 5.0),
    r0=st.sampled_from([0.0, 0.2, -0.2, 0.4]),
    size=st.floats(0.05, 0.8),
    sign=st.sampled_from([-1.0, 1.0]),
    noise=st.floats(0.0, 0.01),
    seed=st.integers(0, 2**31 - 1),
)
def test_property_equals_step_info_noisy(zeta, wn, r0, size, sign, noise, seed):
    r1 = r0 + sign * size
    T = np.arange(0, 20.0, DT)
    rng = np.random.default_rng(seed)
    n = rng.normal(0.0, noise * size, size=len(T) + 100)
    t, ref, y, zero, k = _single_step(second_order_step(T, zeta, wn), r0, r1, noise=n)
    # the sample definitions themselves: noise treatment off (noise up to 1 % of the step
    # would otherwise be smoothed, tests/telemetry/test_metrics_noise.py)
    raw = MetricsParams(noise_sigma_rad=0.0)
    (s,) = compute_metrics(t, ref, y, zero, zero, params=raw).pitch.steps
    z = (y[k:] - r0) / (r1 - r0)
    if not np.any(z >= 0.9):
        # too slow to reach 90 % in the window: step_info raises IndexError, we say NaN
        with pytest.raises(IndexError):
            ct.step_info(z, T, final_output=1.0)
        assert math.isnan(s.rise_time_s)
        return
    info = ct.step_info(z, T, final_output=1.0)
    assert s.rise_time_s == pytest.approx(info["RiseTime"], abs=1e-12)
    # step_info: settled if the last sample is in the band; ours: the whole tail (last
    # 10 % of the window) must be. The same instant whenever step_info's is before the tail.
    tail_start = T[len(T) - math.ceil(0.1 * len(T))]
    if math.isnan(info["SettlingTime"]) or info["SettlingTime"] > tail_start:
        assert math.isnan(s.settling_time_s) and not s.settled
    else:
        assert s.settling_time_s == pytest.approx(info["SettlingTime"], abs=1e-12)
    assert s.overshoot_pct == pytest.approx(info["Overshoot"], abs=1e-9)


def test_measured_final_value_equals_step_info_default():
    T = np.arange(0, 15.0, DT)
    unit = 0.9 * second_order_step(T, 0.5, 2.0)  # steady-state error of 10 %
    t, ref, y, zero, k = _single_step(unit, 0.0, 0.2)
    p = MetricsParams(final_value="measured", tail_fraction=1e-9)  # tail = last sample
    (s,) = compute_metrics(t, ref, y, zero, zero, params=p).pitch.steps
    info = ct.step_info(y[k:], T)  # final value = last sample
    assert s.rise_time_s == pytest.approx(info["RiseTime"], abs=1e-12)
    assert s.settling_time_s == pytest.approx(info["SettlingTime"], abs=1e-12)
    assert s.overshoot_pct == pytest.approx(info["Overshoot"], abs=1e-9)
    # against the reference the response never enters the 2 % band
    (sr,) = compute_metrics(t, ref, y, zero, zero).pitch.steps
    assert math.isnan(sr.settling_time_s)
    assert sr.steady_state_error_rad == pytest.approx(0.02, rel=1e-3)


def test_scenario_cut_into_steps_with_errors_effort_and_coupling():
    sig = scenario_run(zeta=0.6, wn=1.5, coupling=0.05)
    m = compute_metrics(
        sig["t_s"],
        sig["ref_pitch_rad"],
        sig["pitch_rad"],
        sig["ref_yaw_rad"],
        sig["yaw_rad"],
        sig["u1_v"],
        sig["u2_v"],
    )
    assert [s.t_start_s for s in m.pitch.steps] == pytest.approx([2.0, 22.0, 42.0, 62.0])
    assert [s.t_start_s for s in m.yaw.steps] == pytest.approx([12.0, 32.0, 52.0, 72.0])
    # each step ends where the other axis steps next
    assert [s.t_end_s for s in m.pitch.steps] == pytest.approx([11.99, 31.99, 51.99, 71.99])
    assert [s.step_rad for s in m.pitch.steps] == pytest.approx([0.2, -0.2, -0.2, 0.2])
    # the same unit response in every pitch step: identical times, overshoot of zeta=0.6
    T = np.arange(0, 10.0, DT)
    info = ct.step_info(second_order_step(T, 0.6, 1.5), T, final_output=1.0)
    for s in m.pitch.steps:
        assert s.rise_time_s == pytest.approx(info["RiseTime"], abs=1.5 * DT)
        assert s.settling_time_s == pytest.approx(info["SettlingTime"], abs=1.5 * DT)
        assert s.overshoot_pct == pytest.approx(info["Overshoot"], abs=0.05)
    assert m.pitch.rise_time_s == pytest.approx(info["RiseTime"], abs=1.5 * DT)
    # IAE of a unit second-order step: integral of |1 - y| over the segment, times |step|
    iae_unit = float(np.sum(np.abs(1 - second_order_step(np.arange(0, 9.995, DT), 0.6, 1.5))) * DT)
    for s in m.pitch.steps:
        assert s.iae_rad_s == pytest.approx(0.2 * iae_unit, rel=0.01)
    # the pitch steps leak into yaw as coupling * dy/dt: its peak is known
    T2 = np.arange(0, 10.0, DT)
    peak = 0.05 * 0.2 * np.max(np.gradient(second_order_step(T2, 0.6, 1.5), T2))
    for s in m.pitch.steps:
        assert s.coupling_peak_rad == pytest.approx(peak, rel=0.02)
    assert m.pitch.steps[0].u_peak_v == pytest.approx(0.5 + 2.0 * 0.2, rel=1e-6)
    assert m.pitch.steps[0].effort_v2_s > 0


def test_json_shape_and_nan_as_null():
    T = np.arange(0, 3.0, DT)
    t, ref, y, zero, _ = _single_step(0.5 * second_order_step(T, 0.7, 1.0), 0.0, 0.2)
    out = compute_metrics(t, ref, y, zero, zero).to_json()
    import json

    json.dumps(out, allow_nan=False)  # strict JSON
    p = out["pitch"]
    assert set(p) >= {"rise_time_s", "settling_time_s", "overshoot_pct", "worst", "steps"}
    assert p["rise_time_s"] is None and p["settling_time_s"] is None  # never reached 90 %
    assert p["n_unsettled"] == 1 and p["n_no_rise"] == 1
    assert out["yaw"]["n_steps"] == 0 and out["yaw"]["steps"] == []


def test_nan_samples_are_ignored_and_inputs_validated():
    T = np.arange(0, 10.0, DT)
    t, ref, y, zero, k = _single_step(second_order_step(T, 0.5, 2.0), 0.0, 0.2)
    clean = compute_metrics(t, ref, y, zero, zero).pitch.steps[0]
    y2 = y.copy()
    y2[k + 500 : k + 510] = np.nan  # a dropout long after settling
    s = compute_metrics(t, ref, y2, zero, zero).pitch.steps[0]
    assert s.settling_time_s == clean.settling_time_s and s.rise_time_s == clean.rise_time_s
    with pytest.raises(ValueError, match="shape"):
        compute_metrics(t, ref, y[:-1], zero, zero)
    with pytest.raises(ValueError, match="increasing"):
        compute_metrics(t[::-1], ref, y, zero, zero)
    with pytest.raises(KeyError, match="ref_yaw"):
        metrics_from_columns({"t": t, "ref_pitch": ref, "pitch": y, "yaw": zero})
    with pytest.raises(ValueError):
        MetricsParams(rise_limits=(0.9, 0.1))


@pytest.mark.parametrize(("band", "limits"), [(0.05, (0.1, 0.9)), (0.01, (0.05, 0.95))])
def test_thresholds_are_passed_like_step_info(band, limits):
    """Tolerance: exact (1e-12), the same samples go through the same definitions."""
    T = np.arange(0, 15.0, DT)
    t, ref, y, zero, k = _single_step(second_order_step(T, 0.35, 1.2), 0.1, 0.3)
    p = MetricsParams(settling_band=band, rise_limits=limits)
    (s,) = compute_metrics(t, ref, y, zero, zero, params=p).pitch.steps
    z = (y[k:] - 0.1) / 0.2
    info = ct.step_info(z, T, final_output=1.0, SettlingTimeThreshold=band, RiseTimeLimits=limits)
    assert s.rise_time_s == pytest.approx(info["RiseTime"], abs=1e-12)
    assert s.settling_time_s == pytest.approx(info["SettlingTime"], abs=1e-12)
