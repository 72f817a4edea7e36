"""Frequency responses and the H∞ norm for the design toolchain (numpy only).

The systems themselves (:class:`StateSpace`, :func:`feedback_lft`) live in
:mod:`trms_hil.linsys`, shared with the runtime; they are re-exported here.
Everything is continuous time unless a function says otherwise.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg as sla

from trms_hil.linsys import StateSpace, feedback_lft

__all__ = [
    "HinfNorm",
    "StateSpace",
    "feedback_lft",
    "freqresp",
    "hinf_norm",
    "sigma",
]


#: Hessenberg forms of recently evaluated systems (a margin's peak search evaluates the
#: same system at one frequency after another): id -> (system, H, Q.T B, C Q)
_HESS: dict[int, tuple[StateSpace, np.ndarray, np.ndarray, np.ndarray]] = {}
_HESS_SIZE = 16
_SOLVE_BLOCK = 128  # frequencies per stacked solve


def _hessenberg(sys: StateSpace) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    hit = _HESS.get(id(sys))
    if hit is not None and hit[0] is sys and np.array_equal(hit[0].A, sys.A):
        return hit[1], hit[2], hit[3]
    H, Q = sla.hessenberg(sys.A, calc_q=True)
    Bq = Q.T @ sys.B
    Cq = sys.C @ Q
    if len(_HESS) >= _HESS_SIZE:
        _HESS.pop(next(iter(_HESS)))
    _HESS[id(sys)] = (sys, H, Bq, Cq)
    return H, Bq, Cq


def freqresp(sys: StateSpace, w_rad_s: np.ndarray) -> np.ndarray:
    """Frequency response G(jw) (or G(e^{jw dt}) for discrete) as (nw, p, m) complex.

    Each frequency is one solve with the Hessenberg form (computed once per system and
    kept for the next calls); the solves of a block of frequencies are one stacked call
    (the same LAPACK solve per matrix: the same numbers as one call per frequency)."""
    w = np.atleast_1d(np.asarray(w_rad_s, dtype=float))
    n = sys.nstates
    out = np.empty((w.size, sys.noutputs, sys.ninputs), dtype=complex)
    if n == 0:
        out[:] = sys.D
        return out
    # Hessenberg form makes every solve cheap and numerically sound.
    H, Bq, Cq = _hessenberg(sys)
    eye = np.eye(n)
    for lo in range(0, w.size, _SOLVE_BLOCK):
        wb = w[lo : lo + _SOLVE_BLOCK]
        s = np.exp(1j * wb * sys.dt) if sys.dt > 0 else 1j * wb
        X = np.linalg.solve(s[:, None, None] * eye - H, Bq)
        out[lo : lo + wb.size] = Cq @ X + sys.D
    return out


def sigma(sys: StateSpace, w_rad_s: np.ndarray) -> np.ndarray:
    """Singular values of the frequency response, shape (nw, min(p, m)), descending."""
    return np.linalg.svd(freqresp(sys, w_rad_s), compute_uv=False)


@dataclass(frozen=True)
class HinfNorm:
    """Result of :func:`hinf_norm`.

    Attributes
    ----------
    norm : float
        The H-infinity norm (peak of the largest singular value); ``inf`` if unstable.
    peak_w_rad_s : float
        Frequency of the peak (rad/s).
    iterations : int
        Hamiltonian iterations used.
    """

    norm: float
    peak_w_rad_s: float
    iterations: int


def _sigma_max(sys: StateSpace, w: float, H: np.ndarray, Bq: np.ndarray, Cq: np.ndarray) -> float:
    if sys.nstates == 0:
        return float(np.linalg.norm(sys.D, 2))
    g = Cq @ np.linalg.solve(1j * w * np.eye(sys.nstates) - H, Bq) + sys.D
    return float(np.linalg.norm(g, 2))


def hinf_norm(sys: StateSpace, rtol: float = 1e-6, max_iter: int = 30) -> HinfNorm:
    """H-infinity norm of a stable continuous system by the Bruinsma-Steinbuch iteration.

    The Hamiltonian ``H(g)`` of the system has an eigenvalue on the imaginary axis exactly
    when ``g`` is below the norm; each iteration evaluates the largest singular value at
    the midpoints of the imaginary eigenvalue intervals (quadratic convergence). This is
    independent of the synthesis routines and used to verify every controller.

    Parameters
    ----------
    sys : StateSpace
        Continuous-time system. Unstable systems return ``norm = inf``.
    rtol : float
        Relative tolerance of the result.
    max_iter : int
        Iteration cap.

    Returns
    -------
    HinfNorm
    """
    if sys.dt > 0:
        raise ValueError("hinf_norm: continuous systems only")
    n = sys.nstates
    if n == 0:
        return HinfNorm(float(np.linalg.norm(sys.D, 2)), 0.0, 0)
    poles = np.linalg.eigvals(sys.A)
    if np.max(poles.real) >= 0:
        return HinfNorm(float("inf"), 0.0, 0)
    A, B, C, D = sys.A, sys.B, sys.C, sys.D
    Hh, Q = sla.hessenberg(A, calc_q=True)
    Bq, Cq = Q.T @ B, C @ Q
    # Initial lower bound: DC and the resonances of the three most lightly damped poles.
    cands = [0.0]
    cplx = poles[poles.imag > 0]
    if cplx.size:
        damping = -cplx.real / np.abs(cplx)
        cands.extend(float(x) for x in np.abs(cplx[np.argsort(damping)[:3]]))
    lb, wpk = -1.0, 0.0
    for w in cands:
        s = _sigma_max(sys, w, Hh, Bq, Cq)
        if s > lb:
            lb, wpk = s, w
    dnorm = float(np.linalg.norm(D, 2))
    if dnorm > lb:
        lb, wpk = dnorm, float("inf")
    if lb <= 0.0:
        lb = 1e-300  # a zero system: the first Hamiltonian test settles it
    it = 0
    eye_p = np.eye(D.shape[0])
    while it < max_iter:
        it += 1
        g = lb * (1.0 + 2.0 * rtol)
        R = g * g * np.eye(D.shape[1]) - D.T @ D
        Ri = np.linalg.inv(R)
        Ah = A + B @ Ri @ D.T @ C
        Hm = np.block(
            [
                [Ah, B @ Ri @ B.T],
                [-C.T @ (eye_p + D @ Ri @ D.T) @ C, -Ah.T],
            ]
        )
        ev = np.linalg.eigvals(Hm)
        scale = max(1.0, float(np.max(np.abs(ev))))
        im = np.sort(ev.imag[(np.abs(ev.real) < 1e-8 * scale) & (ev.imag > 0)])
        if im.size == 0:
            return HinfNorm(lb if lb > 1e-300 else 0.0, wpk, it)
        # midpoints of consecutive imaginary frequencies (and the single one if odd)
        if im.size == 1:
            mids = im
        else:
            mids = 0.5 * (im[:-1] + im[1:])
        improved = False
        for w in mids:
            s = _sigma_max(sys, float(w), Hh, Bq, Cq)
            if s > lb:
                lb, wpk, improved = s, float(w), True
        if not improved:
            return HinfNorm(lb, wpk, it)
    return HinfNorm(lb, wpk, it)
