"""Evaluation of controller candidates against the MOI inequalities, in two stages.

Every metric is "smaller is better" and compared with ``value <= bound``.

Stage 1, linear (cheap, per candidate, providers of :data:`LINEAR_METRICS`)::

    gamma                               H∞ norm of the design (if any)
    linear.<axis>.<figure>              the discrete linear closed loop (controller + its
                                        design plant), a 0.2 rad pitch and a 0.4 rad yaw
                                        step, no saturation (figures as below)
    linear.loop.inv_disk_margin         1/α of the multi-loop input disk margin
    linear.loop.closed_loop_radius      spectral radius of the discrete design loop
    robust.inv_sim_alpha.<point>        1/α, simultaneous disk margin of the loop the
                                        runtime closes (NDI linearized + controller +
                                        plant, trms_hil.design.margins) at ``input``
                                        (motor voltages), ``sensor`` (angle and rate of an
                                        axis together) or ``output`` (angles alone)
    robust.inv_loop_alpha.<point>       1/α of the weakest loop-at-a-time disk margin there
    robust.inv_delay_margin             1/(delay margin) [1/s], the weaker motor;
                                        ``inv_common_delay_margin``: both motors at once;
                                        ``inv_delay_margin_estimate``: ω_c/PM (cheap)
    robust.ms, robust.mt                peaks of σ̄(S), σ̄(T) (worst of input and output)
    robust.<axis>.u_noise_v             u1/u2 rms [V] at ``noise_std_rad`` of white sensor
                                        noise on both angles (discrete Lyapunov)
    robust.<axis>.u_noise_rate_v        ... at ``rate_noise_std_rad_s`` of white noise on
                                        both measured rates (what the NDI reads and, with
                                        rate feedback, the controller)
    robust.<axis>.u_noise_total_v       both, independent: the root sum of squares
    robust.closed_loop_radius           spectral radius of that loop
    robust.box.<figure>                 the linear box screen (trms_hil.design.robust):
                                        ``worst_radius``, ``unstable_fraction``,
                                        ``fail_fraction`` (plants missing settling 2.0/2.5 s
                                        or overshoot 2 %), ``<axis>.settling_time_s`` ...
                                        (worst plant); ``robust.nominal.<axis>.u_peak_v``:
                                        peak applied voltage on the nominal plant

Stage 2, nonlinear (the batched engine, :mod:`trms_hil.engine`; every candidate of a
generation times every evaluation plant in one batch, on the executor's workers)::

    nonlinear.<name>    the scenario on its own (nominal) plant
    perturbed.<name>    worst over the evaluation plants: corners of the ±rel box (the slow
                        and fast ones first) and seeded interior plants
    corners.<name>      worst over the corners only

where ``<name>`` is any figure of :data:`trms_hil.engine.evaluate.LOOP_METRICS`
(``pitch.settling_time_s``, ``yaw.overshoot_pct``, ``pitch.u_noise_v``,
``yaw.coupling_peak_rad``, ``pitch.u_cmd_peak_v`` ... with the unsettled-step surrogate),
plus ``unstable_fraction`` (plants that diverged or limit-cycle, a fraction) and
``fail_fraction`` (plants not meeting the campaign's spec: stable, settling <= 2.0/2.5 s,
overshoot <= 2 %, every step settled) in each group, and the median and 90th percentile
over the group's plants of each plant's normalized spec violation ``violation_median``,
``violation_p90`` (graded: a search sees progress before any plant meets the spec).
The runs are the service's own closed loop (start-up, quantization, noise, saturation,
failsafes): the engine equals the single-run harness.

Screening: a candidate whose linear-stage worst ratio (over the inequalities stage 1
decides) exceeds ``screen`` (default 1: it cannot pass) skips stage 2; its objective is
that ratio, a lower bound of its true worst ratio.

Plug-ins: ``LINEAR_METRICS.register(name, fn(artifact, settings) -> dict, names)`` adds linear
metrics (margins, delay margin, noise-to-u ...), ``LOOP_METRICS.register`` (engine) adds
per-loop figures (then ``nonlinear.*``/``perturbed.*``/``corners.*`` of them), and
:data:`GROUPS` adds plant groups (e.g. corner stability); spec parsing knows every name
they produce (:func:`known_metrics`).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from trms_hil.core.errors import ConfigError
from trms_hil.engine.evaluate import AXES, LOOP_METRICS, LoopTrace, MetricRegistry, loop_task

__all__ = [
    "AXES",
    "GROUPS",
    "LINEAR_METRICS",
    "EvalSettings",
    "Evaluation",
    "Evaluator",
    "known_metrics",
    "linear_metrics",
    "meets_spec",
    "spec_violation",
]

STEP_RAD = (0.2, 0.4)


# ------------------------------------------------------------------ settings
@dataclass(frozen=True)
class EvalSettings:
    """``[evaluation]`` of a spec.

    Parameters
    ----------
    scenario : str
        Scenario name or path of the nonlinear stage.
    perturbed_plants : int
        Interior plants of the box.
    corners : int
        Corners of the box (the slow and fast ones first, then seeded distinct ones);
        ``true``/``false`` in old specs mean 2/0.
    perturbation : float
        Half-width of the box (uniform ± on every physical parameter).
    perturbation_seed : int
        Seeds the plants (and, offset, their sensor noise).
    linear_duration_s : float
        Length of each linear step response.
    nonlinear : bool
        Run the nonlinear stage when the inequalities need it.
    duration_s : float or None
        Length of the final evaluation (None: the whole scenario).
    search_duration_s : float or None
        Shorter nonlinear runs during the search (the optimum's final evaluation always
        uses ``duration_s``); old name ``search_perturbed_duration_s``.
    variant : int or None
        Plant variant of the nonlinear stage (None: the scenario's).
    screen : float
        Linear-screening threshold (see the module docstring; inf: no screening).
    robust_delay_s : float
        Loop delay of the linear robustness figures (``robust.*``) [s]: 0 is the
        lockstep simulation, a rig adds its computation and transport time.
    linear_box_corners, linear_box_plants : int
        Corners (slow and fast first) and interior plants of the linear box screen
        (``robust.box.*``), drawn from the same ``ParameterBox`` as the campaign, with
        ``perturbation`` and ``perturbation_seed``.
    linear_box_variant : int
        Plant variant of the linear box screen (6 or 7).
    noise_std_rad : float
        Sensor-noise level of ``robust.<axis>.u_noise_v`` [rad] (default the paper's 0.1°).
    rate_noise_std_rad_s : float
        Rate-sensor noise level of ``robust.<axis>.u_noise_rate_v`` [rad/s] (default the
        default scenario's 0.003: a gyro or tachometer).
    """

    scenario: str = "default"
    perturbed_plants: int = 4
    corners: int = 0
    perturbation: float = 0.1
    perturbation_seed: int = 7
    linear_duration_s: float = 10.0
    nonlinear: bool = True
    duration_s: float | None = None
    search_duration_s: float | None = None
    variant: int | None = None
    screen: float = 1.0
    robust_delay_s: float = 0.0
    linear_box_corners: int = 64
    linear_box_plants: int = 64
    linear_box_variant: int = 6
    noise_std_rad: float = math.pi / 1800.0
    rate_noise_std_rad_s: float = 0.003

    def __post_init__(self) -> None:
        if not (math.isfinite(self.robust_delay_s) and 0 <= self.robust_delay_s < 1):
            raise ConfigError(
                f"evaluation.robust_delay_s: must be in [0, 1) s (got {self.robust_delay_s!r})"
            )
        if self.linear_box_corners < 0 or self.linear_box_plants < 0:
            raise ConfigError("evaluation.linear_box_corners and linear_box_plants: must be >= 0")
        if self.linear_box_variant not in (6, 7):
            raise ConfigError(
                f"evaluation.linear_box_variant: 6 or 7 (got {self.linear_box_variant!r})"
            )
        if not (math.isfinite(self.noise_std_rad) and self.noise_std_rad > 0):
            raise ConfigError(
                f"evaluation.noise_std_rad: must be a number > 0 (got {self.noise_std_rad!r})"
            )
        r = self.rate_noise_std_rad_s
        if isinstance(r, bool) or not (isinstance(r, (int, float)) and math.isfinite(r) and r > 0):
            raise ConfigError(
                f"evaluation.rate_noise_std_rad_s: must be a number > 0 [rad/s] (got {r!r})"
            )
        if not (0 <= self.perturbation < 1):
            raise ConfigError(
                f"evaluation.perturbation: must be in [0, 1) (got {self.perturbation!r})"
            )
        if self.perturbed_plants < 0 or self.corners < 0:
            raise ConfigError("evaluation.perturbed_plants and corners: must be >= 0")
        if self.variant not in (None, 6, 7):
            raise ConfigError(f"evaluation.variant: 6 or 7 (got {self.variant!r})")
        if not self.screen > 0:
            raise ConfigError(f"evaluation.screen: must be > 0 (got {self.screen!r})")

    @staticmethod
    def from_table(table: dict[str, Any]) -> EvalSettings:
        """From ``[evaluation]``, accepting the keys of earlier specs."""
        t = dict(table)
        if isinstance(t.get("corners"), bool):
            t["corners"] = 2 if t["corners"] else 0
        for old in ("search_perturbed_duration_s", "perturbed_duration_s"):
            if old in t:
                t.setdefault("search_duration_s", t.pop(old))
        method = t.pop("perturbed_method", None)
        if method not in (None, "simulate", "batch", "engine"):
            raise ConfigError(f"evaluation.perturbed_method: unknown {method!r} (the engine "
                              "runs every nonlinear evaluation)")  # fmt: skip
        if "screen" in t and t["screen"] == "off":
            t["screen"] = math.inf
        return EvalSettings(**t)

    @property
    def n_plants(self) -> int:
        """Evaluation plants of the ``perturbed`` group."""
        return self.perturbed_plants + self.corners


# ------------------------------------------------------------------ stage 1: linear
LINEAR_METRICS = MetricRegistry()

_FIG = ("rise_time_s", "settling_time_s", "overshoot_pct", "mean_rise_time_s",
        "mean_settling_time_s", "mean_overshoot_pct", "steady_state_error_rad",
        "coupling_peak_rad", "u_peak_v", "u_cmd_peak_v", "n_steps", "n_unsettled")  # fmt: skip


def _gamma(art: Any, settings: EvalSettings) -> dict[str, float]:
    return {"gamma": math.inf if art.gamma is None else float(art.gamma)}


def linear_metrics(artifact: Any, duration_s: float = 10.0) -> dict[str, float]:
    """Step figures of the discrete linear closed loop (controller + its design plant):
    one run, a pitch step at sample 1 and a yaw step at sample n+1 (superposition)."""
    from sim.scenario import Scenario, SensorSpec
    from trms_hil.design.loops import linear_step_response
    from trms_hil.engine.evaluate import _table5

    Ts = artifact.Ts
    n = round(duration_s / Ts)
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
        return {f"linear.{a}.{m}": math.inf for a in AXES for m in _FIG}
    sc = Scenario(duration_s=(N - 1) * Ts, rate_hz=1.0 / Ts, sensors=SensorSpec(0.0))
    tr = LoopTrace(t, ref, y, u, u, np.full(N, 2, dtype=np.int8), 0, sc)
    return {f"linear.{k}": v for k, v in _table5(tr).items()}


def _linear_step(art: Any, settings: EvalSettings) -> dict[str, float]:
    return linear_metrics(art, settings.linear_duration_s)


def _margins(art: Any, settings: EvalSettings) -> dict[str, float]:
    from trms_hil.design.loops import loop_margins

    alpha = loop_margins(art)[-1].disk_alpha
    return {"linear.loop.inv_disk_margin": 1.0 / alpha if alpha > 0 else math.inf}


def _radius(art: Any, settings: EvalSettings) -> dict[str, float]:
    from trms_hil.control.artifact import closed_loop_matrices

    A = closed_loop_matrices(art)[0]
    return {"linear.loop.closed_loop_radius": float(np.max(np.abs(np.linalg.eigvals(A))))}


# robustness of the loop the runtime closes (trms_hil.design.margins): every figure as a
# "smaller is better" metric, so the spec bounds it with <=
_ROBUST_MARGINS = (
    "robust.inv_sim_alpha.input", "robust.inv_sim_alpha.output",
    "robust.inv_loop_alpha.input", "robust.inv_loop_alpha.output", "robust.ms", "robust.mt",
    "robust.pitch.u_noise_v", "robust.yaw.u_noise_v",
    "robust.pitch.u_noise_rate_v", "robust.yaw.u_noise_rate_v",
    "robust.pitch.u_noise_total_v", "robust.yaw.u_noise_total_v", "robust.closed_loop_radius",
    "robust.inv_delay_margin_estimate",
)  # fmt: skip
_ROBUST_SENSOR = ("robust.inv_sim_alpha.sensor", "robust.inv_loop_alpha.sensor")
_ROBUST_DELAY = ("robust.inv_delay_margin", "robust.inv_common_delay_margin")
_ROBUST_BOX = (
    "robust.box.worst_radius", "robust.box.unstable_fraction", "robust.box.fail_fraction",
    "robust.box.violation_median", "robust.box.violation_p90",
    *(f"robust.box.{a}.{m}" for a in AXES
      for m in ("settling_time_s", "overshoot_pct", "u_peak_v", "coupling_peak_rad")),
    *(f"robust.nominal.{a}.u_peak_v" for a in AXES),
)  # fmt: skip


def _inv(x: float) -> float:
    return 1.0 / x if x > 0 and math.isfinite(x) else (0.0 if x == math.inf else math.inf)


def _robust_margins(art: Any, settings: EvalSettings) -> dict[str, float]:
    """``robust.*`` margins: 1/α simultaneous and loop-at-a-time at the input, the sensors
    and the angle-only output, the peaks of σ̄(S) and σ̄(T) (worst of input and output),
    u rms at ``noise_std_rad`` of angle noise and at ``rate_noise_std_rad_s`` of rate noise
    (Lyapunov; alone and together), the closed-loop radius."""
    from trms_hil.design.margins import robustness

    r = robustness(art, delay_s=settings.robust_delay_s, delay_margins=False,
                   noise_std_rad=settings.noise_std_rad, sensor=False,
                   rate_noise_std_rad_s=settings.rate_noise_std_rad_s)  # fmt: skip
    if not r.stable:
        out = {k: math.inf for k in _ROBUST_MARGINS}
        out["robust.closed_loop_radius"] = r.spectral_radius
        return out
    out = {"robust.closed_loop_radius": r.spectral_radius,
           "robust.ms": max(r.ms_input, r.ms_output), "robust.mt": max(r.mt_input, r.mt_output),
           "robust.pitch.u_noise_v": float(r.noise.u_rms_v[0]) if r.noise else math.inf,
           "robust.yaw.u_noise_v": float(r.noise.u_rms_v[1]) if r.noise else math.inf}  # fmt: skip
    ur = r.noise.u_rms_rate_v if r.noise else None
    for i, a in enumerate(AXES):
        rate = math.inf if ur is None else float(ur[i])
        out[f"robust.{a}.u_noise_rate_v"] = rate
        out[f"robust.{a}.u_noise_total_v"] = math.hypot(out[f"robust.{a}.u_noise_v"], rate)
    # phase margin / crossover of each motor's loop: the delay margin of a loop with one
    # crossover (a cheap estimate; robust.inv_delay_margin is the exact sampled figure)
    est = [math.radians(c.phase_margin_deg) / c.crossover_w_rad_s for c in r.channels
           if c.point == "input" and math.isfinite(c.crossover_w_rad_s)]  # fmt: skip
    out["robust.inv_delay_margin_estimate"] = _inv(min(est)) if est else 0.0
    for point in ("input", "output"):
        out[f"robust.inv_sim_alpha.{point}"] = _inv(r.simultaneous_at(point).alpha)
        alphas = [c.disk_alpha for c in r.channels if c.point == point]
        out[f"robust.inv_loop_alpha.{point}"] = _inv(min(alphas))
    return out


def _robust_sensor(art: Any, settings: EvalSettings) -> dict[str, float]:
    """``robust.inv_*_alpha.sensor``: 1/α at the sensors (angle and rate of an axis
    scaled together; the D-scaled μ upper bound for the simultaneous one)."""
    from trms_hil.design.margins import _sensor_channels, frequency_grid, runtime_loop

    loop = runtime_loop(art, None, settings.robust_delay_s)
    if loop.spectral_radius() >= 1.0:
        return {k: math.inf for k in _ROBUST_SENSOR}
    chans, sim = _sensor_channels(loop, frequency_grid(art.Ts))
    return {"robust.inv_sim_alpha.sensor": _inv(sim.alpha),
            "robust.inv_loop_alpha.sensor": _inv(min(c.disk_alpha for c in chans))}  # fmt: skip


def _robust_delay(art: Any, settings: EvalSettings) -> dict[str, float]:
    """``robust.inv_delay_margin``: 1/(smallest extra delay on one motor that destabilizes
    the sampled loop) [1/s]; ``robust.inv_common_delay_margin``: both motors at once."""
    from trms_hil.design.margins import delay_margin

    d = settings.robust_delay_s
    per = [delay_margin(art, j, delay_s=d) for j in (0, 1)]
    return {"robust.inv_delay_margin": _inv(min(per)),
            "robust.inv_common_delay_margin": _inv(delay_margin(art, None, delay_s=d))}  # fmt: skip


_BOXSETS: dict[tuple[Any, ...], Any] = {}


def _boxset(settings: EvalSettings, Ts: float) -> Any:
    from trms_hil.design.robust import BoxSet

    key = (settings.linear_box_corners, settings.linear_box_plants, settings.perturbation,
           settings.perturbation_seed, settings.linear_box_variant, Ts, settings.robust_delay_s)  # fmt: skip
    if key not in _BOXSETS:
        _BOXSETS.clear()
        _BOXSETS[key] = BoxSet.from_box(
            settings.linear_box_corners, settings.linear_box_plants, rel=settings.perturbation,
            seed=settings.perturbation_seed, variant=settings.linear_box_variant, Ts=Ts,
            delay_s=settings.robust_delay_s,
        )  # fmt: skip
    return _BOXSETS[key]


def _robust_box(art: Any, settings: EvalSettings) -> dict[str, float]:
    """``robust.box.*``: the linear box screen (:mod:`trms_hil.design.robust`) over the
    nominal plant, ``linear_box_corners`` corners and ``linear_box_plants`` interior plants:
    the worst spectral radius, the unstable fraction, the fraction *failing* the spec
    (settling <= 2.0/2.5 s, overshoot <= 2 %), the worst figures per axis, and the nominal
    plant's peak applied voltage (NDI included, no saturation)."""
    from trms_hil.design.robust import box_steps

    bs = _boxset(settings, art.Ts)
    st = box_steps(art, bs)
    ok = st.meets()
    out = {"robust.box.worst_radius": float(np.max(st.radius)),
           "robust.box.unstable_fraction": float(np.mean(st.radius >= 1.0)),
           "robust.box.fail_fraction": float(1.0 - ok.mean())}  # fmt: skip
    viol = np.minimum(st.violation(), 100.0)
    out["robust.box.violation_median"] = float(np.median(viol))
    out["robust.box.violation_p90"] = float(np.quantile(viol, 0.9))
    for i, a in enumerate(AXES):
        out[f"robust.box.{a}.settling_time_s"] = float(np.max(st.settling_s[:, i]))
        out[f"robust.box.{a}.overshoot_pct"] = float(np.max(st.overshoot_pct[:, i]))
        out[f"robust.box.{a}.u_peak_v"] = float(np.max(st.u_peak_v[:, i]))
        out[f"robust.box.{a}.coupling_peak_rad"] = float(np.max(st.coupling_rad[:, i]))
        out[f"robust.nominal.{a}.u_peak_v"] = float(st.u_peak_v[0, i])
    return out


LINEAR_METRICS.register("gamma", _gamma, ["gamma"])
LINEAR_METRICS.register("linear_step", _linear_step,
                        [f"linear.{a}.{m}" for a in AXES for m in _FIG])  # fmt: skip
LINEAR_METRICS.register("margins", _margins, ["linear.loop.inv_disk_margin"])
LINEAR_METRICS.register("closed_loop", _radius, ["linear.loop.closed_loop_radius"])
LINEAR_METRICS.register("robust_margins", _robust_margins, _ROBUST_MARGINS)
LINEAR_METRICS.register("robust_sensor", _robust_sensor, _ROBUST_SENSOR)
LINEAR_METRICS.register("robust_delay", _robust_delay, _ROBUST_DELAY)
LINEAR_METRICS.register("robust_box", _robust_box, _ROBUST_BOX)

#: The order of a staged linear evaluation (:meth:`Evaluator.linear_staged`): cheapest
#: first (measured per candidate of the shipped spec: gamma free, robust_box ~0.1 s,
#: robust_margins ~0.2 s, robust_delay ~0.35 s, robust_sensor ~0.5 s); providers not
#: listed (plug-ins) come last, in registration order.
LINEAR_ORDER = ("gamma", "closed_loop", "margins", "linear_step", "robust_box",
                "robust_margins", "robust_delay", "robust_sensor")  # fmt: skip


# ------------------------------------------------------------------ stage 2: groups
#: the campaign's spec of one plant (settling pitch/yaw [s], overshoot [%])
SPEC_SETTLING_S = (2.0, 2.5)
SPEC_OVERSHOOT_PCT = (2.0, 2.0)


def meets_spec(v: dict[str, float]) -> bool:
    """One loop meets the spec: stable, every step settled within 2.0/2.5 s (worst step,
    the unsettled surrogate counting as not settled) and overshoot <= 2 %."""
    if v.get("stable", 0.0) < 1.0:
        return False
    for i, a in enumerate(AXES):
        if not (v.get(f"{a}.settling_time_s", math.inf) <= SPEC_SETTLING_S[i]
                and v.get(f"{a}.overshoot_pct", math.inf) <= SPEC_OVERSHOOT_PCT[i]
                and v.get(f"{a}.n_unsettled", 0.0) == 0):  # fmt: skip
            return False
    return True


def spec_violation(v: dict[str, float]) -> float:
    """One loop's largest normalized spec violation ``max(settling/bound, overshoot/bound)``
    over both axes (the campaign's score; 100 if not stable or unmeasurable): <= 1 meets."""
    if v.get("stable", 0.0) < 1.0:
        return 100.0
    r = 0.0
    for i, a in enumerate(AXES):
        for name, b in (("settling_time_s", SPEC_SETTLING_S[i]),
                        ("overshoot_pct", SPEC_OVERSHOOT_PCT[i])):  # fmt: skip
            x = v.get(f"{a}.{name}", math.inf)
            r = max(r, x / b if math.isfinite(x) else 100.0)
    return min(r, 100.0)


def _worst(values: list[dict[str, float]]) -> dict[str, float]:
    out: dict[str, float] = {}
    if not values:
        return out
    for k in values[0]:
        out[k] = max(v.get(k, math.inf) for v in values)
    out["stable"] = min(v.get("stable", 0.0) for v in values)
    out["unstable_fraction"] = float(np.mean([1.0 - v.get("stable", 0.0) for v in values]))
    out["fail_fraction"] = float(np.mean([not meets_spec(v) for v in values]))
    viol = np.array([spec_violation(v) for v in values])
    out["violation_median"] = float(np.median(viol))
    out["violation_p90"] = float(np.quantile(viol, 0.9))
    return out


@dataclass(frozen=True)
class Group:
    """A plant group of the nonlinear stage: which plants (``"nominal"``, ``"box"``,
    ``"corners"``) and how their loop figures combine (default: the worst)."""

    plants: str
    aggregate: Callable[[list[dict[str, float]]], dict[str, float]] = _worst


#: plant groups of the nonlinear stage (their names prefix the metrics)
GROUPS: dict[str, Group] = {
    "nonlinear": Group("nominal"),
    "perturbed": Group("box"),
    "corners": Group("corners"),
}


def known_metrics() -> set[str]:
    """Every metric name a spec may bound."""
    loop = set(LOOP_METRICS.names()) | {"unstable_fraction", "fail_fraction",
                                        "violation_median", "violation_p90"}  # fmt: skip
    return set(LINEAR_METRICS.names()) | {f"{g}.{n}" for g in GROUPS for n in loop}


# ------------------------------------------------------------------ the evaluator
@dataclass(frozen=True)
class Evaluation:
    """One candidate's values; ``stage`` is ``"linear"`` (screened out, or no nonlinear
    metric needed), ``"full"`` or ``"bounded"`` (its staged linear stage stopped once
    the search knew enough: only some linear values)."""

    values: dict[str, float]
    stage: str
    linear_ratio: float = math.nan


@dataclass
class Evaluator:
    """Evaluates batches of candidate artifacts for the metrics ``needed``.

    Parameters
    ----------
    settings : EvalSettings
    needed : iterable of str
        The metric names the inequalities use.
    bounds : dict
        ``metric -> bound`` of the inequalities (for screening).
    executor : trms_hil.engine.dist.Executor, optional
        Where the nonlinear batches run (default: this process).
    """

    settings: EvalSettings
    needed: Iterable[str]
    bounds: dict[str, float] = field(default_factory=dict)
    executor: Any = None
    loops_run: int = 0

    def __post_init__(self) -> None:
        from sim.scenario import load_scenario
        from trms_hil.engine.box import ParameterBox
        from trms_hil.engine.dist import Executor

        s = self.settings
        self.needed = set(self.needed)
        unknown = self.needed - known_metrics()
        if unknown:
            raise ConfigError(f"unknown metric {sorted(unknown)[0]!r}")
        self.executor = self.executor or Executor()
        sc = load_scenario(s.scenario)
        if s.variant is not None:
            sc = dataclasses.replace(sc, plant_variant=s.variant)
        self.scenario = sc
        self.groups = {n.split(".")[0] for n in self.needed} & set(GROUPS)
        if not s.nonlinear:
            self.groups = set()
        box = ParameterBox(sc.plant.apply(_nominal()), s.perturbation)
        corners = box.corners(s.corners, s.perturbation_seed)
        interior = box.random(s.perturbed_plants, s.perturbation_seed + 1)
        self.plants = [sc.plant_params()] + [p.params for p in corners + interior]
        self.kinds = ["nominal"] + ["corner"] * len(corners) + ["random"] * len(interior)
        self.seeds = [sc.seed] + [sc.seed + 1 + j for j in range(len(self.plants) - 1)]
        need_plants = {GROUPS[g].plants for g in self.groups}
        self._use = [
            i for i, k in enumerate(self.kinds)
            if (k == "nominal" and "nominal" in need_plants)
            or (k != "nominal" and "box" in need_plants)
            or (k == "corner" and "corners" in need_plants)
        ]  # fmt: skip
        self._linear_providers = [
            name for name, (_, names) in LINEAR_METRICS.providers.items()
            if self.needed & set(names)
        ]  # fmt: skip

    def linear(self, artifact: Any) -> dict[str, float]:
        """Stage 1 values of one artifact."""
        return LINEAR_METRICS.compute(artifact, self._linear_providers, self.settings)

    def linear_staged(
        self, artifact: Any, stop: Callable[[dict[str, float]], bool] | None = None
    ) -> tuple[dict[str, float], bool]:
        """Stage 1 one provider at a time in :data:`LINEAR_ORDER`, until ``stop(values so
        far)`` is true; returns (values, complete). Without ``stop``: :meth:`linear`."""
        if stop is None:
            return self.linear(artifact), True
        rank = {n: i for i, n in enumerate(LINEAR_ORDER)}
        order = sorted(self._linear_providers, key=lambda n: rank.get(n, len(rank)))
        out: dict[str, float] = {}
        for k, name in enumerate(order):
            out.update(LINEAR_METRICS.compute(artifact, [name], self.settings))
            if k < len(order) - 1 and stop(out):
                return out, False
        return out, True

    def _ratio(self, values: dict[str, float]) -> float:
        r = 0.0
        for m, b in self.bounds.items():
            if m in values:
                v = values[m]
                r = max(r, v / b if math.isfinite(v) else math.inf)
        return r

    def evaluate(
        self,
        artifacts: Sequence[Any],
        final: bool = False,
        linear: Sequence[dict[str, float]] | None = None,
        bounded: Sequence[bool] | None = None,
    ) -> list[Evaluation]:
        """Both stages for a batch of artifacts (one nonlinear batch for all survivors);
        ``linear``: their stage-1 values if already computed (e.g. on the workers);
        ``bounded``: the candidates whose staged stage 1 stopped early (stage
        ``"bounded"``: no nonlinear stage, their values are the ones computed)."""
        lin = [self.linear(a) for a in artifacts] if linear is None else list(linear)
        cut = [False] * len(lin) if bounded is None else [bool(b) for b in bounded]
        ratios = [self._ratio(v) for v in lin]
        results = [Evaluation(v, "bounded" if c else "linear", r)
                   for v, r, c in zip(lin, ratios, cut)]  # fmt: skip
        if not self.groups or not self._use:
            return results
        go = [i for i, r in enumerate(ratios)
              if not cut[i] and (final or r <= self.settings.screen)]  # fmt: skip
        if not go:
            return results
        s = self.settings
        duration = s.duration_s if final else (s.search_duration_s or s.duration_s)
        loops = [(c, p) for c in go for p in self._use]
        from trms_hil.engine.dist import chunks

        parts = chunks(len(loops), self.executor.workers, min_size=32)
        arts = [artifacts[c] for c in go]
        cpos = {c: j for j, c in enumerate(go)}
        payloads = [
            (arts, self.scenario, [self.plants[loops[k][1]] for k in r],
             [self.seeds[loops[k][1]] for k in r], [cpos[loops[k][0]] for k in r], list(r),
             duration)
            for r in parts
        ]  # fmt: skip
        vals: dict[int, dict[str, float]] = {}
        for part in self.executor.map(loop_task, payloads):
            for k, v in part:
                vals[k] = v
        self.loops_run += len(loops)
        for c in go:
            per = {p: vals[k] for k, (cc, p) in enumerate(loops) if cc == c}
            v = dict(lin[c])
            for g in self.groups:
                kind = GROUPS[g].plants
                sel = [per[p] for p in per
                       if (kind == "nominal" and self.kinds[p] == "nominal")
                       or (kind == "box" and self.kinds[p] != "nominal")
                       or (kind == "corners" and self.kinds[p] == "corner")]  # fmt: skip
                for name, x in GROUPS[g].aggregate(sel).items():
                    v[f"{g}.{name}"] = x
            results[c] = Evaluation(v, "full", ratios[c])
        return results


def _nominal() -> Any:
    from sim.model import TRMSParams

    return TRMSParams()
