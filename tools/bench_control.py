"""Benchmark of the runtime control pieces: ``python tools/bench_control.py`` (JSON).

Group "control" for ``tools/bench.py`` (``run() -> dict``). Measures (median of repeats,
single BLAS thread):

- ``ss_step_numpy_us`` / ``ss_step_plain_float_us``: one 14-state, 4-input, 2-output
  state-space update, stacked-matrix numpy dot vs flattened plain-float loops;
- ``controller_step_us``: a full :meth:`Controller.step` (8-state LQI servo + NDI +
  saturation + anti-windup) and ``controller_step_14_us`` with a 14-state controller;
- ``closed_loop_80s_s``: one single run of the default scenario on the plant harness
  (``trms_hil.engine.harness.run_harness``: service loop + inproc link, 8001 cycles);
- ``batch_16_plants_80s_s``: the batched engine (``trms_hil.engine.batch``) over 16
  perturbed plants;
- the NDI coupling comparison on the default scenario (same LQI matrices with and
  without NDI, and an LQI designed on the plain linearization without NDI) [rad]; the
  same for the shipped ``trms_hil/controllers/moi.json`` when it loads. Note: the LQI
  designed on the NDI model is barely stable on the plain plant (closed-loop spectral
  radius 0.99998 with the origin linearization), so its "no NDI" figures show a nearly
  oscillating loop; the MOI H∞ controller (robust, radius 0.990 there) is the fairer
  comparison.
"""

from __future__ import annotations

import json
import os
import statistics
import sys
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))


def _median_us(fn, number: int, repeat: int = 5) -> float:
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        for _ in range(number):
            fn()
        times.append((time.perf_counter() - t0) / number)
    return statistics.median(times) * 1e6


def run() -> dict:
    """Run the benchmarks and return a flat dict of figures."""
    import numpy as np

    from sim.model import TRMSParams, trim
    from sim.scenario import load_scenario
    from sim.sensors import Measurement
    from trms_hil.control.controller import Controller
    from trms_hil.control.ndi import linear_design_model, ndi_design_model
    from trms_hil.control.statespace import DiscreteStateSpace, spectral_radius
    from trms_hil.design.lqi import lqi_artifact
    from trms_hil.engine.batch import simulate_batch
    from trms_hil.engine.coupling import compare_ndi_coupling, coupling_peaks
    from trms_hil.engine.harness import run_harness

    out: dict = {}
    rng = np.random.default_rng(0)
    n = 14
    A = rng.standard_normal((n, n))
    A *= 0.9 / spectral_radius(A)
    B = rng.standard_normal((n, 4))
    C = rng.standard_normal((2, n))
    D = rng.standard_normal((2, 4))
    ss = DiscreteStateSpace(A, B, C, D)
    x = np.zeros(n)
    e = np.ones(4)
    out["ss_step_numpy_us"] = round(_median_us(lambda: ss.step(x, e), 20000), 3)
    M = np.block([[A, B], [C, D]]).tolist()
    xl = [0.0] * n
    el = [1.0] * 4

    def plain() -> list[float]:
        z = xl + el
        res = []
        for row in M:
            s = 0.0
            for a, b in zip(row, z):
                s += a * b
            res.append(s)
        return res

    out["ss_step_plain_float_us"] = round(_median_us(plain, 5000), 3)

    p = TRMSParams()
    art = lqi_artifact(ndi_design_model(p), 0.01)
    ctl = Controller(art, p)
    tr = trim(p, 0.1)
    xs = tr.x0
    meas = Measurement(float(xs[0]), 0.0, 0.01, 0.02, float(xs[4]) * p.omega1_per_tau, 0.0)
    state = ctl.initial_state(meas, (0.1, 0.0))
    ref = (0.15, 0.1)
    out["controller_step_us"] = round(_median_us(lambda: ctl.step(state, meas, ref), 20000), 3)
    art14 = art.replace(A=A * 0.5, B=B * 0.01, C=C * 0.01, D=D * 0.0, design_plant=art.design_plant)
    ctl14 = Controller(art14, p)
    s14 = ctl14.initial_state(meas, (0.1, 0.0))
    out["controller_step_14_us"] = round(_median_us(lambda: ctl14.step(s14, meas, ref), 20000), 3)

    sc = load_scenario("default")
    t0 = time.perf_counter()
    run_harness(art, sc)
    out["closed_loop_80s_s"] = round(time.perf_counter() - t0, 3)
    plants = [p.perturbed(np.random.default_rng(i), 0.1) for i in range(16)]
    simulate_batch([art], sc, plants[:1], duration_s=1.0)  # load the compiled kernel
    t0 = time.perf_counter()
    simulate_batch([art], sc, plants)
    out["batch_16_plants_80s_s"] = round(time.perf_counter() - t0, 3)

    cmp = compare_ndi_coupling(art, sc, p)
    out["coupling_ndi_pitch_during_yaw_rad"] = round(cmp.with_ndi.pitch_during_yaw_rad, 5)
    out["coupling_ndi_yaw_during_pitch_rad"] = round(cmp.with_ndi.yaw_during_pitch_rad, 5)
    out["coupling_same_K_no_ndi_pitch_during_yaw_rad"] = round(
        cmp.without_ndi.pitch_during_yaw_rad, 5
    )
    out["coupling_same_K_no_ndi_yaw_during_pitch_rad"] = round(
        cmp.without_ndi.yaw_during_pitch_rad, 5
    )
    lin_art = lqi_artifact(linear_design_model(p), 0.01, structure="linear")
    res = run_harness(lin_art, sc)
    run = res.state == 2
    cl = coupling_peaks(res.t_s[run], res.ref[run], res.y_true[run])
    out["coupling_linear_design_no_ndi_pitch_during_yaw_rad"] = round(cl.pitch_during_yaw_rad, 5)
    out["coupling_linear_design_no_ndi_yaw_during_pitch_rad"] = round(cl.yaw_during_pitch_rad, 5)
    # the shipped H∞ MOI controller (design helper's artifact), if present and loadable
    moi_path = Path(__file__).resolve().parent.parent / "trms_hil" / "controllers" / "moi.json"
    try:
        from trms_hil.control.artifact import load_artifact

        moi = load_artifact(moi_path, expected_Ts=sc.period_s)
    except Exception as exc:  # report, do not fail the benchmark
        out["moi_coupling"] = f"unavailable: {exc}"
    else:
        cm = compare_ndi_coupling(moi, sc, p)
        out["moi_coupling_ndi_pitch_during_yaw_rad"] = round(cm.with_ndi.pitch_during_yaw_rad, 5)
        out["moi_coupling_ndi_yaw_during_pitch_rad"] = round(cm.with_ndi.yaw_during_pitch_rad, 5)
        out["moi_coupling_no_ndi_pitch_during_yaw_rad"] = round(
            cm.without_ndi.pitch_during_yaw_rad, 5
        )
        out["moi_coupling_no_ndi_yaw_during_pitch_rad"] = round(
            cm.without_ndi.yaw_during_pitch_rad, 5
        )
    return out


if __name__ == "__main__":
    from threadpoolctl import threadpool_limits

    with threadpool_limits(1):
        print(json.dumps({"group": "control", **run()}))
