"""Continuous H∞ output-feedback synthesis: own γ iteration, slycot controller formulas,
independent verification.

γ feasibility is decided by the Glover-Doyle (1988) conditions, evaluated here with numpy
(two Hamiltonian Riccati equations by ordered Schur form and the coupling condition
ρ(XY) < γ²). The search runs on a fixed logarithmic grid γ_k = (1 + rtol)^k and returns
the smallest feasible grid point whose lower neighbour is infeasible: the result depends
on the plant and the grid only, not on the path of the root-finder (interpolation of
the coupling value against log γ, see :func:`_search_block`), so a faster search cannot
move a shipped controller. A generalized plant that is block
diagonal up to a permutation of states, inputs and outputs (the NDI design model with
diagonal weights: one problem per axis) is split into its independent sub-problems: γ is
feasible iff it is feasible for every one, their Riccati solutions are the diagonal
blocks of the whole problem's, and the central controller is the block-diagonal
combination of the sub-problems' central controllers at the common γ (a sub-problem
that did not lead the search is shown feasible at the final γ by its verified closed
loop when its controller comes from sb10fd, see :func:`_certified`). The controller at
the final γ comes from slycot's ``sb10fd`` (which itself does not check the coupling
condition: it returns a destabilizing controller below γ_opt, so it is no feasibility test
on its own). Every controller is then verified independently on the whole closed loop
Fl(P, K): its poles must be stable and its H∞ norm, recomputed by slycot's ``ab13dd``
(Bruinsma-Steinbuch; per independent block of the closed loop, the norm being their
maximum), must lie between the infeasible and the feasible end of the bracket. BLAS is
limited to one thread (OpenBLAS threading makes a 14-state synthesis ~100x slower on
small matrices).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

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
    "components",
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
        Reciprocal condition numbers of the controller formulas at the final γ (the
        smallest over the blocks): that of I − γ⁻²·Y·X (:func:`_central`), or slycot
        ``sb10fd``'s four estimates where it computed the controller.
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
    ``H`` is overwritten.
    """
    n = H.shape[0] // 2
    scale = max(1.0, float(np.abs(H).max()))
    try:
        T, wr, _wi, U, info = _gees(H)
    except (np.linalg.LinAlgError, ValueError):
        return None
    if info != 0 or float(np.abs(wr).min()) < 1e-10 * scale:
        return None
    sel = wr < 0
    if int(np.count_nonzero(sel)) != n:
        return None
    T, U, info = _trsen(sel, T, U)
    if info != 0:
        return None
    lu, piv, info = lapack.dgetrf(U[:n, :n])
    if info != 0:
        return None
    if float(np.abs(lu.diagonal()).min()) < 1e-12 * max(1.0, float(np.abs(lu).max())):
        return None
    Xt, info = lapack.dgetrs(lu, piv, U[n:, :n].T, trans=1)  # U11' X' = U21'
    if info != 0:
        return None
    X = Xt.T
    X = 0.5 * (X + Xt)
    if not np.isfinite(X).all():
        return None
    return X


def _gees(H: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, int]:
    """Real Schur form T = U' H U with eigenvalues (LAPACK dgees, unsorted; H overwritten)."""
    res = lapack.dgees(_no_sort, H, compute_v=1, sort_t=0, overwrite_a=1)
    T, _sdim, wr, wi, U = res[0], res[1], res[2], res[3], res[4]
    return T, wr, wi, U, int(res[-1])


def _no_sort(_re: float, _im: float) -> int:  # pragma: no cover - never called (sort_t=0)
    return 0


def _trsen(sel: np.ndarray, T: np.ndarray, U: np.ndarray) -> tuple[np.ndarray, np.ndarray, int]:
    """Reorder the Schur form so the selected eigenvalues lead (LAPACK dtrsen)."""
    res = lapack.dtrsen(sel.astype(np.int32), T, U, job="N", overwrite_t=1, overwrite_q=1)
    return res[0], res[1], int(res[-1])


def _psd(X: np.ndarray) -> bool:
    ev, _v, info = lapack.dsyevd(X, compute_v=0)
    if info != 0:
        return False
    lo, hi = float(ev[0]), float(ev[-1])  # ascending: max |ev| = max(-lo, hi)
    return lo >= -1e-9 * max(1.0, -lo, hi)


@dataclass(frozen=True)
class _Parts:
    """The γ-independent pieces of the two Hamiltonians (built once per plant).

    ``H(γ) = H0 − L·R(γ)⁻¹·Rr`` with ``R(γ) = R0 − γ²·E`` (E selects the w block), and
    likewise ``J(γ) = J0 − Lt·Rt(γ)⁻¹·Rrt``. H is built on the states ``kx`` only and J
    on ``ky`` (see :func:`_reduce_pattern`); ``cx``, ``cy`` are the positions of the states in
    both within ``kx`` and ``ky``.
    """

    H0: np.ndarray
    L: np.ndarray
    Rr: np.ndarray
    R0: np.ndarray
    J0: np.ndarray
    Lt: np.ndarray
    Rrt: np.ndarray
    Rt0: np.ndarray
    Ew: np.ndarray
    Ez: np.ndarray
    kx: np.ndarray
    ky: np.ndarray
    cx: np.ndarray
    cy: np.ndarray
    d11_upper: float  # ‖D11‖_F·(1 + 1e-12) >= _d11_bound(D11, D12, D21)
    D11: np.ndarray
    D12: np.ndarray
    D21: np.ndarray

    def d11_excludes(self, gamma: float) -> bool:
        """γ <= max(σ̄(U12⊥' D11), σ̄(D11 V21⊥)) (:func:`_d11_bound`), which is evaluated
        only when γ does not exceed its upper bound ‖D11‖_F (rarely: D11 is small or zero)."""
        return gamma <= self.d11_upper and gamma <= _d11_bound(self.D11, self.D12, self.D21)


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


