"""Linear systems shared by the runtime (``trms_hil.control``) and the design toolchain
(``trms_hil.design``): numpy/scipy only, no python-control.

- :class:`StateSpace`: ``x' = A x + B u, y = C x + D u`` (continuous, or discrete with
  ``dt``), series/append, DC gain;
- :func:`zoh`: the one zero-order-hold discretization (block matrix exponential);
- :func:`feedback_lft`: the one lower linear fractional transformation ``Fl(P, K)``;
- :func:`discrete_loop`: a controller ``[r; y] -> u`` closed around a plant ``u -> y``,
  from ``r`` to ``[y; u]``: an LFT of the plant's generalized form;
- :func:`step_response`: the discrete response to a step on one input.

``control.interconnect`` costs ~16 ms per plant here, more than a synthesis, so every
interconnection is assembled from matrices.
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

__all__ = [
    "IllPosedLoop",
    "StateSpace",
    "blas_single_thread",
    "discrete_loop",
    "feedback_lft",
    "step_response",
    "zoh",
]

FloatArray = NDArray[np.float64]


_POOLS: dict[tuple[bool, ...], Any] = {}
_BLAS_MODULES = ("numpy", "scipy.linalg", "slycot", "numba")


def blas_single_thread() -> Any:
    """A context manager that limits BLAS/OpenMP pools to one thread (OpenBLAS threading
    makes small dense linear algebra ~100x slower here).

    ``threadpool_limits(1)`` rescans the loaded libraries on every call (~0.5 ms, more
    than a Riccati solve); here one ``threadpoolctl.ThreadpoolController`` is kept per set
    of loaded BLAS-carrying packages (numpy, scipy, slycot, numba) and reused. When every
    pool it controls already runs one thread (inside an outer limit: the service, the
    benches, a search), nothing is changed (a do-nothing context; the limiter's
    bookkeeping costs ~50 µs per use, a tenth of a synthesis).
    """
    import sys

    key = tuple(m in sys.modules for m in _BLAS_MODULES)
    pool = _POOLS.get(key)
    if pool is None:
        from threadpoolctl import ThreadpoolController

        pool = _POOLS[key] = ThreadpoolController()
    if all(lib.get_num_threads() == 1 for lib in pool.lib_controllers):
        return contextlib.nullcontext()
    return pool.limit(limits=1)


class IllPosedLoop(ValueError):
    """The feedback has an algebraic loop ``I - Dk·D22`` that is (numerically) singular."""


@dataclass(frozen=True)
class StateSpace:
    """A real state-space system ``x' = A x + B u, y = C x + D u`` (or discrete with dt).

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
        A = _blockdiag_rect(self.A, other.A)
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
        """Raise ValueError (a ConfigError in trms_hil) if a matrix entry is not finite."""
        from trms_hil.core.errors import ConfigError

        for k in ("A", "B", "C", "D"):
            if not np.all(np.isfinite(getattr(self, k))):
                raise ConfigError(f"{what}: matrix {k} has non-finite entries")


def _blockdiag_rect(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    out = np.zeros((a.shape[0] + b.shape[0], a.shape[1] + b.shape[1]))
    out[: a.shape[0], : a.shape[1]] = a
    out[a.shape[0] :, a.shape[1] :] = b
    return out


def zoh(A: FloatArray, B: FloatArray, Ts: float) -> tuple[FloatArray, FloatArray]:
    """Zero-order-hold discretization ``(Ad, Bd)`` of ``x' = A x + B u`` at period ``Ts``
    (the block matrix exponential ``expm([[A, B], [0, 0]]·Ts)``)."""
    A = np.asarray(A, dtype=float)
    B = np.asarray(B, dtype=float)
    n, m = B.shape
    M = np.zeros((n + m, n + m))
    M[:n, :n] = A * Ts
    M[:n, n:] = B * Ts
    import scipy.linalg  # lazily: the runtime (artifact checks) never needs it

    E = scipy.linalg.expm(M)
    return E[:n, :n], E[:n, n:]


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

    Raises
    ------
    IllPosedLoop
        ``I - Dk·D22`` is singular (|det| < 1e-12).
    """
    nw = P.ninputs - nu
    nz = P.noutputs - ny
    B1, B2 = P.B[:, :nw], P.B[:, nw:]
    C1, C2 = P.C[:nz], P.C[nz:]
    D11, D12 = P.D[:nz, :nw], P.D[:nz, nw:]
    D21, D22 = P.D[nz:, :nw], P.D[nz:, nw:]
    Ak, Bk, Ck, Dk = K.A, K.B, K.C, K.D
    # u = Ck xk + Dk y ; y = C2 x + D21 w + D22 u  ->  (I - Dk D22) u = Ck xk + Dk C2 x + Dk D21 w
    E = np.eye(nu) - Dk @ D22
    if abs(np.linalg.det(E)) < 1e-12:
        raise IllPosedLoop("controller and plant form an ill-posed algebraic loop")
    Mi = np.linalg.inv(E)
    Uu_x = Mi @ Dk @ C2
    Uu_k = Mi @ Ck
    Uu_w = Mi @ Dk @ D21
    Y_x = C2 + D22 @ Uu_x
    Y_k = D22 @ Uu_k
    Y_w = D21 + D22 @ Uu_w
    n, nk = P.nstates, K.nstates
    A = np.empty((n + nk, n + nk))
    A[:n, :n] = P.A + B2 @ Uu_x
    A[:n, n:] = B2 @ Uu_k
    A[n:, :n] = Bk @ Y_x
    A[n:, n:] = Ak + Bk @ Y_k
    B = np.empty((n + nk, nw))
    B[:n] = B1 + B2 @ Uu_w
    B[n:] = Bk @ Y_w
    C = np.empty((nz, n + nk))
    C[:, :n] = C1 + D12 @ Uu_x
    C[:, n:] = D12 @ Uu_k
    D = D11 + D12 @ Uu_w
    return StateSpace(A, B, C, D, P.dt)


def discrete_loop(K: StateSpace, G: StateSpace) -> StateSpace:
    """The controller ``K`` ([r; y] -> u, signs included) closed around the plant ``G``.

    ``Fl(P, K)`` with the plant's generalized form ``P: [r; u] -> [y; u; r; y]``. Returns
    the system from r (2) to [y (2); u (2)], state ``[x_G; x_K]``.
    """
    n = G.nstates
    nr, nu, ny = 2, G.ninputs, G.noutputs
    Z = np.zeros
    I_u = np.eye(nu)
    I_r = np.eye(nr)
    B = np.hstack([Z((n, nr)), G.B])
    C = np.vstack([G.C, Z((nu, n)), Z((nr, n)), G.C])
    D = np.block([
        [Z((ny, nr)), G.D],
        [Z((nu, nr)), I_u],
        [I_r, Z((nr, nu))],
        [Z((ny, nr)), G.D],
    ])  # fmt: skip
    P = StateSpace(G.A, B, C, D, G.dt)
    return feedback_lft(P, K, nr + ny, nu)


def step_response(sys: StateSpace, n_steps: int, input_index: int,
                  amplitude: float = 1.0) -> FloatArray:  # fmt: skip
    """Outputs (n_steps, p) of a discrete system for a step of ``amplitude`` on input
    ``input_index`` at k = 0, from rest."""
    b = sys.B[:, input_index] * amplitude
    d = sys.D[:, input_index] * amplitude
    out = np.empty((n_steps, sys.noutputs))
    x = np.zeros(sys.nstates)
    A, C = sys.A, sys.C
    for k in range(n_steps):
        np.dot(C, x, out=out[k])
        out[k] += d
        x = A @ x + b
    return out
