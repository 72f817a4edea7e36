"""Step-response metrics of a run (the paper's Table 5), from the archive or a CSV.

Cutting into steps
------------------
A step starts at every sample ``k`` where a reference changes by more than
``MetricsParams.min_step`` (``|r[k] - r[k-1]|``); it lasts up to the next step on
*either* axis (or the end of the run), so a step on pitch is judged only while yaw's
reference is still. Time zero of a step is ``t[k]``, the first sample carrying the new
reference. A reference that is non-zero from the first sample is not a step.

Per step, with ``r0`` the reference before and ``r1`` after, ``d = yfinal - r0`` and the
normalised response ``z = (y - r0) / d``:

- rise time: first time ``z >= 0.9`` minus first time ``z >= 0.1`` (10-90 %);
- settling time: time from the step until ``|z - 1|`` stays below 0.02 (the 2 % band of
  the step size) to the end of the segment; NaN if the last sample is outside the band;
- overshoot: ``100·(max z − 1)`` if positive, else 0 (% of the step size); undershoot:
  ``−100·min z`` if ``min z < 0`` (initial inverse response);
- steady-state error: ``r1 − mean(y)`` over the last 10 % of the segment (rad);
- IAE ``∫|r − y| dt`` and ISE ``∫(r − y)² dt`` over the segment (trapezoid);
- control effort ``∫u² dt`` (V²·s) and peak ``|u|`` of the axis's input (pitch: u1,
  yaw: u2);
- coupling peak: ``max |r_other − y_other|`` on the other axis during the segment.

``yfinal`` is the new reference ``r1`` (``final_value="reference"``, the default: "of the
step size") or the mean of ``y`` over the last 10 % of the segment
(``final_value="measured"``, what python-control and MATLAB use when no final value is
given).

Relation to python-control's ``step_info`` and MATLAB's ``stepinfo``
----------------------------------------------------------------------
These are the ``step_info`` definitions applied to ``z`` with ``final_output=1``: with the
same samples the rise time, settling time, overshoot and undershoot are identical
(tested). Differences:

1. ``step_info`` assumes the response starts at 0 and measures against the final value
   alone; we measure against ``yfinal − r0`` (MATLAB's ``yinit`` argument), so steps from
   a non-zero level (0.2 → 0, −0.2 → 0) are judged on their size. ``step_info`` cannot
   even be given such a step: it treats ``final_output=0`` as unset (``if yfinal:``) and
   falls back to the last sample.
2. ``step_info`` raises IndexError when the response never reaches 10 %/90 %; we return
   NaN (null in JSON) and count the step.
3. Times are taken at samples, not interpolated between them (like ``step_info``); MATLAB
   may differ by up to one sample period.
4. Peak time here is the time of the largest ``z``; ``step_info`` takes ``argmax |y|``.

Aggregation per axis: ``rise_time_s``, ``settling_time_s`` and ``overshoot_pct`` are means
over the steps where they are defined; ``worst`` holds the maxima (largest rise and
settling time, overshoot, |steady-state error|, coupling) and ``n_unsettled`` /
``n_no_rise`` count the steps where they are undefined.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

__all__ = [
    "AxisMetrics",
    "MetricsParams",
    "RunMetrics",
    "StepMetrics",
    "compute_metrics",
    "metrics_from_columns",
]

AXES = ("pitch", "yaw")


@dataclass(frozen=True)
class MetricsParams:
    """Definitions' parameters.

    Attributes
    ----------
    settling_band : float
        Settling band as a fraction of the step size (0.02).
    rise_limits : tuple of float
        Rise-time fractions (0.1, 0.9).
    min_step : float
        Smallest reference change that starts a step [rad].
    final_value : str
        "reference" (yfinal = new reference) or "measured" (tail mean of y).
    tail_fraction : float
        Fraction of the segment used for the steady state (0.1).
    min_samples : int
        Segments with fewer valid samples are skipped.
    """

    settling_band: float = 0.02
    rise_limits: tuple[float, float] = (0.1, 0.9)
    min_step: float = 1e-3
    final_value: str = "reference"
    tail_fraction: float = 0.1
    min_samples: int = 3

    def __post_init__(self) -> None:
        lo, hi = self.rise_limits
        if not 0.0 <= lo < hi <= 1.0:
            raise ValueError(f"rise_limits must satisfy 0 <= lo < hi <= 1, got {self.rise_limits}")
        if not 0.0 < self.settling_band < 1.0:
            raise ValueError(f"settling_band must be in (0, 1), got {self.settling_band}")
        if self.final_value not in ("reference", "measured"):
            raise ValueError(
                f"final_value must be 'reference' or 'measured', got {self.final_value!r}"
            )
        if not 0.0 < self.tail_fraction <= 1.0:
            raise ValueError(f"tail_fraction must be in (0, 1], got {self.tail_fraction}")
        if self.min_step <= 0.0:
            raise ValueError("min_step must be > 0")


def _num(x: float) -> float | None:
    return None if x is None or not math.isfinite(x) else float(x)


@dataclass(frozen=True)
class StepMetrics:
    """Metrics of one step of one axis (times in s from the step, angles in rad)."""

    axis: str
    t_start_s: float
    t_end_s: float
    initial_rad: float
    final_rad: float
    rise_time_s: float
    settling_time_s: float
    overshoot_pct: float
    undershoot_pct: float
    peak_time_s: float
    steady_state_error_rad: float
    iae_rad_s: float
    ise_rad2_s: float
    effort_v2_s: float
    u_peak_v: float
    coupling_peak_rad: float

    @property
    def step_rad(self) -> float:
        """Reference step size r1 − r0."""
        return self.final_rad - self.initial_rad

    def to_json(self) -> dict[str, Any]:
        """JSON-ready dict (NaN as null)."""
        d = {k: _num(v) if isinstance(v, float) else v for k, v in self.__dict__.items()}
        d["step_rad"] = _num(self.step_rad)
        return d


def _mean(values: list[float]) -> float:
    finite = [v for v in values if math.isfinite(v)]
    return float(np.mean(finite)) if finite else math.nan


def _max(values: list[float]) -> float:
    finite = [v for v in values if math.isfinite(v)]
    return float(np.max(finite)) if finite else math.nan


@dataclass(frozen=True)
class AxisMetrics:
    """All steps of one axis and their aggregates."""

    axis: str
    steps: tuple[StepMetrics, ...]

    def _vals(self, name: str) -> list[float]:
        return [float(getattr(s, name)) for s in self.steps]

    @property
    def rise_time_s(self) -> float:
        """Mean rise time over the steps where it is defined."""
        return _mean(self._vals("rise_time_s"))

    @property
    def settling_time_s(self) -> float:
        """Mean settling time over the steps that settled."""
        return _mean(self._vals("settling_time_s"))

    @property
    def overshoot_pct(self) -> float:
        """Mean overshoot over the steps."""
        return _mean(self._vals("overshoot_pct"))

    @property
    def n_unsettled(self) -> int:
        """Steps whose last sample is outside the settling band."""
        return sum(1 for v in self._vals("settling_time_s") if not math.isfinite(v))

    @property
    def n_no_rise(self) -> int:
        """Steps that never reached the upper rise limit."""
        return sum(1 for v in self._vals("rise_time_s") if not math.isfinite(v))

    def worst(self) -> dict[str, float]:
        """Worst value over the steps of each metric."""
        return {
            "rise_time_s": _max(self._vals("rise_time_s")),
            "settling_time_s": _max(self._vals("settling_time_s")),
            "overshoot_pct": _max(self._vals("overshoot_pct")),
            "steady_state_error_rad": _max([abs(v) for v in self._vals("steady_state_error_rad")]),
            "iae_rad_s": _max(self._vals("iae_rad_s")),
            "coupling_peak_rad": _max(self._vals("coupling_peak_rad")),
            "u_peak_v": _max(self._vals("u_peak_v")),
        }

    def to_json(self) -> dict[str, Any]:
        """``{rise_time_s, settling_time_s, overshoot_pct, ..., worst, steps}``."""
        return {
            "rise_time_s": _num(self.rise_time_s),
            "settling_time_s": _num(self.settling_time_s),
            "overshoot_pct": _num(self.overshoot_pct),
            "steady_state_error_rad": _num(_mean(self._vals("steady_state_error_rad"))),
            "iae_rad_s": _num(_mean(self._vals("iae_rad_s"))),
            "ise_rad2_s": _num(_mean(self._vals("ise_rad2_s"))),
            "effort_v2_s": _num(_mean(self._vals("effort_v2_s"))),
            "coupling_peak_rad": _num(_mean(self._vals("coupling_peak_rad"))),
            "n_steps": len(self.steps),
            "n_unsettled": self.n_unsettled,
            "n_no_rise": self.n_no_rise,
            "worst": {k: _num(v) for k, v in self.worst().items()},
            "steps": [s.to_json() for s in self.steps],
        }


@dataclass(frozen=True)
class RunMetrics:
    """Metrics of both axes."""

    pitch: AxisMetrics
    yaw: AxisMetrics
    params: MetricsParams = field(default_factory=MetricsParams)

    def axis(self, name: str) -> AxisMetrics:
        """``"pitch"`` or ``"yaw"``."""
        if name not in AXES:
            raise KeyError(name)
        return self.pitch if name == "pitch" else self.yaw

    def to_json(self) -> dict[str, Any]:
        """``{"pitch": {...}, "yaw": {...}, "definitions": {...}}``."""
        p = self.params
        return {
            "pitch": self.pitch.to_json(),
            "yaw": self.yaw.to_json(),
            "definitions": {
                "rise": f"{int(p.rise_limits[0] * 100)}-{int(p.rise_limits[1] * 100)} % of the step",
                "settling_band": p.settling_band,
                "final_value": p.final_value,
                "min_step_rad": p.min_step,
                "aggregate": "mean over steps where defined; worst = max",
            },
        }


def _step_indices(ref: np.ndarray, min_step: float) -> np.ndarray:
    d = np.abs(np.diff(ref))
    with np.errstate(invalid="ignore"):
        return np.nonzero(d > min_step)[0] + 1


def _trapz(y: np.ndarray, t: np.ndarray) -> float:
    if len(t) < 2:
        return 0.0
    return float(np.sum(0.5 * (y[1:] + y[:-1]) * np.diff(t)))


def _first(mask: np.ndarray) -> int | None:
    idx = np.flatnonzero(mask)
    return int(idx[0]) if idx.size else None


def _one_step(
    axis: str,
    t: np.ndarray,
    r: np.ndarray,
    y: np.ndarray,
    u: np.ndarray,
    r_other: np.ndarray,
    y_other: np.ndarray,
    r0: float,
    p: MetricsParams,
) -> StepMetrics | None:
    valid = np.isfinite(t) & np.isfinite(y)
    if int(valid.sum()) < p.min_samples:
        return None
    t0 = float(t[0])
    tv = t[valid] - t0
    yv = y[valid]
    r1 = float(r[0])
    n_tail = max(1, int(math.ceil(p.tail_fraction * len(yv))))
    y_tail = float(np.mean(yv[-n_tail:]))
    yfinal = r1 if p.final_value == "reference" else y_tail
    d = yfinal - r0
    nan = math.nan
    if abs(d) < 1e-12:
        return None
    z = (yv - r0) / d
    lo, hi = p.rise_limits
    i_lo, i_hi = _first(z >= lo), _first(z >= hi)
    rise = float(tv[i_hi] - tv[i_lo]) if i_lo is not None and i_hi is not None else nan
    outside = np.flatnonzero(np.abs(z - 1.0) >= p.settling_band)
    settled = 0 if outside.size == 0 else int(outside[-1]) + 1
    settling = float(tv[settled]) if settled < len(tv) else nan
    zmax = float(np.max(z))
    overshoot = 100.0 * (zmax - 1.0) if zmax > 1.0 else 0.0
    zmin = float(np.min(z))
    undershoot = -100.0 * zmin if zmin < 0.0 else 0.0
    peak_time = float(tv[int(np.argmax(z))])
    e = r[valid] - yv
    uv = u[np.isfinite(u)]
    tu = t[np.isfinite(u)]
    ov = np.isfinite(y_other) & np.isfinite(r_other)
    coupling = float(np.max(np.abs(r_other[ov] - y_other[ov]))) if ov.any() else nan
    return StepMetrics(
        axis=axis,
        t_start_s=t0,
        t_end_s=float(t[-1]),
        initial_rad=float(r0),
        final_rad=r1,
        rise_time_s=rise,
        settling_time_s=settling,
        overshoot_pct=overshoot,
        undershoot_pct=undershoot,
        peak_time_s=peak_time,
        steady_state_error_rad=r1 - y_tail,
        iae_rad_s=_trapz(np.abs(e), tv),
        ise_rad2_s=_trapz(e * e, tv),
        effort_v2_s=_trapz(uv * uv, tu) if uv.size else nan,
        u_peak_v=float(np.max(np.abs(uv))) if uv.size else nan,
        coupling_peak_rad=coupling,
    )


def compute_metrics(
    t_s: np.ndarray,
    ref_pitch: np.ndarray,
    pitch: np.ndarray,
    ref_yaw: np.ndarray,
    yaw: np.ndarray,
    u1: np.ndarray | None = None,
    u2: np.ndarray | None = None,
    params: MetricsParams | None = None,
) -> RunMetrics:
    """Cut a run into steps and compute the metrics of every step of both axes.

    Parameters
    ----------
    t_s : array
        Sample times [s], increasing.
    ref_pitch, pitch, ref_yaw, yaw : array
        References and measurements [rad], same length as ``t_s``.
    u1, u2 : array, optional
        Inputs after saturation [V] (effort and peak are NaN without them).
    params : MetricsParams, optional
        Definitions (defaults: 10-90 % rise, 2 % band, final value = reference).

    Returns
    -------
    RunMetrics
        ``.pitch`` and ``.yaw`` with per-step metrics; ``.to_json()`` for the CLI.

    Raises
    ------
    ValueError
        If the arrays differ in length or ``t_s`` is not increasing.
    """
    p = params or MetricsParams()
    t = np.asarray(t_s, dtype=np.float64)
    arrays = {
        "ref_pitch": np.asarray(ref_pitch, dtype=np.float64),
        "pitch": np.asarray(pitch, dtype=np.float64),
        "ref_yaw": np.asarray(ref_yaw, dtype=np.float64),
        "yaw": np.asarray(yaw, dtype=np.float64),
        "u1": np.full(len(t), np.nan) if u1 is None else np.asarray(u1, dtype=np.float64),
        "u2": np.full(len(t), np.nan) if u2 is None else np.asarray(u2, dtype=np.float64),
    }
    for name, a in arrays.items():
        if a.shape != t.shape:
            raise ValueError(f"{name} has shape {a.shape}, t_s has {t.shape}")
    if t.ndim != 1:
        raise ValueError("t_s must be one-dimensional")
    ft = t[np.isfinite(t)]
    if ft.size > 1 and np.any(np.diff(ft) <= 0):
        raise ValueError("t_s must be strictly increasing")
    starts = {
        "pitch": _step_indices(arrays["ref_pitch"], p.min_step),
        "yaw": _step_indices(arrays["ref_yaw"], p.min_step),
    }
    boundaries = np.unique(np.concatenate([starts["pitch"], starts["yaw"], [len(t)]]))
    result: dict[str, AxisMetrics] = {}
    for axis, other, u in (("pitch", "yaw", "u1"), ("yaw", "pitch", "u2")):
        r, y = arrays[f"ref_{axis}"], arrays[axis]
        ro, yo = arrays[f"ref_{other}"], arrays[other]
        steps: list[StepMetrics] = []
        for k in starts[axis]:
            end = int(boundaries[np.searchsorted(boundaries, k, side="right")])
            sl = slice(int(k), end)
            m = _one_step(
                axis, t[sl], r[sl], y[sl], arrays[u][sl], ro[sl], yo[sl], float(r[k - 1]), p
            )
            if m is not None:
                steps.append(m)
        result[axis] = AxisMetrics(axis, tuple(steps))
    return RunMetrics(result["pitch"], result["yaw"], p)


#: Accepted names for each signal: archive column names, then export (CSV) names.
SIGNAL_NAMES: dict[str, tuple[str, ...]] = {
    "t_s": ("t_s", "t"),
    "ref_pitch": ("ref_pitch_rad", "ref_pitch"),
    "pitch": ("pitch_rad", "pitch"),
    "ref_yaw": ("ref_yaw_rad", "ref_yaw"),
    "yaw": ("yaw_rad", "yaw"),
    "u1": ("u1_v", "u1"),
    "u2": ("u2_v", "u2"),
}


def metrics_from_columns(
    columns: Mapping[str, np.ndarray], params: MetricsParams | None = None
) -> RunMetrics:
    """:func:`compute_metrics` on a column mapping with archive or export names.

    Raises
    ------
    KeyError
        If a required signal (time, references, measurements) is missing.
    """
    found: dict[str, np.ndarray | None] = {}
    for key, names in SIGNAL_NAMES.items():
        found[key] = next((np.asarray(columns[n]) for n in names if n in columns), None)
        if found[key] is None and key not in ("u1", "u2"):
            raise KeyError(f"missing column {' or '.join(names)}")
    return compute_metrics(
        found["t_s"],  # type: ignore[arg-type]
        found["ref_pitch"],  # type: ignore[arg-type]
        found["pitch"],  # type: ignore[arg-type]
        found["ref_yaw"],  # type: ignore[arg-type]
        found["yaw"],  # type: ignore[arg-type]
        found["u1"],
        found["u2"],
        params,
    )