def _reduce_pattern(nz: np.ndarray, onz: np.ndarray, neg: np.ndarray) -> np.ndarray:
    """States the Riccati solution needs (the others are exact zero rows and columns).

    A state j is dropped when it drives no other kept state (column j of A zero off the
    diagonal), does not reach the outputs of the equation (``out[:, j] = 0``: C1 for X)
    and is stable on its own (A[j, j] < 0). Then X[j, :] = 0 solves the Riccati equation
    and keeps its closed loop stable (block triangular, eigenvalue A[j, j]), so it is the
    stabilizing solution. Repeated until no state drops. ``nz``, ``onz``, ``neg``: the
    patterns A != 0, out != 0, diag(A) < 0; for Y pass those of A' and B1'. In the
    model-matching plant this drops the Wn states from X and the Wu states from Y.
    """
    off = nz.copy()
    np.fill_diagonal(off, False)
    candidate = ~np.any(onz, axis=0) & neg
    keep = np.ones(nz.shape[0], dtype=bool)
    while True:
        drop = keep & candidate & ~off[keep].any(axis=0)
        if not drop.any():
            return np.flatnonzero(keep)
        keep &= ~drop


def _structure(A: np.ndarray, B1: np.ndarray, C1: np.ndarray, m: int, p: int) -> tuple[Any, ...]:
    """(kx, ky, cx, cy, Ew, Ez) of :class:`_Parts`: they depend on the sparsity pattern of
    A, B1, C1 and the sizes only (cached per pattern; the arrays are read-only)."""
    nz, bnz, cnz, neg = A != 0, B1 != 0, C1 != 0, np.diagonal(A) < 0
    key = b"s%d,%d,%d,%d:" % (*B1.shape, m, p) + b"".join(
        np.packbits(k).tobytes() for k in (nz, bnz, cnz, neg)
    )
    return _pattern_cached(key, lambda: _structure_pattern(nz, bnz, cnz, neg, m, p))


def _structure_pattern(
    nz: np.ndarray, bnz: np.ndarray, cnz: np.ndarray, neg: np.ndarray, m: int, p: int
) -> tuple[Any, ...]:
    kx = _reduce_pattern(nz, cnz, neg)  # X: A, C1
    ky = _reduce_pattern(nz.T, bnz.T, neg)  # Y: A', B1'
    common = np.intersect1d(kx, ky)
    nw, nzo = bnz.shape[1], cnz.shape[0]
    Ew = np.zeros((m, m))
    Ew[:nw, :nw] = np.eye(nw)
    Ez = np.zeros((p, p))
    Ez[:nzo, :nzo] = np.eye(nzo)
    cx, cy = np.searchsorted(kx, common), np.searchsorted(ky, common)
    out = (kx, ky, cx, cy, Ew, Ez)
    for a in out:
        a.flags.writeable = False
    return out


def _parts(P: StateSpace, ny: int, nu: int) -> _Parts:
    nw, nz = P.ninputs - nu, P.noutputs - ny
    A, B, C, D = P.A, P.B, P.C, P.D
    B1, C1 = B[:, :nw], C[:nz]
    D1dot, Ddot1 = D[:nz, :], D[:, :nw]
    D11, D12, D21 = D[:nz, :nw], D[:nz, nw:], D[nz:, :nw]
    kx, ky, cx, cy, Ew, Ez = _structure(A, B1, C1, P.ninputs, P.noutputs)
    # X: H = [A 0; -C1'C1 -A'] - [B; -C1'D1.] R^-1 [D1.'C1  B']   (states kx)
    Ax, Bx, C1x = A[np.ix_(kx, kx)], B[kx], C1[:, kx]  # (layouts: see _sub)
    nx = kx.size
    H0 = np.zeros((2 * nx, 2 * nx))
    H0[:nx, :nx] = Ax
    H0[nx:, :nx] = -C1x.T @ C1x
    H0[nx:, nx:] = -Ax.T
    # Y: J = [A' 0; -B1B1' -A] - [C'; -B1D.1'] Rt^-1 [D.1B1'  C]   (states ky)
    Ay, B1y, Cy = A[np.ix_(ky, ky)], B1[ky], C[:, ky]
    nyy = ky.size
    J0 = np.zeros((2 * nyy, 2 * nyy))
    J0[:nyy, :nyy] = Ay.T
    J0[nyy:, :nyy] = -B1y @ B1y.T
    J0[nyy:, nyy:] = -Ay
    return _Parts(
        H0=H0,
        L=np.vstack([Bx, -C1x.T @ D1dot]),
        Rr=np.hstack([D1dot.T @ C1x, Bx.T]),
        R0=D1dot.T @ D1dot,
        J0=J0,
        Lt=np.vstack([Cy.T, -B1y @ Ddot1.T]),
        Rrt=np.hstack([Ddot1 @ B1y.T, Cy]),
        Rt0=Ddot1 @ Ddot1.T,
        Ew=Ew,
        Ez=Ez,
        kx=kx,
        ky=ky,
        cx=cx,
        cy=cy,
        d11_upper=math.sqrt(float(np.sum(D11 * D11))) * (1.0 + 1e-12),
        D11=D11,
        D12=D12,
        D21=D21,
    )


_PATTERNS: dict[bytes, Any] = {}  # structural results by sparsity pattern (bounded)


def _pattern_cached(key: bytes, compute: Any) -> Any:
    """``compute()`` once per pattern ``key`` (the result depends on the pattern only)."""
    hit = _PATTERNS.get(key)
    if hit is None:
        if len(_PATTERNS) > 256:
            _PATTERNS.clear()
        hit = _PATTERNS[key] = compute()
    return hit


