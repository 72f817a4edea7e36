"""Continuous H∞ output-feedback synthesis: own γ iteration, slycot controller formulas,
independent verification.

γ feasibility is decided by the Glover-Doyle (1988) conditions, evaluated here with numpy
(two Hamiltonian Riccati equations by ordered Schur form and the coupling condition
ρ(XY) < γ²); the bisection runs on log γ between bounds to a relative tolerance. The
controller at the final γ comes from slycot's ``sb10fd`` (which itself does not check the
coupling condition: it returns a destabilizing controller below γ_opt, so it is no
feasibility test on its own). Every controller is then verified independently: the
closed-loop poles must be stable and the closed-loop H∞ norm, recomputed by slycot's
``ab13dd`` (Bruinsma-Steinbuch), must lie between the infeasible and the feasible end of
the bracket. BLAS is limited to one thread (OpenBLAS threading makes a 14-state synthesis
~100x slower on small matrices).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import scipy.linalg as sla
import slycot
from scipy.linalg import lapack

from trms_hil.core.errors import TrmsError
from trms_hil.design.lti import StateSpace, feedback_lft
from trms_hil.linsys import blas_single_thread

__all__ = [
    "HinfResult",
    "SynthesisError",
    "Verification",
    "gamma_feasible",
    "hinf_synthesize",
    "verify_controller",
]

# slycot sb10fd / sb10ad info codes -> what went wrong, in the designer's terms
_SB10_INFO = {
    1: "P12 = [A-jwI, B2; C1, D12] loses column rank on the imaginary axis "
    "(an error weight or plant zero on the jw axis: check Wp/Wu)",
    2: "P21 = [A-jwI, B1; C2, D21] loses row rank on the imaginary axis "
    "(a noise/disturbance weight or plant zero on the jw axis: check Wn/Gd)",
    3: "D12 is not of full column rank (Wu must be bi-proper: nonzero high-frequency gain)",
    4: "D21 is not of full row rank (Wn must have a nonzero high-frequency gain)",
    5: "the SVD of a D12/D21 or P12/P21 block did not converge",
    6: "the X-Riccati equation has no stabilizing solution (gamma too small)",
    7: "the Y-Riccati equation has no stabilizing solution (gamma too small)",
    8: "the controller cannot be formed: Im2 + Tu*D11HAT*Ty*D22 is singular",
}


class SynthesisError(TrmsError):
    """H∞ synthesis failed; the message says why in terms of the weights."""


@dataclass(frozen=True)
class Verification:
    """Independent check of a synthesized controller.

    Attributes
    ----------
    stable : bool
        All closed-loop poles strictly in the left half plane.
    max_pole_real : float
        Largest real part of the closed-loop poles.
    norm : float
        Closed-loop H∞ norm recomputed from Fl(P, K).
    peak_w_rad_s : float
        Frequency of that peak.
    gamma : float
        The γ the synthesis reported.
    ok : bool
        stable and ``gamma_lower·(1-rtol) <= norm <= gamma·(1+rtol)``.
    """

    stable: bool
    max_pole_real: float
    norm: float
    peak_w_rad_s: float
    gamma: float
    ok: bool


@dataclass(frozen=True)
class HinfResult:
    """Outcome of :func:`hinf_synthesize`.

    Attributes
    ----------
    K : StateSpace
        Controller from the measurements y to u (positive feedback, u = K y).
    gamma : float
        Feasible γ at which K was computed.
    gamma_lower : float
        Largest γ found infeasible (0 if none was tested).
    iterations : int
        Feasibility tests performed.
    closed_loop : StateSpace
        Fl(P, K) from w to z.
    verification : Verification
    rcond : tuple of float
        slycot's reciprocal condition estimates at the final γ.
    """

    K: StateSpace
    gamma: float
    gamma_lower: float
    iterations: int
    closed_loop: StateSpace
    verification: Verification
    rcond: tuple[float, ...] = field(default=())


def _ric(H: np.ndarray) -> np.ndarray | None:
    """Stabilizing solution X of the Riccati equation of Hamiltonian H, or None.

    None when H has eigenvalues on (or numerically at) the imaginary axis, when the
    stable invariant subspace is not a graph (U11 singular) or the result is not finite.
    """
    n = H.shape[0] // 2
    try:
        T, wr, _wi, U, info = _gees(H)
    except (np.linalg.LinAlgError, ValueError):
        return None
    if info != 0:
        return None
    scale = max(1.0, float(np.max(np.abs(H))))
    if np.min(np.abs(wr)) < 1e-10 * scale:
        return None
    sel = wr < 0
    if int(np.count_nonzero(sel)) != n:
        return None
    T, U, info = _trsen(sel, T, U)
    if info != 0:
        return None
    U11, U21 = U[:n, :n], U[n:, :n]
    try:
        lu = sla.lu_factor(U11, check_finite=False)
    except (np.linalg.LinAlgError, ValueError):
        return None
    if np.min(np.abs(np.diag(lu[0]))) < 1e-12 * max(1.0, float(np.max(np.abs(lu[0])))):
        return None
    X = sla.lu_solve(lu, U21.T, trans=1, check_finite=False).T  # U21 U11^-1
    X = 0.5 * (X + X.T)
    if not np.all(np.isfinite(X)):
        return None
    return X


def _gees(H: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, int]:
    """Real Schur form T = U' H U with eigenvalues (LAPACK dgees, unsorted)."""
    res = lapack.dgees(_no_sort, H, compute_v=1, sort_t=0, overwrite_a=0)
    T, _sdim, wr, wi, U = res[0], res[1], res[2], res[3], res[4]
    return T, wr, wi, U, int(res[-1])


