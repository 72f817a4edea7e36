"""Discretization at the loop period and the discrete closed-loop check.

Controllers: Tustin (bilinear) with optional prewarping at a frequency ``w_rad_s`` (the
frequency response matches exactly there), or ZOH. Design plants: ZOH (what the
sample-and-hold loop does to the plant).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import scipy.linalg as sla

from trms_hil.linsys import StateSpace, discrete_loop, zoh

__all__ = [
    "DiscreteCheck",
    "c2d",
    "check_discrete_loop",
    "discrete_loop",  # from trms_hil.linsys
]


def c2d(
    sys: StateSpace, Ts: float, method: str = "tustin", prewarp_rad_s: float = 0.0
) -> StateSpace:
    """Discretize a continuous system.

    Parameters
    ----------
    sys : StateSpace
        Continuous system.
    Ts : float
        Sample period (s).
    method : str
        ``"tustin"`` (bilinear, optionally prewarped) or ``"zoh"``.
    prewarp_rad_s : float
        Tustin prewarping frequency (rad/s); 0 for none. Must be below the Nyquist
        frequency π/Ts.

    Returns
    -------
    StateSpace
        Discrete system with ``dt = Ts``.
    """
    if sys.dt != 0.0:
        raise ValueError("c2d: system is already discrete")
    if not (Ts > 0 and math.isfinite(Ts)):
        raise ValueError(f"c2d: Ts must be > 0 (got {Ts})")
    n = sys.nstates
    if n == 0:
        return StateSpace(sys.A, sys.B, sys.C, sys.D.copy(), Ts)
    if method == "zoh":
        Ad, Bd = zoh(sys.A, sys.B, Ts)
        return StateSpace(Ad, Bd, sys.C.copy(), sys.D.copy(), Ts)
    if method != "tustin":
        raise ValueError(f"c2d: unknown method {method!r} (tustin or zoh)")
    if prewarp_rad_s > 0:
        if prewarp_rad_s * Ts >= math.pi:
            raise ValueError("c2d: prewarp frequency must be below the Nyquist frequency")
        c = prewarp_rad_s / math.tan(prewarp_rad_s * Ts / 2.0)
    else:
        c = 2.0 / Ts
    # s = c (z - 1)/(z + 1); with a = 1/c:  Ad = (I - aA)^-1 (I + aA),
    # Bd = sqrt(2a)(I - aA)^-1 B, Cd = sqrt(2a) C (I - aA)^-1, Dd = D + a C (I - aA)^-1 B
    a = 1.0 / c
    eye = np.eye(n)
    lu = sla.lu_factor(eye - a * sys.A)
    Ad = sla.lu_solve(lu, eye + a * sys.A)
    IB = sla.lu_solve(lu, sys.B)
    CI = sla.lu_solve(lu, sys.C.T, trans=1).T
    k = math.sqrt(2.0 * a)
    return StateSpace(Ad, k * IB, k * CI, sys.D + a * (sys.C @ IB), Ts)


@dataclass(frozen=True)
class DiscreteCheck:
    """Discrete closed-loop check.

    Attributes
    ----------
    controller_radius : float
        Spectral radius of the discrete controller's A.
    loop_radius : float
        Spectral radius of the discrete closed loop with the ZOH design plant.
    stable : bool
        Both below 1.
    """

    controller_radius: float
    loop_radius: float
    stable: bool


def check_discrete_loop(Kd: StateSpace, Gd: StateSpace) -> DiscreteCheck:
    """Spectral radii of the discrete controller and of its loop with the design plant."""
    rk = float(np.max(np.abs(np.linalg.eigvals(Kd.A)))) if Kd.nstates else 0.0
    cl = discrete_loop(Kd, Gd)
    rl = float(np.max(np.abs(np.linalg.eigvals(cl.A)))) if cl.nstates else 0.0
    return DiscreteCheck(rk, rl, bool(rk < 1.0 and rl < 1.0))