def components(sys: StateSpace) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Independent subsystems of ``sys``: (state, input, output) index arrays of each.

    The connected components of the graph whose nodes are the states, inputs and outputs
    and whose edges are the nonzero entries of A (state-state), B (state-input), C
    (output-state) and D (output-input). After permuting states, inputs and outputs by
    component, every matrix is block diagonal, exactly (zeros are tested as zeros).
    Components are ordered by their smallest node (states first, then inputs, outputs).
    """
    key, masks = _pattern_key(sys)
    n, m, p = sys.nstates, sys.ninputs, sys.noutputs
    return _pattern_cached(b"c" + key, lambda: _components(n, m, p, *masks))


def _pattern_key(sys: StateSpace) -> tuple[bytes, tuple[np.ndarray, ...]]:
    """The sparsity pattern of a system as a dict key, and its masks (A, B, C, D != 0)."""
    masks = (sys.A != 0, sys.B != 0, sys.C != 0, sys.D != 0)
    key = b"%d,%d,%d:" % (sys.nstates, sys.ninputs, sys.noutputs)
    return key + b"".join(np.packbits(k).tobytes() for k in masks), masks


def _components(
    n: int, m: int, p: int, A: np.ndarray, B: np.ndarray, C: np.ndarray, D: np.ndarray
) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    N = n + m + p
    M = np.zeros((N, N), dtype=bool)
    M[:n, :n] = A
    M[:n, n : n + m] = B
    M[n + m :, :n] = C
    M[n + m :, n : n + m] = D
    M |= M.T
    M[np.diag_indices(N)] = True
    seen = np.zeros(N, dtype=bool)
    out = []
    for start in range(N):
        if seen[start]:
            continue
        comp = M[start].copy()
        while True:  # grow the component by its neighbours until it stops growing
            grown = M[comp].any(axis=0)
            if np.array_equal(grown, comp):
                break
            comp = grown
        seen |= comp
        idx = np.flatnonzero(comp)
        out.append((idx[idx < n], idx[(idx >= n) & (idx < n + m)] - n, idx[idx >= n + m] - (n + m)))
    return out


def _sub(sys: StateSpace, xs: np.ndarray, ins: np.ndarray, outs: np.ndarray) -> StateSpace:
    """The subsystem on states ``xs``, inputs ``ins``, outputs ``outs``."""
    # (this indexing, not take(): its results are F-ordered, which fixes the BLAS paths of
    # the products formed from them, so the bits of X, Y and the central controller)
    return StateSpace(sys.A[xs][:, xs], sys.B[xs][:, ins], sys.C[outs][:, xs], sys.D[outs][:, ins])


@dataclass(frozen=True)
class _Block:
    """One independent sub-problem of a generalized plant.

    ``x``, ``inp``, ``out``: its states, inputs (w before u, as in the whole plant) and
    outputs (z before y); ``P`` the sub-plant, ``ny``, ``nu`` its measurements and
    controls, ``parts`` its Hamiltonian pieces.
    """

    x: np.ndarray
    inp: np.ndarray
    out: np.ndarray
    P: StateSpace
    ny: int
    nu: int
    parts: _Parts
    yi: np.ndarray | None = None  # its measurements among the whole plant's y
    ui: np.ndarray | None = None  # its controls among the whole plant's u


def _blocks(P: StateSpace, ny: int, nu: int) -> list[_Block]:
    """Split the H∞ problem into independent sub-problems (one block if it does not split).

    A split is used only when every component has states, exogenous inputs, controls,
    errors and measurements; otherwise the whole plant is one block.
    """
    if P.nstates > 0:
        key, _masks = _pattern_key(P)
        plan = _pattern_cached(b"b%d,%d;" % (ny, nu) + key, lambda: _split_plan(P, ny, nu))
    else:
        plan = _split_plan(P, ny, nu)
    blocks = []
    for xs, ins, outs, bny, bnu, yi, ui in plan:
        sub = P if len(plan) == 1 else _sub(P, xs, ins, outs)
        blocks.append(_Block(xs, ins, outs, sub, bny, bnu, _parts(sub, bny, bnu), yi, ui))
    return blocks


def _split_plan(P: StateSpace, ny: int, nu: int) -> list[tuple[Any, ...]]:
    """The blocks of :func:`_blocks` as index arrays (they depend on the pattern only)."""
    nw, nz = P.ninputs - nu, P.noutputs - ny
    whole = [(np.arange(P.nstates), np.arange(P.ninputs), np.arange(P.noutputs))]
    comps = components(P) if P.nstates > 0 else whole
    if len(comps) > 1:
        for xs, ins, outs in comps:
            if not (
                xs.size
                and np.any(ins < nw)
                and np.any(ins >= nw)
                and np.any(outs < nz)
                and np.any(outs >= nz)
            ):
                comps = whole
                break
    plan = []
    for xs, ins, outs in comps:
        bny, bnu = int(np.count_nonzero(outs >= nz)), int(np.count_nonzero(ins >= nw))
        plan.append((xs, ins, outs, bny, bnu, outs[outs >= nz] - nz, ins[ins >= nw] - nw))
    return plan


def gamma_feasible(P: StateSpace, ny: int, nu: int, gamma: float) -> bool:
    """Glover-Doyle (1988) existence test of a γ-suboptimal controller, general D.

    Conditions: γ > max(σ̄(U12⊥'D11), σ̄(D11 V21⊥)); the Hamiltonians H∞ and J∞ (built
    with R = D1•'D1• − diag(γ²I, 0) and R̃ = D•1 D•1' − diag(γ²I, 0), invariant under the
    normalizations of u and y) have stabilizing Riccati solutions X, Y >= 0; and
    ρ(XY) < γ². D22 does not affect existence. Evaluated on the whole plant (no split).
    """
    f = _coupling(_parts(P, ny, nu), gamma)
    return f is not None and f < 0.0


def _riccati(H0: np.ndarray, L: np.ndarray, R: np.ndarray, Rr: np.ndarray) -> np.ndarray | None:
    """The stabilizing solution >= 0 of the Hamiltonian ``H0 − L·R⁻¹·Rr``, or None."""
    _lu, _piv, RiRr, info = lapack.dgesv(R, Rr)
    if info != 0:
        return None
    X = _ric(H0 - L @ RiRr)
    return X if X is not None and _psd(X) else None


def _solve(p: _Parts, gamma: float) -> tuple[float | None, np.ndarray | None, np.ndarray | None]:
    """(log(ρ(XY)/γ²), X, Y) at γ on the reduced states (``p.kx``, ``p.ky``); the value
    is None when X or Y >= 0 does not exist (then X, Y may be None too).

    Feasible iff the value is < 0. X and Y are zero outside their states, so the nonzero
    eigenvalues of XY are those of the product of their blocks on the common states.
    """
    if p.d11_excludes(gamma):
        return None, None, None
    g2 = gamma * gamma
    X = _riccati(p.H0, p.L, p.R0 - g2 * p.Ew, p.Rr)
    if X is None:
        return None, None, None
    Y = _riccati(p.J0, p.Lt, p.Rt0 - g2 * p.Ez, p.Rrt)
    if Y is None:
        return None, X, None
    XY = X[p.cx][:, p.cx] @ Y[p.cy][:, p.cy]
    if XY.size == 0:
        return math.log(1e-300 / g2), X, Y
    wr, wi, _vl, _vr, info = lapack.dgeev(XY, compute_vl=0, compute_vr=0)
    if info != 0:
        return None, X, Y
    rho = float(np.sqrt(wr * wr + wi * wi).max())
    return math.log(max(rho, 1e-300) / g2), X, Y


def _coupling(p: _Parts, gamma: float) -> float | None:
    """log(ρ(XY)/γ²) if X, Y >= 0 exist at γ, else None (feasible iff the value < 0)."""
    return _solve(p, gamma)[0]


def _central(
    P: StateSpace, ny: int, nu: int, gamma: float, p: _Parts, X: np.ndarray, Y: np.ndarray
) -> tuple[StateSpace, tuple[float, ...]] | None:
    """The central controller at γ from the stabilizing X, Y (Glover-Doyle 1988; Zhou,
    Doyle, Glover 1996, Sec. 17.1, the case D11 = 0, D22 = 0, without the orthogonality
    assumptions D12'C1 = 0, B1 D21' = 0), or None if D11 or D22 is not zero.

        F = −R1⁻¹ (B2'X + D12'C1),   L = −(Y C2' + B1 D21') R2⁻¹,   R1 = D12'D12, R2 = D21 D21'
        Z = (I − γ⁻² Y X)⁻¹
        K = [A + γ⁻² B1 B1' X + B2 F + Z L (C2 + γ⁻² D21 B1' X) | −Z L ; F | 0]

    (positive feedback u = K y). X, Y come from the feasibility test at γ (reduced
    states, zero elsewhere). The returned condition number is LAPACK's estimate of the
    reciprocal 1-norm condition number of I − γ⁻² Y X (small near γ_opt).
    """
    nw, nz = P.ninputs - nu, P.noutputs - ny
    D = P.D
    if np.any(D[:nz, :nw]) or np.any(D[nz:, nw:]):
        return None
    n = P.nstates
    Xf = np.zeros((n, n))
    Xf[p.kx[:, None], p.kx] = X
    Yf = np.zeros((n, n))
    Yf[p.ky[:, None], p.ky] = Y
    A, B, C = P.A, P.B, P.C
    B1, B2, C1, C2 = B[:, :nw], B[:, nw:], C[:nz], C[nz:]
    D12, D21 = D[:nz, nw:], D[nz:, :nw]
    g2i = 1.0 / (gamma * gamma)
    M = np.eye(n) - g2i * (Yf @ Xf)
    _lu, _piv, F, info1 = lapack.dgesv(D12.T @ D12, B2.T @ Xf + D12.T @ C1)
    _lu, _piv, Lt, info2 = lapack.dgesv(D21 @ D21.T, C2 @ Yf + D21 @ B1.T)
    lu, _piv, ZL, info3 = lapack.dgesv(M, -Lt.T)
    if info1 or info2 or info3:
        return None
    F = -F
    B1X = B1.T @ Xf
    Ak = A + g2i * (B1 @ B1X) + B2 @ F + ZL @ (C2 + g2i * (D21 @ B1X))
    if not (np.isfinite(Ak).all() and np.isfinite(ZL).all() and np.isfinite(F).all()):
        return None
    rc, _info = lapack.dgecon(lu, float(np.abs(M).sum(axis=0).max()), norm="1")
    return StateSpace(Ak, -ZL, F, np.zeros((nu, ny))), (float(rc),)


def _central_applies(b: _Block) -> bool:
    """:func:`_central` gives this block's controller (D11 = 0 and D22 = 0), else sb10fd."""
    nw, nz = b.P.ninputs - b.nu, b.P.noutputs - b.ny
    D = b.P.D
    return not (np.any(D[:nz, :nw]) or np.any(D[nz:, nw:]))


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


