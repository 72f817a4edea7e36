"""Design benchmarks (``python tools/bench.py design --json``).

- ``synthesis_ms``: median wall time of generalized-plant assembly + split into
  independent blocks + γ search + central controller + verification (closed-loop poles
  and slycot ab13dd H∞ norm) for the shipped MOI spec at its recorded optimum
  (trms_hil/controllers/moi.json): the problem its design solves, i.e. the regulation
  (feedback) problem of the explicit 2-DOF design on the ZOH-sampled design model with
  the loop delay, in the w-plane (``build_feedback_plant`` + ``hinf_synthesize``, as every
  candidate of its search runs it).
- ``python_control_ms``: the same problem the python-control way, in the same run:
  ``control.interconnect`` of the named blocks (G, Wp, Wu, Wn, Gd, summing junctions) +
  ``control.hinfsyn`` (slycot sb10ad from γ = 1e100); median of a few runs. ``gamma`` and
  ``python_control_gamma`` beside it (they agree to python-control's bisection
  tolerance).
- ``speedup_vs_python_control``: the ratio (same run).
- ``synthesis_coupled_ms``, ``python_control_coupled_ms``,
  ``speedup_coupled_vs_python_control``: the same weights on the ``linear`` design model
  (coupled axes: the problem does not split into one per axis), same run.
- ``synthesis_unverified_ms``: our synthesis without the verification (what a search
  candidate could skip; every shipped artifact is verified), for reference.
- ``moi_default_search_s``: the shipped spec's full search (``run_moi`` on
  trms_hil/controllers/moi.toml: scipy DE with its evaluation budget, the nominal plant and
  the box plants of its ``[evaluation]`` (corners, the slow and fast ones first, and
  interior plants) per candidate on the engine, LocalCluster of 2 workers), wall time;
  ``moi_evaluations`` (candidates designed and evaluated), ``moi_evaluation_stages``
  (how far each went: ``full`` linear + nonlinear, ``linear`` screened out by its linear
  musts, ``bounded`` decided by a lower bound of its objective, ``design_failed``),
  ``moi_plants`` / ``moi_corners`` (evaluation plants of the perturbed group, corners
  among them), ``moi_nonlinear_loops`` (candidate x plant runs), ``moi_objective``;
  ``moi_busy_fraction_2_workers`` (the fraction of the wall time the two workers spent
  computing tasks, Dask's task stream: near 1 means the workers were never idle, so a
  longer search is the CPU they got); ``load_1m_start`` / ``load_1m_end`` beside it (the
  machine is shared).
- ``candidate_eval_s``: one candidate's full evaluation (design + linear + nominal
  nonlinear + the box plants over the whole scenario), in process.

Set ``TRMS_BENCH_DESIGN_QUICK=1`` to skip the MOI design (the slow part).
"""

from __future__ import annotations

import copy
import os
import statistics
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
CONTROLLERS = ROOT / "trms_hil" / "controllers"


def _weights_and_model() -> tuple[Any, Any, Any]:
    """The shipped spec's weights at its optimum and its synthesis model (the design
    model as the synthesis sees it: ZOH-sampled with the loop delay, in the w-plane,
    when the spec says so)."""
    from trms_hil.control.artifact import load_artifact
    from trms_hil.design.moi import parse_spec, weights_at
    art = load_artifact(CONTROLLERS / "moi.json")
    spec = parse_spec(copy.deepcopy(art.spec), "moi.json")
    ws = weights_at(spec, art.spec["optimum"])
    return spec, ws, _synthesis_model(spec, spec.options.structure)


def _synthesis_model(spec: Any, structure: str) -> Any:
    from trms_hil.design.pipeline import design_model, sampled_design_model, to_wplane

    o = spec.options
    G = design_model(structure, o.nominal_params()).G
    if o.discretization == "wplane":
        G = to_wplane(sampled_design_model(G, o.Ts, o.design_delay_s))
    return G


def _feedback_problem(spec: Any) -> bool:
    return bool(spec.options.two_dof == "feedforward")


