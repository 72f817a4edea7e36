"""The generalized plant of the 2-DOF H∞ model-matching problem (Eqs. 30-34), assembled
directly from numpy blocks.

Signals (two axes each, index 0 pitch, 1 yaw)::

    exogenous  w = [r; d; n]          reference, disturbance, sensor noise
    errors     z = [Wp (y - M r); Wu u]
    measured   y_m = [r; y + Wn n]
    control    u = K y_m  = Kr r + Ky' (y + Wn n)

The synthesized K maps [r; y_measured] -> u with every sign included (Ky' = -Ky of the
paper's Eq. 29), which is exactly what the controller artifact stores.

State order of the generalized plant: [x_G, x_M, x_Wp, x_Wu, x_Wn].
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from trms_hil.design.lti import StateSpace
from trms_hil.design.weights import WeightSet

__all__ = [
    "GeneralizedPlant",
    "build_feedback_plant",
    "build_generalized_plant",
    "build_rate_feedback_plant",
]


@dataclass(frozen=True)
class GeneralizedPlant:
    """A partitioned plant P with inputs [w; u] and outputs [z; y].

    Attributes
    ----------
    P : StateSpace
        The full system.
    nw, nu, nz, ny : int
        Exogenous, control, error and measurement dimensions.
    n_design : int
        Number of states that belong to the design model G (first block of x).
    """

    P: StateSpace
    nw: int
    nu: int
    nz: int
    ny: int
    n_design: int

    @property
    def nstates(self) -> int:
        return self.P.nstates


def build_generalized_plant(G: StateSpace, weights: WeightSet) -> GeneralizedPlant:
    """Assemble the generalized plant of Eqs. 30-34 for the 2x2 design model ``G``.

    Parameters
    ----------
    G : StateSpace
        Continuous design model from [u1, u2] (or the NDI virtual inputs) to [pitch, yaw].
    weights : WeightSet
        Wp, Wu, Wn, M per axis and the disturbance model Gd.

    Returns
    -------
    GeneralizedPlant
        nw = 6 ([r; d; n]), nu = 2, nz = 4, ny = 4 ([r; y + Wn n]).
    """
    return _assemble(G, weights, reference=True)


def build_feedback_plant(G: StateSpace, weights: WeightSet) -> GeneralizedPlant:
    """The regulation (feedback) problem of the explicit 2-DOF design: the generalized plant
    of :func:`build_generalized_plant` without its reference channel and reference model.

    ``w = [d; n]``, ``z = [Wp y; Wu u]``, ``y_m = y + Wn n``, ``u = K y_m``: four blocks
    ``Wp S G gd``, ``Wp T Wn`` (noise), ``Wu K S G gd``, ``Wu K S Wn`` (input disturbance
    and noise), the tracking left to the feedforward. nw = 4, nu = 2, nz = 4, ny = 2.

    Assembled directly (M is not built): every entry is the same product as in
    :func:`build_generalized_plant`, whose states, inputs and outputs of M and r it leaves
    out, so the matrices equal that plant's sub-matrices bit for bit.
    """
    return _assemble(G, weights, reference=False)


def build_rate_feedback_plant(G: StateSpace, weights: WeightSet) -> GeneralizedPlant:
    """The regulation problem of :func:`build_feedback_plant` with the rates measured too
    (rate feedback: ``weights.Wn_rate`` set).

    ``G`` has the outputs ``[θ, φ, θ̇, φ̇]`` (``pipeline.with_rate_outputs``). ``w = [d; n;
    n_r]``, ``z = [Wp y; Wu u]``, ``y_m = [y + Wn n; ẏ + Wn_rate n_r]``, ``u = K y_m``: the
    feedback plant of the angle rows of ``G`` (the same matrices) with the states of
    ``Wn_rate`` appended and the rate rows ``ẏ = C_r x_G + D_r (u + gi d)``, ``+ Wn_rate
    n_r`` (an output disturbance does not reach the rates). nw = 6, nu = 2, nz = 4, ny = 4.
    """
    if G.ninputs != 2 or G.noutputs != 4:
        raise ValueError("build_rate_feedback_plant: G must be 4x2 ([θ, φ, θ̇, φ̇] from u)")
    if weights.Wn_rate is None:
        raise ValueError("build_rate_feedback_plant: weights.Wn_rate is not set")
    Gy = StateSpace(G.A, G.B, G.C[:2], G.D[:2], G.dt)
    P = build_feedback_plant(Gy, weights).P
    n0, ng = P.nstates, G.nstates
    gi, _ = weights.gd_matrices()
    Cr, Dr = G.C[2:], G.D[2:]
    Wr = weights.ss(("Wn_rate",))["Wn_rate"]
    nr = Wr.nstates
    n = n0 + nr
    # P's inputs [d 2, n 2, u 2] -> [d 2, n 2, n_r 2, u 2]; outputs [z 4, y 2] -> [z 4, y_m 4]
    A = np.zeros((n, n))
    A[:n0, :n0] = P.A
    A[n0:, n0:] = Wr.A
    B = np.zeros((n, 8))
    B[:n0, :4] = P.B[:, :4]
    B[:n0, 6:] = P.B[:, 4:]
    B[n0:, 4:6] = Wr.B
    Crow = np.zeros((2, n))
    Crow[:, :ng] = Cr
    Crow[:, n0:] = Wr.C
    C = np.vstack([np.hstack([P.C, np.zeros((6, nr))]), Crow])
    D = np.zeros((8, 8))
    D[:6, :4] = P.D[:, :4]
    D[:6, 6:] = P.D[:, 4:]
    D[6:, 0:2] = Dr @ gi
    D[6:, 4:6] = Wr.D
    D[6:, 6:] = Dr
    return GeneralizedPlant(P=StateSpace(A, B, C, D), nw=6, nu=2, nz=4, ny=4, n_design=ng)


def _assemble(G: StateSpace, weights: WeightSet, reference: bool) -> GeneralizedPlant:
    """Both plants from numpy blocks; ``reference`` adds M's states, the input r and the
    measurement r (see the module docstring for the signal and state order)."""
    if G.ninputs != 2 or G.noutputs != 2:
        raise ValueError("build_generalized_plant: G must be 2x2")
    W = weights.ss(("Wp", "Wu", "Wn", "M") if reference else ("Wp", "Wu", "Wn"))
    Wp, Wu, Wn = W["Wp"], W["Wu"], W["Wn"]
    gi, go = weights.gd_matrices()
    Cg, Dg = G.C, G.D
    nm = W["M"].nstates if reference else 0
    ng, np_, nuw, nn = G.nstates, Wp.nstates, Wu.nstates, Wn.nstates
    # disturbance entry: y = G(u + gi d) + go d
    Bd, Dd = G.B @ gi, Dg @ gi + go
    # y = Cg xg + Dg u + Dd d ; ym = Cm xm + Dm r ; e = y - ym
    # states [xg, xm, xp, xu, xn]; inputs [r, d, n | u]; outputs [z1 = Wp e, z2 = Wu u | r, y + Wn n]
    # (without the reference: no xm, no r among the inputs or the measurements)
    g, m, q, u = 0, ng, ng + nm, ng + nm + np_
    e = u + nuw
    n = e + nn
    xg, xm, xp = slice(g, m), slice(m, q), slice(q, u)
    xu, xn = slice(u, e), slice(e, n)
    o = 2 if reference else 0
    d, w_n, uu = slice(o, o + 2), slice(o + 2, o + 4), slice(o + 4, o + 6)
    z1, z2, ym_y = slice(0, 2), slice(2, 4), slice(o + 4, o + 6)
    ni = no = o + 6
    A = np.zeros((n, n))
    A[xg, xg] = G.A
    A[xp, xg] = Wp.B @ Cg
    A[xp, xp] = Wp.A
    A[xu, xu] = Wu.A
    A[xn, xn] = Wn.A
    B = np.zeros((n, ni))
    B[xg, d] = Bd
    B[xp, d] = Wp.B @ Dd
    B[xn, w_n] = Wn.B
    B[xg, uu] = G.B
    B[xp, uu] = Wp.B @ Dg
    B[xu, uu] = Wu.B
    C = np.zeros((no, n))
    C[z1, xg] = Wp.D @ Cg
    C[z1, xp] = Wp.C
    C[z2, xu] = Wu.C
    C[ym_y, xg] = Cg
    C[ym_y, xn] = Wn.C
    D = np.zeros((no, ni))
    D[z1, d] = Wp.D @ Dd
    D[z1, uu] = Wp.D @ Dg
    D[z2, uu] = Wu.D
    D[ym_y, d] = Dd
    D[ym_y, w_n] = Wn.D
    D[ym_y, uu] = Dg
    if reference:
        M = W["M"]
        r, ym_r = slice(0, 2), slice(4, 6)
        A[xm, xm] = M.A
        A[xp, xm] = -Wp.B @ M.C
        B[xm, r] = M.B
        B[xp, r] = -Wp.B @ M.D
        C[z1, xm] = -Wp.D @ M.C
        D[z1, r] = -Wp.D @ M.D
        D[ym_r, r] = np.eye(2)
    P = StateSpace(A, B, C, D)
    if reference:
        return GeneralizedPlant(P=P, nw=6, nu=2, nz=4, ny=4, n_design=ng)
    return GeneralizedPlant(P=P, nw=4, nu=2, nz=4, ny=2, n_design=ng)
