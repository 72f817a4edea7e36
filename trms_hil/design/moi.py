"""Method of inequalities (MOI) over the H∞ weights (the paper's Section 3.3, Fig. 10).

A TOML spec lists the design variables (weight fields, with ranges) and inequalities
``metric <= bound`` (see :mod:`trms_hil.design.evaluate` for metric names). The search
minimizes the worst normalized violation ``max_i value_i / bound_i`` (minimax; a design
satisfies the spec when it is <= 1) by seeded differential evolution whose generations
are evaluated in parallel processes, and stops early once the worst ratio is below the
spec's ``target``. The best point is re-synthesized and returned with every inequality
(bound, achieved value, ratio, binding or not).

Spec layout::

    [design]      kind, structure ("ndi"|"linear"), discretization, prewarp_rad_s,
                  gamma_min, gamma_max, gamma_rtol, backoff
    [weights]     the base WeightSet (Wp, Wu, Wn, M: one table per axis; Gd)
    [[variable]]  name, paths = ["Wp.0.wb_rad_s", ...] (all set to the same value),
                  min, max, scale = "log"|"linear", start
    [[inequality]] metric, bound, (name)
    [evaluation]  scenario, perturbed_plants, perturbation, perturbation_seed
    [search]      method ("de" | "local" | "none"), seed, max_evaluations, popsize, step
                  (local), target, workers
    [optimum]     optional: variable values to design at when method = "none"
"""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from sim.tomlfile import read_toml
from trms_hil.core.errors import ConfigError
from trms_hil.design.evaluate import AXES, METRICS, EvalSettings
from trms_hil.design.pipeline import DesignOptions
from trms_hil.design.weights import WeightSet

__all__ = [
    "Inequality",
    "InequalityResult",
    "MOIResult",
    "MOISpec",
    "Variable",
    "evaluate_point",
    "load_spec",
    "parse_spec",
    "run_moi",
]

PENALTY = 1e3  # objective of a candidate whose synthesis or simulation failed
_GROUPS = ("linear", "nonlinear", "perturbed")


@dataclass(frozen=True)
class Variable:
    """A design variable: one value written to one or more weight fields."""

    name: str
    paths: tuple[str, ...]
    lo: float
    hi: float
    scale: str = "log"
    start: float | None = None

    def to_unit(self, value: float) -> float:
        if self.scale == "log":
            return (math.log(value) - math.log(self.lo)) / (math.log(self.hi) - math.log(self.lo))
        return (value - self.lo) / (self.hi - self.lo)

    def from_unit(self, u: float) -> float:
        u = min(max(float(u), 0.0), 1.0)
        if self.scale == "log":
            return math.exp(math.log(self.lo) + u * (math.log(self.hi) - math.log(self.lo)))
        return self.lo + u * (self.hi - self.lo)


@dataclass(frozen=True)
class Inequality:
    """``metric <= bound``."""

    metric: str
    bound: float
    name: str = ""

    @property
    def label(self) -> str:
        return self.name or self.metric


@dataclass(frozen=True)
class SearchSettings:
    method: str = "de"
    seed: int = 1
    max_evaluations: int = 60
    popsize: int = 2
    target: float = 1.0
    workers: int = 1
    step: float = 0.08


@dataclass(frozen=True)
class MOISpec:
    """A parsed MOI spec (see the module docstring)."""

    kind: str
    options: DesignOptions
    weights: dict[str, Any]
    variables: tuple[Variable, ...]
    inequalities: tuple[Inequality, ...]
    evaluation: EvalSettings
    search: SearchSettings
    optimum: dict[str, float] = field(default_factory=dict)
    raw: dict[str, Any] = field(default_factory=dict)
    source: str = ""

    def groups(self) -> set[str]:
        """Which metric groups the inequalities need."""
        return {i.metric.split(".")[0] for i in self.inequalities if "." in i.metric}

    def start_point(self) -> dict[str, float]:
        out = {}
        for v in self.variables:
            if v.name in self.optimum:
                out[v.name] = float(self.optimum[v.name])
            elif v.start is not None:
                out[v.name] = v.start
            else:
                out[v.name] = v.from_unit(0.5)
        return out


