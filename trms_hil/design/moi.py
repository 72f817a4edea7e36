"""Method of inequalities (MOI) over the H∞ weights (the paper's Section 3.3, Fig. 10).

A TOML spec (:mod:`trms_hil.design.spec`) lists the design variables (weight fields, with
ranges) and inequalities ``metric <= bound`` (:mod:`trms_hil.design.evaluate` for the
metrics). The search minimizes the worst normalized violation ``max_i value_i / bound_i``
(minimax; a design satisfies the spec when it is <= 1) with
``scipy.optimize.differential_evolution`` in the unit cube of the variables, vectorized:
each generation's candidates are designed, screened on their linear inequalities, and the
survivors times the evaluation plants (box corners included) run as one batch on the
engine, on the executor's workers (this process, a LocalCluster, or a dask scheduler).
The search stops at the budget or once the best worst-ratio is below the spec's
``target``. The best point is re-designed, evaluated over the whole scenario and returned
with every inequality (bound, achieved value, ratio, binding or not).
"""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from trms_hil.design.evaluate import Evaluator
from trms_hil.design.spec import (
    Inequality,
    MOISpec,
    Variable,
    load_spec,
    parse_spec,
    table_at,
    weights_at,
)

__all__ = [
    "Inequality",
    "InequalityResult",
    "MOIResult",
    "MOISpec",
    "PointResult",
    "Variable",
    "evaluate_point",
    "load_spec",
    "parse_spec",
    "run_moi",
    "table_at",
    "weights_at",
]

PENALTY = 1e3  # objective of a candidate whose synthesis or simulation failed
AIM_OFFSET = 100.0  # objective offset of a candidate that misses a must while aims exist


@dataclass(frozen=True)
class PointResult:
    """One evaluated candidate: values, objective, the stage it reached, any error."""

    point: dict[str, float]
    values: dict[str, float]
    objective: float
    error: str = ""
    artifact: Any = None
    stage: str = ""


def objective_of(spec: MOISpec, values: dict[str, float]) -> float:
    """Worst normalized violation ``max value/bound`` over the inequalities whose metric
    has a value (inf/NaN count as a large penalty).

    With ``aim`` inequalities the objective is lexicographic: while a must is violated it
    is ``AIM_OFFSET + (worst must ratio)``, once every must holds the worst aim ratio. So
    any design meeting the musts beats every design that does not, and among those the
    aims decide (a spec satisfied in full still has objective <= 1).
    """
    musts = 0.0
    aims = 0.0
    # a spec with aims is lexicographic even for a candidate without aim values (one the
    # linear screen kept from stage 2): it misses a must and scores AIM_OFFSET + its ratio
    has_aims = any(q.priority == "aim" for q in spec.inequalities)
    for q in spec.inequalities:
        if q.metric not in values:
            continue
        v = values[q.metric]
        r = v / q.bound if math.isfinite(v) else PENALTY / 10
        if q.priority == "aim":
            aims = max(aims, r)
        else:
            musts = max(musts, r)
    if not has_aims:
        return musts
    return aims if musts <= 1.0 else AIM_OFFSET + musts


def _design(spec: MOISpec, point: dict[str, float]) -> tuple[Any, float | None, str]:
    from trms_hil.core.errors import TrmsError
    from trms_hil.design.candidates import design_from_spec
    from trms_hil.linsys import blas_single_thread

    with blas_single_thread():
        try:
            art, gamma = design_from_spec(spec, point)
        except (TrmsError, np.linalg.LinAlgError, ValueError) as exc:
            return None, None, " ".join(str(exc).split())
    return art, gamma, ""


def _evaluator(spec: MOISpec, executor: Any = None) -> Evaluator:
    # screening on the musts only: an aim never keeps a candidate from stage 2
    return Evaluator(spec.evaluation, {q.metric for q in spec.inequalities},
                     {q.metric: q.bound for q in spec.inequalities if q.priority == "must"},
                     executor)  # fmt: skip


