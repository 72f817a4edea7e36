"""Discrete state-space controller update with observer-form anti-windup.

The controller maps ``e = [r_pitch, r_yaw, y_pitch, y_yaw]`` to ``u = [u1, u2]``::

    x[k+1] = A x[k] + B e[k]
    u[k]   = C x[k] + D e[k]

Anti-windup (observer form, Åström & Rundqwist 1989 / the Hanus family): the state is
driven by the *realized* output ``u_real`` (the saturated value, mapped back through NDI
when the controller output goes through it)::

    x[k+1] = (A - L C) x[k] + (B - L D) e[k] + L u_real[k]

When nothing saturates, ``u_real = u`` and this is exactly the plain update. When the
actuator saturates, the state evolves with ``A - L C``, which is Schur (``L`` from the
discrete Riccati equation of the dual problem, :func:`antiwindup_gain`), so it stays
bounded however long the saturation lasts. Hanus' classic choice ``L = B_e D^-1`` needs an
invertible ``D`` and a minimum-phase controller, which H∞ controllers seldom are; the
Riccati gain always exists for a stable ``A`` (every artifact's controller is, see
:mod:`trms_hil.control.artifact`).

Speed: one stacked matrix ``[[A, B], [C, D]]`` and one ``numpy.dot`` into preallocated
buffers; 0.8 µs for 14 states here against 12-16 µs for flattened plain-float loops
(``tools/bench_control.py`` measures both).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = [
    "DiscreteStateSpace",
    "antiwindup_gain",
    "spectral_radius",
]

FloatArray = NDArray[np.float64]


def spectral_radius(A: ArrayLike) -> float:
    """Largest eigenvalue magnitude of the square matrix ``A`` (0 for an empty matrix)."""
    a = np.asarray(A, dtype=float)
    if a.size == 0:
        return 0.0
    return float(np.max(np.abs(np.linalg.eigvals(a))))


def antiwindup_gain(A: ArrayLike, C: ArrayLike, q: float = 1.0, r: float = 1.0) -> FloatArray:
    """Observer gain ``L`` (n, p) with ``A - L C`` Schur, for anti-windup.

    Solves the discrete Riccati equation of the dual (filtering) problem
    ``P = A P A' - A P C' (C P C' + r I)^-1 C P A' + q I`` and returns
    ``L = A P C' (C P C' + r I)^-1``.

    Parameters
    ----------
    A, C : array_like
        Controller matrices, ``A`` (n, n), ``C`` (p, n).
    q, r : float
        State and output weights (> 0). Smaller ``r / q`` makes the state track the
        realized output faster during saturation (stronger anti-windup).

    Returns
    -------
    numpy.ndarray
        ``L`` (n, p); zeros of shape (0, p) for a static controller.

    Raises
    ------
    ValueError
        If the weights are not positive or the Riccati equation has no stabilizing
        solution (``(C, A)`` not detectable).
    """
    # C order whatever the caller's layout: LAPACK's last bit follows it, and a stored gain
    # must be the one the runtime computes from a loaded (C-ordered) artifact
    a = np.ascontiguousarray(A, dtype=float)
    c = np.ascontiguousarray(C, dtype=float)
    n, p = a.shape[0], c.shape[0]
    if n == 0:
        return np.zeros((0, p))
    if not (q > 0 and r > 0):
        raise ValueError(f"anti-windup weights must be > 0, got q={q!r}, r={r!r}")
    import scipy.linalg  # lazily: an artifact that stores L needs no scipy at run time

    try:
        P = scipy.linalg.solve_discrete_are(a.T, c.T, q * np.eye(n), r * np.eye(p))
    except (np.linalg.LinAlgError, ValueError) as exc:
        raise ValueError(f"anti-windup Riccati equation has no solution: {exc}") from None
    S = c @ P @ c.T + r * np.eye(p)
    L = np.linalg.solve(S.T, (a @ P @ c.T).T).T
    if spectral_radius(a - L @ c) >= 1.0:
        raise ValueError("anti-windup gain does not stabilize A - L C")
    return np.asarray(L, dtype=float)


@dataclass(frozen=True)
class SteadyStart:
    """Result of :meth:`DiscreteStateSpace.bumpless_state`.

    Attributes
    ----------
    x : numpy.ndarray
        Initial state; ``C x + D e`` equals the requested output exactly.
    residual : float
        ``||(I - A) x - B e||``: 0 means ``x`` is a fixed point for the held input.
    """

    x: FloatArray
    residual: float


class DiscreteStateSpace:
    """A discrete LTI system ``x+ = A x + B e``, ``y = C x + D e`` with anti-windup.

    Parameters
    ----------
    A, B, C, D : array_like
        Shapes (n, n), (n, m), (p, n), (p, m); n may be 0 (a static gain).
    L : array_like, optional
        Anti-windup observer gain (n, p). ``None`` means no anti-windup (L = 0):
        :meth:`update` then ignores the realized output.

    Notes
    -----
    The object holds only parameters and private scratch buffers; the state is passed in
    and returned. Not thread-safe (scratch buffers): use one object per thread.
    """

    def __init__(
        self,
        A: ArrayLike,
        B: ArrayLike,
        C: ArrayLike,
        D: ArrayLike,
        L: ArrayLike | None = None,
    ) -> None:
        a = np.atleast_2d(np.asarray(A, dtype=float))
        b = np.asarray(B, dtype=float)
        c = np.asarray(C, dtype=float)
        d = np.atleast_2d(np.asarray(D, dtype=float))
        p, m = d.shape
        n = 0 if a.size == 0 else a.shape[0]
        a = a.reshape(n, n)
        b = b.reshape(n, m)
        c = c.reshape(p, n)
        if a.shape != (n, n):
            raise ValueError(f"A must be square, got {a.shape}")
        self.A, self.B, self.C, self.D = a, b, c, d
        self.n_states, self.n_inputs, self.n_outputs = n, m, p
        if L is None:
            lm = np.zeros((n, p))
            self.has_antiwindup = False
        else:
            lm = np.asarray(L, dtype=float).reshape(n, p)
            self.has_antiwindup = bool(np.any(lm != 0.0))
        self.L = lm
        # Stacked matrices for one dot product per phase.
        self._M = np.ascontiguousarray(np.block([[a, b], [c, d]]))  # plain step
        self._CD = np.ascontiguousarray(np.hstack([c, d]))  # output phase
        self._AW = np.ascontiguousarray(np.hstack([a - lm @ c, b - lm @ d, lm]))  # update
        self._z = np.zeros(n + m + p)
        self._xy = np.zeros(n + p)

    # ------------------------------------------------------------ plain update
    def step(self, x: FloatArray, inp: FloatArray) -> tuple[FloatArray, FloatArray]:
        """One plain update (no saturation feedback).

        Parameters
        ----------
        x : numpy.ndarray
            State (n,).
        inp : numpy.ndarray
            Input (m,).

        Returns
        -------
        (x_next, y) : tuple of numpy.ndarray
            Fresh arrays (n,) and (p,): the caller may keep them.
        """
        n, m = self.n_states, self.n_inputs
        z = self._z
        z[:n] = x
        z[n : n + m] = inp
        xy = np.dot(self._M, z[: n + m])
        return xy[:n], xy[n:]

    # ------------------------------------------------------------ anti-windup phases
    def output(self, x: FloatArray, inp: FloatArray, out: FloatArray | None = None) -> FloatArray:
        """Controller output ``C x + D e`` (phase 1 of a cycle), written into ``out``."""
        n, m = self.n_states, self.n_inputs
        z = self._z
        z[:n] = x
        z[n : n + m] = inp
        if out is None:
            return np.dot(self._CD, z[: n + m])
        np.dot(self._CD, z[: n + m], out=out)
        return out

    def update(
        self,
        x: FloatArray,
        inp: FloatArray,
        u_real: FloatArray,
        out: FloatArray | None = None,
    ) -> FloatArray:
        """State update driven by the realized output (phase 2 of a cycle).

        ``x+ = (A - L C) x + (B - L D) e + L u_real``; equals :meth:`step`'s ``x_next``
        when ``u_real`` is the unsaturated output. ``out`` (n,) must not alias ``x``.
        """
        n, m = self.n_states, self.n_inputs
        z = self._z
        z[:n] = x
        z[n : n + m] = inp
        z[n + m :] = u_real
        if out is None:
            return np.dot(self._AW, z)
        np.dot(self._AW, z, out=out)
        return out

    # ------------------------------------------------------------ bumpless start
    def bumpless_state(self, inp: ArrayLike, y_target: ArrayLike) -> SteadyStart:
        """Initial state that outputs ``y_target`` now and is as steady as possible.

        Solves ``min ||(I - A) x - B e||`` subject to ``C x + D e = y_target`` (KKT system,
        least squares). With integral-like controller modes (eigenvalues near 1) the
        steady-state residual is ~0 and the output is exactly ``y_target``: switching the
        controller on causes no step.

        Parameters
        ----------
        inp : array_like
            The input ``e`` at the switching instant (m,).
        y_target : array_like
            The output the controller must produce at that instant (p,).
        """
        e = np.asarray(inp, dtype=float).reshape(self.n_inputs)
        yt = np.asarray(y_target, dtype=float).reshape(self.n_outputs)
        n, p = self.n_states, self.n_outputs
        if n == 0:
            return SteadyStart(x=np.zeros(0), residual=0.0)
        M = np.eye(n) - self.A
        be = self.B @ e
        K = np.zeros((n + p, n + p))
        K[:n, :n] = M.T @ M
        K[:n, n:] = self.C.T
        K[n:, :n] = self.C
        rhs = np.concatenate([M.T @ be, yt - self.D @ e])
        sol = np.linalg.lstsq(K, rhs, rcond=None)[0]
        x = sol[:n]
        # Enforce the output equality exactly (lstsq of a rank-deficient KKT can leave
        # a tiny error): project onto C x = y_target - D e.
        err = yt - self.D @ e - self.C @ x
        if np.any(err != 0.0):
            x = x + np.linalg.lstsq(self.C, err, rcond=None)[0]
        return SteadyStart(x=x, residual=float(np.linalg.norm(M @ x - be)))
