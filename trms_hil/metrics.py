"""Step-response metrics of a run (the paper's Table 5), from the archive or a CSV.

Cutting into steps
------------------
A step starts at every sample ``k`` where a reference changes by more than
``MetricsParams.min_step`` (``|r[k] - r[k-1]|``); its *window* lasts up to the next step
on *either* axis (or the end of the run), so a step on pitch is judged only while yaw's
reference is still. Time zero of a step is ``t[k]``, the first sample carrying the new
reference. A reference that is non-zero from the first sample is not a step.

Which steps are measured
------------------------
A step is measured only if the service was RUNNING on every sample of its window, from
its first to its last sample, and the window is complete. Otherwise it is *excluded*
(listed with the reason, never averaged):

- a sample of the window is not RUNNING (a FAILSAFE, with its reason, a disarm ...):
  "FAILSAFE (SENSOR_TIMEOUT) from 4.60 s";
- the recording stops before the window's end: the run ended early or the file is
  truncated ("recording ends at 45.3 s, before the run's end at 80 s");
- fewer than ``min_samples`` finite samples in the window.

The state is known when the data carry the ``state`` column (every archive does); data
without it (a CSV of your own) are taken as RUNNING throughout.

Per step, with ``r0`` the reference before and ``r1`` after, ``d = yfinal - r0`` and the
normalised response ``z = (y - r0) / d``:

- rise time: first time ``z >= 0.9`` minus first time ``z >= 0.1`` (10-90 %);
- settling time: time from the step until ``|z - 1|`` stays below 0.02 (the 2 % band of
  the step size) to the end of the window. **Settled rule**: the response must be inside
  the band over at least the window's tail (its last ``tail_fraction``, 10 %, the same
  samples that give the steady state). A step that entered the band later than that, or
  is outside it at the end, is *not settled* (NaN; ``settled`` false), never its window
  length: 9.92 s into a 10 s window is not settled, 8.9 s is;
- overshoot: ``100·(max z − 1)`` if positive, else 0 (% of the step size); undershoot:
  ``−100·min z`` if ``min z < 0`` (initial inverse response);
- steady-state error: ``r1 − mean(y)`` over the last 10 % of the window (rad);
- IAE ``∫|r − y| dt`` and ISE ``∫(r − y)² dt`` over the window (trapezoid);
- control effort ``∫u² dt`` (V²·s) and peak ``|u|`` of the axis's input (pitch: u1,
  yaw: u2);
- coupling peak: ``max |r_other − y_other|`` on the other axis during the window.

``yfinal`` is the new reference ``r1`` (``final_value="reference"``, the default: "of the
step size") or the mean of ``y`` over the last 10 % of the window
(``final_value="measured"``, what python-control and MATLAB use when no final value is
given).

Relation to python-control's ``step_info`` and MATLAB's ``stepinfo``
----------------------------------------------------------------------
These are the ``step_info`` definitions applied to ``z`` with ``final_output=1``: with the
same samples the rise time, settling time, overshoot and undershoot are identical
(tested) for every step that settles before the window's tail. Differences:

1. ``step_info`` assumes the response starts at 0 and measures against the final value
   alone; we measure against ``yfinal − r0`` (MATLAB's ``yinit`` argument), so steps from
   a non-zero level (0.2 → 0, −0.2 → 0) are judged on their size. ``step_info`` cannot
   even be given such a step: it treats ``final_output=0`` as unset (``if yfinal:``) and
   falls back to the last sample.
2. ``step_info`` raises IndexError when the response never reaches 10 %/90 %; we return
   NaN (null in JSON) and count the step.
3. ``step_info`` calls a response settled if its last sample is inside the band; we ask
   for the whole tail (above).
4. Times are taken at samples, not interpolated between them (like ``step_info``); MATLAB
   may differ by up to one sample period.
5. Peak time here is the time of the largest ``z``; ``step_info`` takes ``argmax |y|``.

Aggregation per axis
--------------------
``settling_time_s``, ``rise_time_s`` and ``overshoot_pct`` are means over the measured
steps where they are defined (settling: the settled steps); ``worst`` holds the maxima,
and is null (NaN) for settling/rise when at least one measured step did not settle/rise
(the worst is then "not settled"); ``n_unsettled`` / ``n_no_rise`` count those steps and
``excluded`` lists the steps not measured.

Text
----
Every table (demo, ``metrics``, ``compare``) prints settling, rise, overshoot in that
order (the paper's Table 5), with three significant digits (:func:`fmt_sig`), "not
settled" for a step that did not settle and "—" for a value that is undefined. JSON
keeps the full floats.
"""

from __future__ import annotations

import csv
import io
import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from trms_hil.core.types import FailsafeReason, State

__all__ = [
    "AXES",
    "PAPER_TABLE4",
    "PAPER_TABLE5",
    "AxisMetrics",
    "ExcludedStep",
    "MetricsParams",
    "RunMetrics",
    "StepMetrics",
    "UserTable",
    "compute_metrics",
    "exclusion_lines",
    "fmt_sig",
    "format_steps",
    "format_table",
    "metrics_from_columns",
    "metrics_from_run",
    "read_user_table",
]

