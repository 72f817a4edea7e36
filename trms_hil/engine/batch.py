"""The batched closed-loop engine: N loops at once, each with its own plant, seed and
controller, with the semantics of the single-run harness (:mod:`trms_hil.engine.harness`).

Which cycles the engine models
------------------------------
Exactly the cycles of the service loop on the inproc link in lockstep, for the service's
default :class:`~trms_hil.runtime.loop.LoopConfig` and the rig's default
:class:`~sim.rig.RigConfig` (what ``trms-hil demo --link inproc`` runs):

- rig sample ``k`` at ``t = k·T``; a cycle for every sample the scenario's drop-outs do
  not withhold, until the first cycle at or after ``duration_s`` (8001 cycles for 80 s);
- start-up: the rig starts disarmed at rest, the loop DISARMED sends 0 V; once the sensor
  stream has been steady for ``arm_after_fresh_periods`` cycles (10) it sends the arm
  request, the rig arms before that cycle's actuator frame, and on the next frame (which
  says ARMED) the loop goes ARMED -> RUNNING in one cycle: ``Controller.initial_state``
  (bumpless, from that frame) and the first ``Controller.step`` (cycle 10 by default);
- every rig sample the plant advances one period (RK4, the scenario's substeps) with the
  held command, saturated, plus the disturbance voltage and torque of the interval's
  start; the sensors sample (seeded noise per loop, quantization, delay) whether or not
  the frame is withheld; the rig's wire-range clamp latches its FAULT;
- drop-outs: no cycle while withheld; the rig holds the last command until its command
  timeout (0.1 s) cuts the motors; the first frame after a gap of >= 3 periods latches the
  loop's FAILSAFE (sensor timeout); shorter gaps are one controller step with the new
  frame;
- per loop: from the second RUNNING cycle on, the safety checks (non-finite, rates, rotor
  speeds, angle limits, the rig's FAULT bit) latch FAILSAFE, and so does a non-finite
  controller output; FAILSAFE sends 0 V until the end.

What is common to all loops is computed once by :func:`schedule` from the scenario; the
rest runs in a compiled kernel (:mod:`trms_hil.engine.kernel`), or in numpy
(``backend="numpy"``, the same equations vectorized over loops; slower, kept as the
measured alternative and as a second implementation). Not modelled: the wire (no
encoding; the inproc link has none either), ground-station tunables and operator
requests, loop/rig configurations other than the defaults.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from firmware_iface.units import ANGLE_MAX_RAD, RATE_MAX_RAD_S, ROTOR_MAX_RAD_S
from sim.model import ActuatorPath, Plant, TRMSParams
from sim.rig import RigConfig
from sim.scenario import Scenario
from sim.sensors import Measurement
from trms_hil.control.artifact import ControllerArtifact
from trms_hil.control.controller import Controller
from trms_hil.control.ndi import NDI
from trms_hil.control.pid import pid_realization
from trms_hil.core.errors import ConfigError
from trms_hil.runtime.loop import LoopConfig

__all__ = ["BatchRun", "Schedule", "schedule", "simulate_batch"]

FloatArray = NDArray[np.float64]
BACKENDS = ("numba", "numpy")
#: loops per Engine.run (the kernel runs one loop per call; a chunk's per-cycle records
#: are ~5 MB, so a worker's fresh buffers cost little first-touch time and stay in cache)
CHUNK_LOOPS = 16
#: the numpy backend vectorizes over the loops of a chunk: larger chunks
NUMPY_CHUNK_LOOPS = 256


def chunk_loops(backend: str) -> int:
    """Loops per :meth:`Engine.run` for ``backend``."""
    return CHUNK_LOOPS if backend == "numba" else NUMPY_CHUNK_LOOPS


# ------------------------------------------------------------------ the common schedule
@dataclass(frozen=True, eq=False)
class Schedule:
    """What all loops of a scenario share, per rig sample ``k`` (S samples).

    Attributes
    ----------
    t_rig_s : (S,) rig sample times ``k·T``.
    cycle : (S,) int64, the cycle index of sample k, -1 if the frame is withheld.
    phase : (S,) int8, 0 DISARMED (0 V), 1 START (bumpless start + step), 2 RUN (checks +
        step), 3 TIMEOUT (sensor-timeout FAILSAFE).
    enabled : (S,) bool, the rig applies the last command over [t_k, t_k+1) (armed, motors
        not cut).
    dt_s : (S,) the interval the rig integrates to reach sample k (``t_k - t_{k-1}``).
    dist_v, dist_torque : (S, 2) disturbance at t_k (voltage [V], torque [N·m]).
    ref : (S, 2) the loop's reference at the cycle's time.
    t_s : (C,) cycle times (the loop's clock: the rig time of the frame, µs resolution).
    k_start : int, the sample of the first RUNNING cycle (-1: never).
    substeps : int, RK4 steps per period.
    """

    t_rig_s: FloatArray
    cycle: NDArray[np.int64]
    phase: NDArray[np.int8]
    enabled: NDArray[np.bool_]
    dt_s: FloatArray
    dist_v: FloatArray
    dist_torque: FloatArray
    ref: FloatArray
    t_s: FloatArray
    k_start: int
    substeps: int

    @property
    def n_samples(self) -> int:
        return int(self.cycle.size)

    @property
    def n_cycles(self) -> int:
        return int(self.t_s.size)


@functools.lru_cache(maxsize=16)
def schedule(
    scenario: Scenario,
    duration_s: float | None = None,
    loop: LoopConfig | None = None,
    rig: RigConfig | None = None,
) -> Schedule:
    """The common timeline of ``scenario`` as the service loop and the rig core run it.

    A replay of :class:`~trms_hil.runtime.loop.ServiceLoop`'s bookkeeping (rig-clock
    gaps, fresh streak, arm request and retry, sensor timeout) and of
    :class:`~sim.rig.RigCore`'s (arming, command timeout), which depend only on time.
    Cached per arguments (a worker running many batches of one scenario builds it once);
    the arrays are shared: do not modify them.
    """
    cfg = loop or LoopConfig(period_s=scenario.period_s)
    rcfg = rig or RigConfig(pacing="lockstep")
    T = 1.0 / (rcfg.rate_hz or scenario.rate_hz)
    if abs(cfg.period_s - T) > 1e-12 * T:
        raise ConfigError(f"loop period {cfg.period_s} s differs from the rig's {T} s")
    duration = scenario.duration_s if duration_s is None else float(duration_s)
    h_max = T / max(1, scenario.substeps)
    timeout = cfg.limits.sensor_timeout_periods
    t_list: list[float] = []
    cyc: list[int] = []
    ph: list[int] = []
    en: list[bool] = []
    dts: list[float] = []
    dv: list[tuple[float, float]] = []
    dq: list[tuple[float, float]] = []
    ref: list[tuple[float, float]] = []
    t_cyc: list[float] = []
    substeps = max(1, scenario.substeps)
    # loop state
    state = "DISARMED"
    arm_requested = True
    arm_sent_at = -math.inf
    streak = 0
    last_us: int | None = None
    # rig state
    armed = rcfg.start_armed
    cut = False
    last_cmd_t = 0.0
    t_prev = 0.0
    k_start = -1
    k = 0
    while True:
        t = k * T
        dt = t - t_prev
        if k > 0:
            ns = max(1, math.ceil(dt / h_max - 1e-9))
            if ns != substeps:  # pragma: no cover - only with exotic rates
                raise ConfigError(f"rig sample {k}: {ns} RK4 substeps instead of {substeps}")
        t_prev = t
        d = scenario.disturbance_at(t)
        t_list.append(t)
        dts.append(dt)
        dv.append(d.voltage_v)
        dq.append(d.torque_nm)
        # RigCore._check_timeout after advancing
        if armed and not cut and t - last_cmd_t > rcfg.command_timeout_s + 1e-9:
            cut = True
        if scenario.in_dropout(t):
            cyc.append(-1)
            ph.append(0)
            ref.append((0.0, 0.0))
            en.append(armed and not cut)
            k += 1
            continue
        status_armed = armed
        status_cut = cut
        us = max(0, round(t * 1e6))
        gap_periods = 0
        if last_us is not None:
            gap_periods = max(0, round((us - last_us) * 1e-6 / cfg.period_s) - 1)
        last_us = us
        now_s = us * 1e-6
        streak = streak + 1 if gap_periods == 0 else 0
        phase = 0
        if state in ("ARMED", "RUNNING"):
            if gap_periods >= timeout or status_cut or not status_armed:
                state = "FAILSAFE"
                phase = 3
        if arm_requested and state == "DISARMED":
            if status_armed and gap_periods < timeout:
                arm_requested = False
                state = "ARMED"
            elif streak >= cfg.arm_after_fresh_periods and now_s - arm_sent_at >= cfg.arm_retry_s:
                arm_sent_at = now_s
                armed, cut, last_cmd_t = True, False, t  # RigCore.on_arm
        if state == "ARMED":
            state = "RUNNING"
            phase = 1
            k_start = k
        elif state == "RUNNING":
            phase = 2
        elif state == "FAILSAFE" and phase != 3:
            phase = 2  # every loop has latched by now: the kernel sends 0 V
        # the actuator frame (RigCore.on_actuator)
        if armed:
            last_cmd_t = t
            cut = False
        cyc.append(len(t_cyc))
        ph.append(phase)
        ref.append(scenario.reference_at(now_s))
        en.append(armed and not cut)
        t_cyc.append(now_s)
        if now_s >= duration - 1e-9:
            break
        k += 1
    return Schedule(
        t_rig_s=np.array(t_list),
        cycle=np.array(cyc, dtype=np.int64),
        phase=np.array(ph, dtype=np.int8),
        enabled=np.array(en, dtype=np.bool_),
        dt_s=np.array(dts),
        dist_v=np.array(dv, dtype=float).reshape(-1, 2),
        dist_torque=np.array(dq, dtype=float).reshape(-1, 2),
        ref=np.array(ref, dtype=float).reshape(-1, 2),
        t_s=np.array(t_cyc),
        k_start=k_start,
        substeps=substeps,
    )


# ------------------------------------------------------------------ controllers
@dataclass(frozen=True, eq=False)
class EngineController:
    """A runtime controller as the kernel runs it.

    ``AW`` (n, n+6) and ``CD`` (2, n+4) are the stacked update and output matrices of
    :class:`~trms_hil.control.statespace.DiscreteStateSpace` (observer anti-windup); a
    PID artifact is its realization with the back-calculation gain as ``L``.
    """

    runtime: Controller
    AW: FloatArray
    CD: FloatArray
    ndi: bool
    u0: tuple[float, float]

    @property
    def n_states(self) -> int:
        return int(self.AW.shape[0])

    @property
    def n_e(self) -> int:
        """Controller inputs: 4 ``[r; y]`` or 6 ``[r; y; θ̇, φ̇]`` (rate feedback)."""
        return int(self.CD.shape[1]) - self.n_states

    @staticmethod
    def build(artifact: ControllerArtifact, saturation_v: float,
              nominal: TRMSParams | None = None) -> EngineController:  # fmt: skip
        ctl = Controller(artifact, nominal or TRMSParams(), saturation_v=saturation_v)
        if ctl.ss is not None:
            AW = np.array(ctl.ss._AW)
            CD = np.array(ctl.ss._CD)
        else:
            assert ctl.pids is not None
            pp, py = ctl.pids
            A, B, C, D = pid_realization(pp.params, py.params, artifact.Ts)
            L = np.zeros((4, 2))
            L[0, 0] = pp._aw
            L[2, 1] = py._aw
            AW = np.hstack([A - L @ C, B - L @ D, L])
            CD = np.hstack([C, D])
        return EngineController(ctl, AW, CD, artifact.structure == "ndi", ctl.u0)


def ndi_constants(nominal: TRMSParams, guard_fraction: float = 0.25) -> FloatArray:
    """The nominal-model constants the kernel's NDI uses (see ``kernel.py``)."""
    ndi = NDI(nominal, guard_fraction)
    p = nominal
    return np.array([
        p.a1, p.b1, p.a2, p.b2, p.Mg, p.kgy, 0.5 * p.c_cf, p.B1_phi, p.I2, ndi.kR, p.k1,
        p.k2, p.T10, p.T11, p.T20, p.T21, ndi.eps1, ndi.eps2, 1.0 / p.omega1_per_tau,
        1.0 / p.omega2_per_tau,
    ])  # fmt: skip