def _controller(
    P: StateSpace,
    blocks: list[_Block],
    ny: int,
    nu: int,
    gamma: float,
    sols: dict[int, tuple[float, np.ndarray, np.ndarray]],
) -> tuple[StateSpace, tuple[float, ...]]:
    """The central controller at γ, per block, combined block-diagonally (states in
    block order, inputs and outputs back at the whole plant's y and u positions).

    Each block's controller comes from :func:`_central` with the X, Y of its feasibility
    test at γ (``sols[i] = (γ, X, Y)``, solved again if the block was last tested at
    another γ); slycot's ``sb10fd`` when D11 or D22 is not zero. The condition numbers
    are the smallest over the blocks.
    """
    nw, nz = P.ninputs - nu, P.noutputs - ny
    parts = []
    for i, b in enumerate(blocks):
        if not _central_applies(b):
            parts.append((b, *_sb10fd(b.P, b.ny, b.nu, gamma)))
            continue
        sol = sols.get(i)
        if sol is None or sol[0] != gamma:
            f, X, Y = _solve(b.parts, gamma)
            sol = (gamma, X, Y) if _feasible(f) and X is not None and Y is not None else None
        res = None if sol is None else _central(b.P, b.ny, b.nu, gamma, b.parts, sol[1], sol[2])
        if res is None:
            res = _sb10fd(b.P, b.ny, b.nu, gamma)
        parts.append((b, *res))
    if len(parts) == 1:
        return parts[0][1], parts[0][2]
    nk = sum(K.nstates for _b, K, _r in parts)
    Ak, Bk = np.zeros((nk, nk)), np.zeros((nk, ny))
    Ck, Dk = np.zeros((nu, nk)), np.zeros((nu, ny))
    off = 0
    for b, K, _r in parts:
        yi = b.out[b.out >= nz] - nz if b.yi is None else b.yi
        ui = b.inp[b.inp >= nw] - nw if b.ui is None else b.ui
        s = slice(off, off + K.nstates)
        Ak[s, s] = K.A
        Bk[s, yi] = K.B
        Ck[ui, s] = K.C
        Dk[ui[:, None], yi] = K.D
        off += K.nstates
    m = min(len(r) for _b, _K, r in parts)
    rcond = tuple(float(min(r[i] for _b, _K, r in parts)) for i in range(m))
    return StateSpace(Ak, Bk, Ck, Dk), rcond