AXES = ("pitch", "yaw")

#: The paper's Table 4 (simulation): settling time pitch, yaw [s] and the overshoot
#: remark (PLOS ONE 10.1371/journal.pone.0300305; the paper prints the unit as "rad/s").
PAPER_TABLE4: dict[str, dict[str, Any]] = {
    "loop_shaping": {"label": "H∞ LSC", "settling_s": (3.5, 4.0), "overshoot": "minor"},
    "mixed_sensitivity": {
        "label": "H∞ mixed sensitivity",
        "settling_s": (3.2, 3.6),
        "overshoot": "minor",
    },
    "moi": {"label": "H∞ mixed optimization (MOI)", "settling_s": (2.0, 2.5), "overshoot": "zero"},
}

#: The paper's Table 5 (experiment on the authors' rig): (pitch, yaw) settling [s],
#: rise [s], overshoot [%].
PAPER_TABLE5: dict[str, dict[str, Any]] = {
    "moi": {
        "label": "Proposed H∞ MOI",
        "settling_s": (13.16, 12.43),
        "rise_s": (4.17, 3.23),
        "overshoot_pct": (2.10, 2.59),
    },
    "fractional_pid": {
        "label": "Fractional-order PID [45]",
        "settling_s": (19.97, 17.77),
        "rise_s": (5.87, 8.79),
        "overshoot_pct": (38.03, 37.65),
    },
    "model_free": {
        "label": "Model-free control [46]",
        "settling_s": (15.45, 12.17),
        "rise_s": (3.51, 1.97),
        "overshoot_pct": (34.62, 31.85),
    },
    "ilc": {
        "label": "Iterative learning control [47]",
        "settling_s": (18.76, 16.25),
        "rise_s": (8.36, 5.23),
        "overshoot_pct": (20.13, 17.69),
    },
}

#: Why Table 5 of the paper is not a target for a simulated run.
RIG_CAVEAT = (
    "measured on the authors' physical rig with their own steps and sensors; "
    "not comparable with a simulated run"
)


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
        Fraction of the window used for the steady state (0.1); a settled step is inside
        the band over at least this tail.
    min_samples : int
        Windows with fewer finite samples are excluded.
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
        if not self.min_step > 0.0:
            raise ValueError(f"min_step must be > 0, got {self.min_step}")


def _num(x: float | None) -> float | None:
    return None if x is None or not math.isfinite(x) else float(x)


@dataclass(frozen=True)
class StepMetrics:
    """Metrics of one measured step of one axis (times in s from the step, angles in rad)."""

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

    @property
    def settled(self) -> bool:
        """Whether the step settled (see the settled rule in the module docstring)."""
        return math.isfinite(self.settling_time_s)

    def to_json(self) -> dict[str, Any]:
        """JSON-ready dict (NaN as null), settling/rise/overshoot first."""
        d: dict[str, Any] = {
            "axis": self.axis,
            "t_start_s": self.t_start_s,
            "t_end_s": self.t_end_s,
            "initial_rad": self.initial_rad,
            "final_rad": self.final_rad,
            "step_rad": _num(self.step_rad),
            "settling_time_s": _num(self.settling_time_s),
            "settled": self.settled,
            "rise_time_s": _num(self.rise_time_s),
            "overshoot_pct": _num(self.overshoot_pct),
        }
        for k, v in self.__dict__.items():
            if k not in d:
                d[k] = _num(v) if isinstance(v, float) else v
        return d


@dataclass(frozen=True)
class ExcludedStep:
    """A step found in the references but not measured, and why."""

    axis: str
    t_start_s: float
    t_end_s: float
    initial_rad: float
    final_rad: float
    reason: str

    @property
    def step_rad(self) -> float:
        """Reference step size r1 − r0."""
        return self.final_rad - self.initial_rad

    def to_json(self) -> dict[str, Any]:
        """JSON-ready dict."""
        return {
            "axis": self.axis,
            "t_start_s": self.t_start_s,
            "t_end_s": self.t_end_s,
            "initial_rad": self.initial_rad,
            "final_rad": self.final_rad,
            "step_rad": self.step_rad,
            "reason": self.reason,
        }


def _mean(values: list[float]) -> float:
    finite = [v for v in values if math.isfinite(v)]
    return float(np.mean(finite)) if finite else math.nan


def _max(values: list[float]) -> float:
    finite = [v for v in values if math.isfinite(v)]
    return float(np.max(finite)) if finite else math.nan