def _no_sort(_re: float, _im: float) -> int:  # pragma: no cover - never called (sort_t=0)
    return 0


def _trsen(sel: np.ndarray, T: np.ndarray, U: np.ndarray) -> tuple[np.ndarray, np.ndarray, int]:
    """Reorder the Schur form so the selected eigenvalues lead (LAPACK dtrsen)."""
    res = lapack.dtrsen(sel.astype(np.int32), T, U, job="N")
    return res[0], res[1], int(res[-1])


def _psd(X: np.ndarray) -> bool:
    ev = np.linalg.eigvalsh(X)
    return bool(ev[0] >= -1e-9 * max(1.0, float(np.max(np.abs(ev)))))


@dataclass(frozen=True)
class _Parts:
    """The γ-independent pieces of the two Hamiltonians (built once per plant).

    ``H(γ) = H0 − L·R(γ)⁻¹·Rr`` with ``R(γ) = R0 − γ²·E`` (E selects the w block), and
    likewise ``J(γ) = J0 − Lt·Rt(γ)⁻¹·Rrt``.
    """

    H0: np.ndarray
    L: np.ndarray
    Rr: np.ndarray
    R0: np.ndarray
    J0: np.ndarray
    Lt: np.ndarray
    Rrt: np.ndarray
    Rt0: np.ndarray
    m1: int
    p1: int
    d11_bound: float  # γ must exceed max(σ̄(U12⊥' D11), σ̄(D11 V21⊥))


def _d11_bound(D11: np.ndarray, D12: np.ndarray, D21: np.ndarray) -> float:
    """The D11 condition of the general (Glover-Doyle) case: the parts of D11 that no
    controller can touch (orthogonal to range D12 on the left, to the row space of D21 on
    the right) bound γ from below."""
    if not np.any(D11):
        return 0.0
    U = sla.null_space(D12.T)  # complement of range(D12)
    V = sla.null_space(D21)  # complement of the row space of D21
    a = float(np.linalg.norm(U.T @ D11, 2)) if U.size else 0.0
    b = float(np.linalg.norm(D11 @ V, 2)) if V.size else 0.0
    return max(a, b)


