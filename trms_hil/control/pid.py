"""One PID per axis: filtered derivative on the measurement, back-calculation anti-windup.

Discretization at the period ``Ts`` (per axis, ``e = r - y``)::

    u[k]   = kp*(b*r - y) + I[k] + Dk
    Dk     = alpha*D[k-1] - beta*(y[k] - y[k-1])      backward Euler of -kd*s/(tf*s+1)*y
    I[k+1] = I[k] + ki*Ts*e[k] + (Ts/tt)*(u_real[k] - u[k])   forward Euler + back-calc

with ``alpha = tf/(tf+Ts)``, ``beta = kd/(tf+Ts)``. The derivative filter is realized by
``w[k] = alpha*D[k-1] + beta*y[k-1]`` so that ``D[k] = w[k] - beta*y[k]`` and
``w[k+1] = alpha*w[k] + beta*(1-alpha)*y[k]``; the state per axis is ``(I, w)``.
:func:`pid_realization` gives the same map as a state-space system (without the
back-calculation term, which needs the realized output).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

__all__ = ["PID", "PIDParams", "PIDState", "PIDStep", "pid_realization"]


@dataclass(frozen=True)
class PIDParams:
    """Gains of one axis.

    Attributes
    ----------
    kp : float
        Proportional gain [V/rad].
    ki : float
        Integral gain [V/(rad·s)], >= 0.
    kd : float
        Derivative gain [V·s/rad], >= 0 (on the measurement only).
    tf_s : float
        Derivative filter time constant [s], > 0.
    tt_s : float
        Back-calculation tracking time constant [s], > 0 (smaller = stronger anti-windup;
        Åström's rule of thumb: between Td and Ti).
    setpoint_weight : float
        ``b`` of the proportional term ``kp*(b*r - y)`` (1 = error feedback).
    """

    kp: float
    ki: float
    kd: float = 0.0
    tf_s: float = 0.05
    tt_s: float = 0.5
    setpoint_weight: float = 1.0

    def __post_init__(self) -> None:
        for name in ("kp", "ki", "kd", "tf_s", "tt_s", "setpoint_weight"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
                raise ValueError(f"PID {name}: expected a finite number, got {v!r}")
            object.__setattr__(self, name, float(v))
        if self.ki < 0 or self.kd < 0:
            raise ValueError(f"PID gains ki, kd must be >= 0, got ki={self.ki}, kd={self.kd}")
        if self.tf_s <= 0 or self.tt_s <= 0:
            raise ValueError(f"PID tf_s and tt_s must be > 0, got {self.tf_s}, {self.tt_s}")

    def as_dict(self) -> dict[str, float]:
        """Field name -> value (the artifact's ``pid`` block format)."""
        return {
            "kp": self.kp,
            "ki": self.ki,
            "kd": self.kd,
            "tf_s": self.tf_s,
            "tt_s": self.tt_s,
            "setpoint_weight": self.setpoint_weight,
        }


@dataclass(frozen=True, slots=True)
class PIDState:
    """State of one axis: integral term ``integral`` [V] and derivative-filter state ``w``."""

    integral: float = 0.0
    w: float = 0.0


@dataclass(frozen=True, slots=True)
class PIDStep:
    """Result of :meth:`PID.step`: next state, command, saturated value and flag."""

    state: PIDState
    u_cmd: float
    u: float
    saturated: bool


class PID:
    """Discrete PID of one axis (see the module docstring for the equations).

    Parameters
    ----------
    params : PIDParams
    period_s : float
        Sampling period ``Ts`` [s].
    """

    def __init__(self, params: PIDParams, period_s: float) -> None:
        if not (period_s > 0 and math.isfinite(period_s)):
            raise ValueError(f"PID period must be > 0, got {period_s!r}")
        self.params = params
        self.period_s = period_s
        p = params
        self.alpha = p.tf_s / (p.tf_s + period_s)
        self.beta = p.kd / (p.tf_s + period_s)
        self._kpb = p.kp * p.setpoint_weight
        self._ky = p.kp + self.beta
        self._kits = p.ki * period_s
        self._aw = period_s / p.tt_s
        self._wy = self.beta * (1.0 - self.alpha)

    def initial_state(self, r: float, y: float, u_target: float = 0.0) -> PIDState:
        """Bumpless start: derivative at rest and the integral set so that ``u = u_target``."""
        w = self.beta * y  # D = w - beta*y = 0, and w is a fixed point for constant y
        integral = u_target - self._kpb * r + self.params.kp * y
        return PIDState(integral=integral, w=w)

    def output(self, state: PIDState, r: float, y: float) -> float:
        """Command ``u[k]`` (before saturation)."""
        return self._kpb * r - self._ky * y + state.integral + state.w

    def update(self, state: PIDState, r: float, y: float, u_cmd: float, u_real: float) -> PIDState:
        """Next state given the command and the realized (saturated) value."""
        integral = state.integral + self._kits * (r - y) + self._aw * (u_real - u_cmd)
        w = self.alpha * state.w + self._wy * y
        return PIDState(integral=integral, w=w)

    def step(self, state: PIDState, r: float, y: float, limit: float = math.inf) -> PIDStep:
        """Output, saturation to ``±limit`` and update in one call (standalone use)."""
        u = self.output(state, r, y)
        us = min(max(u, -limit), limit)
        return PIDStep(state=self.update(state, r, y, u, us), u_cmd=u, u=us, saturated=us != u)


def pid_realization(
    pitch: PIDParams, yaw: PIDParams, period_s: float
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """The two-axis PID as a discrete state space from ``[r_p, r_y, y_p, y_y]`` to ``[u1, u2]``.

    State ``[I_pitch, w_pitch, I_yaw, w_yaw]``; the integrators have eigenvalue 1 exactly.
    Without saturation, the realization and :class:`PID` give identical outputs (tested).

    Returns
    -------
    (A, B, C, D) : tuple of numpy.ndarray
        Shapes (4, 4), (4, 4), (2, 4), (2, 4).
    """
    A = np.zeros((4, 4))
    B = np.zeros((4, 4))
    C = np.zeros((2, 4))
    D = np.zeros((2, 4))
    for ax, p in enumerate((pitch, yaw)):
        c = PID(p, period_s)
        i, w = 2 * ax, 2 * ax + 1
        r_col, y_col = ax, 2 + ax
        A[i, i] = 1.0
        A[w, w] = c.alpha
        B[i, r_col] = c._kits
        B[i, y_col] = -c._kits
        B[w, y_col] = c._wy
        C[ax, i] = 1.0
        C[ax, w] = 1.0
        D[ax, r_col] = c._kpb
        D[ax, y_col] = -c._ky
    return A, B, C, D