# ------------------------------------------------------------------ results
@dataclass(frozen=True, eq=False)
class BatchRun:
    """N closed loops over the C cycles of one schedule.

    Attributes
    ----------
    t_s : (C,) cycle times [s]; ``ref`` (C, 2) [rad].
    y : (N, C, 2) measured pitch, yaw the loop used [rad].
    u : (N, C, 2) sent (saturated) voltages [V]; ``u_cmd`` before saturation; ``v`` the
        controller output.
    y_true : (N, C, 2) true pitch, yaw at the cycle's sample [rad].
    state : (N, C) int8 loop state (0 DISARMED, 2 RUNNING, 3 FAILSAFE).
    failsafe_reason : (N,) int8 ``FailsafeReason`` latched at the end (0 none).
    schedule : the common timeline.
    """

    t_s: FloatArray
    ref: FloatArray
    y: FloatArray
    u: FloatArray
    u_cmd: FloatArray
    v: FloatArray
    y_true: FloatArray
    state: NDArray[np.int8]
    failsafe_reason: NDArray[np.int8]
    schedule: Schedule = field(repr=False)

    @property
    def n_loops(self) -> int:
        return int(self.y.shape[0])


# ------------------------------------------------------------------ the driver
def _plant_arrays(plants: Sequence[TRMSParams], variant: int) -> tuple[FloatArray, FloatArray]:
    pc = np.array([Plant(p, variant)._c for p in plants], dtype=float)
    omega = np.array([[p.omega1_per_tau, p.omega2_per_tau] for p in plants], dtype=float)
    return pc, omega