def _parts(P: StateSpace, ny: int, nu: int) -> _Parts:
    nw, nz = P.ninputs - nu, P.noutputs - ny
    A, B, C = P.A, P.B, P.C
    n = A.shape[0]
    B1, C1 = B[:, :nw], C[:nz]
    D1dot, Ddot1 = P.D[:nz, :], P.D[:, :nw]
    D11, D12, D21 = P.D[:nz, :nw], P.D[:nz, nw:], P.D[nz:, :nw]
    Z = np.zeros((n, n))
    # X: H = [A 0; -C1'C1 -A'] - [B; -C1'D1.] R^-1 [D1.'C1  B']
    # Y: J = [A' 0; -B1B1' -A] - [C'; -B1D.1'] Rt^-1 [D.1B1'  C]
    return _Parts(
        H0=np.block([[A, Z], [-C1.T @ C1, -A.T]]),
        L=np.vstack([B, -C1.T @ D1dot]),
        Rr=np.hstack([D1dot.T @ C1, B.T]),
        R0=D1dot.T @ D1dot,
        J0=np.block([[A.T, Z], [-B1 @ B1.T, -A]]),
        Lt=np.vstack([C.T, -B1 @ Ddot1.T]),
        Rrt=np.hstack([Ddot1 @ B1.T, C]),
        Rt0=Ddot1 @ Ddot1.T,
        m1=nw,
        p1=nz,
        d11_bound=_d11_bound(D11, D12, D21),
    )


def gamma_feasible(P: StateSpace, ny: int, nu: int, gamma: float) -> bool:
    """Glover-Doyle (1988) existence test of a γ-suboptimal controller, general D.

    Conditions: γ > max(σ̄(U12⊥'D11), σ̄(D11 V21⊥)); the Hamiltonians H∞ and J∞ (built
    with R = D1•'D1• − diag(γ²I, 0) and R̃ = D•1 D•1' − diag(γ²I, 0), invariant under the
    normalizations of u and y) have stabilizing Riccati solutions X, Y >= 0; and
    ρ(XY) < γ². D22 does not affect existence.
    """
    f = _coupling(P, ny, nu, gamma, None)
    return f is not None and f < 0.0


def _coupling(P: StateSpace, ny: int, nu: int, gamma: float, _p: _Parts | None) -> float | None:
    """log(ρ(XY)/γ²) if X, Y >= 0 exist at γ, else None (feasible iff the value < 0)."""
    p = _p if _p is not None else _parts(P, ny, nu)
    if gamma <= p.d11_bound:
        return None
    g2 = gamma * gamma
    R = p.R0.copy()
    R[: p.m1, : p.m1] -= g2 * np.eye(p.m1)
    try:
        Ri = np.linalg.inv(R)
    except np.linalg.LinAlgError:
        return None
    X = _ric(p.H0 - p.L @ (Ri @ p.Rr))
    if X is None or not _psd(X):
        return None
    Rt = p.Rt0.copy()
    Rt[: p.p1, : p.p1] -= g2 * np.eye(p.p1)
    try:
        Rti = np.linalg.inv(Rt)
    except np.linalg.LinAlgError:
        return None
    Y = _ric(p.J0 - p.Lt @ (Rti @ p.Rrt))
    if Y is None or not _psd(Y):
        return None
    rho = float(np.max(np.abs(np.linalg.eigvals(X @ Y))))
    return math.log(max(rho, 1e-300) / g2)


def _sb10fd(P: StateSpace, ny: int, nu: int, gamma: float):
    from slycot.exceptions import SlycotError

    n, m, p = P.nstates, P.ninputs, P.noutputs
    try:
        Ak, Bk, Ck, Dk, rcond = slycot.sb10fd(n, m, p, nu, ny, gamma, P.A, P.B, P.C, P.D)
    except SlycotError as exc:
        info = int(getattr(exc, "info", -1))
        msg = _SB10_INFO.get(
            info, f"slycot sb10fd failed (info={info}): {str(exc).splitlines()[0]}"
        )
        raise SynthesisError(f"H-infinity synthesis at gamma={gamma:.4g}: {msg}") from None
    return StateSpace.make(Ak, Bk, Ck, Dk), tuple(float(x) for x in rcond)


