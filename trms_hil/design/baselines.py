"""Baselines yielding the same artifact type, and the spec dispatcher.

- Glover-McFarlane H∞ loop shaping (:func:`lsc_design`): shaped plant Gs = W2·G·W1,
  normalized coprime-factor robust stabilization from the control and filter Riccati
  equations, central controller at γ = (1+α)·γ_min; reports γ, ε = 1/γ and the
  normalized-coprime stability margin b_max = 1/γ_min, with the four-block norm
  recomputed from the closed loop.
- H∞ mixed sensitivity S/KS (:func:`mixsyn_design`): z = [W1·e; W2·u], e = r − y.
- One PID per axis (:func:`pid_design`), gains from the spec (tuned by the MOI search).

:func:`trms_hil.design.candidates.design_from_spec` builds any of them (and the MOI's
2-DOF H∞) at a point of the search and returns the artifact.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.linalg as sla

from trms_hil.core.errors import ConfigError
from trms_hil.design.lti import StateSpace
from trms_hil.design.pipeline import (
    ArtifactInfo,
    DesignOptions,
    make_artifact,
)
from trms_hil.design.synthesis import SynthesisError, hinf_synthesize, verify_controller
from trms_hil.design.weights import ControlWeight, PerformanceWeight, diag_ss

__all__ = [
    "LSCResult",
    "LoopShapingWeights",
    "MixsynResult",
    "lsc_design",
    "mixsyn_design",
    "pid_design",
]


# ------------------------------------------------------------------ loop shaping
@dataclass(frozen=True)
class LoopShapingWeights:
    """Pre-compensator W1 = diag(k·(s + z)/(s + z·leak)) (PI-like, quasi-integral) and
    post-compensator W2 = diag(w2) (constant), per axis.

    Parameters
    ----------
    k : (float, float)
        Gains of W1.
    z_rad_s : (float, float)
        Zeros of W1 (integral action below them).
    leak : float
        W1's pole at ``-z·leak`` instead of 0: the artifact needs a strictly stable
        controller.
    w2 : (float, float)
        Output weights.
    alpha : float
        The controller is computed at γ = (1+alpha)·γ_min.
    lead_ratio, lead_w_rad_s : (float, float)
        Optional lead in W1 per axis: pole/zero ratio (1: none) and centre frequency.
    """

    k: tuple[float, float] = (1.0, 1.0)
    z_rad_s: tuple[float, float] = (1.0, 1.0)
    leak: float = 1e-3
    w2: tuple[float, float] = (1.0, 1.0)
    alpha: float = 0.1
    lead_ratio: tuple[float, float] = (1.0, 1.0)
    lead_w_rad_s: tuple[float, float] = (1.0, 1.0)

    def W1(self) -> StateSpace:
        """``k (s + z)/(s + z·leak)`` per axis, times a lead ``(s/zl + 1)/(s/pl + 1)``
        centred at ``lead_w_rad_s`` with ``pl/zl = lead_ratio`` (1: no lead) to give the
        shaped loop phase at crossover (the plant's motor lag and double integrator leave
        it near -250°)."""
        parts = []
        for i, (k, z) in enumerate(zip(self.k, self.z_rad_s)):
            p = z * self.leak
            sec = StateSpace.make([[-p]], [[1.0]], [[k * (z - p)]], [[k]])
            r = self.lead_ratio[i]
            if r > 1.0:
                wm = self.lead_w_rad_s[i]
                pl = wm * math.sqrt(r)  # zero at wm/sqrt(r): (s/zl + 1)/(s/pl + 1)
                sec = sec.series(StateSpace.make([[-pl]], [[1.0]], [[(1 - r) * pl]], [[r]]))
            parts.append(sec)
        return diag_ss(parts)

    def W2(self) -> StateSpace:
        return StateSpace.gain(np.diag(self.w2))


@dataclass(frozen=True)
class LSCResult:
    """Glover-McFarlane result.

    Attributes
    ----------
    K : StateSpace
        Feedback controller u = K·y (positive feedback) including W1 and W2.
    gamma_min : float
        Optimal four-block level sqrt(1 + ρ(XZ)).
    gamma : float
        Four-block norm of the closed loop with K∞ (recomputed).
    epsilon : float
        1/gamma, the achieved normalized-coprime robustness.
    b_max : float
        1/gamma_min, the best achievable normalized-coprime stability margin.
    """

    K: StateSpace
    gamma_min: float
    gamma: float
    epsilon: float
    b_max: float


def _care(A: np.ndarray, B: np.ndarray, Q: np.ndarray) -> np.ndarray:
    """X = X' >= 0 with A'X + XA − XBB'X + Q = 0."""
    return sla.solve_continuous_are(A, B, Q, np.eye(B.shape[1]))