#: what a chunk run can record per cycle (``BatchRun`` fields)
RECORDS = ("y", "u", "u_cmd", "v", "y_true", "state")


class Engine:
    """The prepared engine for one scenario and a set of controllers.

    :meth:`run` advances a chunk of loops and returns their per-cycle records; buffers are
    reused between chunks (copy what you keep). :func:`simulate_batch` is the one-call form.

    Parameters
    ----------
    controllers : sequence of ControllerArtifact
    scenario : Scenario
    duration_s : float, optional
    nominal : TRMSParams, optional
        The controllers' model (default nominal, as the service).
    backend : {"numba", "numpy"}
    """

    def __init__(
        self,
        controllers: Sequence[ControllerArtifact],
        scenario: Scenario,
        *,
        duration_s: float | None = None,
        nominal: TRMSParams | None = None,
        backend: str = "numba",
    ) -> None:
        if backend not in BACKENDS:
            raise ConfigError(
                f"engine backend must be one of {', '.join(BACKENDS)}; got {backend!r}"
            )
        if not controllers:
            raise ConfigError("the engine needs at least one controller")
        T = scenario.period_s
        for a in controllers:
            if abs(a.Ts - T) > 1e-9 * T:
                raise ConfigError(
                    f"controller period {a.Ts} s differs from the scenario's {T} s"
                )
        self.scenario = scenario
        self.backend = backend
        self.nominal = nominal or TRMSParams()
        sat = scenario.actuators.saturation_v
        self.controllers = [EngineController.build(a, sat, self.nominal) for a in controllers]
        self.schedule = schedule(scenario, duration_s)
        self.variant = scenario.plant_variant
        ecs = self.controllers
        self.nx = max(ec.n_states for ec in ecs)
        # each controller's matrices unpadded, back to back (the kernel slices and reshapes)
        self._AW = np.concatenate([ec.AW.ravel() for ec in ecs] + [np.zeros(1)])
        self._CD = np.concatenate([ec.CD.ravel() for ec in ecs])
        self._aw_off = np.cumsum([0] + [ec.AW.size for ec in ecs])[:-1].astype(np.int64)
        self._cd_off = np.cumsum([0] + [ec.CD.size for ec in ecs])[:-1].astype(np.int64)
        self._nxc = np.array([ec.n_states for ec in ecs], dtype=np.int64)
        self._nec = np.array([ec.n_e for ec in ecs], dtype=np.int64)
        self._is_ndi = np.array([ec.ndi for ec in ecs], dtype=np.bool_)
        self._u0 = np.array([ec.u0 for ec in ecs], dtype=float)
        self._q = ndi_constants(self.nominal)
        self._nstd, self._res, self._delay = _sensor_arrays(scenario)
        self._path = actuator_path(scenario)
        self._limits, self._wire = _limits()
        self._noise = np.zeros((0, self.schedule.n_samples, 6))
        self._outs: dict[str, NDArray[np.float64]] = {}

    @property
    def n_cycles(self) -> int:
        return self.schedule.n_cycles

    def _buffers(self, n: int) -> dict[str, NDArray[np.float64]]:
        C = self.schedule.n_cycles
        if not self._outs or self._outs["y"].shape[0] < n:
            self._outs = {k: np.zeros((n, C, 2)) for k in RECORDS if k != "state"}
            self._outs["state"] = np.zeros((n, C), dtype=np.int8)  # type: ignore[assignment]
            self._noise = np.zeros((n, self.schedule.n_samples, 6))
        return {k: v[:n] for k, v in self._outs.items()}

    def run(
        self,
        plants: Sequence[TRMSParams],
        seeds: Sequence[int],
        controller_index: NDArray[np.int64],
    ) -> tuple[dict[str, NDArray[np.float64]], NDArray[np.int8]]:
        """Run one chunk of loops; returns (records by name, failsafe reasons)."""
        n = len(plants)
        outs = self._buffers(n)
        fsr = np.zeros(n, dtype=np.int8)
        if self.backend == "numba":
            self._run_numba(plants, controller_index, seeds, outs, fsr)
        else:
            noise = self._noise[:n]
            for j, sd in enumerate(seeds):  # each loop's SensorModel draws 6 normals a sample
                np.random.default_rng(sd).standard_normal(out=noise[j])
            self._run_numpy(plants, controller_index, noise, outs, fsr)
        return outs, fsr

    def _run_numba(self, plants, cidx, seeds, outs, fsr):  # type: ignore[no-untyped-def]
        """One loop at a time (the kernel draws its noise from the loop's generator), each
        in two kernel calls around the bumpless start when the loop starts running."""
        from trms_hil.engine import kernel

        n = len(plants)
        sch = self.schedule
        pc, omega = _plant_arrays(plants, self.variant)
        x = np.zeros((n, 7))
        xc = np.zeros((n, max(self.nx, 1)))
        urig = np.zeros((n, 2))
        fault = np.zeros(n, dtype=np.bool_)
        hist = np.zeros((n, self._delay + 1, 6))
        meas = np.zeros((n, 6))
        ap = self._path
        uhist = np.zeros((n, ap.delay_periods + 1, 2))
        yf = np.zeros((n, 2))
        head = (sch.cycle, sch.phase, sch.enabled, sch.dt_s, sch.dist_v, sch.dist_torque,
                sch.ref, self.variant, sch.substeps)  # fmt: skip
        ctl = (self._AW, self._aw_off, self._CD, self._cd_off, self._nxc, self._nec,
               self._is_ndi,
               self._u0, self._q, self.scenario.actuators.saturation_v, self._limits,
               self._wire)  # fmt: skip
        S = sch.n_samples
        ks = sch.k_start
        names = ("y", "u", "u_cmd", "v", "y_true", "state")
        for i in range(n):
            s = slice(i, i + 1)
            rng = np.random.default_rng(seeds[i])
            args = (*head, pc[s], omega[s], rng, self._nstd, self._res, self._delay,
                    ap.delay_periods, ap.filtered, ap.a, ap.m, cidx[s], *ctl, x[s], xc[s],
                    urig[s], fsr[s], fault[s], hist[s], meas[s], uhist[s], yf[s],
                    *(outs[k][s] for k in names))  # fmt: skip
            if ks < 0:
                kernel.run_loops(0, S, False, False, *args)
                continue
            kernel.run_loops(0, ks + 1, False, True, *args)
            _initial_states(self.controllers, cidx[s], meas[s], tuple(sch.ref[ks]), xc[s])
            kernel.run_loops(ks, S, True, False, *args)

    def _run_numpy(self, plants, cidx, noise, outs, fsr):  # type: ignore[no-untyped-def]
        """The same loop vectorized over loops with numpy (BatchPlant, NDI's batch forms)."""
        from sim.model import BatchPlant

        n = len(plants)
        sch = self.schedule
        sat = self.scenario.actuators.saturation_v
        bp = BatchPlant(list(plants), self.variant)
        omega = np.array([[p.omega1_per_tau, p.omega2_per_tau] for p in plants])
        X = np.zeros((n, self.variant))
        xc = np.zeros((n, max(self.nx, 1)))
        urig = np.zeros((n, 2))
        fault = np.zeros(n, dtype=bool)
        nh = self._delay + 1
        hist = np.zeros((nh, n, 6))
        nstd, res = self._nstd, self._res
        lim, wire = self._limits, self._wire
        ndi = NDI(self.nominal)
        groups = [(j, np.flatnonzero(cidx == j)) for j in range(len(self.controllers))]
        groups = [(j, g) for j, g in groups if g.size]
        w = self._q[18:20]
        ap = self._path
        nd = ap.delay_periods + 1
        uhist = np.zeros((nd, n, 2))
        yf = np.zeros((n, 2))
        for k in range(sch.n_samples):
            if k > 0:
                cmd = urig
                if ap.delay_periods:  # the command from delay_periods samples before
                    uhist[(k - 1) % nd] = urig
                    j = k - 1 - ap.delay_periods
                    cmd = uhist[j % nd] if j >= 0 else np.zeros((n, 2))
                on = sch.enabled[k - 1] & ~fault
                U = np.where(on[:, None], cmd, 0.0)
                U = np.where(np.isnan(U), 0.0, np.clip(U, -sat, sat))
                tq = np.tile(sch.dist_torque[k - 1], (n, 1))
                with np.errstate(all="ignore"):
                    if ap.filtered:  # one RK4 step at a time, the filter's mean over each
                        hs = float(sch.dt_s[k]) / sch.substeps
                        for _s in range(sch.substeps):
                            d = yf - U
                            Uf = U + d * ap.m
                            yf = U + d * ap.a
                            X = bp.step(X, Uf + sch.dist_v[k - 1], hs, 1, tq)
                    else:
                        X = bp.step(X, U + sch.dist_v[k - 1], float(sch.dt_s[k]), sch.substeps,
                                    tq)  # fmt: skip
                bad = ~np.all(np.isfinite(X), axis=1)
                fault |= bad
                X[bad] = 0.0
            nz = noise[:, k]
            m = hist[k % nh]
            ang = X[:, [0, 2]] + nstd[:2] * nz[:, :2]
            m[:, :2] = np.round(ang / res) * res if res > 0 else ang
            m[:, 2] = X[:, 1] + nstd[2] * nz[:, 2]
            m[:, 3] = X[:, 3] + nstd[3] * nz[:, 3]
            m[:, 4] = X[:, 4] * omega[:, 0] + nstd[4] * nz[:, 4]
            m[:, 5] = X[:, 5] * omega[:, 1] + nstd[5] * nz[:, 5]
            kc = int(sch.cycle[k])
            if kc < 0:
                continue
            raw = hist[(k - self._delay) % nh if k >= self._delay else 0]
            meas = np.where(np.isnan(raw), 0.0, np.clip(raw, -wire, wire))
            fault |= np.any(np.isnan(raw) | (np.abs(raw) > wire), axis=1)
            ph = int(sch.phase[k])
            if ph == 1:
                _initial_states(self.controllers, cidx, meas, tuple(sch.ref[k]), xc)
            if ph == 3:
                fsr[fsr == 0] = 1
            if ph == 2:
                free = fsr == 0
                fin = np.all(np.isfinite(meas), axis=1)
                rate = np.any(np.abs(meas[:, 2:4]) > lim[2], axis=1)
                rotor = np.any(np.abs(meas[:, 4:6]) > lim[3], axis=1)
                angle = (np.abs(meas[:, 0]) > lim[0]) | (np.abs(meas[:, 1]) > lim[1])
                for code, cond in ((2, ~fin), (3, rate | rotor), (4, angle), (5, fault)):
                    hit = free & cond
                    fsr[hit] = code
                    free &= ~hit
            run = (fsr == 0) if ph in (1, 2) else np.zeros(n, dtype=bool)
            Uc = np.zeros((n, 2))
            Us = np.zeros((n, 2))
            V = np.zeros((n, 2))
            if run.any():
                th, phi, thd, phd = meas[:, 0], meas[:, 1], meas[:, 2], meas[:, 3]
                t1, t2 = meas[:, 4] * w[0], meas[:, 5] * w[1]
                E = np.stack([np.full(n, sch.ref[k, 0]), np.full(n, sch.ref[k, 1]), th, phi], 1)
                for j, g in groups:
                    ec = self.controllers[j]
                    m_ = ec.n_states
                    Eg = E[g] if ec.n_e == 4 else np.hstack([E[g], meas[g][:, 2:4]])
                    Z = np.hstack([xc[g, :m_], Eg])
                    V[g] = Z @ ec.CD.T
                    if ec.ndi:
                        u1c, u2c = ndi.voltages_batch(th[g], thd[g], phd[g], t1[g], t2[g],
                                                      V[g, 0], V[g, 1], sat)  # fmt: skip
                        Uc[g] = np.stack([u1c, u2c], 1)
                    else:
                        Uc[g] = V[g] + np.asarray(ec.u0)
                    Us[g] = np.where(np.isnan(Uc[g]), 0.0, np.clip(Uc[g], -sat, sat))
                    clipped = np.any(Us[g] != Uc[g], axis=1)
                    if ec.ndi:
                        vr1, vr2 = ndi.realized_v_batch(th[g], thd[g], phd[g], t1[g], t2[g],
                                                        Us[g, 0], Us[g, 1])  # fmt: skip
                        Vr = np.where(clipped[:, None], np.stack([vr1, vr2], 1), V[g])
                    else:
                        Vr = np.where(clipped[:, None], Us[g] - np.asarray(ec.u0), V[g])
                    if m_:
                        xc[g, :m_] = np.hstack([Z, Vr]) @ ec.AW.T
                bad_u = run & ~np.all(np.isfinite(Us), axis=1)
                fsr[bad_u] = 2
                run &= ~bad_u
            off = ~run
            Uc[off] = Us[off] = V[off] = 0.0
            urig[:] = Us
            outs["y"][:, kc] = meas[:, :2]
            outs["u"][:, kc] = Us
            outs["u_cmd"][:, kc] = Uc
            outs["v"][:, kc] = V
            outs["y_true"][:, kc] = X[:, [0, 2]]
            outs["state"][:, kc] = np.where(run, 2, np.where(fsr != 0, 3, 0)) if ph else 0


