"""Evaluation of a controller artifact against the MOI inequalities.

Metric names (all "smaller is better", each compared with ``value <= bound``)::

    gamma                                   H∞ norm of the design (if any)
    linear.<axis>.<metric>                  discrete linear closed loop (design plant),
                                            a 0.2 rad pitch / 0.4 rad yaw step, no saturation
    nonlinear.<axis>.<metric>               worst step of the scenario on the nominal
                                            nonlinear plant (engine.closedloop.simulate:
                                            noisy, quantized sensors, ±2.5 V saturation)
    perturbed.<axis>.<metric>               worst over K perturbed plants (±rel on every
                                            physical parameter, seeded) and their steps
                                            (engine.closedloop.simulate per plant, same
                                            sensors; or simulate_batch, exact sensors)
    <axis> in pitch, yaw; <metric> in rise_time_s, settling_time_s, overshoot_pct,
    u_peak_v (control peak of the axis's input), coupling_peak_rad (deviation of the
    other axis during this axis's steps), steady_state_error_rad.
    u_noise_v (nonlinear groups only): the standard deviation of the axis's input over
    the steady part of every step segment (from 5 s after the step to the next one),
    the worst segment: control activity driven by sensor noise and quantization.
    linear.loop.inv_disk_margin             1/α of the multi-loop input disk margin
                                            (α >= 0.4 <=> inv <= 2.5)

Steps are cut and measured by :func:`trms_hil.metrics.compute_metrics` (the same
definitions as Table 5 of a run). A step that never settles gets the surrogate
``segment length · (1 + |final error| / band)`` (longer than any real settling time, and
graded so that the search has a slope); a diverged run evaluates to ``inf``.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

__all__ = [
    "AXES",
    "METRICS",
    "EvalSettings",
    "evaluate_artifact",
    "linear_metrics",
    "nonlinear_metrics",
    "perturbed_metrics",
    "perturbed_params",
]

AXES = ("pitch", "yaw")
METRICS = (
    "u_noise_v",
    "rise_time_s",
    "settling_time_s",
    "overshoot_pct",
    "u_peak_v",
    "coupling_peak_rad",
    "steady_state_error_rad",
)
STEP_RAD = (0.2, 0.4)


@dataclass(frozen=True)
class EvalSettings:
    """What to simulate.

    Parameters
    ----------
    scenario : str
        Scenario name or path for the nonlinear checks.
    perturbed_plants : int
        K, the number of perturbed plants (0: none).
    perturbation : float
        Relative perturbation of every physical parameter (uniform ±).
    perturbation_seed : int
        Seed of the perturbed parameter sets.
    linear_duration_s : float
        Length of each linear step response.
    nonlinear : bool
        Run the nominal nonlinear scenario.
    duration_s : float or None
        Shorter nonlinear runs (None: the whole scenario).
    perturbed_method : str
        "simulate" (per plant, the scenario's sensors) or "batch" (exact sensors).
    corners : bool
        Make the first two perturbed plants the slow/fast corners (:func:`corner_params`).
    search_perturbed_duration_s : float or None
        During the search only, run the perturbed plants for this long (the first steps
        of each axis); the final evaluation of the optimum always runs the whole scenario.
    """

    scenario: str = "default"
    perturbed_plants: int = 4
    perturbation: float = 0.1
    perturbation_seed: int = 7
    linear_duration_s: float = 10.0
    nonlinear: bool = True
    duration_s: float | None = None
    perturbed_method: str = "simulate"
    corners: bool = False
    search_perturbed_duration_s: float | None = None
    perturbed_duration_s: float | None = None

    def __post_init__(self) -> None:
        from trms_hil.core.errors import ConfigError

        if self.perturbed_method not in ("simulate", "batch"):
            raise ConfigError(
                f"evaluation.perturbed_method: 'simulate' or 'batch' (got {self.perturbed_method!r})"
            )
        if not (0 <= self.perturbation < 1):
            raise ConfigError(
                f"evaluation.perturbation: must be in [0, 1) (got {self.perturbation!r})"
            )
        if self.perturbed_plants < 0:
            raise ConfigError("evaluation.perturbed_plants: must be >= 0")


def _metrics_dict(prefix: str, run: Any) -> dict[str, float]:
    out: dict[str, float] = {}
    for axis in AXES:
        am = run.axis(axis)
        w = am.worst()
        for m in METRICS:
            if m == "u_noise_v":  # set from the time series (nonlinear groups)
                continue
            v = w.get(m, math.nan)
            out[f"{prefix}.{axis}.{m}"] = float(v)
        # A step that never settles (or rises) is a violation, not a missing value. It
        # gets a finite, graded surrogate so that the search still sees a slope: the
        # segment length scaled by how far outside the band the step ends.
        if am.n_unsettled or am.n_no_rise:
            worst_s = 0.0
            for st in am.steps:
                size = abs(st.final_rad - st.initial_rad) or 1.0
                seg = st.t_end_s - st.t_start_s
                miss = abs(st.steady_state_error_rad) / (0.02 * size)
                if not math.isfinite(st.settling_time_s):
                    worst_s = max(worst_s, seg * (1.0 + (miss if math.isfinite(miss) else 100.0)))
            if am.n_unsettled:
                out[f"{prefix}.{axis}.settling_time_s"] = worst_s if worst_s > 0 else math.inf
            if am.n_no_rise:
                out[f"{prefix}.{axis}.rise_time_s"] = worst_s if worst_s > 0 else math.inf
        out[f"{prefix}.{axis}.mean_settling_time_s"] = float(am.settling_time_s)
        out[f"{prefix}.{axis}.mean_overshoot_pct"] = float(am.overshoot_pct)
        out[f"{prefix}.{axis}.mean_rise_time_s"] = float(am.rise_time_s)
    return {k: (math.inf if not math.isfinite(v) else v) for k, v in out.items()}


def u_noise(
    t_s: np.ndarray, ref: np.ndarray, u: np.ndarray, settle_s: float = 5.0
) -> tuple[float, float]:
    """Worst steady-segment standard deviation of u1 and u2 (see the module docstring)."""
    change = np.flatnonzero(np.any(np.abs(np.diff(ref, axis=0)) > 0, axis=1)) + 1
    bounds = [0, *change.tolist(), len(t_s)]
    worst = [0.0, 0.0]
    for a, b in itertools.pairwise(bounds):
        seg = (t_s[a:b] >= t_s[a] + settle_s) if b > a else np.zeros(0, dtype=bool)
        if np.count_nonzero(seg) < 10:
            continue
        for i in (0, 1):
            worst[i] = max(worst[i], float(np.std(u[a:b, i][seg])))
    return worst[0], worst[1]


def _with_noise(prefix: str, out: dict[str, float], t_s: Any, ref: Any, u: Any) -> dict[str, float]:
    n1, n2 = u_noise(t_s, ref, u)
    out[f"{prefix}.pitch.u_noise_v"] = n1
    out[f"{prefix}.yaw.u_noise_v"] = n2
    return out


def linear_metrics(artifact: Any, duration_s: float = 10.0) -> dict[str, float]:
    """Step metrics of the discrete linear closed loop (controller + its design plant)."""
    from trms_hil.engine.closedloop import linear_step_response
    from trms_hil.metrics import compute_metrics

    Ts = artifact.Ts
    n = round(duration_s / Ts)
    # one run: pitch step at sample 1, yaw step at sample n+1 (superposition)
    N = 2 * n + 1
    t = np.arange(N) * Ts
    ref = np.zeros((N, 2))
    y = np.zeros((N, 2))
    u = np.zeros((N, 2))
    rp = linear_step_response(artifact, (2 * n) * Ts, 0, STEP_RAD[0])
    ry = linear_step_response(artifact, n * Ts, 1, STEP_RAD[1])
    ref[1:, 0] = STEP_RAD[0]
    ref[n + 1 :, 1] = STEP_RAD[1]
    y[1:] += rp.y
    u[1:] += rp.u
    y[n + 1 :] += ry.y
    u[n + 1 :] += ry.u
    if not (np.all(np.isfinite(y)) and np.all(np.isfinite(u))):
        return {f"linear.{a}.{m}": math.inf for a in AXES for m in METRICS}
    run = compute_metrics(t, ref[:, 0], y[:, 0], ref[:, 1], y[:, 1], u[:, 0], u[:, 1])
    out = _metrics_dict("linear", run)
    from trms_hil.design.analysis import loop_margins

    alpha = loop_margins(artifact)[-1].disk_alpha
    out["linear.loop.inv_disk_margin"] = 1.0 / alpha if alpha > 0 else math.inf
    return out


def _scenario(name: str) -> Any:
    from sim.scenario import load_scenario

    return load_scenario(name)


def nonlinear_metrics(
    artifact: Any, scenario: str = "default", params: Any = None, duration_s: float | None = None
) -> dict[str, float]:
    """Worst-step metrics of the scenario on the nonlinear plant (closedloop.simulate)."""
    from sim.model import TRMSParams
    from trms_hil.control.controller import Controller
    from trms_hil.engine.closedloop import simulate
    from trms_hil.metrics import compute_metrics

    sc = _scenario(scenario)
    ctl = Controller(artifact, TRMSParams(), saturation_v=sc.actuators.saturation_v)
    res = simulate(ctl, sc, params, duration_s=duration_s)
    if res.diverged:
        return {f"nonlinear.{a}.{m}": math.inf for a in AXES for m in METRICS}
    run = compute_metrics(
        res.t_s, res.ref[:, 0], res.y[:, 0], res.ref[:, 1], res.y[:, 1], res.u[:, 0], res.u[:, 1]
    )
    return _with_noise("nonlinear", _metrics_dict("nonlinear", run), res.t_s, res.ref, res.u)


# Corner plants: every parameter at ±rel in the direction that makes the loop slower and
# weaker ("slow": more inertia, damping, gravity and coupling, less thrust and motor
# gain, slower motors) or faster and stronger ("fast": the opposite). Parameters not
# listed keep their nominal value.
_SLOW = {
    "I1": +1, "I2": +1, "a1": -1, "b1": -1, "a2": -1, "b2": -1, "Mg": +1, "B1_theta": +1,
    "B1_phi": +1, "kgy": +1, "k1": -1, "k2": -1, "T11": +1, "T21": +1, "kc": +1,
}  # fmt: skip


def corner_params(rel: float) -> list[Any]:
    """The two corner plants (slow/weak, fast/strong) at ±rel."""
    from sim.model import TRMSParams

    base = TRMSParams()
    out = []
    for sign in (+1, -1):
        out.append(
            base.replace(**{k: getattr(base, k) * (1 + sign * d * rel) for k, d in _SLOW.items()})
        )
    return out


def perturbed_params(k: int, rel: float, seed: int, corners: bool = False) -> list[Any]:
    """K perturbed parameter sets (uniform ±rel on every physical parameter), seeded.

    With ``corners``, the first two are the corner plants of :func:`corner_params`.
    """
    from sim.model import TRMSParams

    rng = np.random.default_rng(seed)
    base = TRMSParams()
    head = corner_params(rel)[: min(k, 2)] if corners else []
    return head + [base.perturbed(rng, rel) for _ in range(k - len(head))]


def perturbed_metrics(
    artifact: Any,
    scenario: str = "default",
    k: int = 4,
    rel: float = 0.1,
    seed: int = 7,
    duration_s: float | None = None,
    method: str = "simulate",
    corners: bool = False,
) -> dict[str, float]:
    """Worst over K perturbed plants of the worst-step metrics.

    ``method="simulate"``: :func:`trms_hil.engine.closedloop.simulate` per plant (the
    scenario's sensors and noise; faster than the batch for K <= 8 here);
    ``"batch"``: ``simulate_batch`` (exact sensors, one vectorized run).
    """
    from trms_hil.metrics import compute_metrics

    sc = _scenario(scenario)
    plist = perturbed_params(k, rel, seed, corners)
    runs: list[tuple[Any, Any, Any, Any, bool]] = []
    if method == "batch":
        from trms_hil.engine.closedloop import simulate_batch

        res = simulate_batch(artifact, sc, plist, duration_s=duration_s)
        for i in range(k):
            runs.append((res.t_s, res.ref, res.y_true[i], res.u[i], bool(res.diverged[i])))
    else:
        from sim.model import TRMSParams
        from trms_hil.control.controller import Controller
        from trms_hil.engine.closedloop import simulate

        ctl = Controller(artifact, TRMSParams(), saturation_v=sc.actuators.saturation_v)
        for p in plist:
            r = simulate(ctl, sc, p, duration_s=duration_s)
            runs.append((r.t_s, r.ref, r.y, r.u, r.diverged))
    worst: dict[str, float] = {}
    for t_s, ref, y, u, diverged in runs:
        if diverged:
            return {f"perturbed.{a}.{m}": math.inf for a in AXES for m in METRICS}
        run = compute_metrics(t_s, ref[:, 0], y[:, 0], ref[:, 1], y[:, 1], u[:, 0], u[:, 1])
        vals = _with_noise("perturbed", _metrics_dict("perturbed", run), t_s, ref, u)
        for key, v in vals.items():
            worst[key] = max(worst.get(key, -math.inf), v)
    return worst


def evaluate_artifact(
    artifact: Any, settings: EvalSettings, gamma: float | None = None
) -> dict[str, float]:
    """All metric values of an artifact (see the module docstring for the names)."""
    out: dict[str, float] = {}
    if gamma is not None:
        out["gamma"] = float(gamma)
    elif artifact.gamma is not None:
        out["gamma"] = float(artifact.gamma)
    out.update(linear_metrics(artifact, settings.linear_duration_s))
    if settings.nonlinear:
        out.update(nonlinear_metrics(artifact, settings.scenario, None, settings.duration_s))
    if settings.perturbed_plants > 0:
        out.update(
            perturbed_metrics(
                artifact,
                settings.scenario,
                settings.perturbed_plants,
                settings.perturbation,
                settings.perturbation_seed,
                settings.perturbed_duration_s or settings.duration_s,
                settings.perturbed_method,
                settings.corners,
            )
        )
    return out