def lsc_design(G: StateSpace, w: LoopShapingWeights) -> LSCResult:
    """Glover-McFarlane loop-shaping design (the two Riccati equations, central controller).

    With Gs = W2·G·W1 = (A, B, C, 0): X solves the control ARE A'X + XA − XBB'X + C'C = 0,
    Z the filter ARE AZ + ZA' − ZC'CZ + BB' = 0; γ_min = sqrt(1 + ρ(XZ)). At γ:
    L = (1−γ²)I + XZ, K∞ = [A − BB'X + γ²L'⁻¹ZC'C | γ²L'⁻¹ZC' ; B'X | 0] (u = K∞ y,
    positive feedback, Skogestad & Postlethwaite Eq. 9.69). The final controller is
    W1·K∞·W2.
    """
    Gs = w.W1().series(G).series(w.W2())
    A, B, C = Gs.A, Gs.B, Gs.C
    if np.any(Gs.D):
        raise SynthesisError("loop shaping: the shaped plant must be strictly proper")
    n = A.shape[0]
    try:
        X = _care(A, B, C.T @ C)
        Z = _care(A.T, C.T, B @ B.T)
    except (np.linalg.LinAlgError, ValueError) as exc:
        raise SynthesisError(f"loop shaping: Riccati equation failed ({exc})") from None
    rho = float(np.max(np.abs(np.linalg.eigvals(X @ Z))))
    gmin = math.sqrt(1.0 + rho)
    g = (1.0 + w.alpha) * gmin
    L = (1.0 - g * g) * np.eye(n) + X @ Z
    LtiZCt = np.linalg.solve(L.T, Z @ C.T)
    Ak = A - B @ B.T @ X + g * g * LtiZCt @ C
    Bk = g * g * LtiZCt
    Ck = B.T @ X
    Dk = np.zeros((B.shape[1], C.shape[0]))
    Kinf = StateSpace(Ak, Bk, Ck, Dk)
    # four-block [I; K](I - Gs K)^-1 [I, Gs] from the LFT
    ny, nu = C.shape[0], B.shape[1]
    P = StateSpace(
        A,
        np.hstack([np.zeros((n, ny)), B, B]),
        np.vstack([C, np.zeros((nu, n)), C]),
        np.block(
            [
                [np.eye(ny), np.zeros((ny, nu)), np.zeros((ny, nu))],
                [np.zeros((nu, ny)), np.zeros((nu, nu)), np.eye(nu)],
                [np.eye(ny), np.zeros((ny, nu)), np.zeros((ny, nu))],
            ]
        ),
    )
    v, _cl = verify_controller(P, Kinf, ny, nu, g, gmin)
    if not v.ok:
        raise SynthesisError(
            f"loop shaping: verification failed (stable={v.stable}, four-block norm "
            f"{v.norm:.6g}, gamma_min {gmin:.6g}, gamma {g:.6g})"
        )
    K = w.W2().series(Kinf).series(w.W1())
    return LSCResult(K=K, gamma_min=gmin, gamma=v.norm, epsilon=1.0 / v.norm, b_max=1.0 / gmin)


def _one_dof(K: StateSpace, prefilter_T_s: float = 0.0) -> StateSpace:
    """[r; y] -> u for a feedback controller u = K·(y − F·r) (positive-feedback K).

    ``F = 1/(T s + 1)²`` per axis smooths the reference (``prefilter_T_s = 0``: F = I,
    the plain one-degree-of-freedom loop).
    """
    if prefilter_T_s <= 0:
        return StateSpace(K.A, np.hstack([-K.B, K.B]), K.C, np.hstack([-K.D, K.D]), K.dt)
    from trms_hil.design.weights import ReferenceModel

    F = diag_ss([ReferenceModel(prefilter_T_s, 2, 1.0).to_ss()] * 2)
    nf, nk = F.nstates, K.nstates
    # states [xf; xk]: xf' = Af xf + Bf r ; e = y - (Cf xf + Df r) ; xk' = Ak xk + Bk e
    A = np.block([[F.A, np.zeros((nf, nk))], [-K.B @ F.C, K.A]])
    B = np.block([[F.B, np.zeros((nf, 2))], [-K.B @ F.D, K.B]])
    C = np.hstack([-K.D @ F.C, K.C])
    D = np.hstack([-K.D @ F.D, K.D])
    return StateSpace(A, B, C, D, K.dt)


# ------------------------------------------------------------------ mixed sensitivity
@dataclass(frozen=True)
class MixsynResult:
    """S/KS mixed-sensitivity result: K maps e = r − y to u; gamma verified."""

    K: StateSpace
    gamma: float
    gamma_lower: float