def simulate_batch(
    controllers: Sequence[ControllerArtifact],
    scenario: Scenario,
    plants: Sequence[TRMSParams],
    *,
    controller_index: Sequence[int] | None = None,
    seeds: Sequence[int] | None = None,
    duration_s: float | None = None,
    nominal: TRMSParams | None = None,
    backend: str = "numba",
) -> BatchRun:
    """Run N closed loops: loop i is ``controllers[controller_index[i]]`` on ``plants[i]``
    with sensor-noise seed ``seeds[i]``.

    Parameters
    ----------
    controllers : sequence of ControllerArtifact
        Their ``Ts`` must equal the scenario's period.
    scenario : Scenario
        References, sensors, saturation, disturbances, drop-outs, variant, substeps (its
        plant section and perturbation are not used: ``plants`` are the plants).
    plants : sequence of TRMSParams
        N plant parameter sets, used exactly.
    controller_index : sequence of int, optional
        Default: all loops run ``controllers[0]``.
    seeds : sequence of int, optional
        Default: ``scenario.seed`` for every loop (the harness's default).
    duration_s : float, optional
    nominal : TRMSParams, optional
        The controllers' model (default nominal, as the service).
    backend : {"numba", "numpy"}

    Returns
    -------
    BatchRun
    """
    n = len(plants)
    if n == 0:
        raise ConfigError("simulate_batch needs at least one plant")
    cidx = np.zeros(n, dtype=np.int64) if controller_index is None else np.asarray(
        controller_index, dtype=np.int64
    )
    if cidx.shape != (n,) or cidx.min() < 0 or cidx.max() >= len(controllers):
        raise ConfigError("controller_index: one index into controllers per plant")
    seed_list = [scenario.seed] * n if seeds is None else [int(s) for s in seeds]
    if len(seed_list) != n:
        raise ConfigError("seeds: one per plant")
    eng = Engine(controllers, scenario, duration_s=duration_s, nominal=nominal, backend=backend)
    C = eng.n_cycles
    full = {k: np.zeros((n, C, 2)) for k in RECORDS if k != "state"}
    state = np.zeros((n, C), dtype=np.int8)
    fsr = np.zeros(n, dtype=np.int8)
    step = chunk_loops(backend)
    for lo in range(0, n, step):
        sl = slice(lo, min(n, lo + step))
        outs, f = eng.run(list(plants[sl]), seed_list[sl], cidx[sl])
        for k, arr in full.items():
            arr[sl] = outs[k]
        state[sl] = outs["state"]
        fsr[sl] = f
    sch = eng.schedule
    return BatchRun(sch.t_s, sch.ref[sch.cycle >= 0], full["y"], full["u"], full["u_cmd"],
                    full["v"], full["y_true"], state, fsr, sch)  # fmt: skip