# ------------------------------------------------------------------ parsing
def _num(where: str, value: Any, *, positive: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ConfigError(f"{where}: not a finite number ({value!r})")
    if positive and value <= 0:
        raise ConfigError(f"{where}: must be > 0 (got {value!r})")
    return float(value)


def _set_path(d: Any, path: str, value: float, where: str) -> None:
    """Write ``value`` at a dotted path (list indices as numbers), e.g. ``Wp.0.wb_rad_s``."""
    parts = path.split(".")
    node = d
    for i, part in enumerate(parts[:-1]):
        try:
            node = node[int(part)] if isinstance(node, list) else node[part]
        except (KeyError, IndexError, ValueError, TypeError):
            raise ConfigError(
                f"{where}: path {path!r}: no {'.'.join(parts[: i + 1])!r} in the base table"
            ) from None
    last = parts[-1]
    if isinstance(node, list) and last.isdigit() and int(last) < len(node):
        node[int(last)] = float(value)
        return
    if not isinstance(node, dict):
        raise ConfigError(f"{where}: path {path!r} does not end in a table field")
    node[last] = int(round(value)) if last == "order" else float(value)


_SUBTABLE = {"hinf_moi": "weights", "hinf_lsc": "lsc", "hinf_mixsyn": "mixsyn", "pid": "pid"}


_KNOWN_METRICS = {"gamma", "linear.loop.inv_disk_margin"} | {
    f"{g}.{a}.{m}"
    for g in _GROUPS
    for a in AXES
    for m in (*METRICS, "mean_settling_time_s", "mean_overshoot_pct", "mean_rise_time_s")
}


def parse_spec(data: dict[str, Any], source: str = "spec") -> MOISpec:
    """Validate a spec dictionary (decoded TOML)."""
    import copy

    known = {"design", "weights", "variable", "inequality", "evaluation", "search", "optimum"}
    for key in data:
        if key not in known:
            raise ConfigError(
                f"{source}: unknown table [{key}] (expected one of {', '.join(sorted(known))})"
            )
    dz = dict(data.get("design", {}))
    kind = dz.pop("kind", "hinf_moi")
    if kind not in ("hinf_moi", "hinf_lsc", "hinf_mixsyn", "pid"):
        raise ConfigError(f"{source}: design.kind: unknown kind {kind!r}")
    allowed = {f for f in DesignOptions.__dataclass_fields__ if f != "params"}
    for k in dz:
        if k not in allowed and k not in ("lsc", "mixsyn", "pid"):
            raise ConfigError(f"{source}: design.{k}: unknown field")
    opts_kw = {k: v for k, v in dz.items() if k in allowed}
    try:
        options = DesignOptions(**opts_kw)
    except TypeError as exc:
        raise ConfigError(f"{source}: design: {exc}") from None
    weights = copy.deepcopy(data.get("weights", {}))
    if kind == "hinf_moi":
        WeightSet.from_dict(weights)  # validates
    variables = []
    names = set()
    for i, v in enumerate(data.get("variable", [])):
        where = f"{source}: variable[{i}]"
        name = v.get("name")
        if not isinstance(name, str) or not name:
            raise ConfigError(f"{where}: needs a name")
        if name in names:
            raise ConfigError(f"{where}: duplicate variable name {name!r}")
        names.add(name)
        paths = v.get("paths", [v["path"]] if "path" in v else [])
        if not paths:
            raise ConfigError(f"{where}: needs 'path' or 'paths'")
        lo = _num(f"{where}.min", v.get("min"), positive=v.get("scale", "log") == "log")
        hi = _num(f"{where}.max", v.get("max"))
        if not hi > lo:
            raise ConfigError(f"{where}: max must be > min")
        scale = v.get("scale", "log")
        if scale not in ("log", "linear"):
            raise ConfigError(f"{where}.scale: must be 'log' or 'linear'")
        start = v.get("start")
        if start is not None:
            start = _num(f"{where}.start", start)
            if not lo <= start <= hi:
                raise ConfigError(f"{where}.start: {start} outside [{lo}, {hi}]")
        var = Variable(name, tuple(str(p) for p in paths), lo, hi, scale, start)
        base = weights if kind == "hinf_moi" else data.get("design", {}).get(_SUBTABLE[kind], {})
        for p in var.paths:
            _set_path(copy.deepcopy(base), p, var.from_unit(0.5), where)
        variables.append(var)
    ineqs = []
    for i, q in enumerate(data.get("inequality", [])):
        where = f"{source}: inequality[{i}]"
        metric = q.get("metric")
        if metric not in _KNOWN_METRICS:
            raise ConfigError(
                f"{where}: unknown metric {metric!r} (e.g. gamma, nonlinear.pitch.settling_time_s)"
            )
        ineqs.append(
            Inequality(
                metric, _num(f"{where}.bound", q.get("bound"), positive=True), q.get("name", "")
            )
        )
    ev = dict(data.get("evaluation", {}))
    try:
        evaluation = EvalSettings(**ev)
    except TypeError as exc:
        raise ConfigError(f"{source}: evaluation: {exc}") from None
    se = dict(data.get("search", {}))
    try:
        search = SearchSettings(**se)
    except TypeError as exc:
        raise ConfigError(f"{source}: search: {exc}") from None
    if search.method not in ("de", "local", "none"):
        raise ConfigError(
            f"{source}: search.method: must be 'de', 'local' or 'none' (got {search.method!r})"
        )
    optimum = {
        str(k): _num(f"{source}: optimum.{k}", v) for k, v in data.get("optimum", {}).items()
    }
    for k in optimum:
        if k not in names:
            raise ConfigError(f"{source}: optimum.{k}: not a variable")
    return MOISpec(
        kind,
        options,
        weights,
        tuple(variables),
        tuple(ineqs),
        evaluation,
        search,
        optimum,
        data,
        source,
    )


def load_spec(path: str | Path) -> MOISpec:
    """Read and validate a TOML spec."""
    return parse_spec(read_toml(path, "spec", ConfigError), str(path))


# ------------------------------------------------------------------ evaluation
def table_at(spec: MOISpec, point: dict[str, float]) -> dict[str, Any]:
    """The kind's base table (weights, or design.lsc/mixsyn/pid) with ``point`` written in."""
    import copy

    base = (
        spec.weights
        if spec.kind == "hinf_moi"
        else spec.raw.get("design", {}).get(_SUBTABLE[spec.kind], {})
    )
    w = copy.deepcopy(base)
    for v in spec.variables:
        for p in v.paths:
            _set_path(w, p, point[v.name], spec.source)
    return w


def weights_at(spec: MOISpec, point: dict[str, float]) -> WeightSet:
    """The WeightSet with the variables of ``point`` written into the base weights."""
    return WeightSet.from_dict(table_at(spec, point))


@dataclass(frozen=True)
class PointResult:
    """One evaluated candidate."""

    point: dict[str, float]
    values: dict[str, float]
    objective: float
    error: str = ""
    artifact: Any = None


def objective_of(spec: MOISpec, values: dict[str, float]) -> float:
    """Worst normalized violation ``max value/bound`` (inf/NaN count as a large penalty)."""
    worst = 0.0
    for q in spec.inequalities:
        v = values.get(q.metric, math.inf)
        r = v / q.bound if math.isfinite(v) else PENALTY / 10
        worst = max(worst, r)
    return worst


def build_candidate(spec: MOISpec, point: dict[str, float]) -> tuple[Any, float | None]:
    """Design at ``point``; returns (artifact, gamma)."""
    from trms_hil.design.baselines import design_from_spec

    return design_from_spec(spec, point)


def evaluate_point(
    spec: MOISpec, point: dict[str, float], keep_artifact: bool = False, final: bool = True
) -> PointResult:
    """Design at ``point`` and evaluate every inequality group the spec needs.

    ``final=False`` (inside the search) applies ``search_perturbed_duration_s``.
    """
    from threadpoolctl import threadpool_limits

    from trms_hil.core.errors import TrmsError
    from trms_hil.design.evaluate import evaluate_artifact

    groups = spec.groups()
    settings = replace(
        spec.evaluation,
        nonlinear=("nonlinear" in groups) and spec.evaluation.nonlinear,
        perturbed_plants=spec.evaluation.perturbed_plants if "perturbed" in groups else 0,
    )
    if not final and spec.evaluation.search_perturbed_duration_s is not None:
        settings = replace(
            settings, perturbed_duration_s=spec.evaluation.search_perturbed_duration_s
        )
    with threadpool_limits(1):
        try:
            art, gamma = build_candidate(spec, point)
        except (TrmsError, np.linalg.LinAlgError, ValueError) as exc:
            return PointResult(point, {}, PENALTY, " ".join(str(exc).split()))
        try:
            values = evaluate_artifact(art, settings, gamma)
        except (TrmsError, np.linalg.LinAlgError, ValueError, FloatingPointError) as exc:
            return PointResult(point, {}, PENALTY, " ".join(str(exc).split()))
    return PointResult(
        point, values, objective_of(spec, values), "", art if keep_artifact else None
    )


class _Objective:
    """Picklable evaluation of a unit-cube point (for the process pool)."""

    def __init__(self, spec: MOISpec) -> None:
        self.spec = spec

    def point(self, u: Sequence[float] | np.ndarray) -> dict[str, float]:
        return {v.name: v.from_unit(x) for v, x in zip(self.spec.variables, u)}

    def __call__(self, u: Sequence[float] | np.ndarray) -> PointResult:
        return evaluate_point(self.spec, self.point(u), final=False)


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

    def as_dict(self) -> dict[str, Any]:
        return {
            "name": self.label,
            "metric": self.metric,
            "bound": self.bound,
            "value": _jnum(self.value),
            "ratio": _jnum(self.ratio),
            "satisfied": self.satisfied,
            "binding": self.binding,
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

    @property
    def satisfied(self) -> bool:
        return all(q.satisfied for q in self.inequalities)

    def binding(self) -> list[str]:
        return [q.label for q in self.inequalities if q.binding]

    def summary(self) -> dict[str, Any]:
        return {
            "satisfied": self.satisfied,
            "objective": _jnum(self.objective),
            "point": self.point,
            "binding": self.binding(),
            "inequalities": [q.as_dict() for q in self.inequalities],
            "evaluations": self.evaluations,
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
                q.label, q.metric, q.bound, v, r, r <= 1.0, r >= bind_ratio or r == worst
            )
        )
    return tuple(out)


# ------------------------------------------------------------------ search
def run_moi(
    spec: MOISpec,
    workers: int | None = None,
    progress: Callable[[int, int, float], None] | None = None,
    max_evaluations: int | None = None,
) -> MOIResult:
    """Search the weights for a point satisfying every inequality (minimax, seeded DE).

    Parameters
    ----------
    spec : MOISpec
    workers : int, optional
        Parallel processes (default: the spec's ``search.workers``).
    progress : callable, optional
        ``progress(evaluations_done, budget, best_objective)`` after every batch.
    max_evaluations : int, optional
        Override the spec's budget.

    Returns
    -------
    MOIResult
        The best point, re-designed, with the artifact and every inequality.
    """
    t0 = time.perf_counter()
    nw = max(1, int(workers if workers is not None else spec.search.workers))
    budget = int(max_evaluations if max_evaluations is not None else spec.search.max_evaluations)
    obj = _Objective(spec)
    nvar = len(spec.variables)
    start = spec.start_point()
    u0 = np.array([v.to_unit(start[v.name]) for v in spec.variables])
    history: list[float] = []
    n_eval = 0
    best_u, best_f = u0, math.inf
    pool = None
    if nw > 1:
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor

        pool = ProcessPoolExecutor(max_workers=nw, mp_context=mp.get_context("fork"))

    def evaluate_batch(us: list[np.ndarray]) -> list[float]:
        nonlocal n_eval, best_u, best_f
        if pool is not None:
            res = list(pool.map(obj, us))
        else:
            res = [obj(u) for u in us]
        fs = []
        for u, r in zip(us, res):
            n_eval += 1
            fs.append(r.objective)
            if r.objective < best_f:
                best_f, best_u = r.objective, np.array(u)
        history.append(best_f)
        if progress is not None:
            progress(n_eval, budget, best_f)
        return fs

    try:
        if spec.search.method == "none" or nvar == 0 or budget <= 1:
            evaluate_batch([u0])
        elif spec.search.method == "local":
            _local_search(
                evaluate_batch,
                u0,
                nvar,
                budget,
                spec.search.seed,
                max(2, nw) * 2,
                spec.search.target,
                spec.search.step,
            )
        else:
            _differential_evolution(
                evaluate_batch,
                u0,
                nvar,
                budget,
                spec.search.seed,
                spec.search.popsize,
                spec.search.target,
            )
    finally:
        if pool is not None:
            pool.shutdown()
    point = obj.point(best_u)
    final = evaluate_point(spec, point, keep_artifact=True)
    if final.error:
        from trms_hil.design.synthesis import SynthesisError

        raise SynthesisError(f"MOI: no admissible design found (last error: {final.error})")
    ineq = inequality_results(spec, final.values)
    res = MOIResult(
        spec,
        point,
        final.objective,
        ineq,
        final.values,
        None,
        n_eval,
        time.perf_counter() - t0,
        tuple(history),
    )
    art = _annotate(final.artifact, res)
    return replace(res, artifact=art)


def _differential_evolution(
    evaluate_batch: Callable[[list[np.ndarray]], list[float]],
    u0: np.ndarray,
    nvar: int,
    budget: int,
    seed: int,
    popsize: int,
    target: float,
) -> None:
    """Seeded DE/rand-to-best/1/bin in the unit cube; generations evaluated as batches.

    The start point is a member of the initial population (the rest Latin hypercube), so
    a start that already satisfies the spec ends the search after one generation.
    """
    rng = np.random.default_rng(seed)
    npop = max(4, popsize * nvar)
    # Latin hypercube for the rest of the population
    lhs = (
        rng.permuted(np.tile(np.arange(npop - 1), (nvar, 1)), axis=1).T
        + rng.random((npop - 1, nvar))
    ) / (npop - 1)
    # keep the population near the start point: mix LHS with local perturbations
    local = np.clip(u0 + 0.15 * rng.standard_normal((npop - 1, nvar)), 0, 1)
    pop = np.vstack([u0, np.where(rng.random((npop - 1, 1)) < 0.5, lhs, local)])
    fit = np.array(evaluate_batch(list(pop)))
    used = npop
    F, CR = 0.6, 0.8
    while used < budget and float(np.min(fit)) > target:
        n_this = min(npop, budget - used)
        ib = int(np.argmin(fit))
        trials = []
        idx = rng.permutation(npop)[:n_this]
        for i in idx:
            a, b = rng.choice([j for j in range(npop) if j != i], 2, replace=False)
            mutant = pop[i] + F * (pop[ib] - pop[i]) + F * (pop[a] - pop[b])
            cross = rng.random(nvar) < CR
            cross[rng.integers(nvar)] = True
            trial = np.clip(np.where(cross, mutant, pop[i]), 0.0, 1.0)
            trials.append(trial)
        ft = evaluate_batch(trials)
        used += n_this
        for i, tr, f in zip(idx, trials, ft):
            if f <= fit[i]:
                pop[i], fit[i] = tr, f


def _local_search(
    evaluate_batch: Callable[[list[np.ndarray]], list[float]],
    u0: np.ndarray,
    nvar: int,
    budget: int,
    seed: int,
    lam: int,
    target: float,
    step: float,
) -> None:
    """Seeded (1+λ) evolution strategy in the unit cube around the incumbent.

    Each generation samples λ Gaussian moves of size σ (per coordinate) around the best
    point so far; σ grows by 1.5 after an improving generation and shrinks by 0.6
    otherwise (a success rule in the spirit of the moving-boundaries process: small moves
    that push the worst normalized violation down). Stops at the budget or the target.
    """
    rng = np.random.default_rng(seed)
    sigma = step
    # first generation: the start point and λ-1 moves around it (keeps every worker busy)
    first = [np.array(u0, dtype=float)] + [
        np.clip(u0 + sigma * rng.standard_normal(nvar), 0.0, 1.0)
        for _ in range(min(lam, budget) - 1)
    ]
    fs0 = evaluate_batch(first)
    used = len(first)
    i0 = int(np.argmin(fs0))
    best_u, best_f = first[i0], fs0[i0]
    while used < budget and best_f > target and sigma > 1e-4:
        n = min(lam, budget - used)
        cand = [np.clip(best_u + sigma * rng.standard_normal(nvar), 0.0, 1.0) for _ in range(n)]
        fs = evaluate_batch(cand)
        used += n
        i = int(np.argmin(fs))
        if fs[i] < best_f:
            best_u, best_f = cand[i], fs[i]
            sigma = min(0.3, sigma * 1.5)
        else:
            sigma *= 0.6


def _annotate(art: Any, res: MOIResult) -> Any:
    """Put spec, optimum, achieved values and inequalities into the artifact."""
    spec = res.spec
    raw = dict(spec.raw)
    raw["optimum"] = {k: float(v) for k, v in res.point.items()}
    achieved = {
        "objective": _jnum(res.objective),
        "satisfied": res.satisfied,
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
    for col in ("inequality", "bound", "achieved", "ratio", "ok", "binds"):
        table.add_column(col)
    for q in res.inequalities:
        table.add_row(
            q.label,
            f"{q.bound:g}",
            f"{q.value:.4g}",
            f"{q.ratio:.3f}",
            "yes" if q.satisfied else "NO",
            "*" if q.binding else "",
        )
    console.print(table)
    console.print("point: " + ", ".join(f"{k}={v:.4g}" for k, v in res.point.items()))
