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
    "build_generalized_plant",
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


def _blk(rows: list[list[np.ndarray]]) -> np.ndarray:
    return np.block(rows)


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
    if G.ninputs != 2 or G.noutputs != 2:
        raise ValueError("build_generalized_plant: G must be 2x2")
    W = weights.ss()
    Wp, Wu, Wn, M = W["Wp"], W["Wu"], W["Wn"], W["M"]
    gi, go = weights.gd_matrices()
    Ag, Bg, Cg, Dg = G.A, G.B, G.C, G.D
    ng, nm, np_, nuw, nn = G.nstates, M.nstates, Wp.nstates, Wu.nstates, Wn.nstates
    Z = np.zeros
    I2 = np.eye(2)
    # disturbance entry: y = G(u + gi d) + go d
    Bd, Dd = Bg @ gi, Dg @ gi + go
    # y = Cg xg + Dg u + Dd d ; ym = Cm xm + Dm r ; e = y - ym
    # rows: xg, xm, xp, xu, xn
    A = _blk(
        [
            [Ag, Z((ng, nm)), Z((ng, np_)), Z((ng, nuw)), Z((ng, nn))],
            [Z((nm, ng)), M.A, Z((nm, np_)), Z((nm, nuw)), Z((nm, nn))],
            [Wp.B @ Cg, -Wp.B @ M.C, Wp.A, Z((np_, nuw)), Z((np_, nn))],
            [Z((nuw, ng)), Z((nuw, nm)), Z((nuw, np_)), Wu.A, Z((nuw, nn))],
            [Z((nn, ng)), Z((nn, nm)), Z((nn, np_)), Z((nn, nuw)), Wn.A],
        ]
    )
    # inputs: r, d, n | u
    B1 = _blk(
        [
            [Z((ng, 2)), Bd, Z((ng, 2))],
            [M.B, Z((nm, 2)), Z((nm, 2))],
            [-Wp.B @ M.D, Wp.B @ Dd, Z((np_, 2))],
            [Z((nuw, 2)), Z((nuw, 2)), Z((nuw, 2))],
            [Z((nn, 2)), Z((nn, 2)), Wn.B],
        ]
    )
    B2 = _blk([[Bg], [Z((nm, 2))], [Wp.B @ Dg], [Wu.B], [Z((nn, 2))]])
    C1 = _blk(
        [
            [Wp.D @ Cg, -Wp.D @ M.C, Wp.C, Z((2, nuw)), Z((2, nn))],
            [Z((2, ng)), Z((2, nm)), Z((2, np_)), Wu.C, Z((2, nn))],
        ]
    )
    D11 = _blk([[-Wp.D @ M.D, Wp.D @ Dd, Z((2, 2))], [Z((2, 2)), Z((2, 2)), Z((2, 2))]])
    D12 = _blk([[Wp.D @ Dg], [Wu.D]])
    C2 = _blk(
        [
            [Z((2, ng)), Z((2, nm)), Z((2, np_)), Z((2, nuw)), Z((2, nn))],
            [Cg, Z((2, nm)), Z((2, np_)), Z((2, nuw)), Wn.C],
        ]
    )
    D21 = _blk([[I2, Z((2, 2)), Z((2, 2))], [Z((2, 2)), Dd, Wn.D]])
    D22 = _blk([[Z((2, 2))], [Dg]])
    P = StateSpace(
        A,
        np.hstack([B1, B2]),
        np.vstack([C1, C2]),
        np.block([[D11, D12], [D21, D22]]),
    )
    return GeneralizedPlant(P=P, nw=6, nu=2, nz=4, ny=4, n_design=ng)
