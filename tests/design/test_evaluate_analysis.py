"""Evaluation of candidates (two stages, screening, plug-in metrics) and loop margins."""

from __future__ import annotations

import math

import numpy as np
import pytest

from trms_hil.design.analysis import _classic, _disk
from trms_hil.engine.evaluate import u_noise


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


# ------------------------------------------------------------------ the evaluator
@pytest.fixture(scope="module")
def moi():
    from trms_hil.control.artifact import load_artifact
    from trms_hil.runtime.session import DEFAULT_CONTROLLER

    return load_artifact(DEFAULT_CONTROLLER)


SHORT = dict(scenario="default", perturbed_plants=2, corners=2, duration_s=24.0)


def test_groups_are_the_nominal_plant_and_the_worst_over_the_box(moi) -> None:
    """nonlinear.* is the engine on the scenario's plant; perturbed.* the worst over the
    corners and interior plants; corners.* over the corners (each checked against the
    engine's per-loop figures of the same plants and seeds)."""
    from trms_hil.design.evaluate import EvalSettings, Evaluator
    from trms_hil.engine.evaluate import evaluate_loops

    needed = {"nonlinear.pitch.settling_time_s", "perturbed.yaw.overshoot_pct",
              "corners.yaw.overshoot_pct", "perturbed.unstable_fraction", "gamma"}  # fmt: skip
    ev = Evaluator(EvalSettings(**SHORT), needed)
    [res] = ev.evaluate([moi], final=True)
    assert res.stage == "full" and ev.loops_run == 5
    recs = evaluate_loops([moi], ev.scenario, ev.plants, seeds=ev.seeds, duration_s=24.0)
    v = [r.values for r in recs]
    assert res.values["nonlinear.pitch.settling_time_s"] == v[0]["pitch.settling_time_s"]
    assert res.values["perturbed.yaw.overshoot_pct"] == max(x["yaw.overshoot_pct"] for x in v[1:])
    assert res.values["corners.yaw.overshoot_pct"] == max(x["yaw.overshoot_pct"] for x in v[1:3])
    # the fast corner makes the shipped MOI limit-cycle in yaw (0.04 rad peak to peak)
    assert res.values["perturbed.unstable_fraction"] == np.mean([1 - x["stable"] for x in v[1:]])
    assert ev.kinds == ["nominal", "corner", "corner", "random", "random"]


def test_linear_screening_spends_no_nonlinear_run_on_a_candidate_that_cannot_pass(moi) -> None:
    from trms_hil.design.evaluate import EvalSettings, Evaluator

    needed = {"linear.pitch.settling_time_s", "perturbed.pitch.settling_time_s"}
    tight = Evaluator(EvalSettings(**SHORT), needed, {"linear.pitch.settling_time_s": 0.5})
    [a] = tight.evaluate([moi])
    assert a.stage == "linear" and tight.loops_run == 0 and a.linear_ratio > 1
    assert "perturbed.pitch.settling_time_s" not in a.values
    loose = Evaluator(EvalSettings(**SHORT), needed, {"linear.pitch.settling_time_s": 5.0})
    [b] = loose.evaluate([moi])
    assert b.stage == "full" and loose.loops_run == 4  # the box only: nominal not needed


def test_plugged_in_metrics_reach_the_spec_and_the_evaluation(moi) -> None:
    """A new linear metric and a new loop figure, registered by name, become metrics a spec
    can bound (the way margins, delay margin or noise-to-u plug in)."""
    import copy

    from design_specs import SMALL

    from trms_hil.design.evaluate import LINEAR_METRICS, EvalSettings, Evaluator
    from trms_hil.design.moi import parse_spec
    from trms_hil.engine.evaluate import LOOP_METRICS

    LINEAR_METRICS.register("order", lambda art, s: {"linear.loop.order": float(art.n_states)},
                            ["linear.loop.order"])  # fmt: skip
    LOOP_METRICS.register("final_yaw", lambda tr: {"final_yaw_rad": float(tr.y[-1, 1])},
                          ["final_yaw_rad"])  # fmt: skip
    try:
        data = copy.deepcopy(SMALL)
        data["inequality"] = [{"metric": "linear.loop.order", "bound": 20.0},
                              {"metric": "nonlinear.final_yaw_rad", "bound": 1.0}]  # fmt: skip
        spec = parse_spec(data)
        ev = Evaluator(EvalSettings(**SHORT), {q.metric for q in spec.inequalities})
        [r] = ev.evaluate([moi])
        assert r.values["linear.loop.order"] == moi.n_states
        assert abs(r.values["nonlinear.final_yaw_rad"] - 0.4) < 0.05  # yaw holds 0.4 rad at 24 s
    finally:
        del LINEAR_METRICS.providers["order"]
        del LOOP_METRICS.providers["final_yaw"]