@dataclass(frozen=True)
class AxisMetrics:
    """The measured and the excluded steps of one axis, and their aggregates.

    Attributes
    ----------
    axis : str
        "pitch" or "yaw".
    steps : tuple of StepMetrics
        Measured steps.
    excluded : tuple of ExcludedStep
        Steps not measured, with the reason.
    in_data : bool
        False when the data hold no signal of this axis (a single-axis file).
    """

    axis: str
    steps: tuple[StepMetrics, ...]
    excluded: tuple[ExcludedStep, ...] = ()
    in_data: bool = True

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
        """Measured steps that did not settle by their window's end."""
        return sum(1 for s in self.steps if not s.settled)

    @property
    def n_no_rise(self) -> int:
        """Measured steps that never reached the upper rise limit."""
        return sum(1 for v in self._vals("rise_time_s") if not math.isfinite(v))

    def worst(self) -> dict[str, float]:
        """Worst value over the measured steps of each metric.

        Settling (rise) time is NaN when a step did not settle (rise): the worst is then
        "not settled", not the largest settled value.
        """
        return {
            "settling_time_s": math.nan
            if self.n_unsettled
            else _max(self._vals("settling_time_s")),
            "rise_time_s": math.nan if self.n_no_rise else _max(self._vals("rise_time_s")),
            "overshoot_pct": _max(self._vals("overshoot_pct")),
            "steady_state_error_rad": _max([abs(v) for v in self._vals("steady_state_error_rad")]),
            "iae_rad_s": _max(self._vals("iae_rad_s")),
            "coupling_peak_rad": _max(self._vals("coupling_peak_rad")),
            "u_peak_v": _max(self._vals("u_peak_v")),
        }

    def to_json(self) -> dict[str, Any]:
        """``{settling_time_s, rise_time_s, overshoot_pct, ..., worst, steps, excluded}``."""
        return {
            "settling_time_s": _num(self.settling_time_s),
            "rise_time_s": _num(self.rise_time_s),
            "overshoot_pct": _num(self.overshoot_pct),
            "steady_state_error_rad": _num(_mean(self._vals("steady_state_error_rad"))),
            "iae_rad_s": _num(_mean(self._vals("iae_rad_s"))),
            "ise_rad2_s": _num(_mean(self._vals("ise_rad2_s"))),
            "effort_v2_s": _num(_mean(self._vals("effort_v2_s"))),
            "coupling_peak_rad": _num(_mean(self._vals("coupling_peak_rad"))),
            "in_data": self.in_data,
            "n_steps": len(self.steps),
            "n_unsettled": self.n_unsettled,
            "n_no_rise": self.n_no_rise,
            "n_excluded": len(self.excluded),
            "worst": {k: _num(v) for k, v in self.worst().items()},
            "steps": [s.to_json() for s in self.steps],
            "excluded": [e.to_json() for e in self.excluded],
        }


@dataclass(frozen=True)
class RunMetrics:
    """Metrics of both axes.

    Attributes
    ----------
    pitch, yaw : AxisMetrics
    params : MetricsParams
        The definitions used.
    notes : tuple of str
        What the reader noticed about the data (truncated file, ...).
    """

    pitch: AxisMetrics
    yaw: AxisMetrics
    params: MetricsParams = field(default_factory=MetricsParams)
    notes: tuple[str, ...] = ()

    def axis(self, name: str) -> AxisMetrics:
        """``"pitch"`` or ``"yaw"``."""
        if name not in AXES:
            raise KeyError(name)
        return self.pitch if name == "pitch" else self.yaw

    @property
    def n_steps(self) -> int:
        """Measured steps of both axes."""
        return len(self.pitch.steps) + len(self.yaw.steps)

    def to_json(self) -> dict[str, Any]:
        """``{"pitch": {...}, "yaw": {...}, "definitions": {...}, "notes": [...]}``."""
        p = self.params
        return {
            "pitch": self.pitch.to_json(),
            "yaw": self.yaw.to_json(),
            "definitions": {
                "rise": f"{p.rise_limits[0] * 100:g}-{p.rise_limits[1] * 100:g} % of the step",
                "settling_band": p.settling_band,
                "settled": f"inside the band over at least the last {p.tail_fraction:g} of "
                "the window",
                "final_value": p.final_value,
                "min_step_rad": p.min_step,
                "measured": "steps whose whole window is RUNNING and recorded",
                "aggregate": "mean over measured steps where defined; worst = max, null if "
                "a step did not settle/rise",
            },
            "notes": list(self.notes),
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
) -> StepMetrics | str:
    """The metrics of one window, or the reason it cannot be measured."""
    valid = np.isfinite(t) & np.isfinite(y)
    if int(valid.sum()) < p.min_samples:
        return f"{int(valid.sum())} finite sample(s) in the window (fewer than {p.min_samples})"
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
        return "measured final value equals the initial reference (no step to normalise)"
    z = (yv - r0) / d
    lo, hi = p.rise_limits
    i_lo, i_hi = _first(z >= lo), _first(z >= hi)
    rise = float(tv[i_hi] - tv[i_lo]) if i_lo is not None and i_hi is not None else nan
    outside = np.flatnonzero(np.abs(z - 1.0) >= p.settling_band)
    settled = 0 if outside.size == 0 else int(outside[-1]) + 1
    # settled only if inside the band over the whole tail (see the module docstring)
    settling = float(tv[settled]) if settled <= len(tv) - n_tail else nan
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