def actuator_path(scenario: Scenario) -> ActuatorPath:
    """The scenario's actuator path as :class:`sim.rig.RigCore` builds it (delay in
    periods, the filter solved over the RK4 step ``period / substeps``)."""
    T = scenario.period_s
    a = scenario.actuators
    return ActuatorPath(a.delay_s, a.filter_cutoff_hz, T, T / max(1, scenario.substeps))


def _sensor_arrays(scenario: Scenario) -> tuple[FloatArray, float, int]:
    s = scenario.sensors
    nstd = np.array([s.noise_std_rad[0], s.noise_std_rad[1], s.rate_noise_std_rad_s[0],
                     s.rate_noise_std_rad_s[1], s.rotor_speed_noise_std_rad_s,
                     s.rotor_speed_noise_std_rad_s])  # fmt: skip
    delay = round(s.delay_s / scenario.period_s) if scenario.period_s > 0 else 0
    return nstd, float(s.encoder_resolution_rad), int(delay)


def _limits() -> tuple[FloatArray, FloatArray]:
    lim = LoopConfig().limits
    limits = np.array([lim.pitch_limit_rad, lim.yaw_limit_rad, lim.rate_limit_rad_s,
                       lim.rotor_limit_rad_s])  # fmt: skip
    wire = np.array([ANGLE_MAX_RAD, ANGLE_MAX_RAD, RATE_MAX_RAD_S, RATE_MAX_RAD_S,
                     ROTOR_MAX_RAD_S, ROTOR_MAX_RAD_S])  # fmt: skip
    return limits, wire


def _initial_states(
    ecs: Sequence[EngineController], cidx: NDArray[np.int64], meas: FloatArray,
    ref: tuple[float, float], xc: FloatArray,
) -> None:  # fmt: skip
    """Controller.initial_state of every loop from its frame at the START cycle."""
    for i in range(meas.shape[0]):
        m = meas[i]
        ec = ecs[int(cidx[i])]
        s = ec.runtime.initial_state(
            Measurement(float(m[0]), float(m[1]), float(m[2]), float(m[3]), float(m[4]),
                        float(m[5])), ref)  # fmt: skip
        xc[i, :] = 0.0
        xc[i, : s.x.size] = s.x