def _rank(M: np.ndarray) -> int:
    """``numpy.linalg.matrix_rank(M)`` (same singular values, same tolerance), without
    its argument handling."""
    if M.size == 0:
        return 0
    sv = np.linalg.svd(M, compute_uv=False)
    return int(np.count_nonzero(sv > sv.max() * max(M.shape) * np.finfo(float).eps))


def _check_ranks(P: StateSpace, ny: int, nu: int) -> None:
    nw, nz = P.ninputs - nu, P.noutputs - ny
    D12 = P.D[:nz, nw:]
    D21 = P.D[nz:, :nw]
    if _rank(D12) < nu:
        raise SynthesisError(f"H-infinity synthesis: {_SB10_INFO[3]}")
    if _rank(D21) < ny:
        raise SynthesisError(f"H-infinity synthesis: {_SB10_INFO[4]}")
    for name, M in (("A", P.A), ("B", P.B), ("C", P.C), ("D", P.D)):
        if not np.isfinite(M).all():
            raise SynthesisError(
                f"H-infinity synthesis: generalized plant matrix {name} is not finite"
            )


_AB13DD_TOL = 1e-6  # the norm's accuracy (relative)
_BOUND_TOL = 1e-3  # ab13dd's tolerance where only an upper bound below the maximum is needed