def _state_name(code: float) -> str:
    try:
        return State(int(code)).name
    except ValueError:
        return f"state {int(code)}"


def _reason_name(code: float) -> str:
    try:
        return FailsafeReason(int(code)).name
    except ValueError:
        return f"reason {int(code)}"


def _not_running(
    t: np.ndarray, state: np.ndarray, reason: np.ndarray | None, sl: slice
) -> str | None:
    """Why the window ``sl`` is not RUNNING throughout (None if it is)."""
    s = state[sl]
    bad = np.flatnonzero(~(s == int(State.RUNNING)))
    if bad.size == 0:
        return None
    i = int(bad[0])
    code = s[i]
    # name the start of that episode (it may have begun before this window)
    k = (sl.start or 0) + i
    same = state == code if math.isfinite(float(code)) else ~np.isfinite(state)
    while k > 0 and same[k - 1]:
        k -= 1
    ts = float(t[k])
    if not math.isfinite(float(code)):
        return f"state unknown from {ts:.2f} s"
    name = _state_name(code)
    if int(code) == int(State.FAILSAFE) and reason is not None:
        r = reason[k:]
        nz = r[np.isfinite(r) & (r != 0)]
        if nz.size:
            return f"{name} ({_reason_name(nz[0])}) from {ts:.2f} s"
    return f"{name} from {ts:.2f} s"


def compute_metrics(
    t_s: np.ndarray,
    ref_pitch: np.ndarray,
    pitch: np.ndarray,
    ref_yaw: np.ndarray,
    yaw: np.ndarray,
    u1: np.ndarray | None = None,
    u2: np.ndarray | None = None,
    params: MetricsParams | None = None,
    *,
    state: np.ndarray | None = None,
    failsafe_reason: np.ndarray | None = None,
    end_s: float | None = None,
    axes: Sequence[str] = AXES,
    notes: Sequence[str] = (),
) -> RunMetrics:
    """Cut a run into steps and compute the metrics of every measurable step.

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
    state : array, optional
        The service state per sample (:class:`trms_hil.core.types.State` codes); steps
        whose window is not RUNNING throughout are excluded. None: RUNNING throughout.
    failsafe_reason : array, optional
        Failsafe reason codes per sample, named in the exclusion reason.
    end_s : float, optional
        When the run was meant to end (the scenario's duration; ``inf`` for "unknown,
        but the recording was cut"): a last window that stops earlier than one sample
        period before it is excluded.
    axes : sequence of str
        The axes present in the data (a single-axis file gives one); the others are
        reported with ``in_data`` false.
    notes : sequence of str
        Carried into :attr:`RunMetrics.notes`.

    Returns
    -------
    RunMetrics
        ``.pitch`` and ``.yaw`` with per-step metrics and the excluded steps;
        ``.to_json()`` for the CLI.

    Raises
    ------
    ValueError
        If the arrays differ in length or ``t_s`` is not increasing.
    """
    p = params or MetricsParams()
    t = np.asarray(t_s, dtype=np.float64)
    n = len(t)
    arrays = {
        "ref_pitch": np.asarray(ref_pitch, dtype=np.float64),
        "pitch": np.asarray(pitch, dtype=np.float64),
        "ref_yaw": np.asarray(ref_yaw, dtype=np.float64),
        "yaw": np.asarray(yaw, dtype=np.float64),
        "u1": np.full(n, np.nan) if u1 is None else np.asarray(u1, dtype=np.float64),
        "u2": np.full(n, np.nan) if u2 is None else np.asarray(u2, dtype=np.float64),
    }
    st = None if state is None else np.asarray(state, dtype=np.float64)
    fr = None if failsafe_reason is None else np.asarray(failsafe_reason, dtype=np.float64)
    if st is not None:
        arrays["state"] = st
    if fr is not None:
        arrays["failsafe_reason"] = fr
    for name, a in arrays.items():
        if a.shape != t.shape:
            raise ValueError(f"{name} has shape {a.shape}, t_s has {t.shape}")
    if t.ndim != 1:
        raise ValueError("t_s must be one-dimensional")
    ft = t[np.isfinite(t)]
    if ft.size > 1 and np.any(np.diff(ft) <= 0):
        raise ValueError("t_s must be strictly increasing")
    unknown = [a for a in axes if a not in AXES]
    if unknown:
        raise ValueError(f"unknown axis {unknown[0]!r} (pitch or yaw)")
    starts = {
        a: _step_indices(arrays[f"ref_{a}"], p.min_step) if a in axes else np.zeros(0, int)
        for a in AXES
    }
    boundaries = np.unique(np.concatenate([starts["pitch"], starts["yaw"], [n]]))
    cut_reason = None
    if end_s is not None and ft.size:
        dt = float(np.median(np.diff(ft))) if ft.size > 1 else 0.0
        last = float(ft[-1])
        if last < end_s - 1.5 * dt:
            cut_reason = (
                f"recording cut at {last:.2f} s (file truncated)"
                if math.isinf(end_s)
                else f"recording ends at {last:.2f} s, before the run's end at {end_s:g} s"
            )
    result: dict[str, AxisMetrics] = {}
    for axis, other, u in (("pitch", "yaw", "u1"), ("yaw", "pitch", "u2")):
        r, y = arrays[f"ref_{axis}"], arrays[axis]
        ro, yo = arrays[f"ref_{other}"], arrays[other]
        steps: list[StepMetrics] = []
        excluded: list[ExcludedStep] = []
        for k in starts[axis]:
            end = int(boundaries[np.searchsorted(boundaries, k, side="right")])
            sl = slice(int(k), end)
            r0 = float(r[k - 1])
            why = None if st is None else _not_running(t, st, fr, sl)
            if why is None and end == n and cut_reason is not None:
                why = cut_reason
            m: StepMetrics | str = (
                why
                if why is not None
                else _one_step(axis, t[sl], r[sl], y[sl], arrays[u][sl], ro[sl], yo[sl], r0, p)
            )
            if isinstance(m, str):
                excluded.append(
                    ExcludedStep(axis, float(t[k]), float(t[end - 1]), r0, float(r[k]), m)
                )
            else:
                steps.append(m)
        result[axis] = AxisMetrics(axis, tuple(steps), tuple(excluded), axis in axes)
    return RunMetrics(result["pitch"], result["yaw"], p, tuple(notes))


