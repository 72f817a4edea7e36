"""Small state-space toolkit for the design toolchain (numpy only, no python-control).

python-control's ``interconnect`` costs ~16 ms per plant here, more than the synthesis
itself, so the generalized plant, the closed loops and the norms are assembled directly
from matrices. Everything is continuous time unless a function says otherwise.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg as sla

from trms_hil.core.errors import ConfigError

__all__ = [
    "HinfNorm",
    "StateSpace",
    "feedback_lft",
    "freqresp",
    "hinf_norm",
    "sigma",
]


def _as2d(a: object, rows: int | None = None, cols: int | None = None) -> np.ndarray:
    arr = np.atleast_2d(np.asarray(a, dtype=float))
    if rows is not None and cols is not None and arr.size == 0:
        return np.zeros((rows, cols))
    return arr


@dataclass(frozen=True)
class StateSpace:
    """A real state-space system ``x' = A x + B u, y = C x + D u`` (or discrete with Ts).

    Parameters
    ----------
    A, B, C, D : numpy.ndarray
        System matrices of shapes (n, n), (n, m), (p, n), (p, m). ``n`` may be 0.
    dt : float
        0.0 for continuous time, the sample period in seconds otherwise.
    """

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    D: np.ndarray
    dt: float = 0.0

    @staticmethod
    def make(A: object, B: object, C: object, D: object, dt: float = 0.0) -> StateSpace:
        """Build and shape-check a system; empty state dimensions are allowed."""
        Dm = np.atleast_2d(np.asarray(D, dtype=float))
        p, m = Dm.shape
        Am = np.asarray(A, dtype=float)
        n = 0 if Am.size == 0 else Am.shape[0]
        Am = Am.reshape(n, n)
        Bm = np.asarray(B, dtype=float).reshape(n, m)
        Cm = np.asarray(C, dtype=float).reshape(p, n)
        return StateSpace(Am, Bm, Cm, Dm, float(dt))

    @staticmethod
    def gain(D: object) -> StateSpace:
        """A static gain ``y = D u``."""
        Dm = np.atleast_2d(np.asarray(D, dtype=float))
        p, m = Dm.shape
        return StateSpace(np.zeros((0, 0)), np.zeros((0, m)), np.zeros((p, 0)), Dm)

    @property
    def nstates(self) -> int:
        return int(self.A.shape[0])

    @property
    def ninputs(self) -> int:
        return int(self.D.shape[1])

    @property
    def noutputs(self) -> int:
        return int(self.D.shape[0])

    def poles(self) -> np.ndarray:
        """Eigenvalues of A."""
        if self.nstates == 0:
            return np.zeros(0, dtype=complex)
        return np.linalg.eigvals(self.A)

    def is_stable(self, margin: float = 0.0) -> bool:
        """True if every pole lies left of ``-margin`` (or inside radius ``1-margin``)."""
        p = self.poles()
        if p.size == 0:
            return True
        if self.dt > 0:
            return bool(np.max(np.abs(p)) < 1.0 - margin)
        return bool(np.max(p.real) < -margin)

    def series(self, other: StateSpace) -> StateSpace:
        """``other`` after ``self``: the system ``u -> other(self(u))``."""
        A = np.block(
            [
                [self.A, np.zeros((self.nstates, other.nstates))],
                [other.B @ self.C, other.A],
            ]
        )
        B = np.vstack([self.B, other.B @ self.D])
        C = np.hstack([other.D @ self.C, other.C])
        D = other.D @ self.D
        return StateSpace(A, B, C, D, self.dt)

    def append(self, other: StateSpace) -> StateSpace:
        """Block-diagonal combination (inputs and outputs stacked)."""
        A = sla.block_diag(self.A, other.A) if self.nstates + other.nstates else np.zeros((0, 0))
        B = _blockdiag_rect(self.B, other.B)
        C = _blockdiag_rect(self.C, other.C)
        D = _blockdiag_rect(self.D, other.D)
        return StateSpace(np.asarray(A), B, C, D, self.dt)

    def dcgain(self) -> np.ndarray:
        """Steady-state gain ``D - C A^-1 B`` (continuous) or ``D + C (I-A)^-1 B``."""
        if self.nstates == 0:
            return self.D.copy()
        if self.dt > 0:
            return self.D + self.C @ np.linalg.solve(np.eye(self.nstates) - self.A, self.B)
        return self.D - self.C @ np.linalg.solve(self.A, self.B)

    def to_dict(self) -> dict[str, list[list[float]]]:
        """Matrices as nested lists (JSON-ready)."""
        return {k: np.asarray(getattr(self, k)).tolist() for k in ("A", "B", "C", "D")}

    def check_finite(self, what: str) -> None:
        """Raise ConfigError if any matrix entry is not finite."""
        for k in ("A", "B", "C", "D"):
            if not np.all(np.isfinite(getattr(self, k))):
                raise ConfigError(f"{what}: matrix {k} has non-finite entries")


def _blockdiag_rect(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    out = np.zeros((a.shape[0] + b.shape[0], a.shape[1] + b.shape[1]))
    out[: a.shape[0], : a.shape[1]] = a
    out[a.shape[0] :, a.shape[1] :] = b
    return out


def freqresp(sys: StateSpace, w_rad_s: np.ndarray) -> np.ndarray:
    """Frequency response G(jw) (or G(e^{jw dt}) for discrete) as (nw, p, m) complex."""
    w = np.atleast_1d(np.asarray(w_rad_s, dtype=float))
    n = sys.nstates
    out = np.empty((w.size, sys.noutputs, sys.ninputs), dtype=complex)
    if n == 0:
        out[:] = sys.D
        return out
    # Hessenberg form makes every solve cheap and numerically sound.
    H, Q = sla.hessenberg(sys.A, calc_q=True)
    Bq = Q.T @ sys.B
    Cq = sys.C @ Q
    eye = np.eye(n)
    for i, wi in enumerate(w):
        s = np.exp(1j * wi * sys.dt) if sys.dt > 0 else 1j * wi
        out[i] = Cq @ np.linalg.solve(s * eye - H, Bq) + sys.D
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


def feedback_lft(P: StateSpace, K: StateSpace, ny: int, nu: int) -> StateSpace:
    """Lower linear fractional transformation ``Fl(P, K)`` (positive feedback ``u = K y``).

    Parameters
    ----------
    P : StateSpace
        Generalized plant with inputs [w; u] and outputs [z; y]; the last ``nu`` inputs are
        u, the last ``ny`` outputs are y.
    K : StateSpace
        Controller from y (ny) to u (nu).
    ny, nu : int
        Measurement and control dimensions.

    Returns
    -------
    StateSpace
        Closed loop from w to z with state [x_P; x_K].
    """
    nw = P.ninputs - nu
    nz = P.noutputs - ny
    B1, B2 = P.B[:, :nw], P.B[:, nw:]
    C1, C2 = P.C[:nz], P.C[nz:]
    D11, D12 = P.D[:nz, :nw], P.D[:nz, nw:]
    D21, D22 = P.D[nz:, :nw], P.D[nz:, nw:]
    Ak, Bk, Ck, Dk = K.A, K.B, K.C, K.D
    # u = Ck xk + Dk y ; y = C2 x + D21 w + D22 u  ->  (I - Dk D22) u = Ck xk + Dk C2 x + Dk D21 w
    Mi = np.linalg.inv(np.eye(nu) - Dk @ D22)
    Uu_x = Mi @ Dk @ C2
    Uu_k = Mi @ Ck
    Uu_w = Mi @ Dk @ D21
    Y_x = C2 + D22 @ Uu_x
    Y_k = D22 @ Uu_k
    Y_w = D21 + D22 @ Uu_w
    A = np.block([[P.A + B2 @ Uu_x, B2 @ Uu_k], [Bk @ Y_x, Ak + Bk @ Y_k]])
    B = np.vstack([B1 + B2 @ Uu_w, Bk @ Y_w])
    C = np.hstack([C1 + D12 @ Uu_x, D12 @ Uu_k])
    D = D11 + D12 @ Uu_w
    return StateSpace(A, B, C, D, P.dt)