def _ab13dd(sys: StateSpace, tol: float = _AB13DD_TOL) -> tuple[float, float]:
    n = sys.nstates
    norm, fpeak = slycot.ab13dd(
        "C", "I", "N", "D", n, sys.ninputs, sys.noutputs,
        sys.A, np.eye(n), sys.B, sys.C, sys.D, tol=tol,
    )  # fmt: skip
    return float(norm), float(fpeak)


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

    The closed loop Fl(P, K) is formed from the whole plant and controller; its poles and
    its norm are computed per independent block of it (:func:`components`: the poles are
    the union, the norm the maximum), the norm by slycot ``ab13dd`` (a separate routine
    from the synthesis; see :func:`_max_norm` for how the blocks below the largest are
    bounded); ``trms_hil.design.lti.hinf_norm`` (numpy) is its cross-check in the tests.

    Returns
    -------
    (Verification, StateSpace)
        The check and the closed loop Fl(P, K).
    """

    v, cl, _comps, _bounds = _verify(P, K, ny, nu, gamma, gamma_lower, rtol)
    return v, cl


def _verify(
    P: StateSpace,
    K: StateSpace,
    ny: int,
    nu: int,
    gamma: float,
    gamma_lower: float,
    rtol: float,
    first: np.ndarray | None = None,
) -> tuple[Verification, StateSpace, list[Any], list[float] | None]:
    """:func:`verify_controller`, and the closed loop's blocks (:func:`components`) with
    an upper bound of each one's H∞ norm (None when the loop is not stable). ``first``:
    plant states whose closed-loop blocks are likely to hold the norm (those of the block
    that set γ), visited first by :func:`_max_norm`."""
    cl = feedback_lft(P, K, ny, nu)
    comps = components(cl) if cl.nstates else []
    mpr = -math.inf
    subs = []
    for xs, ins, outs in comps:
        sub = cl if len(comps) == 1 else _sub(cl, xs, ins, outs)
        subs.append(sub)
        if xs.size:
            mpr = max(mpr, float(np.linalg.eigvals(sub.A).real.max()))
    stable = mpr < 0.0
    bounds: list[float] | None = None
    if stable:
        bounds = []
        order = None
        if first is not None and len(comps) > 1:
            mark = np.zeros(cl.nstates, dtype=bool)
            mark[first] = True
            lead = [bool(mark.take(xs).any()) for xs, _i, _o in comps]
            order = sorted(range(len(comps)), key=lambda j: not lead[j])
        norm, fpeak = _max_norm(subs, bounds, order)
    else:
        norm, fpeak = math.inf, 0.0
    ok = stable and norm <= gamma * (1.0 + rtol) and norm >= gamma_lower * (1.0 - rtol)
    return Verification(stable, mpr, norm, fpeak, float(gamma), bool(ok)), cl, comps, bounds


def _norm_of(sub: StateSpace) -> tuple[float, float]:
    """(H∞ norm, peak frequency) of one stable block: slycot ``ab13dd`` to ``_AB13DD_TOL``."""
    if sub.nstates == 0:
        return float(np.linalg.norm(sub.D, 2)), math.inf
    try:
        return _ab13dd(sub)
    except Exception:  # pragma: no cover - fall back to the numpy iteration
        from trms_hil.design.lti import hinf_norm

        h = hinf_norm(sub)
        return h.norm, h.peak_w_rad_s


def _max_norm(
    subs: list[StateSpace], bounds: list[float] | None = None, order: list[int] | None = None
) -> tuple[float, float]:
    """The largest H∞ norm of the stable blocks and its peak frequency: the same values as
    ``ab13dd`` to ``_AB13DD_TOL`` on every block, the maximum taken in block order.

    Only the blocks that can hold the maximum get that accuracy. The blocks are visited
    in ``order`` if given, else by decreasing DC gain (Frobenius; a guess of the order of
    their norms); the first gets the full accuracy; each further one first gets
    ``ab13dd`` to ``_BOUND_TOL`` (Bruinsma-Steinbuch stops at a lower bound g with no
    imaginary-axis Hamiltonian eigenvalue at (1 + tol)·g, so the norm is at most
    (1 + tol)·g), and when that bound is below the
    largest full-accuracy norm so far (with a 1e-3 margin) the block cannot hold the
    maximum (its full-accuracy value, a lower bound of its norm, is below it too) and is
    done; otherwise it gets the full accuracy as well. In a split design the axis that
    did not set γ is far below it and costs about half an ``ab13dd``. ``bounds``, if
    given, receives an upper bound of every block's norm (block order).
    """
    if order is not None:
        live = [(i, subs[i]) for i in order if subs[i].ninputs and subs[i].noutputs]
    else:
        live = [(i, s) for i, s in enumerate(subs) if s.ninputs and s.noutputs]
        if len(live) > 1:
            live.sort(key=lambda it: -_dc_gain(it[1]))
    exact: list[tuple[float, int, float]] = []  # (norm, -block index, peak frequency)
    upper = [0.0] * len(subs)  # blocks without inputs or outputs: norm 0
    best = 0.0
    for rank, (i, sub) in enumerate(live):
        if rank and sub.nstates and best > 0.0:
            bound = _ab13dd_bound(sub)
            if bound is not None and bound * (1.0 + _BOUND_TOL) < best * (1.0 - 1e-3):
                upper[i] = bound * (1.0 + _BOUND_TOL)
                continue
        nb, fb = _norm_of(sub)
        exact.append((nb, -i, fb))
        upper[i] = nb * (1.0 + _AB13DD_TOL) if sub.nstates else nb
        best = max(best, nb)
    if bounds is not None:
        bounds[:] = upper
    nb, _i, fb = max(exact, key=lambda e: (e[0], e[1]), default=(0.0, 0, 0.0))
    return (nb, fb) if nb > 0.0 else (0.0, 0.0)  # ties: the first block in block order


def _dc_gain(sub: StateSpace) -> float:
    """Frobenius norm of the DC gain of a stable block (an ordering guess only)."""
    g = sub.D
    if sub.nstates:
        _lu, _piv, x, info = lapack.dgesv(sub.A, sub.B)
        if info != 0:
            return 0.0
        g = g - sub.C @ x
    v = float(np.sum(g * g))
    return v if math.isfinite(v) else 0.0


def _ab13dd_bound(sub: StateSpace) -> float | None:
    """ab13dd's norm to ``_BOUND_TOL`` (None if it fails)."""
    try:
        return _ab13dd(sub, _BOUND_TOL)[0]
    except Exception:
        return None


def _certified(
    pending: list[int],
    blocks: list[_Block],
    P: StateSpace,
    comps: list[Any],
    bounds: list[float] | None,
    gamma: float,
) -> bool:
    """Every pending block is feasible at γ by construction: its closed loop (the
    closed-loop blocks on its plant states) is stable, which the verification found, and
    its H∞ norm is bounded below γ·(1 − 1e-2): a stabilizing controller with
    ‖Fl(P_i, K_i)‖∞ < γ exists, which is what the Glover-Doyle test at γ decides. So its
    Riccati test at γ, the last test of the search, is not run; the axis that did not
    set γ of a split design is far below it."""
    if bounds is None:
        return False
    n = P.nstates
    owner = np.empty(n, dtype=np.intp)
    for i, b in enumerate(blocks):
        owner[b.x] = i
    limit = gamma * (1.0 - 1e-2)
    seen = set()
    for (xs, _ins, _outs), ub in zip(comps, bounds, strict=True):
        px = xs[xs < n]
        if px.size == 0:
            continue
        mine = owner.take(px)
        i = int(mine[0])
        if not (mine == i).all():
            return False  # a closed-loop block over several plant blocks: no per-block bound
        if i in pending:
            if not ub < limit:
                return False
            seen.add(i)
    return len(seen) == len(pending)


def _feasible(f: float | None) -> bool:
    return f is not None and f < 0.0


