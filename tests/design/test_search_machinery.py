"""The MOI search machinery (trms_hil.design.moi): lazy trials change nothing.

A trial of the differential-evolution search replaces the member it competes with only
if its objective is <= that member's energy; the lazy search stops evaluating a trial
(cheapest linear providers first) as soon as a lower bound of its objective exceeds that
energy. Checked: the same points, best point, history and objectives of every completely
evaluated trial as the complete search, and some trials actually bounded; the bound is
below the complete objective; the solver the search drives is scipy's
``differential_evolution`` (same trials for the same seed).
"""

from __future__ import annotations

import copy
from typing import Any

import numpy as np
from design_specs import SMALL

from trms_hil.design.moi import lower_bound, objective_of, parse_spec, run_moi


def _spec() -> Any:
    d = copy.deepcopy(SMALL)
    # a margin must that binds: trials failing it are decided before their step figures
    d["inequality"].append({"metric": "linear.loop.inv_disk_margin", "bound": 1.6})
    d["search"].update(max_evaluations=18, target=0.0)
    return parse_spec(d)


def test_lazy_search_is_the_complete_search() -> None:
    spec = _spec()
    full: list[dict[str, Any]] = []
    lazy: list[dict[str, Any]] = []
    a = run_moi(spec, lazy=False, record=full.append)
    b = run_moi(spec, record=lazy.append)
    assert [r["point"] for r in full] == [r["point"] for r in lazy]
    assert a.point == b.point and a.history == b.history and a.objective == b.objective
    assert a.evaluations == b.evaluations == 18
    bounded = [i for i, r in enumerate(lazy) if r["stage"] == "bounded"]
    assert bounded, "no trial was decided early: the test does not exercise the lazy path"
    for i, (f, z) in enumerate(zip(full, lazy, strict=True)):
        if i in bounded:
            # a lower bound, from fewer values (the step figures were never computed)
            assert z["objective"] <= f["objective"]
            assert "linear.pitch.settling_time_s" not in z["values"]
            assert z["objective"] == lower_bound(spec, z["values"])
        else:
            assert z["objective"] == f["objective"] and z["values"] == f["values"]


def test_lower_bound_never_exceeds_the_objective() -> None:
    spec = parse_spec(copy.deepcopy(SMALL))
    full = {"gamma": 0.5, "linear.pitch.settling_time_s": 3.0, "linear.yaw.settling_time_s": 1.0}
    for keys in (["gamma"], ["gamma", "linear.yaw.settling_time_s"], list(full)):
        part = {k: full[k] for k in keys}
        assert lower_bound(spec, part) <= objective_of(spec, full)
    assert lower_bound(spec, full) == objective_of(spec, full) == 2.0


def test_the_driven_solver_is_scipys_differential_evolution() -> None:
    from scipy.optimize import differential_evolution
    from scipy.optimize._differentialevolution import DifferentialEvolutionSolver

    def trials(drive: bool) -> np.ndarray:
        seen: list[np.ndarray] = []

        def f(x: np.ndarray) -> np.ndarray:
            seen.append(x.T.copy())
            return np.sum((x - 0.3) ** 2, axis=0) + np.sin(7 * x[0])

        kw: dict[str, Any] = {"popsize": 4, "maxiter": 4, "vectorized": True, "tol": 0.0,
                              "init": np.random.default_rng(2).random((12, 3)),
                              "updating": "deferred", "polish": False, "atol": 0.0}  # fmt: skip
        if drive:
            with DifferentialEvolutionSolver(f, [(0, 1)] * 3, rng=np.random.default_rng(5),
                                             **kw) as solver:  # fmt: skip
                solver.solve()
        else:
            differential_evolution(f, [(0, 1)] * 3, rng=5, **kw)
        return np.vstack(seen)

    assert np.array_equal(trials(True), trials(False))


def test_exact_shortcuts_of_the_margins() -> None:
    """The search's cheaper margin computations give the same numbers: the μ lower bound's
    grid peak from the frequencies where Osborne's bound allows it, the delay scan's
    state matrix alone and its Ψ cache."""
    from sim.model import TRMSParams
    from trms_hil.control.artifact import load_artifact
    from trms_hil.design import margins as mg
    from trms_hil.runtime.session import DEFAULT_CONTROLLER

    art = load_artifact(DEFAULT_CONTROLLER)
    loop = mg.runtime_loop(art)
    w = mg.frequency_grid(art.Ts, n=300)
    Mf = mg._freq(loop.sensitivity("sensor"), w) - 0.5 * np.eye(4)
    full, _ = mg.mu_repeated_lower(Mf, refine=False)
    part = mg._lower_peak_grid(Mf, mg.osborne_bound(Mf))
    assert np.argmax(part) == np.argmax(full) and part.max() == full.max()
    done = np.isfinite(part)
    assert np.array_equal(part[done], full[done]) and done.sum() < 0.5 * len(w)
    parts = mg._parts(art)
    A, B = mg._plant_jacobian(TRMSParams(), 6)
    cache: dict[float, Any] = {}
    for d in ([0.0, 0.0131], [0.0257, 0.0], [0.0131, 0.0131]):
        Ad, Bd, _ = mg.sample_with_delay(A, B, art.Ts, d)
        Ad2, Bd2, _ = mg.sample_with_delay(A, B, art.Ts, d, cache)
        assert np.array_equal(Ad, Ad2) and np.array_equal(Bd, Bd2)
        assert np.array_equal(mg._close_A(parts, Ad, Bd, 6)[0], mg._close(parts, Ad, Bd, 6).A)


def test_freqresp_is_one_solve_per_frequency() -> None:
    """freqresp (cached Hessenberg form, stacked solves) gives exactly the numbers of one
    Hessenberg solve per frequency, for a grid, its blocks and single frequencies."""
    import scipy.linalg as sla

    from trms_hil.control.artifact import load_artifact
    from trms_hil.design import margins as mg
    from trms_hil.design.lti import freqresp
    from trms_hil.runtime.session import DEFAULT_CONTROLLER

    art = load_artifact(DEFAULT_CONTROLLER)
    S = mg.runtime_loop(art).sensitivity("sensor")
    w = mg.frequency_grid(art.Ts, n=300)
    H, Q = sla.hessenberg(S.A, calc_q=True)
    Bq, Cq = Q.T @ S.B, S.C @ Q
    eye = np.eye(S.nstates)
    ref = np.array([Cq @ np.linalg.solve(np.exp(1j * x * S.dt) * eye - H, Bq) + S.D for x in w])
    assert np.array_equal(freqresp(S, w), ref)
    for k in (0, 137, 299):
        assert np.array_equal(freqresp(S, w[k : k + 1])[0], ref[k])
