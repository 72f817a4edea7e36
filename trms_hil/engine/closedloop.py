"""In-process closed-loop simulation: sim.model plant + sim.sensors + scenario + Controller.

Timing is the service's sample-and-hold: at ``t_k = k·Ts`` the sensor is sampled (during a
drop-out the last delivered measurement is held), the controller computes ``u`` and ``u``
is applied over ``[t_k, t_k + Ts)`` (RK4 with the scenario's substeps), with the
scenario's input-voltage and torque disturbances added at the plant. Deterministic for a
seed (sensor noise from ``numpy.random.default_rng(seed)``).

Also: a linear-only path (:func:`linear_step_response`, the discrete closed loop of the
artifact's design plant), a batched nonlinear path over K plants
(:func:`simulate_batch`, ``sim.model.BatchPlant``) and the coupling metrics used to show
the effect of NDI (:func:`coupling_peaks`, :func:`compare_ndi_coupling`).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from sim.model import BatchPlant, Plant, TRMSParams, trim
from sim.scenario import Scenario
from sim.sensors import Measurement, SensorModel
from trms_hil.control.artifact import ControllerArtifact, closed_loop_matrices
from trms_hil.control.controller import Controller
from trms_hil.control.statespace import antiwindup_gain
from trms_hil.core.errors import ConfigError

__all__ = [
    "BatchResult",
    "ClosedLoopResult",
    "CouplingPeaks",
    "NDIComparison",
    "StepResponse",
    "compare_ndi_coupling",
    "coupling_peaks",
    "linear_step_response",
    "simulate",
    "simulate_batch",
]

FloatArray = NDArray[np.float64]
DIVERGED_RAD = 1e3  # a state beyond this (or non-finite) ends the run as diverged


@dataclass(frozen=True, eq=False)
class ClosedLoopResult:
    """Time series of one closed-loop run (N = number of control periods run).

    Attributes
    ----------
    t_s : (N,) sample instants.
    ref : (N, 2) reference [rad] (pitch, yaw).
    y : (N, 2) measured angles the controller used [rad].
    y_true : (N, 2) true plant angles at the sample instants [rad].
    u_cmd, u, v : (N, 2) command before saturation, applied (saturated) voltage, virtual
        input [V].
    saturated : (N, 2) bool.
    x : (N, n) plant state at the sample instants.
    held : (N,) bool, the measurement was held (drop-out).
    diverged : True if the plant state left the finite range (run truncated).
    params : the plant parameters used.
    """

    t_s: FloatArray
    ref: FloatArray
    y: FloatArray
    y_true: FloatArray
    u_cmd: FloatArray
    u: FloatArray
    v: FloatArray
    saturated: NDArray[np.bool_]
    x: FloatArray
    held: NDArray[np.bool_]
    diverged: bool
    params: TRMSParams


def simulate(
    controller: Controller,
    scenario: Scenario,
    params: TRMSParams | None = None,
    variant: int | None = None,
    *,
    seed: int | None = None,
    x0: Sequence[float] | None = None,
    duration_s: float | None = None,
) -> ClosedLoopResult:
    """Run ``controller`` against the nonlinear plant in ``scenario``.

    Parameters
    ----------
    controller : Controller
        Its period must equal the scenario's.
    scenario : Scenario
        References, sensors, saturation, disturbances, drop-outs, perturbation.
    params : TRMSParams, optional
        Base plant parameters (nominal by default); the scenario's perturbation is
        applied on top (``scenario.plant_params(params)``).
    variant : {6, 7}, optional
        Plant variant (default ``scenario.plant_variant``).
    seed : int, optional
        Sensor-noise seed (default ``scenario.seed``).
    x0 : sequence of float, optional
        Initial plant state (default: trim at the initial reference).
    duration_s : float, optional
        Shorter run than the scenario's.

    Returns
    -------
    ClosedLoopResult
    """
    Ts = scenario.period_s
    if abs(controller.period_s - Ts) > 1e-9 * Ts:
        raise ConfigError(
            f"controller period {controller.period_s} s differs from the scenario's {Ts} s"
        )
    variant = scenario.plant_variant if variant is None else variant
    p = scenario.plant_params(params)
    plant = Plant(p, variant)
    rng = np.random.default_rng(scenario.seed if seed is None else seed)
    sensor = SensorModel(scenario.sensors, rng, Ts, p)
    n_steps = scenario.n_steps if duration_s is None else round(duration_s / Ts)
    r0 = scenario.reference_at(0.0)
    if x0 is None:
        x = trim(p, r0[0], r0[1], variant).x0.tolist()
    else:
        x = [float(v) for v in x0]
        if len(x) != plant.n_states:
            raise ConfigError(f"x0 has {len(x)} entries, the plant has {plant.n_states} states")
    sat = scenario.actuators.saturation_v
    substeps = scenario.substeps
    t_s = np.arange(n_steps, dtype=np.float64) * Ts
    ref = np.zeros((n_steps, 2))
    y = np.zeros((n_steps, 2))
    y_true = np.zeros((n_steps, 2))
    u_cmd = np.zeros((n_steps, 2))
    u_out = np.zeros((n_steps, 2))
    v_out = np.zeros((n_steps, 2))
    satd = np.zeros((n_steps, 2), dtype=bool)
    held = np.zeros(n_steps, dtype=bool)
    X = np.zeros((n_steps, plant.n_states))
    has_dist = len(scenario.disturbances) > 0
    has_drop = len(scenario.dropouts) > 0
    last: Measurement | None = None
    state = None
    diverged = False
    k_end = n_steps
    for k in range(n_steps):
        t = k * Ts
        X[k] = x
        m = sensor.measure(x)
        if has_drop and last is not None and scenario.in_dropout(t):
            m = last
            held[k] = True
        last = m
        r = scenario.reference_at(t)
        if state is None:
            state = controller.initial_state(m, r)
        state, out = controller.step(state, m, r)
        u1 = min(max(out.u[0], -sat), sat)
        u2 = min(max(out.u[1], -sat), sat)
        ref[k] = r
        y[k, 0] = m.pitch_rad
        y[k, 1] = m.yaw_rad
        y_true[k, 0] = x[0]
        y_true[k, 1] = x[2]
        u_cmd[k] = out.u_cmd
        u_out[k, 0] = u1
        u_out[k, 1] = u2
        v_out[k] = out.v
        satd[k] = out.saturated
        if has_dist:
            d = scenario.disturbance_at(t)
            x = plant.step(x, (u1 + d.voltage_v[0], u2 + d.voltage_v[1]), Ts, substeps, d.torque_nm)
        else:
            x = plant.step(x, (u1, u2), Ts, substeps)
        if not all(abs(v) < DIVERGED_RAD for v in x):  # also catches NaN
            diverged = True
            k_end = k + 1
            break
    sl = slice(0, k_end)
    return ClosedLoopResult(
        t_s=t_s[sl],
        ref=ref[sl],
        y=y[sl],
        y_true=y_true[sl],
        u_cmd=u_cmd[sl],
        u=u_out[sl],
        v=v_out[sl],
        saturated=satd[sl],
        x=X[sl],
        held=held[sl],
        diverged=diverged,
        params=p,
    )


# ------------------------------------------------------------------ linear path
@dataclass(frozen=True, eq=False)
class StepResponse:
    """Discrete closed-loop step response of the design plant with the controller.

    ``y`` (N, 2) plant outputs and ``u`` (N, 2) controller outputs for a unit step on
    reference ``axis`` (0 pitch, 1 yaw) at k = 0, times ``t_s`` (N,). No saturation.
    """

    t_s: FloatArray
    y: FloatArray
    u: FloatArray
    axis: int


def linear_step_response(
    artifact: ControllerArtifact, duration_s: float, axis: int, amplitude: float = 1.0
) -> StepResponse:
    """Step response of the linear closed loop (design plant + controller, no saturation).

    Parameters
    ----------
    artifact : ControllerArtifact
    duration_s : float
        Length of the response [s].
    axis : {0, 1}
        Reference that steps (0 pitch, 1 yaw).
    amplitude : float
        Step size [rad].
    """
    if axis not in (0, 1):
        raise ValueError(f"axis must be 0 (pitch) or 1 (yaw), got {axis!r}")
    Acl, Bcl, Ccl, Dcl = closed_loop_matrices(artifact)
    n_steps = round(duration_s / artifact.Ts)
    b = Bcl[:, axis] * amplitude
    d = Dcl[:, axis] * amplitude
    xk = np.zeros(Acl.shape[0])
    out = np.empty((n_steps, 4))
    for k in range(n_steps):
        np.dot(Ccl, xk, out=out[k])
        out[k] += d
        xk = Acl @ xk + b
    return StepResponse(
        t_s=np.arange(n_steps, dtype=np.float64) * artifact.Ts,
        y=out[:, :2].copy(),
        u=out[:, 2:].copy(),
        axis=axis,
    )


# ------------------------------------------------------------------ batched path
@dataclass(frozen=True, eq=False)
class BatchResult:
    """Closed-loop runs over K plants: ``y_true`` (K, N, 2), ``u`` (K, N, 2), ``ref`` (N, 2).

    ``diverged`` (K,) marks plants whose state left the finite range (their rows after
    that point are NaN).
    """

    t_s: FloatArray
    ref: FloatArray
    y_true: FloatArray
    u: FloatArray
    diverged: NDArray[np.bool_]


def simulate_batch(
    artifact: ControllerArtifact,
    scenario: Scenario,
    params_list: Sequence[TRMSParams],
    nominal: TRMSParams | None = None,
    variant: int | None = None,
    *,
    saturation_v: float | None = None,
    duration_s: float | None = None,
) -> BatchResult:
    """The closed loop over K plants at once (numpy), noise-free sensors.

    Same timing, saturation, disturbances and NDI/anti-windup equations as
    :func:`simulate` with :class:`Controller`, but vectorized over the plants with
    ``BatchPlant``; measurements are the exact angles, rates and rotor speeds (no
    quantization, noise, delay or drop-out), so it is for robustness screening (MOI over
    perturbed plants), not a replacement of :func:`simulate`. State-space controllers
    only (a ``pid`` block is run through its realization, without back-calculation).

    Parameters
    ----------
    artifact : ControllerArtifact
    scenario : Scenario
        References, saturation, disturbances, period, substeps.
    params_list : sequence of TRMSParams
        The K plants (used as given; the scenario's perturbation is not applied).
    nominal : TRMSParams, optional
        The controller's NDI model (default nominal).
    """
    Ts = scenario.period_s
    if abs(artifact.Ts - Ts) > 1e-9 * Ts:
        raise ConfigError(f"controller period {artifact.Ts} s differs from the scenario's {Ts} s")
    from trms_hil.control.ndi import NDI

    variant = scenario.plant_variant if variant is None else variant
    nominal = nominal if nominal is not None else TRMSParams()
    plant = BatchPlant(list(params_list), variant)
    K = plant.n
    n_steps = scenario.n_steps if duration_s is None else round(duration_s / Ts)
    sat = scenario.actuators.saturation_v if saturation_v is None else saturation_v
    A, B, C, D = artifact.A, artifact.B, artifact.C, artifact.D
    aw = artifact.antiwindup
    if aw.method == "observer":
        L = aw.L if aw.L is not None else antiwindup_gain(A, C, aw.q, aw.r)
    else:
        L = np.zeros((A.shape[0], 2))
    Aaw, Baw = A - L @ C, B - L @ D
    ndi = NDI(nominal) if artifact.structure == "ndi" else None
    u0 = np.asarray(artifact.u0, dtype=float)
    r0 = scenario.reference_at(0.0)
    X = np.stack([trim(p, r0[0], r0[1], variant).x0 for p in params_list])
    w1 = np.array([p.omega1_per_tau for p in params_list]) / nominal.omega1_per_tau
    w2 = np.array([p.omega2_per_tau for p in params_list]) / nominal.omega2_per_tau
    # Bumpless start at trim: hold voltages, state from the steady-state solve.
    from trms_hil.control.statespace import DiscreteStateSpace

    ss = DiscreteStateSpace(A, B, C, D)
    Xc = np.zeros((K, A.shape[0]))
    for i in range(K):
        t1, t2 = X[i, 4] * w1[i], X[i, 5] * w2[i]
        u_hold = np.array([nominal.T10 * t1 / nominal.k1, nominal.T20 * t2 / nominal.k2])
        if ndi is not None:
            v_start = np.array(ndi.realized_v(X[i, 0], 0.0, 0.0, t1, t2, *u_hold))
        else:
            v_start = u_hold - u0
        e = np.array([r0[0], r0[1], X[i, 0], X[i, 2]])
        Xc[i] = ss.bumpless_state(e, v_start).x
    ref = np.zeros((n_steps, 2))
    Y = np.full((K, n_steps, 2), np.nan)
    U = np.full((K, n_steps, 2), np.nan)
    alive = np.ones(K, dtype=bool)
    E = np.zeros((K, 4))
    for k in range(n_steps):
        t = k * Ts
        r = scenario.reference_at(t)
        ref[k] = r
        E[:, 0] = r[0]
        E[:, 1] = r[1]
        E[:, 2] = X[:, 0]
        E[:, 3] = X[:, 2]
        V = Xc @ C.T + E @ D.T
        t1 = X[:, 4] * w1
        t2 = X[:, 5] * w2
        if ndi is not None:
            uc1, uc2 = ndi.voltages_batch(X[:, 0], X[:, 1], X[:, 3], t1, t2, V[:, 0], V[:, 1], sat)
            Uc = np.stack([uc1, uc2], axis=1)
        else:
            Uc = V + u0
        Us = np.clip(Uc, -sat, sat)
        if ndi is not None:
            vr1, vr2 = ndi.realized_v_batch(X[:, 0], X[:, 1], X[:, 3], t1, t2, Us[:, 0], Us[:, 1])
            Vr = np.stack([vr1, vr2], axis=1)
        else:
            Vr = Us - u0
        Xc = Xc @ Aaw.T + E @ Baw.T + Vr @ L.T
        Y[alive, k, 0] = X[alive, 0]
        Y[alive, k, 1] = X[alive, 2]
        U[alive, k] = Us[alive]
        Up = Us
        dist = None
        if scenario.disturbances:
            d = scenario.disturbance_at(t)
            Up = Us + np.asarray(d.voltage_v)
            dist = np.tile(np.asarray(d.torque_nm), (K, 1))
        with np.errstate(all="ignore"):
            X = plant.step(X, Up, Ts, scenario.substeps, dist)
        bad = ~np.all(np.abs(X) < DIVERGED_RAD, axis=1)
        if np.any(bad & alive):
            alive &= ~bad
            X[bad] = 0.0  # park diverged rows (their outputs stay NaN)
            Xc[bad] = 0.0
    return BatchResult(
        t_s=np.arange(n_steps, dtype=np.float64) * Ts, ref=ref, y_true=Y, u=U, diverged=~alive
    )


# ------------------------------------------------------------------ coupling
@dataclass(frozen=True)
class CouplingPeaks:
    """Cross-coupling of a run [rad].

    Attributes
    ----------
    pitch_during_yaw_rad : float
        Largest |pitch - pitch at the step instant| while a yaw step is settling (until
        the next reference change of either axis), over all yaw steps.
    yaw_during_pitch_rad : float
        The same for yaw during pitch steps.
    pitch_per_step_rad, yaw_per_step_rad : tuple of float
        Per yaw step and per pitch step.
    """

    pitch_during_yaw_rad: float
    yaw_during_pitch_rad: float
    pitch_per_step_rad: tuple[float, ...]
    yaw_per_step_rad: tuple[float, ...]


def coupling_peaks(t_s: FloatArray, ref: FloatArray, y: FloatArray) -> CouplingPeaks:
    """Coupling peaks from time series (``ref``, ``y`` of shape (N, 2)).

    A step of one axis is an instant where its reference changes and the other's does not;
    the window runs to the next reference change of either axis or the end.
    """
    dr = np.abs(np.diff(ref, axis=0)) > 0
    change = np.flatnonzero(dr.any(axis=1)) + 1
    per: dict[int, list[float]] = {0: [], 1: []}  # axis that stepped -> peaks of the other axis
    bounds = [*change.tolist(), len(t_s)]
    for i, k in enumerate(change.tolist()):
        moved = dr[k - 1]
        if moved[0] == moved[1]:
            continue
        axis = 0 if moved[0] else 1
        other = 1 - axis
        end = bounds[i + 1]
        seg = y[k:end, other]
        if seg.size == 0:
            continue
        base = y[k - 1, other]
        per[axis].append(float(np.max(np.abs(seg - base))))
    yaw_during_pitch = tuple(per[0])
    pitch_during_yaw = tuple(per[1])
    return CouplingPeaks(
        pitch_during_yaw_rad=max(pitch_during_yaw, default=0.0),
        yaw_during_pitch_rad=max(yaw_during_pitch, default=0.0),
        pitch_per_step_rad=pitch_during_yaw,
        yaw_per_step_rad=yaw_during_pitch,
    )


@dataclass(frozen=True)
class NDIComparison:
    """Coupling of the same linear controller with and without NDI on the nonlinear plant."""

    with_ndi: CouplingPeaks
    without_ndi: CouplingPeaks
    diverged_with: bool
    diverged_without: bool


def compare_ndi_coupling(
    artifact: ControllerArtifact,
    scenario: Scenario,
    params: TRMSParams | None = None,
    variant: int | None = None,
    *,
    nominal: TRMSParams | None = None,
    u0: tuple[float, float] = (0.0, 0.0),
) -> NDIComparison:
    """Run the same controller matrices through NDI and through ``u = v + u0``.

    Parameters
    ----------
    artifact : ControllerArtifact
        The linear controller (its ``structure`` is overridden).
    scenario : Scenario
        Should have steps of one axis at a time (the default scenario does).
    params, variant
        The plant (see :func:`simulate`).
    nominal : TRMSParams, optional
        NDI model (default nominal).
    u0 : (float, float)
        Offset of the route without NDI (the trim at the origin is zero).
    """
    out = {}
    for structure in ("ndi", "linear"):
        art = artifact.replace(structure=structure, u0=u0)
        ctl = Controller(art, nominal, saturation_v=scenario.actuators.saturation_v)
        res = simulate(ctl, scenario, params, variant)
        out[structure] = (coupling_peaks(res.t_s, res.ref, res.y_true), res.diverged)
    return NDIComparison(
        with_ndi=out["ndi"][0],
        without_ndi=out["linear"][0],
        diverged_with=out["ndi"][1],
        diverged_without=out["linear"][1],
    )