def _check_ranks(P: StateSpace, ny: int, nu: int) -> None:
    nw, nz = P.ninputs - nu, P.noutputs - ny
    D12 = P.D[:nz, nw:]
    D21 = P.D[nz:, :nw]
    if np.linalg.matrix_rank(D12) < nu:
        raise SynthesisError(f"H-infinity synthesis: {_SB10_INFO[3]}")
    if np.linalg.matrix_rank(D21) < ny:
        raise SynthesisError(f"H-infinity synthesis: {_SB10_INFO[4]}")
    for name, M in (("A", P.A), ("B", P.B), ("C", P.C), ("D", P.D)):
        if not np.all(np.isfinite(M)):
            raise SynthesisError(
                f"H-infinity synthesis: generalized plant matrix {name} is not finite"
            )


def _balance(P: StateSpace) -> StateSpace:
    """Diagonal similarity that balances A (I/O behaviour unchanged)."""
    if P.nstates == 0:
        return P
    _, (scale, _perm) = sla.matrix_balance(P.A, permute=False, separate=True)
    s = scale.astype(float)
    return StateSpace(
        P.A * (1.0 / s)[:, None] * s[None, :], P.B / s[:, None], P.C * s[None, :], P.D
    )


def verify_controller(
    P: StateSpace,
    K: StateSpace,
    ny: int,
    nu: int,
    gamma: float,
    gamma_lower: float = 0.0,
    rtol: float = 1e-3,
) -> tuple[Verification, StateSpace]:
    """Close the loop and check stability and the H∞ norm against γ.

    The norm is recomputed by slycot ``ab13dd`` (a separate routine from the synthesis);
    ``trms_hil.design.lti.hinf_norm`` (numpy) is its cross-check in the tests.

    Returns
    -------
    (Verification, StateSpace)
        The check and the closed loop Fl(P, K).
    """

    cl = feedback_lft(P, K, ny, nu)
    poles = np.linalg.eigvals(cl.A)
    mpr = float(np.max(poles.real))
    stable = mpr < 0.0
    if stable:
        try:
            norm, fpeak = slycot.ab13dd(
                "C",
                "I",
                "N",
                "D",
                cl.nstates,
                cl.ninputs,
                cl.noutputs,
                cl.A,
                np.eye(cl.nstates),
                cl.B,
                cl.C,
                cl.D,
                tol=1e-6,
            )
            norm, fpeak = float(norm), float(fpeak)
        except Exception:  # pragma: no cover - fall back to the numpy Hamiltonian iteration
            from trms_hil.design.lti import hinf_norm

            h = hinf_norm(cl)
            norm, fpeak = h.norm, h.peak_w_rad_s
    else:
        norm, fpeak = math.inf, 0.0
    ok = stable and norm <= gamma * (1.0 + rtol) and norm >= gamma_lower * (1.0 - rtol)
    return Verification(stable, mpr, norm, fpeak, float(gamma), bool(ok)), cl