def lower_bound(spec: MOISpec, values: dict[str, float]) -> float:
    """A lower bound of :func:`objective_of` of a candidate of which only ``values`` (some
    of the metrics) are known: the worst must ratio among them (``AIM_OFFSET +`` it when
    the spec has aims and it already exceeds 1, else 0, since the aims are unknown)."""
    musts = 0.0
    for q in spec.inequalities:
        if q.priority == "must" and q.metric in values:
            v = values[q.metric]
            musts = max(musts, v / q.bound if math.isfinite(v) else PENALTY / 10)
    if not any(q.priority == "aim" for q in spec.inequalities):
        return musts
    return AIM_OFFSET + musts if musts > 1.0 else 0.0


def _design_task(
    payload: tuple[Any, ...],
) -> tuple[Any, float | None, str, dict[str, float], bool]:
    """Design one point and compute its stage-1 values (here or on a worker):
    ``(spec, point, evaluator[, bound])`` -> ``(artifact, gamma, error, values, bounded)``.

    With a finite ``bound`` the linear providers run cheapest first and stop as soon as
    the candidate's :func:`lower_bound` exceeds it (``bounded`` true)."""
    spec, point, evaluator = payload[:3]
    bound = float(payload[3]) if len(payload) > 3 else math.inf
    art, gamma, err = _design(spec, point)
    if art is None:
        return None, None, err, {}, False
    from trms_hil.linsys import blas_single_thread

    g = {} if gamma is None else {"gamma": float(gamma)}

    def stop(v: dict[str, float]) -> bool:
        return lower_bound(spec, {**v, **g}) > bound

    with blas_single_thread():
        lin, complete = evaluator.linear_staged(art, stop if math.isfinite(bound) else None)
    return art, gamma, "", lin, not complete


def evaluate_points(
    spec: MOISpec,
    points: Sequence[dict[str, float]],
    evaluator: Evaluator,
    *,
    final: bool = False,
    keep_artifacts: bool = False,
    bounds: Sequence[float] | None = None,
) -> list[PointResult]:
    """Design every point, then evaluate the designs as one batch (see the module
    docstring); a point whose design fails gets the penalty objective. With a cluster
    executor the designs and their linear stage run on its workers, one task per point.

    ``bounds[i]``: the objective point i has to reach to matter (the search's target
    energy of that trial); its evaluation stops as soon as its :func:`lower_bound`
    exceeds it (stage ``"bounded"``, the objective that bound: the search's decision is
    the one the complete evaluation gives, since the objective is at least the bound)."""
    ex = evaluator.executor
    bnd = [math.inf] * len(points) if bounds is None else [float(b) for b in bounds]
    if ex is not None and getattr(ex, "client", None) is not None and len(points) > 1:
        import copy

        light = copy.copy(evaluator)
        light.executor = None  # workers compute stage 1 only
        full = ex.map(_design_task, [(spec, p, light, b) for p, b in zip(points, bnd)])
    else:
        full = [_design_task((spec, p, evaluator, b)) for p, b in zip(points, bnd)]
    designs = [(a, g, e) for a, g, e, _, _ in full]
    ok = [i for i, d in enumerate(designs) if d[0] is not None]
    from trms_hil.core.errors import TrmsError

    try:
        evs = evaluator.evaluate([designs[i][0] for i in ok], final=final,
                                 linear=[full[i][3] for i in ok],
                                 bounded=[full[i][4] for i in ok])  # fmt: skip
    except (TrmsError, np.linalg.LinAlgError, ValueError, FloatingPointError) as exc:
        msg = " ".join(str(exc).split())
        return [PointResult(p, {}, PENALTY, msg) for p in points]
    by = dict(zip(ok, evs))
    out = []
    for i, p in enumerate(points):
        art, gamma, err = designs[i]
        if art is None:
            out.append(PointResult(p, {}, PENALTY, err))
            continue
        ev = by[i]
        vals = dict(ev.values)
        if gamma is not None:
            vals["gamma"] = float(gamma)
        f = lower_bound(spec, vals) if ev.stage == "bounded" else objective_of(spec, vals)
        out.append(PointResult(p, vals, f, "", art if keep_artifacts else None, ev.stage))
    return out


