"""The runtime controller: artifact + NDI + saturation + anti-windup, one call per cycle.

One cycle (:meth:`Controller.step`)::

    e = [r_pitch, r_yaw, y_pitch, y_yaw]
    v = C x + D e                          (state-space core) or the two PIDs
    u_cmd = NDI(v, measurement)            structure "ndi"   (u_cmd = v + u0 for "linear")
    u = clip(u_cmd, ±saturation_v)
    v_real = NDI⁻¹(u)                      the virtual input the plant really gets
    x+ = (A - L C) x + (B - L D) e + L v_real      observer-form anti-windup

The object holds parameters; :class:`ControllerState` is passed in and returned.
A measurement or reference that is not finite is not used: the state is kept, the last
applied voltage is repeated and the output is flagged ``held`` (the service's safety logic
decides whether to go to FAILSAFE).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

from sim.model import TRMSParams, trim
from trms_hil.control.artifact import ControllerArtifact
from trms_hil.control.ndi import NDI
from trms_hil.control.pid import PID, PIDState
from trms_hil.control.statespace import DiscreteStateSpace, antiwindup_gain

__all__ = ["ControlOutput", "Controller", "ControllerState", "MeasurementLike"]

FloatArray = NDArray[np.float64]


class MeasurementLike(Protocol):
    """What the controller reads from a measurement (``sim.sensors.Measurement`` fits).

    A rotor speed that the rig does not report is NaN.
    """

    @property
    def pitch_rad(self) -> float: ...
    @property
    def yaw_rad(self) -> float: ...
    @property
    def pitch_rate_rad_s(self) -> float: ...
    @property
    def yaw_rate_rad_s(self) -> float: ...
    @property
    def main_rotor_rad_s(self) -> float: ...
    @property
    def tail_rotor_rad_s(self) -> float: ...


@dataclass(frozen=True, slots=True)
class ControllerState:
    """State of the runtime controller.

    Attributes
    ----------
    x : numpy.ndarray
        Controller state (state-space order, or ``[I_p, w_p, I_y, w_y]`` for a PID).
    tau1, tau2 : float
        Rotor-state estimates (NDI's motor model; reset to the measurement when reported).
    u_applied : (float, float)
        The voltages applied in the previous cycle [V].
    k : int
        Cycles run since :meth:`Controller.initial_state`.
    """

    x: FloatArray
    tau1: float
    tau2: float
    u_applied: tuple[float, float]
    k: int = 0


@dataclass(frozen=True, slots=True)
class ControlOutput:
    """Result of one cycle.

    Attributes
    ----------
    u_cmd : (float, float)
        Motor voltages before saturation [V].
    u : (float, float)
        Motor voltages after saturation [V] (what to send).
    v : (float, float)
        Controller output (NDI virtual input, or u - u0 for the linear structure) [V].
    saturated : (bool, bool)
        Per motor: the command was clipped.
    guarded : bool
        The NDI singularity guard engaged.
    held : bool
        The input was not finite; the previous voltages were repeated.
    """

    u_cmd: tuple[float, float]
    u: tuple[float, float]
    v: tuple[float, float]
    saturated: tuple[bool, bool]
    guarded: bool = False
    held: bool = False


class Controller:
    """Runtime controller built from a :class:`ControllerArtifact`.

    Parameters
    ----------
    artifact : ControllerArtifact
        Validated artifact (``load_artifact``).
    params : TRMSParams, optional
        Nominal parameters for NDI, the motor model and the trim (default: nominal).
    saturation_v : float
        Symmetric motor-voltage limit [V].
    use_measured_rotors : bool
        Use the measured rotor speeds for NDI when finite (else the motor model).
    guard_fraction : float
        NDI singularity-guard threshold (see :mod:`trms_hil.control.ndi`).
    """

    def __init__(
        self,
        artifact: ControllerArtifact,
        params: TRMSParams | None = None,
        *,
        saturation_v: float = 2.5,
        use_measured_rotors: bool = True,
        guard_fraction: float = 0.25,
    ) -> None:
        if not (saturation_v > 0 and math.isfinite(saturation_v)):
            raise ValueError(f"saturation_v must be > 0, got {saturation_v!r}")
        self.artifact = artifact
        self.params = params if params is not None else TRMSParams()
        self.period_s = artifact.Ts
        self.saturation_v = float(saturation_v)
        self.use_measured_rotors = use_measured_rotors
        self.structure = artifact.structure
        self.ndi = NDI(self.params, guard_fraction) if artifact.structure == "ndi" else None
        self.u0 = (float(artifact.u0[0]), float(artifact.u0[1]))
        self._w1 = 1.0 / self.params.omega1_per_tau
        self._w2 = 1.0 / self.params.omega2_per_tau
        self.pids: tuple[PID, PID] | None = None
        self.ss: DiscreteStateSpace | None = None
        # e = [r; y] (4) or, with rate feedback, [r; y; θ̇, φ̇] (6: the artifact's B, D columns)
        B, D = np.asarray(artifact.B), np.asarray(artifact.D)
        if D.shape[1] == 6 and not (np.any(B[:, 4:] != 0.0) or np.any(D[:, 4:] != 0.0)):
            # rate columns that are all zero read nothing: run the 4-input controller, so
            # the result is bit for bit the angle-only one (a 6-wide product sums in
            # another order and moves the last bit)
            B, D = B[:, :4], D[:, :4]
        if artifact.pid is not None:
            self.pids = (PID(artifact.pid[0], artifact.Ts), PID(artifact.pid[1], artifact.Ts))
            self.n_states = 4
        else:
            aw = artifact.antiwindup
            L = None
            if aw.method == "observer":
                L = (
                    aw.L
                    if aw.L is not None
                    else antiwindup_gain(artifact.A, artifact.C, aw.q, aw.r)
                )
            self.ss = DiscreteStateSpace(artifact.A, B, artifact.C, D, L)
            self.n_states = self.ss.n_states
        self.n_e = int(D.shape[1])
        self.rate_feedback = self.n_e == 6
        self._e = np.zeros(self.n_e)
        self._v = np.zeros(2)
        self._vr = np.zeros(2)

    # ------------------------------------------------------------ helpers
    def _rotors(self, meas: MeasurementLike, t1: float, t2: float) -> tuple[float, float]:
        if self.use_measured_rotors:
            w1 = meas.main_rotor_rad_s
            w2 = meas.tail_rotor_rad_s
            if w1 - w1 == 0.0:  # finite
                t1 = w1 * self._w1
            if w2 - w2 == 0.0:
                t2 = w2 * self._w2
        return t1, t2

    def hold_voltage(self, meas: MeasurementLike) -> tuple[float, float]:
        """The voltage consistent with the current rotor state (bumpless-start default).

        ``T0·τ/k`` per rotor from the measured rotor speeds; without them, the nominal
        trim voltage at the measured pitch.
        """
        p = self.params
        tr = trim(p, _clamp_pitch(meas.pitch_rad))
        t1, t2 = self._rotors(meas, float(tr.x0[4]), float(tr.x0[5]))
        return p.T10 * t1 / p.k1, p.T20 * t2 / p.k2

    # ------------------------------------------------------------ API
    def initial_state(
        self,
        meas: MeasurementLike,
        ref: tuple[float, float],
        u_start: tuple[float, float] | None = None,
    ) -> ControllerState:
        """State for a bumpless start: the first output equals ``u_start``.

        Parameters
        ----------
        meas : MeasurementLike
            The current measurement.
        ref : (float, float)
            The reference at the switching instant [rad].
        u_start : (float, float), optional
            Voltages the first cycle must reproduce (the ones applied now). Default:
            :meth:`hold_voltage` (the trim voltage when the rig is at trim, zero at rest).

        Returns
        -------
        ControllerState
            The controller state is the steady-state solution closest to a fixed point
            with ``C x + D e = v_start`` (see ``DiscreteStateSpace.bumpless_state``).
        """
        p = self.params
        tr = trim(p, _clamp_pitch(meas.pitch_rad))
        t1, t2 = self._rotors(meas, float(tr.x0[4]), float(tr.x0[5]))
        if u_start is None:
            u_start = (p.T10 * t1 / p.k1, p.T20 * t2 / p.k2)
        u_start = (
            min(max(float(u_start[0]), -self.saturation_v), self.saturation_v),
            min(max(float(u_start[1]), -self.saturation_v), self.saturation_v),
        )
        if self.ndi is not None:
            v_start = self.ndi.realized_v(
                meas.pitch_rad, meas.pitch_rate_rad_s, meas.yaw_rate_rad_s, t1, t2, *u_start
            )
        else:
            v_start = (u_start[0] - self.u0[0], u_start[1] - self.u0[1])
        e = np.array([ref[0], ref[1], meas.pitch_rad, meas.yaw_rad], dtype=float)
        if self.rate_feedback:
            e = np.append(e, [meas.pitch_rate_rad_s, meas.yaw_rate_rad_s])
        if self.pids is not None:
            s_p = self.pids[0].initial_state(e[0], e[2], v_start[0])
            s_y = self.pids[1].initial_state(e[1], e[3], v_start[1])
            x = np.array([s_p.integral, s_p.w, s_y.integral, s_y.w])
        else:
            assert self.ss is not None
            x = self.ss.bumpless_state(e, v_start).x
        return ControllerState(x=x, tau1=t1, tau2=t2, u_applied=u_start, k=0)

    def step(
        self, state: ControllerState, meas: MeasurementLike, ref: tuple[float, float]
    ) -> tuple[ControllerState, ControlOutput]:
        """One control cycle (see the module docstring).

        Returns
        -------
        (ControllerState, ControlOutput)
            The next state and this cycle's output.
        """
        th = meas.pitch_rad
        ph = meas.yaw_rad
        thd = meas.pitch_rate_rad_s
        phd = meas.yaw_rate_rad_s
        r1, r2 = ref[0], ref[1]
        if not (
            math.isfinite(th)
            and math.isfinite(ph)
            and math.isfinite(thd)
            and math.isfinite(phd)
            and math.isfinite(r1)
            and math.isfinite(r2)
        ):
            ua = state.u_applied
            return state, ControlOutput(ua, ua, (math.nan, math.nan), (False, False), False, True)
        t1, t2 = self._rotors(meas, state.tau1, state.tau2)
        e = self._e
        e[0] = r1
        e[1] = r2
        e[2] = th
        e[3] = ph
        if self.rate_feedback:
            e[4] = thd
            e[5] = phd
        x = state.x
        # ---- controller output v
        if self.pids is not None:
            pp, py = self.pids
            sp = PIDState(x[0], x[1])
            sy = PIDState(x[2], x[3])
            v1 = pp.output(sp, r1, th)
            v2 = py.output(sy, r2, ph)
        else:
            assert self.ss is not None
            vv = self.ss.output(x, e, self._v)
            v1 = float(vv[0])
            v2 = float(vv[1])
        # ---- NDI / offset, saturation
        guarded = False
        ndi = self.ndi
        if ndi is not None:
            o = ndi.voltages(th, thd, phd, t1, t2, v1, v2, self.saturation_v)
            u1c, u2c = o.u1, o.u2
            guarded = o.guarded
        else:
            u1c, u2c = v1 + self.u0[0], v2 + self.u0[1]
        lim = self.saturation_v
        s1 = not (-lim <= u1c <= lim)
        s2 = not (-lim <= u2c <= lim)
        u1 = (0.0 if u1c != u1c else (lim if u1c > 0 else -lim)) if s1 else u1c
        u2 = (0.0 if u2c != u2c else (lim if u2c > 0 else -lim)) if s2 else u2c
        # ---- realized virtual input
        if s1 or s2 or guarded:
            if ndi is not None:
                vr1, vr2 = ndi.realized_v(th, thd, phd, t1, t2, u1, u2)
            else:
                vr1, vr2 = u1 - self.u0[0], u2 - self.u0[1]
        else:
            vr1, vr2 = v1, v2
        # ---- state update
        if self.pids is not None:
            sp2 = self.pids[0].update(sp, r1, th, v1, vr1)
            sy2 = self.pids[1].update(sy, r2, ph, v2, vr2)
            x_next = np.array([sp2.integral, sp2.w, sy2.integral, sy2.w])
        else:
            assert self.ss is not None
            vr = self._vr
            vr[0] = vr1
            vr[1] = vr2
            x_next = self.ss.update(x, e, vr, np.empty(self.n_states))
        if ndi is not None:
            t1, t2 = ndi.predict_rotors(t1, t2, u1, u2, self.period_s)
        new_state = ControllerState(x_next, t1, t2, (u1, u2), state.k + 1)
        return new_state, ControlOutput((u1c, u2c), (u1, u2), (v1, v2), (s1, s2), guarded, False)


def _clamp_pitch(theta: float) -> float:
    lim = 1.5
    if not math.isfinite(theta):
        return 0.0
    return min(max(theta, -lim), lim)
