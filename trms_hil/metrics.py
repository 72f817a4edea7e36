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

Noisy recordings
----------------
A rig's angles carry sensor noise (the paper's 0.1° = 1.75 mrad, 1σ) and encoder counts
(2π/4096 = 1.53 mrad). The 2 % band of a 0.2 rad step is ±4 mrad, 2.3σ: judged sample by
sample, noise alone leaves the band every few dozen samples (the step is "not settled")
and the largest noise peak adds 2-3 % to the overshoot. Per measured step:

1. **Noise sigma.** Given (``MetricsParams.noise_sigma_rad``, a sensor spec; ``metrics
   --noise-sigma 0.1deg``) or estimated from the window's samples by
   :func:`estimate_noise_sigma` (rms of the second differences without their largest 1 %,
   over sqrt(6): noise plus quantization, what the band sees).
2. **Gate.** If 5σ fits in the band (``noise_gate``: ``σ·5 <= band·|d|``), the step is
   judged on its samples as above: noise-free data, and the default scenario's 0.3 mrad
   with the encoder (σ̂ 0.4-0.7 mrad against 4 mrad), give exactly the figures of the
   sample definitions. Otherwise (``noise_treated``):
3. **Smoothing.** Rise and settling are taken on an order-2 Savitzky-Golay smoothing of
   ``z`` over ``smooth_window_s`` (0.3 s: 31 samples at 100 Hz; zero phase, so no delay;
   exact for quadratics, so a step response's edges and tails are not shifted: measured,
   0 samples of bias on settling and rise for the responses of the tests and the
   experimental scenario's true angles). It divides the noise by 3.7 (σ_s = 0.27σ at
   31 samples); a window of tens of ms (2-5 samples) would divide it by less than 1.5.
   The overshoot (and undershoot and peak time) is taken on a smoothing over the step's
   rise time (at least ``smooth_window_s``, at most ``overshoot_window_max_s``, 1 s): the
   peak is as slow as the rise; it counts only if it exceeds 3σ of that smoothed signal
   (below it, 0: an overshoot smaller than the noise's is not resolved).
4. **Band.** ``max(settling_band·|d|, 3σ_s)`` (``band_noise_k``): widened only when the
   smoothed noise is comparable with the band (small steps); ``band_widened`` says so.
5. **Settling.** The first sample inside the band after the last one beyond it by more
   than ``exit_noise_k`` (1) σ_s, provided the tail rule holds (without the margin the
   smoothed noise re-crosses the band around a slow crossing; with it, a response within
   1σ_s of the band's edge is settled at its first entry). The *bracket*
   ``settling_early_s`` / ``settling_late_s`` is the last-exit settling time with the band
   widened / narrowed by ``bracket_noise_k`` (2) σ_s: where a response runs along the
   band's edge (within the noise), the settling time is not resolved by the data, and
   the bracket says by how much.

Known answers (tests/telemetry/test_metrics_noise.py): first- and second-order responses
(0.2/0.4 rad, overshoot 0-9.5 %) with 0.1° noise and the encoder, 20 seeds each, are
within 0.15 s (settling), 0.03 s (rise) and 0.5 % of the step (overshoot) of their
noise-free figures; the sample definitions say "not settled" and miss the overshoot by
up to 3.5 %. Every step reports ``noise_sigma_rad``, ``noise_source``, ``noise_treated``,
``smooth_window_s``, ``smoothed_sigma_rad``, ``overshoot_window_s``, ``band_rad``,
``band_widened`` and the bracket; the tables print a ``noise:`` line per treated axis. Steady-state error, IAE/ISE, effort and the coupling peak are computed on the
samples in every case (the means are unbiased by white noise; IAE and the coupling peak
include it).

Relation to python-control's ``step_info`` and MATLAB's ``stepinfo``
----------------------------------------------------------------------
These are the ``step_info`` definitions applied to ``z`` with ``final_output=1``: with the
same samples the rise time, settling time, overshoot and undershoot are identical
(tested) for every step that settles before the window's tail and is not noise-treated
(noise below the gate, or ``noise_sigma_rad=0``). Differences:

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
    "estimate_noise_sigma",
    "exclusion_lines",
    "fmt_sig",
    "format_steps",
    "format_table",
    "metrics_from_columns",
    "metrics_from_run",
    "noise_lines",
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
    noise_sigma_rad : float or None
        Measurement noise (1σ, rad) of the angles when known (a sensor spec: 0.1° is
        0.001745 rad); None: estimated per step from the data (:func:`estimate_noise_sigma`);
        0: no noise treatment at all.
    noise_gate : float
        A step is judged on the smoothed signal when its band (``settling_band`` of the
        step) is narrower than ``noise_gate`` noise sigmas (5); wider bands are judged on
        the samples as they are, exactly as without noise.
    smooth_window_s : float
        Savitzky-Golay window (order 2) for settling and rise of a noise-treated step [s].
    band_noise_k : float
        The settling band of a noise-treated step is at least ``band_noise_k`` sigmas of
        the smoothed signal (3); a band widened so is reported.
    exit_noise_k : float
        On a noise-treated step, only a departure beyond the band by more than
        ``exit_noise_k`` smoothed sigmas (1) counts as leaving it.
    bracket_noise_k : float
        The settling bracket of a noise-treated step: the settling times with the band
        widened and narrowed by ``bracket_noise_k`` smoothed sigmas (2).
    overshoot_window_max_s : float
        Longest Savitzky-Golay window for the overshoot (the window is the step's rise
        time, at least ``smooth_window_s``, at most this) [s].
    """

    settling_band: float = 0.02
    rise_limits: tuple[float, float] = (0.1, 0.9)
    min_step: float = 1e-3
    final_value: str = "reference"
    tail_fraction: float = 0.1
    min_samples: int = 3
    noise_sigma_rad: float | None = None
    noise_gate: float = 5.0
    smooth_window_s: float = 0.3
    band_noise_k: float = 3.0
    exit_noise_k: float = 1.0
    bracket_noise_k: float = 2.0
    overshoot_window_max_s: float = 1.0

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
        sig = self.noise_sigma_rad
        if sig is not None and not (math.isfinite(sig) and sig >= 0.0):
            raise ValueError(f"noise_sigma_rad must be finite and >= 0, got {sig}")
        for name in ("noise_gate", "band_noise_k", "exit_noise_k", "bracket_noise_k"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0.0):
                raise ValueError(f"{name} must be finite and >= 0, got {v}")
        for name in ("smooth_window_s", "overshoot_window_max_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0.0):
                raise ValueError(f"{name} must be finite and > 0, got {v}")


def _num(x: float | None) -> float | None:
    return None if x is None or not math.isfinite(x) else float(x)


@dataclass(frozen=True)
class StepMetrics:
    """Metrics of one measured step of one axis (times in s from the step, angles in rad).

    ``noise_sigma_rad`` (and ``noise_source``: "estimated" or "given") is the angle noise
    of the window; ``noise_treated`` whether rise, settling and overshoot were taken on the
    smoothed signal (``smooth_window_s``, ``overshoot_window_s``) against ``band_rad``
    (``band_widened``: wider than the 2 %), with the settling bracket
    ``settling_early_s``/``settling_late_s`` (both equal ``settling_time_s`` when not
    treated). See "Noisy recordings" in the module docstring.
    """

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
    noise_sigma_rad: float = math.nan
    noise_source: str = "estimated"
    noise_treated: bool = False
    settling_early_s: float = math.nan
    settling_late_s: float = math.nan
    smooth_window_s: float = 0.0
    smoothed_sigma_rad: float = math.nan
    overshoot_window_s: float = 0.0
    band_rad: float = math.nan
    band_widened: bool = False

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
            "noise_sigma_rad": _num(_mean(self._vals("noise_sigma_rad"))),
            "n_noise_treated": sum(1 for s in self.steps if s.noise_treated),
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
                "noise": "steps whose band is narrower than "
                f"{p.noise_gate:g} noise sigmas: rise/settling on a {p.smooth_window_s:g} s "
                "Savitzky-Golay (order 2) smoothing, overshoot on one over the rise time, band "
                f">= {p.band_noise_k:g} smoothed sigmas, exits beyond {p.exit_noise_k:g} "
                "smoothed sigma; see noise_* per step",
                "noise_sigma_rad": p.noise_sigma_rad if p.noise_sigma_rad is not None
                else "estimated per step",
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


# ----------------------------------------------------------------------------- noise
#: Trimmed-rms correction: the rms of a unit Gaussian without its largest 1 % of |x|
#: (|x| < 2.576) is 0.9616; dividing by it makes the estimator unbiased on white noise.
_TRIM_FRACTION = 0.01
_TRIM_RMS = 0.9616


def estimate_noise_sigma(y: np.ndarray) -> float:
    """Robust 1σ of the white measurement noise of a sampled signal [its unit].

    The second difference ``y[k+1] - 2 y[k] + y[k-1]`` removes a smooth signal (what is
    left of a step response sampled at 100 Hz is ``y''·dt²``, micro-radians) and
    multiplies white noise's variance by 6. The estimate is the rms of the second
    differences without their largest 1 % (so that a few spikes or the step's first
    samples do not count), corrected for the trimming, over ``sqrt(6)``.

    An rms, not a median of absolute deviations: an encoder's angles sit on a lattice of
    counts, and with noise below a count most second differences are exactly 0, which
    makes a MAD 0 (or one count) whatever the noise is; the rms of a quantized signal is
    its true noise power (noise plus the ``q²/12`` of quantization when the noise spans
    several counts). Non-finite samples are skipped. Fewer than 8 samples: NaN.

    Examples
    --------
    >>> rng = np.random.default_rng(0)
    >>> t = np.arange(8000) * 0.01
    >>> y = 0.2 * (1 - np.exp(-t / 0.5)) + 0.00175 * rng.standard_normal(t.size)  # 0.1 deg
    >>> round(estimate_noise_sigma(y) * 1e3, 2)  # mrad
    1.76
    """
    v = np.asarray(y, dtype=np.float64)
    v = v[np.isfinite(v)]
    if v.size < 8:
        return math.nan
    d2 = np.abs(np.diff(v, 2))
    keep = max(1, int(math.floor((1.0 - _TRIM_FRACTION) * d2.size)))
    kept = np.partition(d2, keep - 1)[:keep]
    return float(math.sqrt(float(np.mean(kept * kept))) / _TRIM_RMS / math.sqrt(6.0))


def _sg_gain(n: int) -> float:
    """Noise power gain of the centre of an order-2 Savitzky-Golay window of n samples
    (its centre coefficient, 3(3n²−7) / (4n(n²−4)))."""
    return 3.0 * (3.0 * n * n - 7.0) / (4.0 * n * (n * n - 4.0))


def _sg_samples(window_s: float, dt: float, n: int) -> int:
    """Odd window length in samples for ``window_s`` (at least 5, at most ``n``)."""
    w = int(round(window_s / dt)) if dt > 0 else 5
    w = max(5, w | 1)
    if w > n:
        w = n if n % 2 else n - 1
    return w


def _smooth(z: np.ndarray, w: int) -> np.ndarray:
    """Zero-phase order-2 Savitzky-Golay smoothing (a polynomial fit at the ends)."""
    if w < 5:
        return z
    from scipy.signal import savgol_filter

    return np.asarray(savgol_filter(z, w, 2, mode="interp"), dtype=np.float64)


@dataclass(frozen=True)
class _Noisy:
    rise_s: float
    settling_s: float
    settling_early_s: float
    settling_late_s: float
    overshoot_pct: float
    undershoot_pct: float
    peak_time_s: float
    window_s: float
    sigma_s: float
    overshoot_window_s: float
    band: float


def _judge_noisy(
    tv: np.ndarray, z: np.ndarray, sigma_z: float, n_tail: int, p: MetricsParams
) -> _Noisy:
    """Rise, settling and overshoot of a normalised noisy response ``z`` whose noise is
    ``sigma_z`` (in units of the step); the rules are in the module docstring."""
    nan = math.nan
    n = len(z)
    dt = float(np.median(np.diff(tv))) if n > 1 else 0.0
    w = _sg_samples(p.smooth_window_s, dt, n)
    zs = _smooth(z, w)
    sig_s = sigma_z * math.sqrt(_sg_gain(w)) if w >= 5 else sigma_z
    lo, hi = p.rise_limits
    i_lo, i_hi = _first(zs >= lo), _first(zs >= hi)
    rise = float(tv[i_hi] - tv[i_lo]) if i_lo is not None and i_hi is not None else nan
    band = max(p.settling_band, p.band_noise_k * sig_s)
    err = np.abs(zs - 1.0)

    def settle(inner: float, outer: float) -> float:
        # the first sample inside `inner` after the last one at or beyond `outer`
        out = np.flatnonzero(err >= outer)
        start = 0 if out.size == 0 else int(out[-1]) + 1
        inside = np.flatnonzero(err[start:] < inner)
        k = start + int(inside[0]) if inside.size else n
        return float(tv[k]) if k <= n - n_tail else nan

    settling = settle(band, band + p.exit_noise_k * sig_s)
    early = settle(band + p.bracket_noise_k * sig_s, band + p.bracket_noise_k * sig_s)
    inner = band - p.bracket_noise_k * sig_s
    late = settle(inner, inner) if inner > 0 else nan
    # overshoot: the peak is slower than the edges; smooth over the rise time
    t_os = p.smooth_window_s if math.isnan(rise) else max(p.smooth_window_s, rise)
    t_os = min(t_os, p.overshoot_window_max_s)
    w_os = _sg_samples(t_os, dt, n)
    zo = _smooth(z, w_os)
    sig_o = sigma_z * math.sqrt(_sg_gain(w_os)) if w_os >= 5 else sigma_z
    zmax = float(np.max(zo))
    overshoot = 100.0 * (zmax - 1.0) if zmax - 1.0 > p.band_noise_k * sig_o else 0.0
    zmin = float(np.min(zo))
    undershoot = -100.0 * zmin if -zmin > p.band_noise_k * sig_o else 0.0
    return _Noisy(rise, settling, early, late, overshoot, undershoot,
                  float(tv[int(np.argmax(zo))]), w * dt, sig_s, w_os * dt, band)  # fmt: skip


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
    if p.noise_sigma_rad is None:
        sigma, source = estimate_noise_sigma(yv), "estimated"
    else:
        sigma, source = float(p.noise_sigma_rad), "given"
    band_rad = p.settling_band * abs(d)
    if sigma * p.noise_gate > band_rad:
        j = _judge_noisy(tv, z, sigma / abs(d), n_tail, p)
        rise, settling = j.rise_s, j.settling_s
        overshoot, undershoot, peak_time = j.overshoot_pct, j.undershoot_pct, j.peak_time_s
        treat: dict[str, Any] = {"noise_treated": True, "smooth_window_s": j.window_s,
                 "settling_early_s": j.settling_early_s, "settling_late_s": j.settling_late_s,
                 "overshoot_window_s": j.overshoot_window_s,
                 "smoothed_sigma_rad": j.sigma_s * abs(d),
                 "band_rad": j.band * abs(d), "band_widened": j.band > p.settling_band}  # fmt: skip
    else:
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
        treat = {"band_rad": band_rad, "settling_early_s": settling,
                 "settling_late_s": settling}  # fmt: skip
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
        noise_sigma_rad=sigma,
        noise_source=source,
        **treat,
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


def parse_noise_sigma(text: str) -> float:
    """``"0.1deg"``, ``"1.75mrad"``, ``"0.00175"`` (rad) -> the noise sigma in rad.

    Raises
    ------
    ValueError
        Not a finite number >= 0 with an optional unit (deg, mrad, rad).
    """
    t = text.strip().lower()
    scale = 1.0
    for unit, f in (("mrad", 1e-3), ("deg", math.pi / 180.0), ("rad", 1.0)):
        if t.endswith(unit):
            t, scale = t[: -len(unit)].strip(), f
            break
    try:
        v = float(t) * scale
    except ValueError:
        raise ValueError(f"not a noise sigma: {text!r} (a number with deg, mrad or rad)") from None
    if not (math.isfinite(v) and v >= 0.0):
        raise ValueError(f"noise sigma must be finite and >= 0, got {text!r}")
    return v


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
    lines += noise_lines(result)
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


def noise_lines(result: RunMetrics) -> list[str]:
    """One line per axis with noise-treated steps: the noise sigma, the smoothing and the
    band used (indented by two spaces); nothing for a noise-free recording."""
    out = []
    for axis in AXES:
        steps = [s for s in result.axis(axis).steps if s.noise_treated]
        if not steps:
            continue
        n_all = len(result.axis(axis).steps)
        sig = _mean([s.noise_sigma_rad for s in steps])
        src = "given" if all(s.noise_source == "given" for s in steps) else "estimated"
        win = _max([s.smooth_window_s for s in steps])
        lo_o, hi_o = (fmt_sig(f([s.overshoot_window_s for s in steps])) for f in (min, max))
        widened = sum(1 for s in steps if s.band_widened)
        which = "every step" if len(steps) == n_all else f"{len(steps)} of {n_all} steps"
        early = min(s.settling_early_s for s in steps)
        lates = [s.settling_late_s for s in steps]
        late = "not settled" if any(math.isnan(v) for v in lates) else f"{fmt_sig(max(lates))} s"
        sig_s = _max([s.smoothed_sigma_rad for s in steps])
        line = (
            f"  noise: {axis} σ {fmt_sig(sig * 1e3)} mrad ({src}; {which}): settling and rise "
            f"on a {fmt_sig(win)} s Savitzky-Golay smoothing, overshoot on "
            + (f"{lo_o} s" if lo_o == hi_o else f"{lo_o}-{hi_o} s")
            + f"; settling with the band ±2σ of the smoothed signal (±{fmt_sig(2e3 * sig_s)} "
            f"mrad): {fmt_sig(early)} s – {late}"
        )
        if widened:
            line += f"; band widened to 3σ of the smoothed signal on {widened}"
        out.append(line)
    return out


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
    treated = any(s.noise_treated for a in AXES for s in result.axis(a).steps)
    head: tuple[str, ...] = ("axis", "t0 [s]", "step [rad]", "settling [s]", "rise [s]",
                             "overshoot [%]", "e_ss [rad]", "IAE [rad·s]", "coupling [rad]")  # fmt: skip
    widths: tuple[int, ...] = (8, 9, 12, 14, 10, 15, 12, 13, 14)
    if treated:
        head += ("σ [mrad]", "band [mrad]", "settling ±2σs [s]")
        widths += (10, 13, 18)
        widths = (*widths[:8], 16, *widths[9:])
    rows: list[list[str]] = [list(head)]
    for axis in AXES:
        for s in result.axis(axis).steps:
            row = [
                axis, f"{s.t_start_s:.2f}", fmt_sig(s.step_rad),
                fmt_sig(s.settling_time_s) if s.settled else "not settled",
                fmt_sig(s.rise_time_s) if math.isfinite(s.rise_time_s) else "no rise",
                fmt_sig(s.overshoot_pct), fmt_sig(s.steady_state_error_rad),
                fmt_sig(s.iae_rad_s), fmt_sig(s.coupling_peak_rad),
            ]  # fmt: skip
            if treated:
                early, late = (fmt_sig(v) if math.isfinite(v) else "not settled"
                               for v in (s.settling_early_s, s.settling_late_s))  # fmt: skip
                bracket = f"{early} – {late}" if s.noise_treated else ""
                band = fmt_sig(s.band_rad * 1e3) + ("*" if s.band_widened else "")
                row += [fmt_sig(s.noise_sigma_rad * 1e3), band, bracket]
            rows.append(row)
        for e in result.axis(axis).excluded:
            rows.append([axis, f"{e.t_start_s:.2f}", fmt_sig(e.step_rad), f"excluded: {e.reason}"])
    return "\n".join(_rows(rows, widths))