def _gamma_search(
    blocks: list[_Block],
    gamma_min: float,
    gamma_max: float,
    rtol: float,
    defer: frozenset[int] = frozenset(),
) -> tuple[float, float, int, dict[int, tuple[float, np.ndarray, np.ndarray]], list[int]] | None:
    """The smallest feasible γ of the grid (see :func:`hinf_synthesize`), or None if
    ``gamma_max`` is infeasible.

    Returns (γ, γ_lower, tests, solutions, pending): γ_lower the infeasible grid point
    below γ (0 if none was tested), ``solutions[i] = (γ_i, X, Y)`` of block i at the last
    γ_i it was found feasible, ``pending`` the blocks of ``defer`` whose test at γ was
    left to the caller (γ is the answer if they are feasible there; else the search
    must run again without ``defer``).

    γ is feasible iff it is for every block. The first test is the bracket's midpoint on
    log γ (when feasible, ``gamma_max`` is too: feasibility is monotone in γ, and it is
    not tested), every block evaluated. Then one block leads: the search runs on it
    alone, and the others are checked only at the γ it returns (where their X, Y are
    needed for the controller anyway; those in ``defer``, whose controller comes from
    sb10fd, are left to the verification, :func:`_certified`). If one of them fails
    there, that γ is a lower
    bound for all and the search goes on above it with that block leading. A block found
    feasible at a γ that is infeasible for another one is feasible at every γ the search
    can still return and is not tested again.
    """
    step = math.log1p(rtol)
    k_lo = math.floor(math.log(gamma_min) / step)  # at or below gamma_min: not tested
    k_hi = math.ceil(math.log(gamma_max) / step)  # the point gamma_max itself

    def grid(k: int) -> float:
        return gamma_max if k >= k_hi else math.exp(k * step)

    sols: dict[int, tuple[float, np.ndarray, np.ndarray]] = {}

    def solve(i: int, k: int) -> float | None:
        g = grid(k)
        f, X, Y = _solve(blocks[i].parts, g)
        if _feasible(f) and X is not None and Y is not None:
            sols[i] = (g, X, Y)
        return f

    nb = len(blocks)
    its = 0
    lo_k, hi_k, lo_tested = k_lo, k_hi, False
    lo_vals: dict[int, float | None] = {}
    hi_vals: dict[int, float | None] = {}
    k_mid = (k_lo + k_hi) // 2
    if k_hi - k_lo > 2:
        its += 1
        fs = {i: solve(i, k_mid) for i in range(nb)}
        if all(_feasible(f) for f in fs.values()):
            hi_k, hi_vals = k_mid, fs
        else:
            lo_k, lo_tested, lo_vals = k_mid, True, fs
    if hi_k == k_hi:
        its += 1
        hi_vals = {i: solve(i, k_hi) for i in range(nb)}
        if not all(_feasible(f) for f in hi_vals.values()):
            return None
    k_all = hi_k  # feasible for every block
    undecided = [i for i in range(nb) if not _feasible(lo_vals.get(i))]

    def badness(i: int) -> float:
        f = lo_vals[i] if lo_vals else hi_vals[i]
        return math.inf if f is None else f

    lead = max(undecided, key=badness)
    while True:
        lo_k, hi_k, lo_tested, n = _search_block(
            lambda k, i=lead: solve(i, k), grid, lo_k, hi_k, k_lo, lo_tested,
            lo_vals.get(lead), hi_vals[lead], gamma_min, step,
        )  # fmt: skip
        its += n
        failing, pending = [], []
        for i in undecided:
            if i != lead and not (i in sols and sols[i][0] == grid(hi_k)):
                if i in defer:
                    pending.append(i)
                    continue
                f = solve(i, hi_k)
                if not _feasible(f):
                    failing.append((i, f))
        if not failing:
            break
        for i in pending:  # the search goes on: they are tested as the others
            f = solve(i, hi_k)
            if not _feasible(f):
                failing.append((i, f))
        defer, pending = frozenset(), []
        # hi_k is infeasible for all: go on above it with a failing block leading
        lo_k, lo_tested = hi_k, True
        lo_vals = dict(failing)
        undecided = [i for i, _f in failing]
        lead = max(undecided, key=badness)
        hi_k = k_all
    return grid(hi_k), (grid(lo_k) if lo_tested else 0.0), its, sols, pending