def mixsyn_design(
    G: StateSpace,
    W1: tuple[PerformanceWeight, PerformanceWeight],
    W2: tuple[ControlWeight, ControlWeight],
    shift: float = 1e-3,
    gamma_max: float = 100.0,
    rtol: float = 1e-3,
    input_disturbance: tuple[float, float] = (0.0, 0.0),
) -> MixsynResult:
    """H∞ S/KS design: minimize ||[W1·S; W2·K·S]||∞ with S = (I + G K)⁻¹.

    The plant's imaginary-axis poles (the integrators of the TRMS) violate the standard
    rank condition of the S/KS problem at ω = 0, so the design uses ``A − shift·I``.

    S/KS alone cancels the plant's slow stable poles with controller zeros (here the
    pitch damping pole at −0.088 1/s): a slow closed-loop mode that the reference
    does not excite but a perturbed plant or an input disturbance does. With
    ``input_disturbance`` = (g1, g2) > 0 a disturbance ``d`` enters at the plant input
    (``y = G(u + g·d)``), adding ``W1·S·G·g`` and ``W2·K·S·G·g`` to the objective, which
    forbids that cancellation (Skogestad & Postlethwaite, Sec. 9.3: S/KS/SG).
    """
    Ws1 = diag_ss([w.to_ss() for w in W1])
    Ws2 = diag_ss([w.to_ss() for w in W2])
    Ag = G.A - shift * np.eye(G.nstates)
    Bg, Cg = G.B, G.C
    ng, n1, n2 = G.nstates, Ws1.nstates, Ws2.nstates
    gdist = np.diag([float(x) for x in input_disturbance])
    use_d = bool(np.any(gdist))
    nd = 2 if use_d else 0
    Z = np.zeros
    A = np.block(
        [
            [Ag, Z((ng, n1)), Z((ng, n2))],
            [-Ws1.B @ Cg, Ws1.A, Z((n1, n2))],
            [Z((n2, ng)), Z((n2, n1)), Ws2.A],
        ]
    )
    Bw = np.block([[Z((ng, 2))], [Ws1.B], [Z((n2, 2))]])
    Bdist = np.block([[Bg @ gdist], [Z((n1, 2))], [Z((n2, 2))]])[:, :nd]
    Bu = np.block([[Bg], [Z((n1, 2))], [Ws2.B]])
    B = np.hstack([Bw, Bdist, Bu])
    C = np.block(
        [
            [-Ws1.D @ Cg, Ws1.C, Z((2, n2))],
            [Z((2, ng)), Z((2, n1)), Ws2.C],
            [-Cg, Z((2, n1)), Z((2, n2))],
        ]
    )
    D = np.block(
        [
            [Ws1.D, Z((2, nd)), Z((2, 2))],
            [Z((2, 2)), Z((2, nd)), Ws2.D],
            [np.eye(2), Z((2, nd)), Z((2, 2))],
        ]
    )
    P = StateSpace(A, B, C, D)
    res = hinf_synthesize(P, 2, 2, gamma_min=0.01, gamma_max=gamma_max, rtol=rtol)
    return MixsynResult(K=res.K, gamma=res.verification.norm, gamma_lower=res.gamma_lower)


# ------------------------------------------------------------------ dispatcher
def _pair(v: Any, where: str) -> tuple[float, float]:
    if isinstance(v, (int, float)):
        return (float(v), float(v))
    if not isinstance(v, list) or len(v) != 2:
        raise ConfigError(f"{where}: expected a number or [pitch, yaw]")
    return (float(v[0]), float(v[1]))


def pid_design(
    tbl: dict[str, Any], opts: DesignOptions, params: Any, Gd: StateSpace, u0: Any, spec: Any
) -> Any:
    """A two-axis PID artifact from the table ``{pitch: {kp, ki, kd, ...}, yaw: {...}}``."""
    from trms_hil.control.pid import PIDParams, pid_realization

    try:
        pp = PIDParams(**tbl.get("pitch", {}))
        py = PIDParams(**tbl.get("yaw", {}))
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{spec.source}: design.pid: {exc}") from None
    A, B, C, D = pid_realization(pp, py, opts.Ts)
    Kd = StateSpace(A, B, C, D, opts.Ts)
    info = ArtifactInfo(weights={}, spec=dict(spec.raw))
    return make_artifact(
        "pid", Kd, Gd, opts.structure, None, params, u0, info, pid=(pp, py), created_utc=""
    )


def ensure_positive(x: float, name: str) -> float:
    if not (math.isfinite(x) and x > 0):
        raise ConfigError(f"{name}: must be > 0")
    return x