#: Accepted names for each signal: archive column names, then export (CSV) names.
SIGNAL_NAMES: dict[str, tuple[str, ...]] = {
    "t_s": ("t_s", "t"),
    "ref_pitch": ("ref_pitch_rad", "ref_pitch"),
    "pitch": ("pitch_rad", "pitch"),
    "ref_yaw": ("ref_yaw_rad", "ref_yaw"),
    "yaw": ("yaw_rad", "yaw"),
    "u1": ("u1_v", "u1"),
    "u2": ("u2_v", "u2"),
    "state": ("state",),
    "failsafe_reason": ("failsafe_reason",),
}


def metrics_from_columns(
    columns: Mapping[str, np.ndarray],
    params: MetricsParams | None = None,
    *,
    end_s: float | None = None,
    notes: Sequence[str] = (),
) -> RunMetrics:
    """:func:`compute_metrics` on a column mapping with archive or export names.

    Time and at least one axis (reference and measurement) are required; an axis with
    neither column is absent (``in_data`` false). ``state`` and ``failsafe_reason``
    columns, when present, restrict the measured steps to RUNNING windows.

    Raises
    ------
    KeyError
        If time is missing, no axis is complete, or an axis has one of its two columns.
    """
    found: dict[str, np.ndarray | None] = {}
    for key, names in SIGNAL_NAMES.items():
        found[key] = next((np.asarray(columns[n]) for n in names if n in columns), None)
    if found["t_s"] is None:
        raise KeyError("missing column t_s or t (time)")
    axes = []
    for axis in AXES:
        have_r, have_y = found[f"ref_{axis}"] is not None, found[axis] is not None
        if have_r and have_y:
            axes.append(axis)
        elif have_r or have_y:
            key = axis if have_r else f"ref_{axis}"
            raise KeyError(f"missing column {' or '.join(SIGNAL_NAMES[key])}")
    if not axes:
        raise KeyError(
            "missing columns: no axis with a reference and a measurement "
            "(ref_pitch and pitch, or ref_yaw and yaw)"
        )
    t = np.asarray(found["t_s"], dtype=np.float64)
    nan = np.full(t.shape, np.nan)
    zero = np.zeros(t.shape)
    return compute_metrics(
        t,
        found["ref_pitch"] if found["ref_pitch"] is not None else zero,
        found["pitch"] if found["pitch"] is not None else nan,
        found["ref_yaw"] if found["ref_yaw"] is not None else zero,
        found["yaw"] if found["yaw"] is not None else nan,
        found["u1"],
        found["u2"],
        params,
        state=found["state"],
        failsafe_reason=found["failsafe_reason"],
        end_s=end_s,
        axes=axes,
        notes=notes,
    )


def run_end_s(metadata: Mapping[str, Any]) -> float | None:
    """The intended end of a run from its archive metadata (the scenario's duration)."""
    scenario = metadata.get("scenario")
    if isinstance(scenario, Mapping):
        d = scenario.get("duration_s")
        if isinstance(d, (int, float)) and math.isfinite(d) and d > 0:
            return float(d)
    return None


def metrics_from_run(run: Any, params: MetricsParams | None = None) -> RunMetrics:
    """The metrics of an archived run (:class:`trms_hil.telemetry.archive.Run`).

    RUNNING windows only; the scenario's duration in the run metadata is the intended
    end (a run that stopped early, or a truncated file, loses its last window).
    """
    end = run_end_s(getattr(run, "metadata", {}) or {})
    notes: list[str] = []
    if getattr(run, "truncated", False):
        notes.append("archive truncated (a killed writer): complete batches only")
        if end is None:
            end = math.inf
    return metrics_from_columns(run.columns, params, end_s=end, notes=notes)


