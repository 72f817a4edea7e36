"""Robustness of the loop the runtime actually closes: disk, gain, phase and delay margins,
sensitivity peaks, noise-to-control and linear robust stability over the parameter box.

The loop (:class:`RuntimeLoop`) is what :class:`trms_hil.control.controller.Controller`
and the plant do at the loop period ``Ts``, linearized at the origin:

- the plant (``sim.model``, any parameter set, variant 6 or 7) linearized at the origin
  and sampled with a zero-order hold, with the loop's computation/transport delay
  ``delay_s`` between the sample instant and the moment the voltage reaches the motors
  (a whole number of samples plus a fraction, sampled exactly: the "modified z-transform"
  of the delayed ZOH, see :func:`sample_with_delay`);
- the NDI of the runtime (nominal parameters) linearized at the origin: ``u = Nv·v +
  Nm·m`` with the measured ``m = [θ, θ̇, φ̇, τ1, τ2]`` (rotor states from the measured
  rotor speeds, the runtime default); for structure ``linear`` simply ``u = v``;
- the discrete controller of the artifact, ``v = C xk + D [r; y]``.

The runtime's lockstep simulation (``closedloop.simulate``, the rig in lockstep) has no
delay (``delay_s = 0``); a real rig adds the computation and transport time (the
``experimental`` scenario: 10 ms each way). For the nominal plant the NDI linearizes the
continuous plant exactly into the design model; sampled, it differs from the artifact's
design loop (the ZOH design plant that :mod:`trms_hil.design.analysis` closes) only by
the sampling of the NDI's own state feedback (gravity compensation held over a period):
closed-loop poles within 1e-3 for the shipped controller.

Break points. *Input*: the motor voltages ``u`` (a multiplicative perturbation of the
applied voltage, as an actuator gain or phase error). *Output*: the measured angles
``y = [θ, φ]`` alone (they feed the controller and the NDI's gravity compensation); the
rate and rotor-speed measurements the NDI uses stay inside the loop. *Sensor*: the angle
and the rate of each axis scaled together, ``[θ, θ̇]·(1 + δ1)``, ``[φ, φ̇]·(1 + δ2)``:
the physical break when the rates are derived from the encoders (an encoder gain or a
filter acts on both). The angle-only break is the harsher one for an NDI loop: with the
angle scaled but not the rate, the NDI's rate feedback (the derivative of its gravity
compensation) is left without its angle term, which alone is unstable, so an NDI design's
margin there stays low whatever the controller; it is reported beside the sensor one.
The issue's output musts are taken at the sensors.

Margins (Seiler, Packard & Gahinet, "An introduction to disk margins", IEEE Control
Systems Magazine 40(5), 2020; skew σ = 0, the balanced disk):

- loop-at-a-time disk margin of channel i, the other closed: ``α_i = 1/||S_ii − 1/2||∞``;
- simultaneous (multi-loop) disk margin: independent complex perturbations in every
  channel at once, ``α = 1/max_ω μ_Δ(S − I/2)`` with Δ = diag(δ1, δ2). For two 1x1
  complex blocks the D-scaled upper bound ``min_d σ̄(D M D⁻¹)`` equals μ (Doyle 1982:
  exact for 2·(scalar blocks) + (full blocks) ≤ 3), and for a 2x2 matrix its minimum has
  a closed form (:func:`mu_diag2`). At the sensors Δ = diag(δ1·I2, δ2·I2) (repeated
  scalars): the D-scaled upper bound with full 2x2 scalings (:func:`mu_repeated_upper`,
  the guaranteed margin) and the lower bound ``max_Q ρ(QM)`` (:func:`mu_repeated_lower`,
  whose maximum is μ) are both computed; ``alpha`` is from the upper bound, ``alpha_max``
  from the lower one. The unstructured bound ``1/||S − I/2||∞`` is reported beside it;
- a disk margin α means every simultaneous gain in ``[(1 − α/2)/(1 + α/2), (1 + α/2)/
  (1 − α/2)]`` or phase within ``±2·atan(α/2)`` keeps the loop stable;
- classical gain and phase margins of ``l_i = 1/S_ii − 1`` (the loop seen by channel i
  with the other closed), and the delay margin of channel i: the smallest extra delay
  on ``u_i`` alone that destabilizes the sampled loop, found on the exact sampled model
  (:func:`delay_margin`); ``common`` delays both motors at once (a transport delay).

Noise to control (:func:`noise_to_control`): white sensor noise on the measured angles,
std σ per sample, independent per axis; the steady-state covariance of the applied
voltages from the discrete Lyapunov equation of the closed loop, no simulation.

Robust stability over the box (:func:`box_stability`): every physical parameter of
``TRMSParams`` within ±rel; the parameters that change the linearization at the origin
(16 of 22 for variant 6) span the corners, all 2^p of them when that is at most
``max_corners`` (else a seeded sample), plus seeded uniform interior plants. The loops are
assembled and their eigenvalues computed in batches (numpy).
"""

from __future__ import annotations

import functools
import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import scipy.linalg as sla
from numpy.typing import NDArray

from trms_hil.design.lti import StateSpace

__all__ = [
    "DEG",
    "PAPER_NOISE_RAD",
    "BoxStability",
    "ChannelMargins",
    "NDILinearization",
    "NoiseToControl",
    "Robustness",
    "RuntimeLoop",
    "SimultaneousMargin",
    "box_stability",
    "close_batch",
    "delay_margin",
    "disk_gain_phase",
    "expm_batch",
    "frequency_grid",
    "mu_diag2",
    "mu_repeated_lower",
    "mu_repeated_scaled",
    "mu_repeated_upper",
    "ndi_linearization",
    "noise_to_control",
    "osborne_bound",
    "robustness",
    "runtime_loop",
    "sample_batch",
    "sample_with_delay",
]

FloatArray = NDArray[np.float64]
DEG = math.pi / 180.0
PAPER_NOISE_RAD = 0.1 * DEG  # the paper's sensor noise (0.1°)
RATE_NOISE_RAD_S = 0.003  # the default scenario's rate-sensor noise (sim/scenarios/default.toml)
_CHANNELS = {"input": ("u1", "u2"), "output": ("pitch", "yaw")}


# ------------------------------------------------------------------ building blocks
def disk_gain_phase(alpha: float) -> tuple[float, float]:
    """Gain (dB) and phase (deg) margins guaranteed by a balanced disk margin ``alpha``.

    ``gain = 20·log10((1 + α/2)/(1 − α/2))`` and ``phase = 2·atan(α/2)`` (Seiler et al.
    2020, Eq. 9 with σ = 0); ``(inf, 180)`` for α ≥ 2, ``(0, 0)`` for α ≤ 0.
    """
    if not math.isfinite(alpha) and alpha > 0:
        return math.inf, 180.0
    if not alpha > 0:
        return 0.0, 0.0
    if alpha >= 2.0:
        return math.inf, 180.0
    return 20.0 * math.log10((1 + alpha / 2) / (1 - alpha / 2)), math.degrees(
        2 * math.atan(alpha / 2)
    )


def mu_diag2(M: NDArray[np.complex128]) -> NDArray[np.float64]:
    """Structured singular value of 2x2 matrices for Δ = diag(δ1, δ2), δi complex.

    The D-scaled upper bound ``min_{d>0} σ̄(diag(d, 1)·M·diag(1/d, 1))``, exact for this
    structure. ``det`` and the diagonal do not depend on d, and for a 2x2 matrix
    ``σ̄² = (F + sqrt(F² − 4|det|²))/2`` grows with the Frobenius norm F, so the optimal d
    minimizes F: ``d² = |m21|/|m12|`` and ``F = |m11|² + |m22|² + 2|m12·m21|``.

    Parameters
    ----------
    M : (..., 2, 2) complex array

    Returns
    -------
    (...) float array
    """
    M = np.asarray(M)
    a = np.abs(M[..., 0, 0]) ** 2 + np.abs(M[..., 1, 1]) ** 2
    F = a + 2.0 * np.abs(M[..., 0, 1]) * np.abs(M[..., 1, 0])
    det = np.abs(M[..., 0, 0] * M[..., 1, 1] - M[..., 0, 1] * M[..., 1, 0])
    disc = np.maximum(F * F - 4.0 * det * det, 0.0)
    return np.sqrt(0.5 * (F + np.sqrt(disc)))


