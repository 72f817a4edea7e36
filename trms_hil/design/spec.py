"""The MOI spec: a TOML file parsed once into a frozen :class:`MOISpec`.

Spec layout::

    [design]      kind, structure ("ndi"|"linear"), discretization, prewarp_rad_s,
                  gamma_min, gamma_max, gamma_rtol, backoff
    [weights]     the base WeightSet (Wp, Wu, Wn, M: one table per axis; Gd); optional
                  Wn_rate = [pitch, yaw]: rate feedback, the rates measured with these
                  noise weights [rad/s] (a number: constant; or a Wn-like table);
                  absent: angles only
    [[variable]]  name, paths = ["Wp.0.wb_rad_s", ...] (all set to the same value),
                  min, max, scale = "log"|"linear", start
    [[inequality]] metric, bound, (name)
    [evaluation]  see :class:`trms_hil.design.evaluate.EvalSettings`
    [search]      method ("de" | "none"), seed, max_evaluations, popsize, target, workers,
                  scheduler
    [optimum]     optional: variable values to design at when method = "none"

Metric names are those the evaluation's registries produce
(:func:`trms_hil.design.evaluate.known_metrics`): a new provider there is a new metric
a spec may bound.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from sim.errors import ConfigError as _BaseConfigError
from sim.tomlfile import read_toml
from sim.validate import FieldSpec
from trms_hil.core.errors import ConfigError
from trms_hil.design.evaluate import EvalSettings, known_metrics
from trms_hil.design.pipeline import DesignOptions
from trms_hil.design.weights import WeightSet

__all__ = [
    "Inequality",
    "MOISpec",
    "SearchSettings",
    "Variable",
    "load_spec",
    "parse_spec",
    "table_at",
    "weights_at",
]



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
    """``metric <= bound``; ``priority`` ``"must"`` (default) or ``"aim"``: aims count only
    once every must holds (the MOI's objective is lexicographic, see
    :func:`trms_hil.design.moi.objective_of`), so a must (a margin) wins any conflict with
    an aim (speed)."""

    metric: str
    bound: float
    name: str = ""
    priority: str = "must"

    @property
    def label(self) -> str:
        return self.name or self.metric


@dataclass(frozen=True)
class SearchSettings:
    """``[search]``.

    Attributes
    ----------
    method : str
        ``"de"``: ``scipy.optimize.differential_evolution`` (vectorized: a generation is one
        batch); ``"none"``: the start point only.
    seed : int
        Seeds the search.
    max_evaluations : int
        Budget of candidate evaluations (designed and evaluated points, the start included).
    popsize : int
        Population = ``popsize`` × number of variables (at least 5).
    target : float
        Stop once the best worst-ratio is <= target (0: spend the whole budget).
    workers : int
        Dask LocalCluster workers for the nonlinear batches (1: in process).
    scheduler : str
        Address of a running dask scheduler ("" : none).
    """

    method: str = "de"
    seed: int = 1
    max_evaluations: int = 60
    popsize: int = 2
    target: float = 1.0
    workers: int = 1
    scheduler: str = ""

    def __post_init__(self) -> None:
        if self.method not in ("de", "none"):
            extra = (" (the hand-written 'local' search was replaced by scipy's 'de')"
                     if self.method == "local" else "")  # fmt: skip
            raise ConfigError(
                f"search.method: must be 'de' or 'none' (got {self.method!r}){extra}"
            )
        if self.max_evaluations < 1 or self.popsize < 1 or self.workers < 1:
            raise ConfigError("search: max_evaluations, popsize and workers must be >= 1")
        if not (math.isfinite(self.target) and self.target >= 0):
            raise ConfigError(f"search.target: must be >= 0, got {self.target!r}")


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
    # the one validation layer (sim.validate): type, finiteness (a huge integer too), bound
    try:
        return float(FieldSpec("float", "", 0.0 if positive else None, lo_open=True).check(value, where))
    except _BaseConfigError as exc:
        raise ConfigError(str(exc)) from None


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


def parse_spec(data: dict[str, Any], source: str = "spec") -> MOISpec:
    """Validate a spec dictionary (decoded TOML)."""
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
        ws = WeightSet.from_dict(weights)  # validates
        if ws.Wn_rate is not None and options.two_dof != "feedforward":
            raise ConfigError(
                f"{source}: weights.Wn_rate: rate feedback needs design.two_dof = "
                f"'feedforward' (got {options.two_dof!r})"
            )
    elif "Wn_rate" in weights:
        raise ConfigError(f"{source}: weights.Wn_rate: rate feedback needs design.kind = "
                          f"'hinf_moi' (got {kind!r})")  # fmt: skip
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
    known_metrics_ = known_metrics()
    for i, q in enumerate(data.get("inequality", [])):
        where = f"{source}: inequality[{i}]"
        metric = q.get("metric")
        if metric not in known_metrics_:
            raise ConfigError(
                f"{where}: unknown metric {metric!r} (e.g. gamma, nonlinear.pitch.settling_time_s)"
            )
        priority = q.get("priority", "must")
        if priority not in ("must", "aim"):
            raise ConfigError(f"{where}.priority: must be 'must' or 'aim' (got {priority!r})")
        ineqs.append(
            Inequality(
                metric, _num(f"{where}.bound", q.get("bound"), positive=True), q.get("name", ""),
                priority,
            )
        )  # fmt: skip
    ev = dict(data.get("evaluation", {}))
    try:
        evaluation = EvalSettings.from_table(ev)
    except TypeError as exc:
        raise ConfigError(f"{source}: evaluation: {exc}") from None
    except ConfigError as exc:
        raise ConfigError(f"{source}: {exc}") from None
    se = dict(data.get("search", {}))
    try:
        search = SearchSettings(**se)
    except TypeError as exc:
        raise ConfigError(f"{source}: search: {exc}") from None
    except ConfigError as exc:
        raise ConfigError(f"{source}: {exc}") from None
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


# ------------------------------------------------------------------ points
def table_at(spec: MOISpec, point: dict[str, float]) -> dict[str, Any]:
    """The kind's base table (weights, or design.lsc/mixsyn/pid) with ``point`` written in."""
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