# ----------------------------------------------------------------------------- user files
#: Canonical signal names accepted by ``--columns`` and their archive names.
USER_SIGNALS: dict[str, str] = {
    "t": "t_s",
    "ref_pitch": "ref_pitch_rad",
    "pitch": "pitch_rad",
    "ref_yaw": "ref_yaw_rad",
    "yaw": "yaw_rad",
    "u1": "u1_v",
    "u2": "u2_v",
    "state": "state",
}

TIME_UNITS: dict[str, float] = {"s": 1.0, "ms": 1e-3, "us": 1e-6}
ANGLE_UNITS: dict[str, float] = {"rad": 1.0, "deg": math.pi / 180.0}


class UserTableError(ValueError):
    """A user's data file that cannot be read as a table (one-line message)."""


@dataclass(frozen=True)
class UserTable:
    """A user's CSV read into archive-named columns in SI units.

    Attributes
    ----------
    columns : dict
        ``t_s``, ``ref_pitch_rad``, ``pitch_rad`` ... (those present).
    delimiter : str
        The delimiter found (``","``, ``";"``, ``"\\t"``, ``" "`` for whitespace).
    truncated : bool
        The last line was cut (fewer fields, no end of line): dropped.
    header : tuple of str
        The file's column names (or "0", "1", ... without a header).
    notes : tuple of str
        Warnings (a time axis that looks like ms, a dropped last line).
    """

    columns: dict[str, np.ndarray]
    delimiter: str
    truncated: bool
    header: tuple[str, ...] = ()
    notes: tuple[str, ...] = ()


def parse_column_map(text: str | None) -> dict[str, str]:
    """``"t=time,pitch=theta"`` -> ``{"t": "time", "pitch": "theta"}`` (validated)."""
    if not text:
        return {}
    out: dict[str, str] = {}
    for part in text.split(","):
        if not part.strip():
            continue
        key, sep, value = part.partition("=")
        key, value = key.strip(), value.strip()
        if not sep or not key or not value:
            raise UserTableError(f"--columns: {part.strip()!r} is not SIGNAL=COLUMN")
        if key not in USER_SIGNALS:
            raise UserTableError(
                f"--columns: unknown signal {key!r} (one of {', '.join(USER_SIGNALS)})"
            )
        if key in out:
            raise UserTableError(f"--columns: {key!r} given twice")
        out[key] = value
    return out


def _sniff(sample: str) -> str:
    lines = [ln for ln in sample.splitlines() if ln.strip() and not ln.lstrip().startswith("#")]
    head = "\n".join(lines[:20])
    if not head:
        return ","
    try:
        return csv.Sniffer().sniff(head, delimiters=",;\t|").delimiter
    except csv.Error:
        return " "  # whitespace-separated (or a single column)


def _to_float(cell: str, decimal_comma: bool) -> float:
    c = cell.strip()
    if decimal_comma:
        c = c.replace(",", ".")
    return float(c)