def evaluate_point(
    spec: MOISpec, point: dict[str, float], keep_artifact: bool = False, final: bool = True,
    executor: Any = None,
) -> PointResult:  # fmt: skip
    """Design at ``point`` and evaluate every inequality (``final=False``: the search's
    shorter runs and linear screening)."""
    return evaluate_points(spec, [point], _evaluator(spec, executor), final=final,
                           keep_artifacts=keep_artifact)[0]  # fmt: skip


# ------------------------------------------------------------------ results
@dataclass(frozen=True)
class InequalityResult:
    """One inequality at the optimum."""

    label: str
    metric: str
    bound: float
    value: float
    ratio: float
    satisfied: bool
    binding: bool
    priority: str = "must"

    def as_dict(self) -> dict[str, Any]:
        return {
            "name": self.label,
            "metric": self.metric,
            "bound": self.bound,
            "value": _jnum(self.value),
            "ratio": _jnum(self.ratio),
            "satisfied": self.satisfied,
            "binding": self.binding,
            "priority": self.priority,
        }


def _jnum(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


@dataclass(frozen=True)
class MOIResult:
    """Outcome of :func:`run_moi`."""

    spec: MOISpec
    point: dict[str, float]
    objective: float
    inequalities: tuple[InequalityResult, ...]
    values: dict[str, float]
    artifact: Any
    evaluations: int
    elapsed_s: float
    history: tuple[float, ...]
    loops_run: int = 0
    plants: int = 0

    evaluated: tuple[dict[str, Any], ...] = ()

    @property
    def satisfied(self) -> bool:
        return all(q.satisfied for q in self.inequalities)

    @property
    def musts_satisfied(self) -> bool:
        """Every ``must`` inequality holds (the aims may not)."""
        return all(q.satisfied for q in self.inequalities if q.priority == "must")

    def binding(self) -> list[str]:
        return [q.label for q in self.inequalities if q.binding]

    def summary(self) -> dict[str, Any]:
        return {
            "satisfied": self.satisfied,
            "musts_satisfied": self.musts_satisfied,
            "objective": _jnum(self.objective),
            "point": self.point,
            "binding": self.binding(),
            "inequalities": [q.as_dict() for q in self.inequalities],
            "evaluations": self.evaluations,
            "evaluation_plants": self.plants,
            "nonlinear_loops": self.loops_run,
            "elapsed_s": round(self.elapsed_s, 3),
        }


def inequality_results(
    spec: MOISpec, values: dict[str, float], bind_ratio: float = 0.95
) -> tuple[InequalityResult, ...]:
    """Every inequality with bound, value, ratio; "binding" = ratio >= bind_ratio or the worst."""
    out = []
    ratios = []
    for q in spec.inequalities:
        v = values.get(q.metric, math.inf)
        ratios.append(v / q.bound if math.isfinite(v) else math.inf)
    worst = max(ratios) if ratios else 0.0
    for q, r in zip(spec.inequalities, ratios):
        v = values.get(q.metric, math.inf)
        out.append(
            InequalityResult(
                q.label, q.metric, q.bound, float(v), float(r), bool(r <= 1.0),
                bool(r >= bind_ratio or r == worst),
                q.priority,
            )
        )  # fmt: skip
    return tuple(out)


# ------------------------------------------------------------------ search
def run_moi(
    spec: MOISpec,
    workers: int | None = None,
    progress: Callable[[int, int, float], None] | None = None,
    max_evaluations: int | None = None,
    *,
    scheduler: str | None = None,
    executor: Any = None,
    record: Callable[[dict[str, Any]], None] | None = None,
    lazy: bool = True,
) -> MOIResult:
    """Search the weights for a point satisfying every inequality (minimax).

    Parameters
    ----------
    spec : MOISpec
    workers : int, optional
        LocalCluster workers for the nonlinear batches (default: the spec's
        ``search.workers``; 1 runs in this process).
    progress : callable, optional
        ``progress(evaluations_done, budget, best_objective)`` after every batch; the count
        is the number of candidates designed and evaluated, never above the budget.
    max_evaluations : int, optional
        Override the spec's budget.
    scheduler : str, optional
        A dask scheduler address (default: the spec's ``search.scheduler``).
    executor : trms_hil.engine.dist.Executor, optional
        An open executor (overrides ``workers`` and ``scheduler``).
    record : callable, optional
        ``record(row)`` for every evaluated candidate as soon as its batch is done (the
        rows of ``MOIResult.evaluated``: point, objective, stage, error, values).
    lazy : bool
        Evaluate a trial of the search only as far as the search's decision needs
        (default): its linear providers cheapest first, stopping once its lower bound
        exceeds the energy of the member it competes with (stage ``"bounded"``, the
        objective that lower bound, only the values computed). The search (every point,
        the best, the history) is the same as with ``lazy=False``, which evaluates every
        trial completely (complete rows, e.g. for the Pareto figure).

    Returns
    -------
    MOIResult
        The best point, re-designed and evaluated over the whole scenario.
    """
    from trms_hil.engine.dist import open_executor

    nw = int(workers if workers is not None else spec.search.workers)
    addr = scheduler if scheduler is not None else (spec.search.scheduler or None)
    if executor is not None:
        return _run(spec, executor, progress, max_evaluations, record, lazy)
    with open_executor(nw if nw > 1 else None, addr) as ex:
        return _run(spec, ex, progress, max_evaluations, record, lazy)


def _run(spec: MOISpec, ex: Any, progress: Any, max_evaluations: int | None,
         record: Any = None, lazy: bool = True) -> MOIResult:  # fmt: skip
    t0 = time.perf_counter()
    budget = int(max_evaluations if max_evaluations is not None else spec.search.max_evaluations)
    budget = max(1, budget)
    ev = _evaluator(spec, ex)
    vs = spec.variables
    start = spec.start_point()
    u0 = np.array([v.to_unit(start[v.name]) for v in vs])
    history: list[float] = []
    evaluated: list[dict[str, Any]] = []
    state: dict[str, Any] = {"n": 0, "best_f": math.inf, "best_u": u0}

    def point(u: np.ndarray) -> dict[str, float]:
        # a spec's [optimum] is a design point: with method "none" (--no-search) it is
        # designed exactly, not through its image in the unit cube (which maps back within
        # an ulp; an ulp of a weight moves a near-optimal H∞ controller by up to 3e-5:
        # controllers/moi_rate.toml). In the DE search the start member passes through
        # scipy's scaling of the population, exact only where that keeps u0's bits. A spec
        # without [optimum] maps its start values as before (the shipped baselines'
        # recorded optima are those images).
        if spec.optimum and np.array_equal(u, u0):
            return dict(start)
        return {v.name: v.from_unit(x) for v, x in zip(vs, u)}

    class _Budget(Exception):
        pass

    def batch(us: np.ndarray, targets: np.ndarray | None = None) -> np.ndarray:
        """Objectives of the rows of ``us`` (at most the remaining budget is spent);
        ``targets``: the energies the trials compete with (see :func:`_run`)."""
        left = budget - state["n"]
        if left <= 0:
            raise _Budget
        rows = us[:left]
        bounds = None if targets is None else targets[: len(rows)].tolist()
        res = evaluate_points(spec, [point(u) for u in rows], ev, bounds=bounds)
        for r in res:
            row = {"point": r.point, "objective": r.objective, "stage": r.stage,
                   "error": r.error, "values": r.values}  # fmt: skip
            evaluated.append(row)
            if record is not None:
                record(row)
        fs = np.array([r.objective for r in res], dtype=float)
        for u, f in zip(rows, fs):
            if f < state["best_f"]:
                state["best_f"], state["best_u"] = float(f), np.array(u)
        state["n"] += len(rows)
        history.append(state["best_f"])
        if progress is not None:
            progress(state["n"], budget, state["best_f"])
        if len(rows) < len(us):  # the budget ends inside this generation
            raise _Budget
        return fs

    nvar = len(vs)
    target = spec.search.target
    npop = max(5, spec.search.popsize * nvar)
    if spec.search.method == "none" or nvar == 0 or budget < npop + 1:
        # the start point (and, with a budget below one generation, seeded LHS points)
        rng = np.random.default_rng(spec.search.seed)
        extra = rng.random((min(budget, npop) - 1, nvar)) if spec.search.method != "none" else None
        pts = np.vstack([u0[None, :]] + ([extra] if extra is not None and len(extra) else []))
        batch(pts[: budget if spec.search.method != "none" else 1])
    else:
        # scipy's differential_evolution is this solver with rng=default_rng(seed); the
        # solver object itself gives each trial's target energy: in the deferred,
        # vectorized form trial i competes with member i and replaces it only if its
        # objective is <= that energy, so a trial whose lower bound already exceeds it
        # need not be evaluated further (lazy: the same search, bit for bit)
        from scipy.optimize._differentialevolution import DifferentialEvolutionSolver

        solver: Any = None

        def func(x: np.ndarray) -> np.ndarray:  # (nvar, S) -> (S,)
            us = np.atleast_2d(x.T)
            e = None if solver is None else np.asarray(solver.population_energies, dtype=float)
            ok = lazy and e is not None and e.shape == (us.shape[0],) and np.isfinite(e).all()
            return batch(us, e.copy() if ok and e is not None else None)

        def stop(intermediate_result: Any) -> bool:
            return state["best_f"] <= target or state["n"] >= budget

        maxiter = max(0, -(-(budget - npop) // npop))  # the last generation may be cut
        init = np.random.default_rng(spec.search.seed).random((npop, nvar))
        init[0] = u0  # the start point is a member of the first generation
        solver = DifferentialEvolutionSolver(
            func, [(0.0, 1.0)] * nvar, popsize=spec.search.popsize, maxiter=maxiter,
            init=init, rng=np.random.default_rng(spec.search.seed), vectorized=True,
            updating="deferred", polish=False, tol=0.0, atol=0.0, callback=stop,
        )  # fmt: skip
        try:
            with solver:
                solver.solve()
        except _Budget:
            pass
    best = point(state["best_u"])
    final = evaluate_points(spec, [best], ev, final=True, keep_artifacts=True)[0]
    if final.error or final.artifact is None:
        from trms_hil.design.synthesis import SynthesisError

        raise SynthesisError(f"MOI: no admissible design found (last error: {final.error})")
    ineq = inequality_results(spec, final.values)
    res = MOIResult(spec, best, final.objective, ineq, final.values, None, state["n"],
                    time.perf_counter() - t0, tuple(history), ev.loops_run,
                    ev.settings.n_plants, tuple(evaluated))  # fmt: skip
    return replace(res, artifact=_annotate(final.artifact, res))


def _annotate(art: Any, res: MOIResult) -> Any:
    """Put spec, optimum, achieved values and inequalities into the artifact."""
    spec = res.spec
    raw = dict(spec.raw)
    raw["optimum"] = {k: float(v) for k, v in res.point.items()}
    achieved = {
        "objective": _jnum(res.objective),
        "satisfied": res.satisfied,
        "musts_satisfied": res.musts_satisfied,
        "binding": res.binding(),
        "inequalities": [q.as_dict() for q in res.inequalities],
        "values": {k: _jnum(v) for k, v in sorted(res.values.items())},
        "evaluations": res.evaluations,
    }
    return art.replace(spec=raw, achieved=achieved)


def print_report(res: MOIResult, file: Any = None) -> None:
    """Every inequality with bound, achieved value and whether it binds (rich table)."""
    from rich.console import Console
    from rich.table import Table

    console = Console(file=file or sys.stderr)
    table = Table(
        title=f"MOI: {res.spec.source}  worst ratio {res.objective:.3f}  ({'satisfied' if res.satisfied else 'NOT satisfied'})"
    )
    for col in ("inequality", "priority", "bound", "achieved", "ratio", "ok", "binds"):
        table.add_column(col)
    for q in res.inequalities:
        table.add_row(
            q.label,
            q.priority,
            f"{q.bound:g}",
            f"{q.value:.4g}",
            f"{q.ratio:.3f}",
            "yes" if q.satisfied else "NO",
            "*" if q.binding else "",
        )
    console.print(table)
    console.print("point: " + ", ".join(f"{k}={v:.4g}" for k, v in res.point.items()))