def _ours(G: Any, ws: Any, spec: Any, verify: bool = True) -> float:
    from trms_hil.design.plant import build_feedback_plant, build_generalized_plant
    from trms_hil.design.synthesis import hinf_synthesize

    o = spec.options
    build = build_feedback_plant if _feedback_problem(spec) else build_generalized_plant
    gp = build(G, ws)
    r = hinf_synthesize(gp.P, gp.ny, gp.nu, o.gamma_min, o.gamma_max, o.gamma_rtol, o.backoff,
                        verify=verify)  # fmt: skip
    assert r.verification.ok
    return r.gamma


def _pc_blocks(G: Any, ws: Any, wp_input: str) -> tuple[Any, list[Any]]:
    """python-control's named blocks of either problem: G, Wp (on ``wp_input``), Wu, Wn,
    the disturbance gains and the summing junctions of u, y and the measurement."""
    import control as ct

    W = ws.ss()
    gi, go = ws.gd_matrices()

    def ss(sys: Any, name: str, inputs: Any, outputs: Any) -> Any:
        return ct.ss(sys.A, sys.B, sys.C, sys.D, name=name, inputs=inputs, outputs=outputs)

    blocks = [
        ss(G, "G", ["ug[0]", "ug[1]"], ["y[0]", "y[1]"]),
        ss(W["Wp"], "Wp", [f"{wp_input}[0]", f"{wp_input}[1]"], ["z1[0]", "z1[1]"]),
        ss(W["Wu"], "Wu", ["u[0]", "u[1]"], ["z2[0]", "z2[1]"]),
        ss(W["Wn"], "Wn", ["n[0]", "n[1]"], ["nw[0]", "nw[1]"]),
        ct.ss([], [], [], gi, name="gin", inputs=["d[0]", "d[1]"], outputs=["di[0]", "di[1]"]),
        ct.ss([], [], [], go, name="gout", inputs=["d[0]", "d[1]"], outputs=["do[0]", "do[1]"]),
        ct.summing_junction(["u", "di"], "ug", dimension=2, name="sum_u"),
        ct.summing_junction(["y", "do"], "yd", dimension=2, name="sum_y"),
        ct.summing_junction(["yd", "nw"], "ymeas", dimension=2, name="sum_m"),
    ]
    return ss(W["M"], "M", ["r[0]", "r[1]"], ["ym[0]", "ym[1]"]), blocks


def _python_control_feedback(G: Any, ws: Any) -> float:
    """The regulation problem of the explicit 2-DOF design (``build_feedback_plant``) the
    python-control way: ``w = [d; n]``, ``z = [Wp y; Wu u]``, ``y_m = y + Wn n``."""
    import control as ct

    _M, blocks = _pc_blocks(G, ws, "yd")
    P = ct.interconnect(
        blocks,
        inplist=["d[0]", "d[1]", "n[0]", "n[1]", "u[0]", "u[1]"],
        outlist=["z1[0]", "z1[1]", "z2[0]", "z2[1]", "ymeas[0]", "ymeas[1]"],
    )
    P = ct.ss(P.A, P.B, P.C, P.D)
    _K, _CL, gam, _ = ct.hinfsyn(P, 2, 2)
    return float(gam)


def _python_control(G: Any, ws: Any) -> float:
    """The model-matching problem (``build_generalized_plant``) the python-control way."""
    import control as ct

    M, blocks = _pc_blocks(G, ws, "e")
    rpass = ct.ss(
        [], [], [], np.eye(2), name="rpass", inputs=["r[0]", "r[1]"], outputs=["rm[0]", "rm[1]"]
    )
    sum_e = ct.summing_junction(["yd", "-ym"], "e", dimension=2, name="sum_e")
    P = ct.interconnect(
        [*blocks, M, rpass, sum_e],
        inplist=["r[0]", "r[1]", "d[0]", "d[1]", "n[0]", "n[1]", "u[0]", "u[1]"],
        outlist=["z1[0]", "z1[1]", "z2[0]", "z2[1]", "rm[0]", "rm[1]", "ymeas[0]", "ymeas[1]"],
    )
    # measurements [r; y + Wn n]: r passes straight through to the controller
    P = ct.ss(P.A, P.B, P.C, P.D)
    _K, _CL, gam, _ = ct.hinfsyn(P, 4, 2)
    return float(gam)


