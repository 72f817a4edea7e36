"""Table 5 on noisy recordings (issue 12, honest metrics): the noise estimate, the gate
that keeps noise-free figures exact, and known answers under the paper's 0.1° sensor noise
with a 4096-count encoder.

The known answers are the metrics of the same synthetic responses without noise (first
and second order, 0.2 and 0.4 rad steps after a 0.3 s dead time, 100 Hz), computed by the
sample definitions; the noisy figures over 20 seeds must stay within 0.15 s (settling),
0.03 s (rise) and 0.5 % of the step (overshoot) of them. The raw definitions on the same
noisy samples miss by seconds ("not settled") and by up to 3.5 % of overshoot.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from trms_hil.cli import main
from trms_hil.metrics import (
    MetricsParams,
    compute_metrics,
    estimate_noise_sigma,
    format_steps,
    format_table,
    parse_noise_sigma,
)

DT = 0.01
Q = 2 * math.pi / 4096  # the encoder of the default and experimental scenarios
SIGMA = math.radians(0.1)  # the paper's sensor noise
T = np.arange(0.0, 12.0, DT)
K0 = 30  # the step at 0.3 s
RAW = MetricsParams(noise_sigma_rad=0.0)


def _second(wn: float, zeta: float) -> np.ndarray:
    tt = np.maximum(T - 0.3, 0.0)  # dead time 0.3 s after the step at 0.3 s: 0.6 s
    wd = wn * math.sqrt(1 - zeta**2)
    c = zeta / math.sqrt(1 - zeta**2)
    return 1 - np.exp(-zeta * wn * tt) * (np.cos(wd * tt) + c * np.sin(wd * tt))


def _first(tau: float) -> np.ndarray:
    return 1 - np.exp(-np.maximum(T - 0.3, 0.0) / tau)


#: (normalised response, step size): overshoot 9.5, 1.5, 0, 4.6, 0, 0.15 %
CASES = [
    (_second(3.0, 0.6), 0.2),
    (_second(2.0, 0.8), 0.2),
    (_first(0.5), 0.2),
    (_second(2.5, 0.7), 0.4),
    (_first(1.0), 0.4),
    (_second(4.0, 0.9), 0.2),
]


def _signals(unit: np.ndarray, size: float) -> tuple[np.ndarray, np.ndarray]:
    r = np.zeros_like(T)
    r[K0:] = size
    y = np.r_[np.zeros(K0), size * unit[:-K0]]
    return r, y


def _measure(y0: np.ndarray, seed: int, sigma: float = SIGMA) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.round((y0 + sigma * rng.standard_normal(y0.size)) / Q) * Q


def _step(r: np.ndarray, y: np.ndarray, params: MetricsParams | None = None):  # type: ignore[no-untyped-def]
    z = np.zeros_like(r)
    (s,) = compute_metrics(T, r, y, z, z, params=params).pitch.steps
    return s


def test_noise_estimate_is_the_measurement_noise() -> None:
    """White noise plus quantization: within 10 % of sqrt(σ² + q²/12) on every seed;
    a noise-free response: micro-radians (the second difference of the response)."""
    _, y0 = _signals(*CASES[0])
    truth = math.sqrt(SIGMA**2 + Q**2 / 12)
    for seed in range(10):
        est = estimate_noise_sigma(_measure(y0, seed)[K0:])
        assert est == pytest.approx(truth, rel=0.1)
    assert estimate_noise_sigma(y0[K0:]) < 2e-5
    assert math.isnan(estimate_noise_sigma(np.ones(5)))
    spikes = _measure(y0, 0)
    spikes[K0 + 100 :: 400] += 0.1  # 0.25 % of the samples (each spoils 3 differences)
    assert estimate_noise_sigma(spikes[K0:]) == pytest.approx(truth, rel=0.15)


def test_noise_free_and_below_gate_are_exactly_the_sample_definitions() -> None:
    """No noise, or noise whose 5σ fits in the band (the default scenario's 0.3 mrad with
    the encoder): every figure equals that of the sample definitions, bit for bit."""
    for unit, size in CASES:
        r, y0 = _signals(unit, size)
        for y in (y0, _measure(y0, 3, sigma=0.0003)):
            s, raw = _step(r, y), _step(r, y, RAW)
            assert not s.noise_treated
            for f in ("settling_time_s", "rise_time_s", "overshoot_pct", "undershoot_pct",
                      "peak_time_s", "iae_rad_s", "steady_state_error_rad"):  # fmt: skip
                assert getattr(s, f) == getattr(raw, f) or (
                    math.isnan(getattr(s, f)) and math.isnan(getattr(raw, f))
                ), f
            assert s.noise_sigma_rad * 5 < s.band_rad


def test_noisy_figures_within_tolerance_of_the_noise_free_truth() -> None:
    """0.1° noise + 4096-count encoder, 20 seeds per response: settling within 0.15 s,
    rise within 0.03 s, overshoot within 0.5 % of the step; the sample definitions on the
    same samples do not come close."""
    worst_raw_settling = 0.0
    worst_raw_overshoot = 0.0
    for unit, size in CASES:
        r, y0 = _signals(unit, size)
        truth = _step(r, y0)
        assert not truth.noise_treated and truth.settled
        for seed in range(20):
            y = _measure(y0, seed)
            s = _step(r, y)
            assert s.noise_treated and s.noise_source == "estimated"
            assert s.settled, (size, seed)
            assert abs(s.settling_time_s - truth.settling_time_s) <= 0.15 + 1e-9, (size, seed)
            assert abs(s.rise_time_s - truth.rise_time_s) <= 0.03 + 1e-9, (size, seed)
            assert abs(s.overshoot_pct - truth.overshoot_pct) <= 0.5, (size, seed)
            assert s.settling_early_s <= truth.settling_time_s + 0.15
            raw = _step(r, y, RAW)
            worst_raw_settling = max(
                worst_raw_settling,
                math.inf if not raw.settled else abs(raw.settling_time_s - truth.settling_time_s),
            )
            worst_raw_overshoot = max(worst_raw_overshoot,
                                      abs(raw.overshoot_pct - truth.overshoot_pct))  # fmt: skip
    assert worst_raw_settling > 1.0 and worst_raw_overshoot > 2.0


def test_smoothing_does_not_bias_noise_free_responses() -> None:
    """The smoothing itself (noise treatment forced on by a given sigma, on noise-free
    samples): settling and rise to the sample, overshoot within 0.02 % of the step (the
    Savitzky-Golay fit is exact for quadratics; the peak's quartic term is what is left).
    The 0.15 % overshoot of the last response is below 3σ of the smoothed noise: 0."""
    given = MetricsParams(noise_sigma_rad=SIGMA)
    for unit, size in CASES:
        r, y0 = _signals(unit, size)
        raw, s = _step(r, y0), _step(r, y0, given)
        assert s.noise_treated and s.noise_source == "given"
        assert s.noise_sigma_rad == SIGMA
        assert abs(s.settling_time_s - raw.settling_time_s) <= 1e-9
        assert abs(s.rise_time_s - raw.rise_time_s) <= 1e-9
        if raw.overshoot_pct > 0.5:
            assert s.overshoot_pct == pytest.approx(raw.overshoot_pct, abs=0.02)
        else:
            assert s.overshoot_pct <= raw.overshoot_pct
        assert s.smooth_window_s == pytest.approx(0.31)
        assert s.settling_early_s <= s.settling_time_s <= s.settling_late_s


def test_band_widened_when_narrower_than_the_noise() -> None:
    """A 0.02 rad step (2 % band = 0.4 mrad) under 0.1° noise: the band becomes 3σ of the
    smoothed signal, and says so."""
    unit, _ = CASES[2]
    r, y0 = _signals(unit, 0.02)
    s = _step(r, _measure(y0, 1))
    assert s.noise_treated and s.band_widened
    assert s.band_rad > 0.02 * 0.02
    assert s.settled
    m = compute_metrics(T, r, _measure(y0, 1), 0 * r, 0 * r)
    assert "band widened to 3σ of the smoothed signal on 1" in format_table(m)


def test_parse_noise_sigma() -> None:
    assert parse_noise_sigma("0.1deg") == pytest.approx(SIGMA)
    assert parse_noise_sigma("1.75 mrad") == pytest.approx(0.00175)
    assert parse_noise_sigma("0.002") == 0.002
    assert parse_noise_sigma("0") == 0.0
    for bad in ("-1", "nan", "x", "0.1 furlong"):
        with pytest.raises(ValueError):
            parse_noise_sigma(bad)
    with pytest.raises(ValueError, match="noise_sigma_rad"):
        MetricsParams(noise_sigma_rad=-1.0)


def test_metrics_command_on_a_noisy_csv(tmp_path, capsys) -> None:  # type: ignore[no-untyped-def]
    """A user's CSV in degrees with 0.1° noise: the table shows the estimated σ and the
    smoothing, every step settles; --noise-sigma 0 gives the sample definitions (not
    settled), --noise-sigma 0.1deg is used as given."""
    unit, size = CASES[0]
    r, y0 = _signals(unit, size)
    y = _measure(y0, 5)
    p = tmp_path / "rig.csv"
    rows = "\n".join(f"{t:.2f},{math.degrees(a):.6f},{math.degrees(b):.6f}" for t, a, b
                     in zip(T, r, y, strict=True))  # fmt: skip
    p.write_text("time,theta_ref,theta\n" + rows + "\n")
    cols = ["--columns", "t=time,ref_pitch=theta_ref,pitch=theta", "--angle-unit", "deg"]
    assert main(["metrics", str(p), *cols]) == 0
    out = capsys.readouterr().out
    assert "noise: pitch σ 1." in out and "mrad (estimated; every step)" in out
    assert "Savitzky-Golay" in out
    assert "σ [mrad]" in out and "not settled" not in out.split("noise:")[0]
    assert main(["metrics", str(p), *cols, "--json"]) == 0
    (step,) = json.loads(capsys.readouterr().out)["pitch"]["steps"]
    assert step["noise_sigma_rad"] == pytest.approx(math.sqrt(SIGMA**2 + Q**2 / 12), rel=0.1)
    assert main(["metrics", str(p), *cols, "--json", "--noise-sigma", "0"]) == 0
    (step,) = json.loads(capsys.readouterr().out)["pitch"]["steps"]
    assert step["settled"] is False and step["noise_treated"] is False
    assert main(["metrics", str(p), *cols, "--json", "--noise-sigma", "0.1deg"]) == 0
    (step,) = json.loads(capsys.readouterr().out)["pitch"]["steps"]
    assert step["noise_source"] == "given" and step["noise_treated"] is True
    assert step["noise_sigma_rad"] == pytest.approx(SIGMA)
    assert step["settled"] is True and step["smooth_window_s"] == pytest.approx(0.31)
    assert main(["metrics", str(p), *cols, "--noise-sigma", "lots"]) == 2
    assert "not a noise sigma" in capsys.readouterr().err


def test_steps_table_shows_noise_columns_only_when_treated() -> None:
    unit, size = CASES[1]
    r, y0 = _signals(unit, size)
    z = 0 * r
    assert "σ [mrad]" not in format_steps(compute_metrics(T, r, y0, z, z))
    text = format_steps(compute_metrics(T, r, _measure(y0, 2), z, z))
    assert "σ [mrad]" in text and "settling ±2σs [s]" in text


def test_experimental_scenario_measured_angles_against_the_true_ones() -> None:
    """The shipped MOI on the ``experimental`` scenario (the engine: the scenario's own
    perturbed plant, 0.1° noise, encoder, 10 ms delays, disturbances; 80 s, 4+4 steps):
    Table 5 of the *measured* angles against that of the true ones. The sample
    definitions call every measured pitch step not settled; noise-treated, every step
    settles, rise is within 0.03 s and overshoot within 0.5 % of the true angles', yaw
    settling within 0.2 s (the session-4 MOI: 0.16, 0.17, 0.18, 0.04 s on its four yaw
    steps; d30f586's: within 0.15 s), and the true settling time lies in every step's bracket
    (pitch runs along the band's edge within the noise for seconds: its brackets say so)."""
    from sim.scenario import load_scenario
    from trms_hil.control.artifact import load_artifact
    from trms_hil.engine.batch import simulate_batch
    from trms_hil.runtime.session import DEFAULT_CONTROLLER

    sc = load_scenario("experimental")
    b = simulate_batch([load_artifact(DEFAULT_CONTROLLER)], sc, [sc.plant_params()])
    k = int(np.flatnonzero(b.state[0] == 2)[0])

    def table5(y: np.ndarray, params: MetricsParams | None = None):  # type: ignore[no-untyped-def]
        return compute_metrics(b.t_s[k:], b.ref[k:, 0], y[k:, 0], b.ref[k:, 1], y[k:, 1],
                               b.u[0, k:, 0], b.u[0, k:, 1], params, state=b.state[0, k:],
                               end_s=sc.duration_s)  # fmt: skip

    true, meas, raw = table5(b.y_true[0]), table5(b.y[0]), table5(b.y[0], RAW)
    assert raw.pitch.n_unsettled == 4
    for axis in ("pitch", "yaw"):
        ts, ms = true.axis(axis).steps, meas.axis(axis).steps
        assert len(ts) == len(ms) == 4
        for t_, m in zip(ts, ms, strict=True):
            assert not t_.noise_treated and m.noise_treated
            assert m.noise_sigma_rad == pytest.approx(math.sqrt(SIGMA**2 + Q**2 / 12), rel=0.1)
            assert m.settled and t_.settled
            assert abs(m.rise_time_s - t_.rise_time_s) <= 0.03 + 1e-9
            assert abs(m.overshoot_pct - t_.overshoot_pct) <= 0.5
            late = math.inf if math.isnan(m.settling_late_s) else m.settling_late_s
            assert m.settling_early_s <= t_.settling_time_s <= late
            if axis == "yaw":
                assert abs(m.settling_time_s - t_.settling_time_s) <= 0.2