def hinf_synthesize(
    P: StateSpace,
    ny: int,
    nu: int,
    gamma_min: float = 0.01,
    gamma_max: float = 100.0,
    rtol: float = 1e-3,
    backoff: float = 0.0,
    verify: bool = True,
) -> HinfResult:
    """γ-optimal (to ``rtol``) continuous H∞ controller for the partitioned plant ``P``.

    Parameters
    ----------
    P : StateSpace
        Generalized plant, inputs [w; u], outputs [z; y].
    ny, nu : int
        Number of measurements (last outputs) and controls (last inputs).
    gamma_min, gamma_max : float
        Bracket; ``gamma_max`` must be feasible (tested first); if γ_opt < gamma_min
        the bracket closes onto gamma_min.
    rtol : float
        Relative tolerance of the bisection (``gamma_hi / gamma_lo - 1 <= rtol``).
    backoff : float
        Compute the controller at ``gamma·(1+backoff)`` (a central controller exactly at
        γ_opt is ill-conditioned, with very fast poles); 0 for none.
    verify : bool
        Verify the controller (raise SynthesisError if the check fails).

    Returns
    -------
    HinfResult

    Raises
    ------
    SynthesisError
        Rank conditions violated, ``gamma_max`` infeasible, slycot failure or failed
        verification; the message names the cause.
    """
    if not (0 < gamma_min < gamma_max) or not math.isfinite(gamma_max):
        raise SynthesisError(
            f"H-infinity synthesis: need 0 < gamma_min < gamma_max (got {gamma_min}, {gamma_max})"
        )
    with blas_single_thread():
        _check_ranks(P, ny, nu)
        Pb = P
        parts = _parts(Pb, ny, nu)
        its = 0

        def test(g: float) -> float | None:
            """Coupling value (< 0 feasible) or None when X or Y does not exist."""
            nonlocal its
            its += 1
            return _coupling(Pb, ny, nu, g, parts)

        f_hi = test(gamma_max)
        if f_hi is None or f_hi >= 0.0:
            _sb10fd(Pb, ny, nu, gamma_max)  # raises the structural cause, if there is one
            raise SynthesisError(
                f"H-infinity synthesis: no stabilizing controller achieves gamma <= {gamma_max:g} "
                "(the weights ask for more than the plant can do: lower Wp bandwidth, raise A, "
                "or lower Wu/Wn)"
            )
        lo, hi = gamma_min, gamma_max
        lo_tested = 0.0
        f_lo: float | None = None
        prev: tuple[float, float] | None = None  # an earlier feasible (log γ, f)
        # Bisection on log γ between the bounds (gamma_min itself is never tested: if
        # it is feasible the bracket closes onto it). Where the coupling value is
        # defined at both ends, an Illinois (regula falsi) step on f = log ρ(XY)/γ²;
        # while only feasible points have a value, a safeguarded secant extrapolation
        # through the two latest of them. Same bracket guarantee, fewer tests.
        side = 0
        while hi / lo - 1.0 > rtol:
            llo, lhi = math.log(lo), math.log(hi)
            width = lhi - llo
            if f_lo is not None and f_hi is not None:
                lg = (llo * f_hi - lhi * f_lo) / (f_hi - f_lo)
                eps = 0.3 * math.log1p(rtol)
                lg = min(max(lg, llo + eps), lhi - eps)
            elif prev is not None and f_hi is not None and prev[1] != f_hi:
                lp, fp = prev
                lg = lhi - f_hi * (lhi - lp) / (f_hi - fp)
                lg = min(max(lg, llo + 0.25 * width), lhi - 0.1 * width)
            else:
                lg = 0.5 * (llo + lhi)
            g = math.exp(lg)
            f = test(g)
            if f is not None and f < 0.0:
                if f_hi is not None:
                    prev = (lhi, f_hi)
                hi, f_hi = g, f
                if side == 1 and f_lo is not None:
                    f_lo *= 0.5
                side = 1
            else:
                lo = lo_tested = g
                f_lo = f
                if side == -1 and f_hi is not None:
                    f_hi *= 0.5
                side = -1
        g_use = hi * (1.0 + backoff)
        K, rcond = _sb10fd(Pb, ny, nu, g_use)
        if verify:
            v, cl = verify_controller(P, K, ny, nu, g_use, lo_tested, rtol=max(rtol, 1e-6))
            if not v.ok:
                raise SynthesisError(
                    "H-infinity synthesis: verification failed "
                    f"(stable={v.stable}, max pole real={v.max_pole_real:.3g}, "
                    f"closed-loop norm {v.norm:.6g} vs gamma in [{lo_tested:.6g}, {g_use:.6g}])"
                )
        else:
            cl = feedback_lft(P, K, ny, nu)
            v = Verification(True, float("nan"), float("nan"), float("nan"), g_use, True)
    return HinfResult(
        K=K,
        gamma=g_use,
        gamma_lower=lo_tested,
        iterations=its,
        closed_loop=cl,
        verification=v,
        rcond=rcond,
    )