def read_user_table(
    path: str | os.PathLike[str],
    *,
    columns: Mapping[str, str] | None = None,
    time_unit: str = "s",
    angle_unit: str = "rad",
) -> UserTable:
    """Read a user's CSV (any common delimiter) into archive-named SI columns.

    Parameters
    ----------
    path : path
        The file. Lines starting with ``#`` are comments. The delimiter (``,`` ``;``
        tab ``|`` or whitespace) is sniffed; with ``;`` a decimal comma is accepted.
        The first line is the header, unless it is all numbers: then columns are named
        by their 0-based index ("0", "1", ...) and ``columns`` must name them.
    columns : mapping, optional
        Canonical signal -> the file's column (``{"t": "time_ms", "pitch": "theta"}``);
        unmapped signals are looked up under their canonical or archive name.
    time_unit : {"s", "ms", "us"}
        Unit of the time column.
    angle_unit : {"rad", "deg"}
        Unit of the references and measurements.

    Raises
    ------
    UserTableError
        Unreadable, empty, ragged or non-numeric file, a mapped column that is not there.
    """
    if time_unit not in TIME_UNITS:
        raise UserTableError(f"unknown time unit {time_unit!r} (s, ms or us)")
    if angle_unit not in ANGLE_UNITS:
        raise UserTableError(f"unknown angle unit {angle_unit!r} (rad or deg)")
    p = Path(path)
    try:
        raw = p.read_bytes()
    except FileNotFoundError:
        raise UserTableError(f"{p}: no such file") from None
    except IsADirectoryError:
        raise UserTableError(f"{p}: is a directory") from None
    except OSError as exc:
        raise UserTableError(f"{p}: unreadable ({exc.strerror})") from None
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError:
        raise UserTableError(f"{p}: not a text file (not UTF-8)") from None
    if "\x00" in text:
        raise UserTableError(f"{p}: not a text file (NUL bytes)")
    delim = _sniff(text[:8192])
    lines = [
        (i, ln)
        for i, ln in enumerate(text.splitlines(), start=1)
        if ln.strip() and not ln.lstrip().startswith("#")
    ]
    if not lines:
        raise UserTableError(f"{p}: empty file (no header, no data)")

    def split(line: str) -> list[str]:
        if delim == " ":
            return line.split()
        return next(csv.reader(io.StringIO(line), delimiter=delim))

    decimal_comma = delim == ";"
    first = [c.strip() for c in split(lines[0][1])]
    try:
        [_to_float(c, decimal_comma) for c in first]
        header = [str(j) for j in range(len(first))]
        body = lines
    except ValueError:
        header = first
        body = lines[1:]
    if any(not h for h in header):
        raise UserTableError(f"{p}: header row has empty column names")
    if len(set(header)) != len(header):
        dup = next(h for h in header if header.count(h) > 1)
        raise UserTableError(f"{p}: column {dup!r} appears twice in the header")
    truncated = False
    notes: list[str] = []
    if body and not text.endswith(("\n", "\r")):
        lineno, last = body[-1]
        if len(split(last)) < len(header):
            truncated = True
            body = body[:-1]
            notes.append(f"line {lineno} cut short (file truncated): dropped")
    values: list[list[float]] = [[] for _ in header]
    for lineno, line in body:
        row = split(line)
        if len(row) != len(header):
            raise UserTableError(f"{p} line {lineno}: {len(row)} fields, header has {len(header)}")
        for j, cell in enumerate(row):
            try:
                values[j].append(_to_float(cell, decimal_comma))
            except ValueError:
                raise UserTableError(
                    f"{p} line {lineno} column {header[j]!r}: not a number {cell.strip()!r}"
                ) from None
    table = {h: np.asarray(v, dtype=np.float64) for h, v in zip(header, values, strict=True)}
    mapping = dict(columns or {})
    out: dict[str, np.ndarray] = {}
    for key, archive in USER_SIGNALS.items():
        if key in mapping:
            name = mapping[key]
            if name not in table:
                raise UserTableError(
                    f"{p}: --columns {key}={name}: no column {name!r} "
                    f"(the file has {', '.join(header)})"
                )
            out[archive] = table[name]
        else:
            for name in (archive, key):
                if name in table:
                    out[archive] = table[name]
                    break
    if "t_s" in out:
        out["t_s"] = out["t_s"] * TIME_UNITS[time_unit]
        ft = out["t_s"][np.isfinite(out["t_s"])]
        if ft.size > 2:
            dt = float(np.median(np.diff(ft)))
            if time_unit == "s" and dt >= 0.5:
                notes.append(
                    f"median sample interval {dt:g} s: are the times in ms or us? "
                    "(--time-unit ms|us)"
                )
    scale = ANGLE_UNITS[angle_unit]
    for name in ("ref_pitch_rad", "pitch_rad", "ref_yaw_rad", "yaw_rad"):
        if name in out:
            out[name] = out[name] * scale
    return UserTable(out, delim, truncated, tuple(header), tuple(notes))


# ----------------------------------------------------------------------------- text
def fmt_sig(v: float | None, digits: int = 3) -> str:
    """``v`` with ``digits`` significant digits, no float noise, "—" if undefined.

    Trailing zeros are kept (they are significant); 0 is "0"; values of ``10**digits``
    and more are printed as integers, below 1e-3 in scientific notation.

    >>> fmt_sig(0.8699999999999999), fmt_sig(13.164), fmt_sig(0.0), fmt_sig(1234.5)
    ('0.870', '13.2', '0', '1234')
    >>> fmt_sig(-1.5625e-05), fmt_sig(0.0123456)
    ('-1.56e-05', '0.0123')
    """
    if v is None or not math.isfinite(v):
        return "—"
    if v == 0:
        return "0"
    if abs(v) >= 10 ** digits:
        return f"{v:.0f}"
    if abs(v) < 1e-3:
        return f"{v:.{digits - 1}e}"
    mag = math.floor(math.log10(abs(v)))
    decimals = max(0, digits - 1 - mag)
    text = f"{v:.{decimals}f}"
    if len(text.lstrip("-").replace(".", "").lstrip("0")) > digits:  # 9.9951 -> 10.00
        text = f"{v:.{max(0, decimals - 1)}f}"
    return text


def _settling_cell(mean: float, worst: float, n_unsettled: int) -> str:
    w = "not settled" if n_unsettled else fmt_sig(worst)
    return f"{fmt_sig(mean)} ({w})"


def _axis_cells(a: AxisMetrics) -> list[str]:
    if not a.in_data:
        return ["not in the data", "", "", ""]
    w = a.worst()
    found = len(a.steps) + len(a.excluded)
    steps = f"{len(a.steps)}" if not a.excluded else f"{len(a.steps)} of {found}"
    if not a.steps:
        return [steps, "—", "—", "—"]
    rise_w = "no rise" if a.n_no_rise else fmt_sig(w["rise_time_s"])
    return [
        steps,
        _settling_cell(a.settling_time_s, w["settling_time_s"], a.n_unsettled),
        f"{fmt_sig(a.rise_time_s)} ({rise_w})",
        f"{fmt_sig(a.overshoot_pct)} ({fmt_sig(w['overshoot_pct'])})",
    ]