def mu_repeated_lower(
    M: NDArray[np.complex128], k: int = 2, n_phase: int = 72, refine: bool = True
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """μ of ``(..., 2k, 2k)`` matrices for Δ = diag(δ1·I_k, δ2·I_k), δi complex, as
    ``max_Q ρ(Q·M)`` over the unitary elements ``Q = diag(I_k, e^{jθ} I_k)``.

    For complex block structures (repeated scalars included) ``μ(M) = max_Q ρ(QM)``
    (Packard & Doyle, "The complex structured singular value", Automatica 29(1), 1993,
    Thm 6.4); a common phase of Q does not change ρ, so the maximum is over one angle θ.
    It is a lower bound whose maximum is μ itself; found on a grid of ``n_phase`` angles and
    (``refine``) refined by a bounded Brent step around the best one.

    Returns
    -------
    (mu, theta)
        The bound and the maximizing θ per matrix.
    """
    from scipy.optimize import minimize_scalar

    M = np.asarray(M, dtype=complex)
    shape = M.shape[:-2]
    Mf = M.reshape(-1, 2 * k, 2 * k)
    th = np.linspace(0.0, 2 * math.pi, n_phase, endpoint=False)
    q = np.exp(1j * th)
    # Q M: the second block row of M scaled by e^{jθ}
    QM = np.broadcast_to(Mf[:, None], (Mf.shape[0], n_phase, 2 * k, 2 * k)).copy()
    QM[:, :, k:, :] *= q[None, :, None, None]
    rho = np.max(np.abs(np.linalg.eigvals(QM)), axis=-1)
    best = np.argmax(rho, axis=1)
    out = rho[np.arange(len(Mf)), best]
    theta = th[best]
    step = 2 * math.pi / n_phase

    def f(t: float, m: NDArray[np.complex128]) -> float:
        X = m.copy()
        X[k:, :] *= np.exp(1j * t)
        return -float(np.max(np.abs(np.linalg.eigvals(X))))

    for i in range(len(Mf) if refine else 0):
        r = minimize_scalar(f, bounds=(theta[i] - step, theta[i] + step), args=(Mf[i],),
                            method="bounded", options={"xatol": 1e-6})  # fmt: skip
        if -r.fun > out[i]:
            out[i], theta[i] = -r.fun, r.x
    return out.reshape(shape), theta.reshape(shape)


def osborne_bound(M: NDArray[np.complex128], iterations: int = 30) -> NDArray[np.float64]:
    """Upper bound of μ for any structure whose blocks are scalars (repeated or not):
    ``σ̄(D M D⁻¹)`` with the diagonal D of Osborne's balancing (which minimizes the
    Frobenius norm of ``D M D⁻¹``); diagonal scalings commute with every such Δ.
    Vectorized over ``(..., n, n)``."""
    M = np.asarray(M, dtype=complex)
    A = np.abs(M) ** 2
    n = M.shape[-1]
    d = np.ones(M.shape[:-1])
    off = 1.0 - np.eye(n)
    for _ in range(iterations):
        S = A * (d[..., :, None] / d[..., None, :]) ** 2 * off
        col = np.sum(S, axis=-2)
        row = np.sum(S, axis=-1)
        ok = (col > 0) & (row > 0)
        d = np.where(ok, d * (col / np.where(row > 0, row, 1.0)) ** 0.25, d)
    Ms = M * d[..., :, None] / d[..., None, :]
    return np.asarray(np.linalg.svd(Ms, compute_uv=False)[..., 0], dtype=float)


@functools.lru_cache(maxsize=8)
def _triu(k: int) -> tuple[NDArray[np.intp], NDArray[np.intp]]:
    """``np.triu_indices(k, 1)``, computed once per k (read-only)."""
    iu = np.triu_indices(k, 1)
    for a in iu:
        a.flags.writeable = False
    return iu


def _repeated_scaling(
    x: NDArray[np.float64], k: int
) -> tuple[NDArray[np.complex128], NDArray[np.complex128]]:
    """D = diag(R1, R2) (upper triangular, positive diagonal, last entry 1) and D⁻¹ from
    the parameters of :func:`mu_repeated_upper`."""
    n = 2 * k
    iu = _triu(k)
    n_off = len(iu[0])
    D = np.diag(np.exp(np.append(x[: n - 1], 0.0))).astype(complex)
    off = x[n - 1 :]
    for b in range(2):
        o = off[2 * n_off * b : 2 * n_off * (b + 1)]
        blk = D[b * k : (b + 1) * k, b * k : (b + 1) * k]
        blk[iu] = o[:n_off] + 1j * o[n_off:]
    return D, np.linalg.inv(D)


def mu_repeated_scaled(M: NDArray[np.complex128], k: int, x: NDArray[np.float64]) -> float:
    """``σ̄(D M D⁻¹)`` for the scaling ``x`` of :func:`mu_repeated_upper` (an upper bound
    of μ for any x)."""
    D, Di = _repeated_scaling(np.asarray(x, dtype=float), k)
    return float(np.linalg.norm(D @ np.asarray(M) @ Di, 2))


def mu_repeated_upper(
    M: NDArray[np.complex128],
    k: int = 2,
    x0: NDArray[np.float64] | None = None,
    target: float = 0.0,
) -> tuple[float, NDArray[np.float64]]:
    """D-scaled upper bound of μ for one ``(2k, 2k)`` matrix, Δ = diag(δ1·I_k, δ2·I_k).

    The scalings commuting with Δ are ``D = diag(D1, D2)`` with any invertible k×k
    blocks; ``σ̄(D M D⁻¹)`` does not change under a block-unitary factor on the left or a
    common scalar, so each ``Di`` is upper triangular with a positive diagonal (QR), and
    the last diagonal entry is 1. ``min_D σ̄(D M D⁻¹) >= μ(M)`` (Doyle 1982); minimized
    by BFGS with the analytic gradient of σ̄ (``dσ̄ = Re u* dX v`` for the top singular
    pair), then Nelder-Mead, from ``x0`` or from Osborne's diagonal scaling; stops as soon
    as the bound is ``<= target`` (a certificate is all a margin check needs).

    Returns
    -------
    (bound, x)
        The bound and the scaling's parameters (a warm start for a neighbouring matrix).
    """
    from scipy.optimize import minimize

    M = np.asarray(M, dtype=complex)
    n = 2 * k
    iu = _triu(k)
    n_off = len(iu[0])
    # dD/dx_p as (row, col, kind): log-diagonal entries, then real/imag off-diagonal ones
    derivs: list[tuple[int, int, complex]] = [(i, i, 0j) for i in range(n - 1)]
    for b in range(2):
        for part in (1.0, 1j):
            for r_, c_ in zip(iu[0], iu[1]):
                derivs.append((b * k + int(r_), b * k + int(c_), part))

    class _Done(Exception):
        pass

    state: dict[str, Any] = {"best": math.inf, "x": None}

    def fg(x: NDArray[np.float64]) -> tuple[float, NDArray[np.float64]]:
        D, Di = _repeated_scaling(x, k)
        X = D @ M @ Di
        U, sv, Vh = np.linalg.svd(X)
        u, v = U[:, 0], Vh[0].conj()
        val = float(sv[0])
        if val < state["best"]:
            state["best"], state["x"] = val, np.array(x)
        if val <= target:
            raise _Done
        # dX = E Di X - X E Di for dD = E (one entry e at (r, c)):
        # dσ̄ = Re(conj(u_r) e (Di X v)_c - (u* X)_r e (Di v)_c)
        g = np.empty(len(x))
        a_ = Di @ (X @ v)
        b_ = Di @ v
        uX = u.conj() @ X
        for p, (r_, c_, part) in enumerate(derivs):
            e = D[r_, c_] if part == 0j else part
            g[p] = float(np.real(np.conj(u[r_]) * e * a_[c_] - uX[r_] * e * b_[c_]))
        return val, g

    if x0 is None:
        A = np.abs(M) ** 2
        d = np.ones(n)
        off_m = 1.0 - np.eye(n)
        for _ in range(30):
            S = A * (d[:, None] / d[None, :]) ** 2 * off_m
            col, row = S.sum(axis=0), S.sum(axis=1)
            d = np.where((col > 0) & (row > 0), d * (col / np.where(row > 0, row, 1)) ** 0.25, d)
        x0 = np.concatenate([np.log(d[:-1] / d[-1]), np.zeros(4 * n_off)])
    x_start = np.asarray(x0, dtype=float)
    try:
        minimize(fg, x_start, jac=True, method="BFGS", options={"maxiter": 500, "gtol": 1e-9})
        minimize(lambda x: fg(x)[0], state["x"], method="Nelder-Mead",
                 options={"xatol": 1e-9, "fatol": 1e-12, "maxiter": 800})  # fmt: skip
    except _Done:
        pass
    return float(state["best"]), np.asarray(state["x"])


def frequency_grid(Ts: float, n: int = 1200, w_min_rad_s: float = 1e-3) -> FloatArray:
    """Log-spaced frequencies from ``w_min_rad_s`` up to the Nyquist frequency π/Ts."""
    return np.logspace(math.log10(w_min_rad_s), math.log10(math.pi / Ts), n)


def _delays(delay_s: float | Sequence[float], m: int, Ts: float) -> list[tuple[int, float]]:
    d = [float(delay_s)] * m if isinstance(delay_s, int | float) else [float(x) for x in delay_s]
    if len(d) != m:
        raise ValueError(f"need {m} delays (one per input), got {len(d)}")
    out = []
    for tau in d:
        if not (math.isfinite(tau) and tau >= 0):
            raise ValueError(f"delay must be a finite number >= 0 s, got {tau!r}")
        q = tau / Ts
        whole = math.floor(q + 1e-9)
        frac = q - whole
        if frac < 1e-9:
            frac = 0.0
        out.append((whole, frac))
    return out


def sample_with_delay(
    A: FloatArray, B: FloatArray, Ts: float, delay_s: float | Sequence[float] = 0.0,
    cache: dict[float, tuple[FloatArray, FloatArray]] | None = None,
) -> tuple[FloatArray, FloatArray, int]:  # fmt: skip
    """Exact sampling of ``x' = A x + B u(t − τ)`` under a zero-order hold.

    The input computed at ``t_k`` reaches the plant at ``t_k + τ_j`` (per input j,
    ``τ_j = d_j·Ts + ε_j·Ts``, 0 ≤ ε_j < 1). Over ``[t_k, t_k+1)`` input j holds
    ``u_j[k−d_j−1]`` until ``t_k + ε_j Ts`` and ``u_j[k−d_j]`` after, so

        x[k+1] = Φ x[k] + Σ_j ( Γ0_j u_j[k−d_j] + Γ1_j u_j[k−d_j−1] ),
        Γ0_j = Ψ((1−ε_j)Ts) b_j,  Γ1_j = e^{A(1−ε_j)Ts} Ψ(ε_j Ts) b_j,  Ψ(t) = ∫0^t e^{Aσ}dσ

    (Åström & Wittenmark, Computer-Controlled Systems, Sec. 2.3). The past inputs are
    kept in a shift register.

    Parameters
    ----------
    A, B : numpy.ndarray
        Continuous plant (n, n), (n, m).
    Ts : float
        Sample period [s].
    delay_s : float or sequence of float
        Delay of every input, or one per input [s].
    cache : dict, optional
        ``Ψ(t)`` by ``t`` for repeated calls with the same ``A``, ``B`` (a delay scan):
        the same matrices, computed once.

    Returns
    -------
    (Ad, Bd, nbuf)
        Discrete ``ξ[k+1] = Ad ξ[k] + Bd u[k]`` with ``ξ = [x; u[k−1]; …; u[k−nbuf]]``
        (``n + m·nbuf`` states); the plant state is the first n entries.
    """
    A = np.asarray(A, dtype=float)
    B = np.asarray(B, dtype=float)
    n, m = B.shape
    dl = _delays(delay_s, m, Ts)
    nbuf = max(w + (1 if f > 0 else 0) for w, f in dl)

    def psi(t: float) -> tuple[FloatArray, FloatArray]:
        if cache is not None and t in cache:
            return cache[t]
        E = np.zeros((n + m, n + m))
        E[:n, :n] = A * t
        E[:n, n:] = B * t
        X = sla.expm(E)
        if cache is not None:
            cache[t] = (X[:n, :n], X[:n, n:])
        return X[:n, :n], X[:n, n:]

    Phi, _ = psi(Ts)
    N = n + m * nbuf
    Ad = np.zeros((N, N))
    Bd = np.zeros((N, m))
    Ad[:n, :n] = Phi
    for j, (w, f) in enumerate(dl):
        e1, p0 = psi((1.0 - f) * Ts)
        g0 = p0[:, j]
        targets = [(w, g0)]
        if f > 0:
            _, p1 = psi(f * Ts)
            targets.append((w + 1, e1 @ p1[:, j]))
        for lag, g in targets:
            if lag == 0:
                Bd[:n, j] += g
            else:
                Ad[:n, n + m * (lag - 1) + j] += g
    if nbuf:
        Bd[n : n + m, :] = np.eye(m)
        for i in range(1, nbuf):
            Ad[n + m * i : n + m * (i + 1), n + m * (i - 1) : n + m * i] = np.eye(m)
    return Ad, Bd, nbuf


@dataclass(frozen=True)
class NDILinearization:
    """The runtime NDI linearized at the origin: ``u = Nv·v + Nm·m``.

    Attributes
    ----------
    Nv : (2, 2) array
        Gain from the virtual input v.
    Nm : (2, 5) array
        Gain from the measurements ``m = [θ, θ̇, φ̇, τ1, τ2]`` (τ from the measured rotor
        speeds). Zero for structure ``linear``.
    """

    Nv: FloatArray
    Nm: FloatArray


def ndi_linearization(
    structure: str = "ndi", params: Any = None, h: float = 1e-5
) -> NDILinearization:
    """Jacobian of :meth:`trms_hil.control.ndi.NDI.voltages` at the origin.

    Central differences with one Richardson step, ``J = 2·D(h) − D(2h)``: the thrust
    maps' ``τ·|τ|`` terms are C¹ but not C² at the origin, so a plain central difference
    carries an O(h) error there; the extrapolation removes it (error O(h²), ~1e-10).
    """
    if structure == "linear":
        return NDILinearization(np.eye(2), np.zeros((2, 5)))
    from trms_hil.control.ndi import NDI

    ndi = NDI(params)

    def f(z: FloatArray) -> FloatArray:
        o = ndi.voltages(z[0], z[1], z[2], z[3], z[4], z[5], z[6])
        return np.array([o.u1, o.u2])

    def D(step: float) -> FloatArray:
        J = np.zeros((2, 7))
        for i in range(7):
            e = np.zeros(7)
            e[i] = step
            J[:, i] = (f(e) - f(-e)) / (2 * step)
        return J

    J = 2.0 * D(h) - D(2.0 * h)
    return NDILinearization(Nv=J[:, 5:7].copy(), Nm=J[:, :5].copy())


def _plant_jacobian(params: Any, variant: int) -> tuple[FloatArray, FloatArray]:
    """(A, B) at the origin; variant 7 without the Coulomb terms (a sign nonlinearity
    whose regularized slope at zero rate is not a linear damping; the nonlinear campaign
    has it)."""
    from sim.model import jacobians

    p = params
    if variant == 7:
        p = p.replace(B2_theta=0.0, B2_phi=0.0)
    A, B = jacobians(p, [0.0] * variant, [0.0, 0.0], variant)
    return A, B


# ------------------------------------------------------------------ the loop
@dataclass(frozen=True, eq=False)
class RuntimeLoop:
    """The linear sampled loop of the runtime (see the module docstring).

    The closed loop has state ``[ξ (plant with delay register); xk]``, inputs
    ``[r (2); d_u (2); d_y (2); d_r (2)]`` (reference, input perturbation ``u_p = u_c +
    d_u``, output perturbation/noise ``y_m = y + d_y`` on the measured angles, and
    ``r_m = [θ̇, φ̇] + d_r`` on the measured rates the NDI reads) and outputs ``[y (2);
    y_m (2); u_c (2); u_p (2); r_m (2)]``.

    Attributes
    ----------
    closed : StateSpace
        The closed loop (discrete, ``dt = Ts``).
    Ts, delay_s : float
        Loop period and the modelled loop delay [s].
    n_plant : int
        Plant states (6 or 7) at the head of the state vector.
    params : object
        Plant parameters (``TRMSParams``).
    """

    closed: StateSpace
    Ts: float
    delay_s: float | tuple[float, ...]
    n_plant: int
    params: Any

    def transfer(self, inputs: str, outputs: str) -> StateSpace:
        """The 2x2 block from input group ``r``/``d_u``/``d_y``/``d_r`` to output group
        ``y``/``y_m``/``u_c``/``u_p``/``r_m``."""
        ii = {"r": 0, "d_u": 2, "d_y": 4, "d_r": 6}[inputs]
        oo = {"y": 0, "y_m": 2, "u_c": 4, "u_p": 6, "r_m": 8}[outputs]
        c = self.closed
        return StateSpace(
            c.A, c.B[:, ii : ii + 2], c.C[oo : oo + 2], c.D[oo : oo + 2, ii : ii + 2], c.dt
        )

    def sensitivity(self, point: str) -> StateSpace:
        """S at the input (``d_u -> u_p``), the output (``d_y -> y_m``, angles only) or the
        sensors (``[d_y0, d_r0, d_y1, d_r1] -> [y_m0, r_m0, y_m1, r_m1]``: angle and rate
        of each axis, 4x4)."""
        if point == "input":
            return self.transfer("d_u", "u_p")
        if point == "output":
            return self.transfer("d_y", "y_m")
        if point == "sensor":
            c = self.closed
            cols = [4, 6, 5, 7]
            rows = [2, 8, 3, 9]
            return StateSpace(c.A, c.B[:, cols], c.C[rows], c.D[np.ix_(rows, cols)], c.dt)
        raise ValueError(f"break point must be 'input', 'output' or 'sensor', got {point!r}")

    def spectral_radius(self) -> float:
        """Largest |eigenvalue| of the closed loop (< 1: stable)."""
        return float(np.max(np.abs(np.linalg.eigvals(self.closed.A))))

    def poles_s(self) -> NDArray[np.complex128]:
        """Closed-loop poles as continuous equivalents ``ln(z)/Ts`` [1/s]."""
        z = np.linalg.eigvals(self.closed.A).astype(complex)
        with np.errstate(divide="ignore"):
            return np.log(z) / self.Ts


@dataclass(frozen=True, eq=False)
class _Parts:
    """Controller and NDI matrices of an artifact, reused across plants."""

    Ak: FloatArray
    Bkr: FloatArray
    Bky: FloatArray
    Cc: FloatArray  # u_c = Cc xk + Dcr r + Dcy y_m + Dcz z
    Dcr: FloatArray
    Dcy: FloatArray
    Dcz: FloatArray
    Ts: float
    Bkz: FloatArray  # controller state from the measured rates (zeros without rate feedback)


def _parts(artifact: Any, nominal: Any = None) -> _Parts:
    nd = ndi_linearization(artifact.structure, nominal)
    Ak = np.asarray(artifact.A, dtype=float)
    Bk = np.asarray(artifact.B, dtype=float)
    Ck = np.asarray(artifact.C, dtype=float)
    Dk = np.asarray(artifact.D, dtype=float)
    Nv, Nm = nd.Nv, nd.Nm
    Dcy = Nv @ Dk[:, 2:4]
    Dcy[:, 0] += Nm[:, 0]  # the NDI reads the measured pitch (gravity compensation)
    Dcz = Nm[:, 1:].copy()  # z = [θ̇, φ̇, τ1, τ2]
    Bkz = np.zeros((Ak.shape[0], 2))
    if Dk.shape[1] == 6:  # rate feedback: K reads the measured rates too (the NDI's own)
        Dcz[:, :2] += Nv @ Dk[:, 4:6]
        Bkz = Bk[:, 4:6].copy()
    return _Parts(
        Ak=Ak,
        Bkr=Bk[:, :2],
        Bky=Bk[:, 2:4],
        Cc=Nv @ Ck,
        Dcr=Nv @ Dk[:, :2],
        Dcy=Dcy,
        Dcz=Dcz,
        Ts=float(artifact.Ts),
        Bkz=Bkz,
    )


def _selectors(variant: int) -> tuple[FloatArray, FloatArray]:
    Cy = np.zeros((2, variant))
    Cy[0, 0] = 1.0
    Cy[1, 2] = 1.0
    Cz = np.zeros((4, variant))
    Cz[0, 1] = Cz[1, 3] = Cz[2, 4] = Cz[3, 5] = 1.0
    return Cy, Cz


def _close_A(
    parts: _Parts, Ad: FloatArray, Bd: FloatArray, n_plant: int
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """The state matrix of :func:`_close` (and the selectors and ``Ux`` it uses)."""
    N = Ad.shape[0]
    nk = parts.Ak.shape[0]
    Cy, Cz = _selectors(n_plant)
    Cy = np.hstack([Cy, np.zeros((2, N - n_plant))])
    Cz = np.hstack([Cz, np.zeros((4, N - n_plant))])
    # u_c = Cc xk + Dcr r + Dcy (Cy ξ + d_y) + Dcz (Cz ξ + [d_r; 0]) ; u_p = u_c + d_u
    Ux = parts.Dcy @ Cy + parts.Dcz @ Cz
    A = np.empty((N + nk, N + nk))
    A[:N, :N] = Ad + Bd @ Ux
    A[:N, N:] = Bd @ parts.Cc
    A[N:, :N] = parts.Bky @ Cy + parts.Bkz @ Cz[:2]
    A[N:, N:] = parts.Ak
    return A, Cy, Cz, Ux


def _close(parts: _Parts, Ad: FloatArray, Bd: FloatArray, n_plant: int) -> StateSpace:
    """Closed loop of the sampled plant (Ad, Bd; no feedthrough) and the compensator."""
    nk = parts.Ak.shape[0]
    A, Cy, Cz, Ux = _close_A(parts, Ad, Bd, n_plant)
    Dcr_ = parts.Dcz[:, :2]  # the NDI's gains on the measured rates
    Z2 = np.zeros((2, 2))
    I2 = np.eye(2)
    B = np.block(
        [
            [Bd @ parts.Dcr, Bd, Bd @ parts.Dcy, Bd @ Dcr_],
            [parts.Bkr, np.zeros((nk, 2)), parts.Bky, parts.Bkz],
        ]
    )
    Zk = np.zeros((2, nk))
    C = np.vstack(
        [
            np.hstack([Cy, Zk]),
            np.hstack([Cy, Zk]),
            np.hstack([Ux, parts.Cc]),
            np.hstack([Ux, parts.Cc]),
            np.hstack([Cz[:2], Zk]),
        ]
    )
    D = np.block(
        [
            [Z2, Z2, Z2, Z2],
            [Z2, Z2, I2, Z2],
            [parts.Dcr, Z2, parts.Dcy, Dcr_],
            [parts.Dcr, I2, parts.Dcy, Dcr_],
            [Z2, Z2, Z2, I2],
        ]
    )
    return StateSpace(A, B, C, D, parts.Ts)


def runtime_loop(
    artifact: Any,
    params: Any = None,
    delay_s: float | Sequence[float] = 0.0,
    variant: int = 6,
    nominal: Any = None,
) -> RuntimeLoop:
    """Assemble the sampled loop of ``artifact`` with the plant ``params``.

    Parameters
    ----------
    artifact : ControllerArtifact
        Any state-space artifact (a ``pid`` artifact through its realization).
    params : TRMSParams, optional
        The plant (default nominal).
    delay_s : float or (float, float)
        Loop delay from the sample instant to the motors [s], common or per motor.
    variant : {6, 7}
        Plant variant (7: with the reaction-torque lead-lag; Coulomb friction left out).
    nominal : TRMSParams, optional
        The NDI's model (default nominal), as the runtime ``Controller`` uses.
    """
    from sim.model import TRMSParams

    p = params if params is not None else TRMSParams()
    parts = _parts(artifact, nominal)
    A, B = _plant_jacobian(p, variant)
    Ad, Bd, _ = sample_with_delay(A, B, parts.Ts, delay_s)
    d = float(delay_s) if isinstance(delay_s, int | float) else tuple(float(x) for x in delay_s)
    return RuntimeLoop(_close(parts, Ad, Bd, variant), parts.Ts, d, variant, p)


# ------------------------------------------------------------------ frequency analysis
def _freq(sys: StateSpace, w: FloatArray) -> NDArray[np.complex128]:
    from trms_hil.design.lti import freqresp

    return freqresp(sys, w)


def _sv_max(G: NDArray[np.complex128]) -> FloatArray:
    """Largest singular value of each matrix of a (nw, p, m) frequency response."""
    return np.asarray(np.linalg.svd(G, compute_uv=False)[:, 0], dtype=float)


def _peak(fun: Any, w: FloatArray, vals: FloatArray, w_max: float) -> tuple[float, float]:
    """Refine the grid maximum of a scalar function of frequency (bounded Brent)."""
    from scipy.optimize import minimize_scalar

    k = int(np.argmax(vals))
    best_v, best_w = float(vals[k]), float(w[k])
    lo = math.log(w[max(k - 1, 0)])
    hi = math.log(min(w[min(k + 1, len(w) - 1)], w_max))
    if hi > lo:
        r = minimize_scalar(
            lambda lw: -fun(np.array([math.exp(lw)]))[0],
            bounds=(lo, hi),
            method="bounded",
            options={"xatol": 1e-7},
        )
        if -r.fun > best_v:
            best_v, best_w = float(-r.fun), float(math.exp(r.x))
    return best_v, best_w


@dataclass(frozen=True)
class ChannelMargins:
    """Loop-at-a-time margins of one channel (the other loop closed).

    Attributes
    ----------
    point : str
        ``input`` (motor voltage) or ``output`` (measured angle).
    channel : str
        ``u1``/``u2`` at the input, ``pitch``/``yaw`` at the output.
    disk_alpha : float
        Balanced disk margin ``1/||S_ii − 1/2||∞``.
    disk_gain_margin_db, disk_phase_margin_deg : float
        What ``disk_alpha`` guarantees (simultaneous gain and phase).
    disk_peak_w_rad_s : float
        Frequency of the worst point of the disk margin.
    gain_margin_db : float
        Gain increase to instability at the −180° crossing nearest 0 dB (inf if none;
        negative: a gain *reduction* margin of a conditionally stable loop).
    phase_margin_deg : float
        Smallest phase margin over the gain crossovers (inf if none).
    crossover_w_rad_s : float
        Gain crossover with the smallest ratio phase margin / frequency (nan if none).
    delay_margin_s : float
        Smallest extra delay on this channel alone that destabilizes the sampled loop
        (input channels; nan at the output).
    """

    point: str
    channel: str
    disk_alpha: float
    disk_gain_margin_db: float
    disk_phase_margin_deg: float
    disk_peak_w_rad_s: float
    gain_margin_db: float
    phase_margin_deg: float
    crossover_w_rad_s: float
    delay_margin_s: float = math.nan

    def as_dict(self) -> dict[str, Any]:
        return {k: _j(v) for k, v in self.__dict__.items()}


@dataclass(frozen=True)
class SimultaneousMargin:
    """Multi-loop disk margin at one break point.

    Attributes
    ----------
    point : str
        ``input``, ``output`` or ``sensor``.
    alpha : float
        ``1/max_ω μ(S − I/2)`` for independent perturbations of both channels (at
        ``sensor``: from the D-scaled upper bound of μ, so a guaranteed margin).
    gain_margin_db, phase_margin_deg : float
        What ``alpha`` guarantees.
    peak_w_rad_s : float
        Frequency of the μ peak.
    unstructured_alpha : float
        ``1/||S − I/2||∞`` (one full complex block; ≤ alpha).
    alpha_max : float
        ``1/max_ω`` of the lower bound of μ: the margin is at most this (equal to
        ``alpha`` when the bounds meet; at ``input``/``output`` μ is exact).
    """

    point: str
    alpha: float
    gain_margin_db: float
    phase_margin_deg: float
    peak_w_rad_s: float
    unstructured_alpha: float
    alpha_max: float = math.nan

    def as_dict(self) -> dict[str, Any]:
        return {k: _j(v) for k, v in self.__dict__.items()}


@dataclass(frozen=True)
class NoiseToControl:
    """Applied-voltage rms caused by white noise on the measured angles.

    Attributes
    ----------
    per_rad : (2, 2) array
        ``per_rad[i, j]``: rms of u_i [V] per rad of noise std on sensor j alone.
    u_rms_per_rad : (2,) array
        rms of (u1, u2) [V] per rad of noise std on both sensors (independent).
    noise_std_rad : float
        The evaluation level (default the paper's 0.1°).
    u_rms_v : (2,) array
        rms of (u1, u2) at ``noise_std_rad`` on both sensors.
    y_rms_per_rad : (2,) array
        rms of the true angles per rad of sensor noise std (noise that reaches the
        plant).
    rate_u_rms_per_rad_s : (2,) array or None
        rms of (u1, u2) [V] per rad/s of white noise std on both measured rates (what the
        NDI reads and, with rate feedback, the controller), independent of the angle noise.
    rate_noise_std_rad_s : float
        The rate-noise level of :attr:`u_rms_rate_v` (default the default scenario's).
    """

    per_rad: FloatArray
    u_rms_per_rad: FloatArray
    noise_std_rad: float
    u_rms_v: FloatArray
    y_rms_per_rad: FloatArray
    rate_u_rms_per_rad_s: FloatArray | None = None
    rate_noise_std_rad_s: float = RATE_NOISE_RAD_S

    @property
    def u_rms_rate_v(self) -> FloatArray | None:
        """rms of (u1, u2) [V] at ``rate_noise_std_rad_s`` on both measured rates."""
        if self.rate_u_rms_per_rad_s is None:
            return None
        return self.rate_u_rms_per_rad_s * self.rate_noise_std_rad_s

    def as_dict(self) -> dict[str, Any]:
        ur = self.u_rms_rate_v
        return {
            "noise_std_rad": self.noise_std_rad,
            "u_rms_v": [_j(x) for x in self.u_rms_v],
            "u_rms_per_rad": [_j(x) for x in self.u_rms_per_rad],
            "per_rad": [[_j(x) for x in row] for row in self.per_rad],
            "y_rms_per_rad": [_j(x) for x in self.y_rms_per_rad],
            "rate_noise_std_rad_s": self.rate_noise_std_rad_s,
            "u_rms_rate_v": None if ur is None else [_j(x) for x in ur],
        }


def _j(x: Any) -> Any:
    if isinstance(x, str):
        return x
    x = float(x)
    return round(x, 9) if math.isfinite(x) else None


def noise_to_control(loop: RuntimeLoop, noise_std_rad: float = PAPER_NOISE_RAD,
                     rate_noise_std_rad_s: float = RATE_NOISE_RAD_S) -> NoiseToControl:  # fmt: skip
    """u rms from white angle-sensor noise by the discrete Lyapunov equation (and, apart,
    from white noise on the measured rates: ``rate_u_rms_per_rad_s``).

    With noise ``n[k]`` (covariance W) entering at ``y_m = y + n``, the closed loop
    ``ξ[k+1] = A ξ + B n``, ``u = C ξ + D n`` has the stationary covariance
    ``P = A P A' + B W B'`` and ``E[u u'] = C P C' + D W D'``.

    Parameters
    ----------
    loop : RuntimeLoop
        Must be stable.
    noise_std_rad : float
        Noise std per sample and sensor for :attr:`NoiseToControl.u_rms_v`.
    rate_noise_std_rad_s : float
        Rate-noise std per sample and rate for :attr:`NoiseToControl.u_rms_rate_v`.
    """
    if loop.spectral_radius() >= 1.0:
        raise ValueError("noise_to_control: the loop is unstable")
    su = loop.transfer("d_y", "u_p")
    sy = loop.transfer("d_y", "y")
    per = np.zeros((2, 2))
    for j in range(2):
        W = np.zeros((2, 2))
        W[j, j] = 1.0
        P = sla.solve_discrete_lyapunov(su.A, su.B @ W @ su.B.T)
        per[:, j] = np.sqrt(np.maximum(np.diag(su.C @ P @ su.C.T + su.D @ W @ su.D.T), 0.0))
    both = np.sqrt(per[:, 0] ** 2 + per[:, 1] ** 2)
    P = sla.solve_discrete_lyapunov(sy.A, sy.B @ sy.B.T)
    yr = np.sqrt(np.maximum(np.diag(sy.C @ P @ sy.C.T + sy.D @ sy.D.T), 0.0))
    sr = loop.transfer("d_r", "u_p")
    P = sla.solve_discrete_lyapunov(sr.A, sr.B @ sr.B.T)
    rr = np.sqrt(np.maximum(np.diag(sr.C @ P @ sr.C.T + sr.D @ sr.D.T), 0.0))
    return NoiseToControl(per, both, float(noise_std_rad), both * noise_std_rad, yr, rr,
                          float(rate_noise_std_rad_s))  # fmt: skip


def _crossings(l: NDArray[np.complex128], w: FloatArray, fun: Any) -> tuple[float, float, float]:
    """(gain margin dB, phase margin deg, crossover with the smallest PM/ω) of a SISO loop
    ``l`` on the grid, the crossings refined by Brent's method on ``fun(w) -> l``."""
    from scipy.optimize import brentq

    def lw(x: float) -> complex:
        return complex(fun(np.array([x]))[0])

    gms: list[float] = []
    im = l.imag
    for k in range(len(w) - 1):
        if im[k] * im[k + 1] < 0 or im[k] == 0:
            wc = w[k] if im[k] == 0 else brentq(lambda x: lw(x).imag, w[k], w[k + 1], xtol=1e-10)
            v = lw(wc)
            if v.real < 0:
                gms.append(-20.0 * math.log10(-v.real))
    gm = min(gms, key=abs) if gms else math.inf
    mag = np.abs(l) - 1.0
    pm, wpm, ratio = math.inf, math.nan, math.inf
    for k in range(len(w) - 1):
        if mag[k] * mag[k + 1] < 0 or mag[k] == 0:
            wc = (
                w[k]
                if mag[k] == 0
                else brentq(lambda x: abs(lw(x)) - 1.0, w[k], w[k + 1], xtol=1e-10)
            )
            ph = math.degrees(math.atan2(lw(wc).imag, lw(wc).real))
            p = 180.0 - abs(ph)
            pm = min(pm, p)
            # phase lag a delay must add to reach -180°
            lag = math.radians((ph + 180.0) % 360.0)
            if lag / wc < ratio:
                ratio, wpm = lag / wc, wc
    return gm, pm, wpm


def _disk_channels(
    loop: RuntimeLoop, point: str, w: FloatArray
) -> tuple[list[ChannelMargins], SimultaneousMargin, float, float]:
    Ssys = loop.sensitivity(point)
    Sf = _freq(Ssys, w)
    wmax = math.pi / loop.Ts
    names = _CHANNELS[point]
    out = []
    for i in range(2):

        def dfun(ww: FloatArray, i: int = i) -> FloatArray:
            return np.abs(_freq(Ssys, ww)[:, i, i] - 0.5)

        def lfun(ww: FloatArray, i: int = i) -> NDArray[np.complex128]:
            return 1.0 / _freq(Ssys, ww)[:, i, i] - 1.0

        peak, wpk = _peak(dfun, w, np.abs(Sf[:, i, i] - 0.5), wmax)
        alpha = 1.0 / peak
        dg, dp = disk_gain_phase(alpha)
        gm, pm, wc = _crossings(1.0 / Sf[:, i, i] - 1.0, w, lfun)
        out.append(ChannelMargins(point, names[i], alpha, dg, dp, wpk, gm, pm, wc))

    def mfun(ww: FloatArray) -> FloatArray:
        return mu_diag2(_freq(Ssys, ww) - 0.5 * np.eye(2))

    def sfun(ww: FloatArray) -> FloatArray:
        return _sv_max(_freq(Ssys, ww) - 0.5 * np.eye(2))

    I = np.eye(2)
    mu, wmu = _peak(mfun, w, mu_diag2(Sf - 0.5 * I), wmax)
    un, _ = _peak(sfun, w, _sv_max(Sf - 0.5 * I), wmax)
    a = 1.0 / mu
    g, p = disk_gain_phase(a)
    sim = SimultaneousMargin(point, a, g, p, wmu, 1.0 / un, a)

    def s_sv(ww: FloatArray) -> FloatArray:
        return _sv_max(_freq(Ssys, ww))

    def t_sv(ww: FloatArray) -> FloatArray:
        return _sv_max(I - _freq(Ssys, ww))

    ms, _ = _peak(s_sv, w, _sv_max(Sf), wmax)
    mt, _ = _peak(t_sv, w, _sv_max(I - Sf), wmax)
    return out, sim, ms, mt


def _lower_peak_grid(Mf: NDArray[np.complex128], upper: FloatArray, block: int = 64) -> FloatArray:
    """:func:`mu_repeated_lower` (grid only) of the matrices ``Mf`` where it can be the
    largest: in decreasing order of an upper bound ``upper`` of μ (Osborne's), until the
    bound of the next matrix is below the largest lower bound found; the others are
    ``-inf``. Its maximum and first maximizer are those of the full grid (the same values
    where computed: one matrix at a time either way), at a fraction of the cost."""
    out = np.full(len(Mf), -np.inf)
    order = np.argsort(-upper, kind="stable")
    best = -np.inf
    for lo in range(0, len(order), block):
        if upper[order[lo]] < best * (1.0 - 1e-9):
            break
        idx = order[lo : lo + block]
        out[idx] = mu_repeated_lower(Mf[idx], refine=False)[0]
        best = max(best, float(np.max(out[idx])))
    return out


def _sensor_channels(
    loop: RuntimeLoop, w: FloatArray
) -> tuple[list[ChannelMargins], SimultaneousMargin]:
    """Disk margins at the sensors: the angle and the rate of an axis scaled together.

    The rig derives the rates from the encoders, so a sensor error (gain or phase, e.g. a
    mis-scaled encoder or a filter) acts on ``[θ, θ̇]`` (and ``[φ, φ̇]``) at once: Δ =
    diag(δ1·I2, δ2·I2) on the 4x4 sensor sensitivity (:meth:`RuntimeLoop.sensitivity`).
    Loop at a time (one axis perturbed): ``μ_{δI}(M) = ρ(M)``, exact. Simultaneous:
    the D-scaled upper bound (:func:`mu_repeated_upper`, a guarantee) and the lower bound
    ``max_Q ρ(QM)`` (:func:`mu_repeated_lower`); the upper bound is computed wherever the
    unstructured bound σ̄(M) could exceed the peak of the lower one, warm-started along
    the frequency grid. Classical GM/PM are not defined for this two-signal break.
    """
    Ssys = loop.sensitivity("sensor")
    wmax = math.pi / loop.Ts
    Sf = _freq(Ssys, w)
    Mf = Sf - 0.5 * np.eye(4)
    out = []
    for i, name in enumerate(("pitch", "yaw")):
        blk = slice(2 * i, 2 * i + 2)

        def rfun(ww: FloatArray, blk: slice = blk) -> FloatArray:
            m = _freq(Ssys, ww)[:, blk, blk] - 0.5 * np.eye(2)
            return np.asarray(np.max(np.abs(np.linalg.eigvals(m)), axis=-1), dtype=float)

        vals = np.max(np.abs(np.linalg.eigvals(Mf[:, blk, blk])), axis=-1)
        peak, wpk = _peak(rfun, w, vals, wmax)
        alpha = 1.0 / peak
        dg, dp = disk_gain_phase(alpha)
        out.append(ChannelMargins("sensor", name, alpha, dg, dp, wpk, math.nan, math.nan,
                                  math.nan))  # fmt: skip
    osb = osborne_bound(Mf)
    lower = _lower_peak_grid(Mf, osb)

    def lfun(ww: FloatArray) -> FloatArray:
        return mu_repeated_lower(_freq(Ssys, ww) - 0.5 * np.eye(4))[0]

    lo_peak, w_lo = _peak(lfun, w, lower, wmax)
    sv = _sv_max(Mf)
    un, _ = _peak(lambda ww: _sv_max(_freq(Ssys, ww) - 0.5 * np.eye(4)), w, sv, wmax)
    # full D-scales only where the cheap diagonal (Osborne) bound leaves room above the
    # lower bound's peak (elsewhere that bound already certifies mu < peak)
    need = np.flatnonzero(osb > lo_peak * (1 + 1e-6))
    # at the peak: the bounds meeting (to 1e-7) ends the minimization
    b, x = mu_repeated_upper(_freq(Ssys, np.array([w_lo]))[0] - 0.5 * np.eye(4), 2,
                             target=lo_peak * (1 + 1e-7))  # fmt: skip
    up_peak, w_up = max(lo_peak, b), w_lo
    # walk away from the peak in both directions: the previous frequency's scaling
    # usually certifies the next one without a new minimization
    kpk = int(np.searchsorted(w, w_lo))
    for order in (need[need >= kpk], need[need < kpk][::-1]):
        xk = x
        for k in order:
            b = mu_repeated_scaled(Mf[k], 2, xk)
            if b > up_peak * (1 + 1e-9):
                b, xk = mu_repeated_upper(Mf[k], 2, xk, target=up_peak)
            if b > up_peak:
                up_peak, w_up = b, float(w[k])
    a = 1.0 / up_peak
    g, p = disk_gain_phase(a)
    return out, SimultaneousMargin("sensor", a, g, p, w_up, 1.0 / un, 1.0 / lo_peak)


# ------------------------------------------------------------------ delay margin
def _loop_radius(
    parts: _Parts, A: FloatArray, B: FloatArray, n_plant: int, delays: Sequence[float],
    cache: dict[float, tuple[FloatArray, FloatArray]] | None = None,
) -> float:  # fmt: skip
    Ad, Bd, _ = sample_with_delay(A, B, parts.Ts, delays, cache)
    return float(np.max(np.abs(np.linalg.eigvals(_close_A(parts, Ad, Bd, n_plant)[0]))))


def delay_margin(
    artifact: Any,
    channel: int | None,
    params: Any = None,
    delay_s: float = 0.0,
    variant: int = 6,
    tau_max_s: float = 1.0,
    tol_s: float = 1e-6,
    estimate_s: float | None = None,
) -> float:
    """Smallest extra delay that destabilizes the sampled loop, on the exact model.

    The extra delay is added to motor ``channel`` (0: u1, 1: u2) or to both (``None``) on
    top of the loop's ``delay_s``. The stability of the exactly sampled loop
    (:func:`sample_with_delay`) is scanned in steps of at most Ts/4 (finer around a
    frequency-domain estimate) and the first loss of stability is located by bisection:
    no assumption that stability is monotone in the delay.

    Returns
    -------
    float
        The delay margin [s]; ``inf`` if stable up to ``tau_max_s``; 0 if the loop is
        unstable without extra delay.
    """
    from sim.model import TRMSParams

    p = params if params is not None else TRMSParams()
    parts = _parts(artifact)
    A, B = _plant_jacobian(p, variant)
    cache: dict[float, tuple[FloatArray, FloatArray]] = {}  # Ψ(t) of this plant

    def unstable(tau: float) -> bool:
        d = [delay_s, delay_s]
        for j in (0, 1) if channel is None else (channel,):
            d[j] += tau
        return _loop_radius(parts, A, B, variant, d, cache) >= 1.0

    if unstable(0.0):
        return 0.0
    step = parts.Ts / 4.0
    grid = list(np.arange(step, tau_max_s + step / 2, step))
    if estimate_s is not None and math.isfinite(estimate_s) and 0 < estimate_s < tau_max_s:
        # a finer look just around the estimate (the boundary usually sits there)
        grid = sorted(set(grid) | {estimate_s * f for f in (0.98, 0.99, 1.0, 1.01, 1.02)})
    lo = 0.0
    for tau in grid:
        if unstable(tau):
            hi = tau
            while hi - lo > tol_s:
                mid = 0.5 * (lo + hi)
                if unstable(mid):
                    hi = mid
                else:
                    lo = mid
            return 0.5 * (lo + hi)
        lo = tau
    return math.inf


# ------------------------------------------------------------------ the report
@dataclass(frozen=True)
class Robustness:
    """Every robustness figure of one loop (see :func:`robustness`).

    Attributes
    ----------
    Ts, delay_s : float
        Loop period and the modelled loop delay [s].
    stable : bool
        Closed loop stable (all other figures are meaningless otherwise).
    spectral_radius : float
        Largest |closed-loop eigenvalue|.
    slowest_pole_s : complex
        Closed-loop pole with the largest real part (continuous equivalent) [1/s].
    channels : tuple of ChannelMargins
        u1, u2 at the input; pitch, yaw at the output.
    simultaneous : tuple of SimultaneousMargin
        Input, output.
    common_delay_margin_s : float
        Extra delay on both motors at once that destabilizes the loop.
    ms_input, mt_input, ms_output, mt_output : float
        Peaks of σ̄(S) and σ̄(T) at the input and at the output.
    noise : NoiseToControl
    """

    Ts: float
    delay_s: float
    stable: bool
    spectral_radius: float
    slowest_pole_s: complex
    channels: tuple[ChannelMargins, ...] = ()
    simultaneous: tuple[SimultaneousMargin, ...] = ()
    common_delay_margin_s: float = math.nan
    ms_input: float = math.nan
    mt_input: float = math.nan
    ms_output: float = math.nan
    mt_output: float = math.nan
    noise: NoiseToControl | None = None

    def channel(self, point: str, name: str) -> ChannelMargins:
        """The margins of channel ``name`` at ``point``."""
        for c in self.channels:
            if c.point == point and c.channel == name:
                return c
        raise KeyError(f"{point}/{name}")

    def simultaneous_at(self, point: str) -> SimultaneousMargin:
        for s in self.simultaneous:
            if s.point == point:
                return s
        raise KeyError(point)

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready (non-finite numbers become null)."""
        return {
            "Ts": self.Ts,
            "delay_s": self.delay_s,
            "stable": self.stable,
            "spectral_radius": _j(self.spectral_radius),
            "slowest_pole_s": [_j(self.slowest_pole_s.real), _j(self.slowest_pole_s.imag)],
            "channels": [c.as_dict() for c in self.channels],
            "simultaneous": [s.as_dict() for s in self.simultaneous],
            "common_delay_margin_s": _j(self.common_delay_margin_s),
            "ms_input": _j(self.ms_input),
            "mt_input": _j(self.mt_input),
            "ms_output": _j(self.ms_output),
            "mt_output": _j(self.mt_output),
            "noise": self.noise.as_dict() if self.noise is not None else None,
        }


def robustness(
    artifact: Any,
    params: Any = None,
    delay_s: float = 0.0,
    *,
    variant: int = 6,
    noise_std_rad: float = PAPER_NOISE_RAD,
    w: FloatArray | None = None,
    delay_margins: bool = True,
    sensor: bool = True,
    rate_noise_std_rad_s: float = RATE_NOISE_RAD_S,
) -> Robustness:
    """Disk, gain, phase and delay margins, Ms/Mt and noise-to-control of the runtime loop.

    Parameters
    ----------
    artifact : ControllerArtifact
    params : TRMSParams, optional
        The plant (default nominal); the NDI always uses the nominal model.
    delay_s : float
        Loop delay already present (0: lockstep simulation) [s].
    variant : {6, 7}
    noise_std_rad : float
        Angle-sensor noise std for the noise-to-control figure (default 0.1°).
    w : array, optional
        Frequency grid [rad/s] (default :func:`frequency_grid`, 1200 points to π/Ts);
        every peak and crossing is refined off the grid.
    delay_margins : bool
        Compute the delay margins (about 2/3 of the cost).
    sensor : bool
        Compute the margins at the sensors (angle and rate of an axis together, see
        :func:`_sensor_channels`).
    rate_noise_std_rad_s : float
        Rate-sensor noise std of the noise-to-control figure's rate part (default the
        default scenario's 0.003 rad/s).

    Returns
    -------
    Robustness
    """
    loop = runtime_loop(artifact, params, delay_s, variant)
    rho = loop.spectral_radius()
    poles = loop.poles_s()
    slow = complex(poles[int(np.argmax(poles.real))])
    if rho >= 1.0:
        return Robustness(loop.Ts, float(delay_s), False, rho, slow)
    w = frequency_grid(loop.Ts) if w is None else np.asarray(w, dtype=float)
    chans_in, sim_in, ms_i, mt_i = _disk_channels(loop, "input", w)
    chans_out, sim_out, ms_o, mt_o = _disk_channels(loop, "output", w)
    chans_sen: list[ChannelMargins] = []
    sims = [sim_in, sim_out]
    if sensor:
        chans_sen, sim_sen = _sensor_channels(loop, w)
        sims.append(sim_sen)
    common = math.nan
    if delay_margins:
        upd = []
        for j, c in enumerate(chans_in):
            est = (
                math.radians(c.phase_margin_deg) / c.crossover_w_rad_s
                if math.isfinite(c.crossover_w_rad_s)
                else None
            )
            dm = delay_margin(artifact, j, params, delay_s, variant, estimate_s=est)
            upd.append(_with(c, delay_margin_s=dm))
        chans_in = upd
        common = delay_margin(artifact, None, params, delay_s, variant)
    return Robustness(
        Ts=loop.Ts,
        delay_s=float(delay_s),
        stable=True,
        spectral_radius=rho,
        slowest_pole_s=slow,
        channels=(*chans_in, *chans_out, *chans_sen),
        simultaneous=tuple(sims),
        common_delay_margin_s=common,
        ms_input=ms_i,
        mt_input=mt_i,
        ms_output=ms_o,
        mt_output=mt_o,
        noise=noise_to_control(loop, noise_std_rad, rate_noise_std_rad_s),
    )


def _with(c: ChannelMargins, **kw: Any) -> ChannelMargins:
    from dataclasses import replace

    return replace(c, **kw)


# ------------------------------------------------------------------ the parameter box
@dataclass(frozen=True)
class BoxStability:
    """Linear robust stability over the ±rel parameter box.

    Attributes
    ----------
    rel : float
        Relative half-width of the box.
    corner_fields : tuple of str
        The parameters whose corners were enumerated (those that change the
        linearization at the origin).
    all_corners : bool
        True if every corner of ``corner_fields`` was checked, else a seeded sample.
    n_corners, n_corners_unstable : int
    n_interior, n_interior_unstable : int
        Seeded uniform plants inside the box (every physical parameter).
    worst_radius : float
        Largest closed-loop spectral radius over all plants checked.
    worst_pole_s : complex
        The corresponding pole, continuous equivalent [1/s].
    worst_factors : dict
        Field -> factor (1 ± rel or interior value) of the worst plant.
    unstable_corners : tuple of dict
        Up to 20 unstable corners as field -> ±1 (sign of the deviation).
    """

    rel: float
    corner_fields: tuple[str, ...]
    all_corners: bool
    n_corners: int
    n_corners_unstable: int
    n_interior: int
    n_interior_unstable: int
    worst_radius: float
    worst_pole_s: complex
    worst_factors: dict[str, float] = field(default_factory=dict)
    unstable_corners: tuple[dict[str, int], ...] = ()

    @property
    def n_unstable(self) -> int:
        return self.n_corners_unstable + self.n_interior_unstable

    def as_dict(self) -> dict[str, Any]:
        return {
            "rel": self.rel,
            "corner_fields": list(self.corner_fields),
            "all_corners": self.all_corners,
            "n_corners": self.n_corners,
            "n_corners_unstable": self.n_corners_unstable,
            "n_interior": self.n_interior,
            "n_interior_unstable": self.n_interior_unstable,
            "worst_radius": _j(self.worst_radius),
            "worst_pole_s": [_j(self.worst_pole_s.real), _j(self.worst_pole_s.imag)],
            "worst_factors": {k: _j(v) for k, v in self.worst_factors.items()},
            "unstable_corners": list(self.unstable_corners),
        }


def _sensitive_fields(variant: int) -> tuple[str, ...]:
    """Physical parameters that change the plant's linearization at the origin."""
    from sim.model import TRMSParams

    base = TRMSParams()
    A0, B0 = _plant_jacobian(base, variant)
    out = []
    for name in TRMSParams.physical_fields():
        v = getattr(base, name)
        if v == 0.0:
            continue
        A1, B1 = _plant_jacobian(base.replace(**{name: v * 1.1}), variant)
        if not (np.array_equal(A1, A0) and np.array_equal(B1, B0)):
            out.append(name)
    return tuple(out)


class _Values:
    """Plain attribute view of parameter values for :func:`sim.model.jacobians` (the
    box has 65536 corners; building and validating a ``TRMSParams`` for each costs more
    than the Jacobian)."""

    def __init__(self, values: dict[str, float]) -> None:
        self.__dict__.update(values)
        self.reaction_gain = values["T0"] / values["Tp"]

    def replace(self, **changes: float) -> _Values:
        d = {k: v for k, v in self.__dict__.items() if k != "reaction_gain"}
        d.update(changes)
        return _Values(d)


def expm_batch(M: FloatArray) -> FloatArray:
    """Matrix exponentials of a batch ``(K, n, n)`` by scaling and squaring with an
    order-18 Taylor polynomial (all matrices at once; error below 1e-16 relative for
    ``||M/2^s||_1 <= 0.5``). Much faster than ``scipy.linalg.expm`` for many small
    matrices, and checked against it in the tests."""
    M = np.asarray(M, dtype=float)
    norm = float(np.max(np.sum(np.abs(M), axis=-2))) if M.size else 0.0
    s = max(0, math.ceil(math.log2(norm / 0.5))) if norm > 0.5 else 0
    X = M / (2.0**s)
    n = M.shape[-1]
    E = np.broadcast_to(np.eye(n), M.shape).copy()
    term = E.copy()
    for k in range(1, 19):
        term = term @ X / k
        E += term
    for _ in range(s):
        E = E @ E
    return E


def sample_batch(
    plist: Sequence[Any], variant: int, Ts: float, delay_s: float = 0.0
) -> tuple[FloatArray, FloatArray]:
    """:func:`sample_with_delay` of many plants at once (one delay common to both motors).

    Parameters
    ----------
    plist : sequence of TRMSParams (or any object with their attributes)
    variant : {6, 7}
    Ts, delay_s : float
        Sample period and loop delay [s].

    Returns
    -------
    (Ad, Bd)
        ``(K, N, N)`` and ``(K, N, 2)`` with ``N = variant + 2·nbuf`` (the shift register
        of the delayed inputs after the plant state, as in :func:`sample_with_delay`).
    """
    n = variant
    m = 2
    w, f = _delays(delay_s, m, Ts)[0]
    nbuf = w + (1 if f > 0 else 0)
    N = n + m * nbuf
    K = len(plist)
    AB = np.zeros((K, n + m, n + m))
    for i, p in enumerate(plist):
        A, B = _plant_jacobian(p, variant)
        AB[i, :n, :n] = A
        AB[i, :n, n:] = B
    E = expm_batch(AB * Ts)
    E1 = E if f == 0 else expm_batch(AB * ((1.0 - f) * Ts))
    Ad = np.zeros((K, N, N))
    Bd = np.zeros((K, N, m))
    Ad[:, :n, :n] = E[:, :n, :n]
    G0 = E1[:, :n, n:]
    if w == 0:
        Bd[:, :n, :] += G0
    else:
        Ad[:, :n, n + m * (w - 1) : n + m * w] += G0
    if f > 0:
        G1 = E1[:, :n, :n] @ expm_batch(AB * (f * Ts))[:, :n, n:]
        Ad[:, :n, n + m * w : n + m * (w + 1)] += G1
    if nbuf:
        Bd[:, n : n + m, :] = np.eye(m)
        for i in range(1, nbuf):
            Ad[:, n + m * i : n + m * (i + 1), n + m * (i - 1) : n + m * i] = np.eye(m)
    return Ad, Bd


def close_batch(
    parts: _Parts, Ad: FloatArray, Bd: FloatArray, variant: int
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, FloatArray]:
    """The closed loops of :func:`runtime_loop` for a batch of sampled plants.

    Returns ``(A, Br, Cy, Cu, Dur)``: state matrices ``(K, N + nk, N + nk)``, the reference
    input ``(K, N + nk, 2)``, the true angles ``y = Cy x`` ``(2, N + nk)`` and the applied
    voltages ``u = Cu x + Dur r`` (``(K, 2, N + nk)``, ``(2, 2)``).
    """
    K, N, _ = Ad.shape
    nk = parts.Ak.shape[0]
    Cy, Cz = _selectors(variant)
    Cy = np.hstack([Cy, np.zeros((2, N - variant))])
    Cz = np.hstack([Cz, np.zeros((4, N - variant))])
    Ux = parts.Dcy @ Cy + parts.Dcz @ Cz
    A = np.zeros((K, N + nk, N + nk))
    A[:, :N, :N] = Ad + Bd @ Ux
    A[:, :N, N:] = Bd @ parts.Cc
    A[:, N:, :N] = parts.Bky @ Cy + parts.Bkz @ Cz[:2]
    A[:, N:, N:] = parts.Ak
    Br = np.concatenate([Bd @ parts.Dcr, np.broadcast_to(parts.Bkr, (K, nk, 2))], axis=1)
    Cyy = np.hstack([Cy, np.zeros((2, nk))])
    Cu = np.broadcast_to(np.hstack([Ux, parts.Cc]), (K, 2, N + nk))
    return A, Br, Cyy, Cu, parts.Dcr


def _batch_radius(
    parts: _Parts, plist: Sequence[Any], variant: int, delay_s: float, chunk: int = 2048
) -> tuple[FloatArray, list[complex]]:
    """Spectral radius and worst pole (ln z / Ts) of the loop for every plant, batched."""
    Ts = parts.Ts
    radii = np.empty(len(plist))
    worst: list[complex] = []
    for s in range(0, len(plist), chunk):
        ps = plist[s : s + chunk]
        K = len(ps)
        Ad, Bd = sample_batch(ps, variant, Ts, delay_s)
        Acl = close_batch(parts, Ad, Bd, variant)[0]
        ev = np.linalg.eigvals(Acl)
        mag = np.abs(ev)
        idx = np.argmax(mag, axis=1)
        radii[s : s + K] = mag[np.arange(K), idx]
        zw = ev[np.arange(K), idx].astype(complex)
        worst.extend((np.log(zw) / Ts).tolist())
    return radii, worst


def box_stability(
    artifact: Any,
    rel: float = 0.1,
    *,
    n_interior: int = 1000,
    max_corners: int = 1 << 16,
    seed: int = 0,
    delay_s: float = 0.0,
    variant: int = 6,
) -> BoxStability:
    """Linear stability of the runtime loop for the corners and interior of the box.

    Parameters
    ----------
    artifact : ControllerArtifact
    rel : float
        Relative half-width (0.1: the issue's ±10 %).
    n_interior : int
        Seeded uniform interior plants (every physical parameter perturbed).
    max_corners : int
        Enumerate all 2^p corners of the sensitive parameters if 2^p ≤ this, else a
        seeded sample of this many.
    seed : int
        Seed of the samples.
    delay_s : float
        Loop delay (common to both motors) [s].
    variant : {6, 7}

    Returns
    -------
    BoxStability
    """
    from sim.model import TRMSParams

    if not 0 <= rel < 1:
        raise ValueError(f"rel must be in [0, 1), got {rel!r}")
    base = TRMSParams()
    names = _sensitive_fields(variant)
    p = len(names)
    rng = np.random.default_rng(seed)
    if (1 << p) <= max_corners:
        signs = np.array(list(itertools.product((-1, 1), repeat=p)), dtype=float)
        all_c = True
    else:
        signs = rng.choice((-1.0, 1.0), size=(max_corners, p))
        all_c = False
    bd = base.as_dict()
    corners = [
        _Values({**bd, **{k: bd[k] * (1 + rel * s) for k, s in zip(names, row)}}) for row in signs
    ]
    phys = TRMSParams.physical_fields()
    interior_f = rng.uniform(1 - rel, 1 + rel, size=(n_interior, len(phys)))
    interior = [_Values({**bd, **{k: bd[k] * f for k, f in zip(phys, row)}}) for row in interior_f]
    parts = _parts(artifact)
    rc, wc = _batch_radius(parts, corners, variant, delay_s) if corners else (np.zeros(0), [])
    ri, wi = _batch_radius(parts, interior, variant, delay_s) if interior else (np.zeros(0), [])
    allr = np.concatenate([rc, ri])
    allw = [*wc, *wi]
    k = int(np.argmax(allr))
    if k < len(rc):
        factors = {n: 1 + rel * s for n, s in zip(names, signs[k])}
    else:
        factors = dict(zip(phys, interior_f[k - len(rc)].tolist()))
    unst = [{n: int(s) for n, s in zip(names, signs[i])} for i in np.flatnonzero(rc >= 1.0)[:20]]
    return BoxStability(
        rel=rel,
        corner_fields=names,
        all_corners=all_c,
        n_corners=len(corners),
        n_corners_unstable=int(np.count_nonzero(rc >= 1.0)),
        n_interior=len(interior),
        n_interior_unstable=int(np.count_nonzero(ri >= 1.0)),
        worst_radius=float(allr[k]),
        worst_pole_s=complex(allw[k]),
        worst_factors={n: float(v) for n, v in factors.items()},
        unstable_corners=tuple(unst),
    )