def run() -> dict[str, Any]:
    from threadpoolctl import threadpool_limits

    out: dict[str, Any] = {}
    with threadpool_limits(1):
        spec, ws, G = _weights_and_model()
        _ours(G, ws, spec)  # warm-up (imports)
        times = []
        for _ in range(30):
            t = time.perf_counter()
            g_ours = _ours(G, ws, spec)
            times.append(time.perf_counter() - t)
        out["synthesis_ms"] = round(1e3 * statistics.median(times), 3)
        out["gamma"] = round(g_ours, 6)
        times = []
        for _ in range(30):
            t = time.perf_counter()
            _ours(G, ws, spec, verify=False)
            times.append(time.perf_counter() - t)
        out["synthesis_unverified_ms"] = round(1e3 * statistics.median(times), 3)
        pyc = _python_control_feedback if _feedback_problem(spec) else _python_control
        pyc(G, ws)  # warm-up
        pc = []
        for _ in range(3):
            t = time.perf_counter()
            g_pc = pyc(G, ws)
            pc.append(time.perf_counter() - t)
        out["python_control_ms"] = round(1e3 * statistics.median(pc), 3)
        out["python_control_gamma"] = round(g_pc, 6)
        out["speedup_vs_python_control"] = round(out["python_control_ms"] / out["synthesis_ms"], 1)
        Gc = _synthesis_model(spec, "linear")
        _ours(Gc, ws, spec)
        times = []
        for _ in range(30):
            t = time.perf_counter()
            _ours(Gc, ws, spec)
            times.append(time.perf_counter() - t)
        out["synthesis_coupled_ms"] = round(1e3 * statistics.median(times), 3)
        pc = []
        for _ in range(3):
            t = time.perf_counter()
            pyc(Gc, ws)
            pc.append(time.perf_counter() - t)
        out["python_control_coupled_ms"] = round(1e3 * statistics.median(pc), 3)
        out["speedup_coupled_vs_python_control"] = round(
            out["python_control_coupled_ms"] / out["synthesis_coupled_ms"], 1
        )

        from trms_hil.design.moi import evaluate_point, load_spec

        mspec = load_spec(CONTROLLERS / "moi.toml")
        t = time.perf_counter()
        evaluate_point(mspec, mspec.start_point())
        out["candidate_eval_s"] = round(time.perf_counter() - t, 3)
    if os.environ.get("TRMS_BENCH_DESIGN_QUICK"):
        return out
    from distributed import get_task_stream

    from trms_hil.design.moi import run_moi
    from trms_hil.engine.dist import open_executor

    out["load_1m_start"] = round(os.getloadavg()[0], 2)
    t = time.perf_counter()
    with open_executor(workers=2) as ex, get_task_stream(client=ex.client) as ts:
        res = run_moi(mspec, executor=ex)
    out["moi_default_search_s"] = round(time.perf_counter() - t, 2)
    busy = sum(s["stop"] - s["start"] for r in ts.data for s in r["startstops"]
               if s["action"] == "compute")  # fmt: skip
    out["moi_busy_fraction_2_workers"] = round(busy / (2 * out["moi_default_search_s"]), 3)
    out["moi_evaluations"] = res.evaluations
    stages = [r["stage"] or "design_failed" for r in res.evaluated]
    out["moi_evaluation_stages"] = {k: stages.count(k) for k in sorted(set(stages))}
    out["moi_plants"] = res.plants
    out["moi_corners"] = mspec.evaluation.corners
    out["moi_nonlinear_loops"] = res.loops_run
    out["moi_objective"] = round(res.objective, 4)
    out["moi_satisfied"] = res.satisfied
    out["cores"] = os.cpu_count()
    out["load_1m_end"] = round(os.getloadavg()[0], 2)
    return out