def _rows(rows: Sequence[Sequence[str]], widths: Sequence[int]) -> list[str]:
    return ["  " + "".join(f"{c:<{w}}" for c, w in zip(r, widths, strict=False)).rstrip()
            for r in rows]  # fmt: skip


_HEAD = ("axis", "steps", "settling [s]", "rise [s]", "overshoot [%]")
_WIDTHS = (8, 9, 22, 20, 16)


def _paper(v: float) -> str:
    return f"{v:g}"


def format_table(
    result: RunMetrics, *, title: str | None = None, source: str | None = None
) -> str:
    """Table 5 of a run as text: one row per axis, then the exclusions.

    Parameters
    ----------
    result : RunMetrics
    title : str, optional
        First line (default: "Table 5 ... (mean over the measured steps, worst in
        parentheses)").
    source : {"simulation", "rig", None}
        What the run is. "simulation": the paper's simulated figures (Table 4) are the
        comparison, its rig figures (Table 5) follow apart with a caveat; "rig": the
        paper's Table 5 is the comparison; None: no paper figures.
    """
    lines = [
        title
        or "Table 5 measured from the run (mean over the measured steps, worst in parentheses)"
    ]
    rows: list[list[str]] = [list(_HEAD)]
    for axis in AXES:
        rows.append([axis, *_axis_cells(result.axis(axis))])
    lines += _rows(rows, _WIDTHS)
    t4, t5 = PAPER_TABLE4["moi"], PAPER_TABLE5["moi"]
    sim = [
        [f"  {axis}", "", _paper(t4["settling_s"][i]), "—", "0 (zero overshoot)"]
        for i, axis in enumerate(AXES)
    ]
    rig = [
        [f"  {axis}", "", _paper(t5["settling_s"][i]), _paper(t5["rise_s"][i]),
         _paper(t5["overshoot_pct"][i])]
        for i, axis in enumerate(AXES)
    ]  # fmt: skip
    if source == "simulation":
        lines.append("  the paper's H∞ MOI in simulation (Table 4), comparable with this run:")
        lines += _rows(sim, _WIDTHS)
        lines.append("  the paper's H∞ MOI on its rig (Table 5), apart:")
        lines.append(f"  ({RIG_CAVEAT})")
        lines += _rows(rig, _WIDTHS)
    elif source == "rig":
        lines.append("  the paper's H∞ MOI on its rig (Table 5):")
        lines += _rows(rig, _WIDTHS)
    lines += exclusion_lines(result)
    lines += [f"  note: {n}" for n in result.notes]
    return "\n".join(lines)


def _step_label(axis: str, t0: float, r0: float, r1: float) -> str:
    return f"{axis} step at {t0:.2f} s ({r0:g} → {r1:g} rad)"


def exclusion_lines(result: RunMetrics) -> list[str]:
    """One line per step not settled or excluded (indented by two spaces)."""
    out = []
    for axis in AXES:
        a = result.axis(axis)
        for s in a.steps:
            if not s.settled:
                out.append(
                    f"  not settled: {_step_label(axis, s.t_start_s, s.initial_rad, s.final_rad)}"
                    f" by the end of its {fmt_sig(s.t_end_s - s.t_start_s)} s window"
                )
        for e in a.excluded:
            out.append(
                f"  excluded: {_step_label(axis, e.t_start_s, e.initial_rad, e.final_rad)}: "
                f"{e.reason}"
            )
    return out


def format_steps(result: RunMetrics) -> str:
    """Every step as a text table (measured, then excluded with the reason)."""
    head = ("axis", "t0 [s]", "step [rad]", "settling [s]", "rise [s]", "overshoot [%]",
            "e_ss [rad]", "IAE [rad·s]", "coupling [rad]")  # fmt: skip
    widths = (8, 9, 12, 14, 10, 15, 12, 13, 14)
    rows: list[list[str]] = [list(head)]
    for axis in AXES:
        for s in result.axis(axis).steps:
            rows.append([
                axis, f"{s.t_start_s:.2f}", fmt_sig(s.step_rad),
                fmt_sig(s.settling_time_s) if s.settled else "not settled",
                fmt_sig(s.rise_time_s) if math.isfinite(s.rise_time_s) else "no rise",
                fmt_sig(s.overshoot_pct), fmt_sig(s.steady_state_error_rad),
                fmt_sig(s.iae_rad_s), fmt_sig(s.coupling_peak_rad),
            ])  # fmt: skip
        for e in result.axis(axis).excluded:
            rows.append([axis, f"{e.t_start_s:.2f}", fmt_sig(e.step_rad), f"excluded: {e.reason}"])
    return "\n".join(_rows(rows, widths))