def _search_block(
    solve: Any,
    grid: Any,
    lo_k: int,
    hi_k: int,
    k_lo: int,
    lo_tested: bool,
    f_lo: float | None,
    f_hi: float | None,
    gamma_min: float,
    step: float,
) -> tuple[int, int, bool, int]:
    """Shrink (lo_k, hi_k) to neighbours on one block; returns (lo_k, hi_k, lo_tested,
    tests). ``hi_k`` is feasible (coupling value ``f_hi``), ``lo_k`` infeasible or the
    untested ``k_lo``; every proposal is a grid index strictly inside.

    The estimate works on the coupling value f = log(ρ(XY)/γ²) against u = log γ: f is
    smooth and decreasing through γ_opt where the coupling condition decides (ρ stays
    finite there), and for large γ, where X and Y tend to their H2 values, it is a line
    of slope −2. Where both ends have a value: inverse quadratic interpolation through
    the three latest values when it lands inside the bracket, else regula falsi
    (Illinois). While only the feasible side has values: a secant through the two
    latest on h = γ²/ρ(XY) − 1 = exp(−f) − 1 against γ, nearly linear where ρ has a pole
    just below (X or Y blowing up where they cease to exist: then the edge is theirs
    and f does not cross 0 there); with a single value and the infeasible end untested,
    the line of slope −2 through it; bisection on u otherwise, and when that secant
    leaves the bracket while the tested infeasible end has no value (X or Y does not
    exist there). An estimate from the feasible side only is otherwise kept at least
    5 % of the bracket away from its infeasible end. Only the number of tests depends on
    these estimates, not the grid point returned.
    """
    its = 0
    prev: tuple[float, float] | None = None  # an earlier feasible (γ, f)
    side = 0
    u_min = math.log(gamma_min)
    pts: list[tuple[float, float]] = []
    if f_lo is not None and lo_tested:
        pts.append((lo_k * step, f_lo))
    if f_hi is not None:
        pts.append((math.log(grid(hi_k)), f_hi))
    while hi_k - lo_k > 1:
        ulo = u_min if lo_k == k_lo else lo_k * step
        uhi = math.log(grid(hi_k))
        if f_lo is not None and f_hi is not None:
            u = (ulo * f_hi - uhi * f_lo) / (f_hi - f_lo)
            if len(pts) >= 3:
                (u0, f0), (u1, f1), (u2, f2) = pts[-3:]
                if f0 != f1 and f1 != f2 and f0 != f2:
                    q = (
                        u0 * f1 * f2 / ((f0 - f1) * (f0 - f2))
                        + u1 * f0 * f2 / ((f1 - f0) * (f1 - f2))
                        + u2 * f0 * f1 / ((f2 - f0) * (f2 - f1))
                    )
                    if ulo < q < uhi:
                        u = q
        elif f_hi is not None and prev is not None and prev[1] != f_hi:
            # secant on h = γ²/ρ(XY) − 1 = exp(−f) − 1 against γ: nearly linear where ρ
            # has a pole just below (X or Y blowing up at the edge of their existence)
            glo, ghi, (gp, fp) = math.exp(ulo), math.exp(uhi), prev
            h_hi, h_p = math.expm1(-f_hi), math.expm1(-fp)
            g = ghi - h_hi * (ghi - gp) / (h_hi - h_p)
            if lo_tested and f_lo is None:  # X or Y does not exist at lo
                u = math.log(g) if glo < g < ghi else 0.5 * (ulo + uhi)
            else:
                u = math.log(max(g, glo + 0.05 * (ghi - glo)))  # not to the far end
        elif lo_tested and f_lo is None:
            u = 0.5 * (ulo + uhi)
        elif f_hi is not None and not lo_tested:
            u = max(uhi + 0.5 * f_hi, ulo + 0.05 * (uhi - ulo))  # the line of slope −2
        else:
            u = 0.5 * (ulo + uhi)
        k = min(max(round(u / step), lo_k + 1), hi_k - 1)
        its += 1
        f = solve(k)
        if f is not None:
            pts.append((k * step, f))
        if _feasible(f):
            if f_hi is not None:
                prev = (math.exp(uhi), f_hi)
            hi_k, f_hi = k, f
            if side == 1 and f_lo is not None:
                f_lo *= 0.5  # Illinois: halve the value kept twice
            side = 1
        else:
            lo_k, lo_tested, f_lo = k, True, f
            if side == -1 and f_hi is not None:
                f_hi *= 0.5
            side = -1
    return lo_k, hi_k, lo_tested, its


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
        the search closes onto the lowest grid point above gamma_min.
    rtol : float
        Grid ratio of the search: γ is the smallest feasible point of the grid
        ``(1 + rtol)^k`` strictly between ``gamma_min`` and ``gamma_max`` (or
        ``gamma_max`` itself), and the grid point below it is infeasible, so
        ``gamma / gamma_lower = 1 + rtol``.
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
    if not (0 < gamma_min < gamma_max) or not math.isfinite(gamma_max) or not rtol > 0:
        raise SynthesisError(
            "H-infinity synthesis: need 0 < gamma_min < gamma_max and rtol > 0 "
            f"(got {gamma_min}, {gamma_max}, {rtol})"
        )
    with blas_single_thread():
        _check_ranks(P, ny, nu)
        blocks = _blocks(P, ny, nu)
        # the other blocks' last test can come from the verification: see _certified
        defer = frozenset(i for i, b in enumerate(blocks) if not _central_applies(b))
        found = _gamma_search(blocks, gamma_min, gamma_max, rtol, defer if verify else frozenset())
        if found is None:
            _sb10fd(P, ny, nu, gamma_max)  # raises the structural cause, if there is one
            raise SynthesisError(
                "H-infinity synthesis: no stabilizing controller achieves gamma <= "
                f"{gamma_max:g} (the weights ask for more than the plant can do: lower Wp "
                "bandwidth, raise A, or lower Wu/Wn)"
            )
        hi, g_lower, its, sols, pending = found
        g_use = hi * (1.0 + backoff)
        try:
            K, rcond = _controller(P, blocks, ny, nu, g_use, sols)
            failed = False
        except SynthesisError:  # sb10fd: a pending block may be infeasible at hi
            if not pending:
                raise
            failed = True
        if verify:
            vtol = max(rtol, 1e-6)
            certified = False
            if not failed:
                led = [b.x for i, b in enumerate(blocks) if i not in pending]
                first = np.concatenate(led) if pending and led else None
                v, cl, comps, bounds = _verify(P, K, ny, nu, g_use, g_lower, vtol, first)
                certified = v.ok and _certified(pending, blocks, P, comps, bounds, hi)
            if pending and not certified:
                # the deferred tests; if one fails, the search that tests every block
                if not all(_feasible(_solve(blocks[i].parts, hi)[0]) for i in pending):
                    found = _gamma_search(blocks, gamma_min, gamma_max, rtol)
                    assert found is not None  # gamma_max was feasible
                    hi, g_lower, its, sols, _p = found
                    g_use = hi * (1.0 + backoff)
                    failed = True
                if failed:  # (sb10fd's error, if any, is raised here as without deferring)
                    K, rcond = _controller(P, blocks, ny, nu, g_use, sols)
                    v, cl, comps, bounds = _verify(P, K, ny, nu, g_use, g_lower, vtol)
            if not v.ok:
                raise SynthesisError(
                    "H-infinity synthesis: verification failed "
                    f"(stable={v.stable}, max pole real={v.max_pole_real:.3g}, "
                    f"closed-loop norm {v.norm:.6g} vs gamma in [{g_lower:.6g}, {g_use:.6g}])"
                )
        else:
            cl = feedback_lft(P, K, ny, nu)
            v = Verification(True, float("nan"), float("nan"), float("nan"), g_use, True)
    return HinfResult(
        K=K,
        gamma=g_use,
        gamma_lower=g_lower,
        iterations=its,
        closed_loop=cl,
        verification=v,
        rcond=rcond,
    )
