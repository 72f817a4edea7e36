"""Evaluation of a controller artifact against the MOI inequalities.

Metric names (all "smaller is better", each compared with ``value <= bound``)::

    gamma                                   H∞ norm of the design (if any)
    linear.<axis>.<metric>                  discrete linear closed loop (design plant),
                                            a 0.2 rad pitch / 0.4 rad yaw step, no saturation
    nonlinear.<axis>.<metric>               worst step of the scenario on the nominal
                                            nonlinear plant (control.closedloop.simulate:
                                            noisy, quantized sensors, ±2.5 V saturation)
    perturbed.<axis>.<metric>               worst over K perturbed plants (±rel on every
                                            physical parameter, seeded) and their steps
                                            (control.closedloop.simulate per plant, same
                                            sensors; or simulate_batch, exact sensors)
    <axis> in pitch, yaw; <metric> in rise_time_s, settling_time_s, overshoot_pct,
    u_peak_v (control peak of the axis's input), coupling_peak_rad (deviation of the
    other axis during this axis's steps), steady_state_error_rad.
    linear.loop.inv_disk_margin             1/α of the multi-loop input disk margin
                                            (α >= 0.4 <=> inv <= 2.5)

Steps are cut and measured by :func:`trms_hil.metrics.compute_metrics` (the same
definitions as Table 5 of a run). A metric that is undefined (a step that never settles,
a diverged run) evaluates to ``inf``.
"""

from __future__ import annotations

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
    """

    scenario: str = "default"
    perturbed_plants: int = 4
    perturbation: float = 0.1
    perturbation_seed: int = 7
    linear_duration_s: float = 10.0
    nonlinear: bool = True
    duration_s: float | None = None
    perturbed_method: str = "simulate"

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
            v = w.get(m, math.nan)
            out[f"{prefix}.{axis}.{m}"] = float(v)
        # a step that never settles / rises is a violation, not a missing value
        if am.n_unsettled:
            out[f"{prefix}.{axis}.settling_time_s"] = math.inf
        if am.n_no_rise:
            out[f"{prefix}.{axis}.rise_time_s"] = math.inf
        out[f"{prefix}.{axis}.mean_settling_time_s"] = float(am.settling_time_s)
        out[f"{prefix}.{axis}.mean_overshoot_pct"] = float(am.overshoot_pct)
        out[f"{prefix}.{axis}.mean_rise_time_s"] = float(am.rise_time_s)
    return {k: (math.inf if not math.isfinite(v) else v) for k, v in out.items()}


def linear_metrics(artifact: Any, duration_s: float = 10.0) -> dict[str, float]:
    """Step metrics of the discrete linear closed loop (controller + its design plant)."""
    from trms_hil.control.closedloop import linear_step_response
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
    from trms_hil.control.closedloop import simulate
    from trms_hil.control.controller import Controller
    from trms_hil.metrics import compute_metrics

    sc = _scenario(scenario)
    ctl = Controller(artifact, TRMSParams(), saturation_v=sc.actuators.saturation_v)
    res = simulate(ctl, sc, params, duration_s=duration_s)
    if res.diverged:
        return {f"nonlinear.{a}.{m}": math.inf for a in AXES for m in METRICS}
    run = compute_metrics(
        res.t_s, res.ref[:, 0], res.y[:, 0], res.ref[:, 1], res.y[:, 1], res.u[:, 0], res.u[:, 1]
    )
    return _metrics_dict("nonlinear", run)


def perturbed_params(k: int, rel: float, seed: int) -> list[Any]:
    """K perturbed parameter sets (uniform ±rel on every physical parameter), seeded."""
    from sim.model import TRMSParams

    rng = np.random.default_rng(seed)
    base = TRMSParams()
    return [base.perturbed(rng, rel) for _ in range(k)]


def perturbed_metrics(
    artifact: Any,
    scenario: str = "default",
    k: int = 4,
    rel: float = 0.1,
    seed: int = 7,
    duration_s: float | None = None,
    method: str = "simulate",
) -> dict[str, float]:
    """Worst over K perturbed plants of the worst-step metrics.

    ``method="simulate"``: :func:`trms_hil.control.closedloop.simulate` per plant (the
    scenario's sensors and noise; faster than the batch for K <= 8 here);
    ``"batch"``: ``simulate_batch`` (exact sensors, one vectorized run).
    """
    from trms_hil.metrics import compute_metrics

    sc = _scenario(scenario)
    plist = perturbed_params(k, rel, seed)
    runs: list[tuple[Any, Any, Any, Any, bool]] = []
    if method == "batch":
        from trms_hil.control.closedloop import simulate_batch

        res = simulate_batch(artifact, sc, plist, duration_s=duration_s)
        for i in range(k):
            runs.append((res.t_s, res.ref, res.y_true[i], res.u[i], bool(res.diverged[i])))
    else:
        from sim.model import TRMSParams
        from trms_hil.control.closedloop import simulate
        from trms_hil.control.controller import Controller

        ctl = Controller(artifact, TRMSParams(), saturation_v=sc.actuators.saturation_v)
        for p in plist:
            r = simulate(ctl, sc, p, duration_s=duration_s)
            runs.append((r.t_s, r.ref, r.y, r.u, r.diverged))
    worst: dict[str, float] = {}
    for t_s, ref, y, u, diverged in runs:
        if diverged:
            return {f"perturbed.{a}.{m}": math.inf for a in AXES for m in METRICS}
        run = compute_metrics(t_s, ref[:, 0], y[:, 0], ref[:, 1], y[:, 1], u[:, 0], u[:, 1])
        for key, v in _metrics_dict("perturbed", run).items():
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
                settings.duration_s,
                settings.perturbed_method,
            )
        )
    return out
