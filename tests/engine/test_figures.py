"""The vectorized loop figures (trms_hil.engine.figures) equal the per-loop ones.

Every figure of :data:`LOOP_METRICS` computed for a whole batch at once must be exactly
(``==``) what the per-loop providers give, i.e. what :func:`trms_hil.metrics.
compute_metrics` computes for that loop alone: on synthetic loops with known edge cases
(a step that never settles, one that never rises, no overshoot, a failsafe, a NaN while
RUNNING, RUNNING cycles in two blocks, a step in the last samples of the run, a run cut
before the scenario's end, a limit cycle) and on an engine batch with unstable plants.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from sim.scenario import load_scenario
from trms_hil.control.artifact import load_artifact
from trms_hil.engine.box import ParameterBox
from trms_hil.engine.evaluate import LOOP_METRICS, _table5, evaluate_loops, loop_trace
from trms_hil.engine.figures import BatchTrace
from trms_hil.metrics import MetricsParams, compute_metrics
from trms_hil.runtime.session import DEFAULT_CONTROLLER

T = 0.01
N_CYC = 3000  # 30 s
t_s = np.arange(N_CYC) * T


def _ref() -> np.ndarray:
    ref = np.zeros((N_CYC, 2))
    ref[t_s >= 2.0, 0] = 0.2
    ref[t_s >= 12.0, 0] = 0.0
    ref[t_s >= 7.0, 1] = 0.4
    ref[t_s >= 22.0, 1] = -0.4
    ref[N_CYC - 7 :, 1] = -0.3  # a yaw step with a 2-sample window (too short: excluded)
    ref[N_CYC - 5 :, 0] = 0.1  # a pitch step 5 samples before the end (measured, unsettled)
    return ref


def _follow(ref: np.ndarray, tau_s: float, zeta: float = 1.0) -> np.ndarray:
    """A second-order response of each axis to its reference (exact recursion)."""
    wn = 1.0 / tau_s
    y = np.zeros_like(ref)
    v = np.zeros(2)
    for k in range(1, len(ref)):
        acc = wn * wn * (ref[k - 1] - y[k - 1]) - 2 * zeta * wn * v
        v = v + T * acc
        y[k] = y[k - 1] + T * v
    return y


def _batch(duration_s: float) -> BatchTrace:
    rng = np.random.default_rng(3)
    ref = _ref()
    base = _follow(ref, 0.3)
    loops = []
    # 0 settles, no overshoot; 1 overshoots; 2 never settles (stays at 60 %)
    loops.append(base)
    loops.append(_follow(ref, 0.25, zeta=0.4))
    loops.append(0.6 * base)
    loops.append(0.05 * base)  # 3 never rises to 10 %
    nan_y = base.copy()
    nan_y[1500:1510, 0] = np.nan  # 4 NaN while RUNNING
    loops.append(nan_y)
    loops.append(base + 1e-3 * rng.standard_normal(base.shape))  # 5 noisy, fails safe
    osc = base.copy()
    osc[:, 1] += 0.01 * np.sin(2 * np.pi * 0.7 * t_s)  # 6 a limit cycle on yaw
    loops.append(osc)
    loops.append(base + 2e-4 * rng.standard_normal(base.shape))  # 7 RUNNING in two blocks
    y = np.stack(loops)
    n = y.shape[0]
    u = np.clip(3.0 * (ref[None] - y), -2.5, 2.5) + 0.01 * rng.standard_normal(y.shape)
    u_cmd = 1.3 * u
    state = np.full((n, N_CYC), 2, dtype=np.int8)
    state[:, :10] = 0
    fsr = np.zeros(n, dtype=np.int8)
    state[5, 1700:] = 3  # failsafe at 17 s (an angle limit)
    fsr[5] = 4
    state[7, 900:950] = 0  # not RUNNING for 0.5 s: u_noise takes RUNNING samples only
    sc = dataclasses.replace(load_scenario("default"), duration_s=duration_s)
    return BatchTrace(t_s, ref, y, u, u_cmd, state, fsr, sc)


def _same(a: dict[str, float], b: dict[str, float]) -> list[str]:
    assert a.keys() == b.keys()
    return [k for k in a if not (a[k] == b[k] or (math.isnan(a[k]) and math.isnan(b[k])))]


@pytest.mark.parametrize("duration_s", [(N_CYC - 1) * T, 40.0], ids=["whole", "cut"])
def test_batch_figures_equal_the_per_loop_figures(duration_s: float) -> None:
    bt = _batch(duration_s)
    fast = LOOP_METRICS.compute_batch(bt)
    ref = LOOP_METRICS.compute_batch(bt, vectorized=False)
    for j, (a, b) in enumerate(zip(fast, ref, strict=True)):
        assert _same(a, b) == [], f"loop {j}"
    # the cases are what they claim to be (each a branch of the definitions)
    assert fast[0]["pitch.overshoot_pct"] == 0.0 and fast[1]["pitch.overshoot_pct"] > 5
    assert fast[2]["pitch.n_unsettled"] > 0 and fast[3]["pitch.rise_time_s"] > 10
    assert fast[4]["diverged"] == 1.0 and fast[5]["failsafe_reason"] == 4.0
    assert fast[6]["limit_cycle"] == 1.0 and fast[0]["limit_cycle"] == 0.0
    assert fast[7]["pitch.u_noise_v"] > 0 and math.isfinite(fast[7]["pitch.u_noise_v"])
    # and the Table 5 numbers are those of trms_hil.metrics for the loop alone (its sample
    # definitions: loop 5's 1 mrad noise would otherwise be smoothed, as on a rig recording)
    raw = MetricsParams(noise_sigma_rad=0.0)
    for j in (0, 1, 5):
        tr = loop_trace(bt, j)
        run = compute_metrics(tr.t_s, tr.ref[:, 0], tr.y[:, 0], tr.ref[:, 1], tr.y[:, 1],
                              tr.u[:, 0], tr.u[:, 1], raw, state=tr.state, end_s=duration_s)  # fmt: skip
        for axis in ("pitch", "yaw"):
            am = run.axis(axis)
            assert fast[j][f"{axis}.n_steps"] == len(am.steps)
            assert fast[j][f"{axis}.mean_settling_time_s"] == am.settling_time_s
            assert fast[j][f"{axis}.overshoot_pct"] == am.worst()["overshoot_pct"]
            assert _table5(tr)[f"{axis}.settling_time_s"] == fast[j][f"{axis}.settling_time_s"]
    # cut: the run stops at 30 s of a 40 s scenario, its last window is not measured
    assert fast[0]["yaw.n_steps"] == 2
    assert fast[0]["pitch.n_steps"] == (2 if duration_s == 40.0 else 3)
    assert fast[0]["pitch.n_unsettled"] == (0 if duration_s == 40.0 else 1)


def test_engine_batch_figures_equal_the_per_loop_figures() -> None:
    """Real loops: a ±40 % box (some plants unstable: failsafes, limit cycles)."""
    art = load_artifact(DEFAULT_CONTROLLER)
    sc = dataclasses.replace(load_scenario("default"), plant_variant=7)
    plants = [p.params for p in ParameterBox(relative=0.4).sample(8, 4, seed=5)]
    seeds = range(len(plants))
    fast = evaluate_loops([art], sc, plants, seeds=seeds, duration_s=30.0)
    ref = evaluate_loops([art], sc, plants, seeds=seeds, duration_s=30.0, vectorized=False)
    for a, b in zip(fast, ref, strict=True):
        assert _same(a.values, b.values) == [], f"loop {a.index}"
    assert any(r.values["pitch.n_unsettled"] + r.values["yaw.n_unsettled"] for r in ref)
