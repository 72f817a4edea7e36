"""A reference linear servo (LQR + Kalman predictor + leaky integral action) built with scipy.

Not one of the project's designed controllers (those come from ``trms_hil.design``): a
self-contained, dependency-light controller of the artifact type, used by the tests, the
NDI coupling comparison and the control benchmark. Discrete design at ``Ts``::

    x̂+ = Ad x̂ + Bd u + L (y - C x̂)          Kalman predictor
    q+  = (1 - leak) q + Ts (r - y)           leaky integrators (pole < 1: a stable artifact)
    u   = -Kx x̂ - Kq q                        LQR on [x; q]
"""

from __future__ import annotations

from datetime import UTC, datetime

import numpy as np
import scipy.linalg
from numpy.typing import NDArray

from trms_hil.control.artifact import AntiWindupSpec, ControllerArtifact, DesignPlant
from trms_hil.control.ndi import LinearModel
from trms_hil.control.statespace import antiwindup_gain
from trms_hil.linsys import zoh

__all__ = ["lqi_artifact"]

FloatArray = NDArray[np.float64]


def lqi_artifact(
    model: LinearModel,
    Ts: float,
    *,
    q_angle: tuple[float, float] = (30.0, 30.0),
    q_integral: tuple[float, float] = (30.0, 30.0),
    r_input: tuple[float, float] = (1.0, 1.0),
    process_noise: float = 1e-3,
    measurement_noise: float = 1e-6,
    leak: float = 1e-4,
    structure: str = "ndi",
    feedforward: bool = False,
) -> ControllerArtifact:
    """Design the reference servo on ``model`` and package it as an artifact.

    Parameters
    ----------
    model : LinearModel
        Continuous design model (``ndi_design_model`` or ``linear_design_model``).
    Ts : float
        Sampling period [s].
    q_angle, q_integral, r_input : (float, float)
        LQR weights on the angles, their integrals and the inputs (per axis).
    process_noise, measurement_noise : float
        Kalman predictor covariances (input-noise intensity, sensor variance).
    leak : float
        Per-sample leak of the integrators (keeps the controller strictly stable).
    structure : {"ndi", "linear"}
        Written into the artifact (``u0`` is taken from ``model``).
    feedforward : bool
        Two-degree-of-freedom LQ servo: ``u = -Kx (x̂ - Nx r) + Nu r - Kq q`` with the
        plant's steady state ``(Nx, Nu)`` at ``y = r`` (faster steps; without it the
        reference acts only through the leaky integrators, slow and ~2 % short).

    Returns
    -------
    ControllerArtifact
        ``kind="lqi"``, not validated against a file (call ``validate_artifact``).
    """
    A, B, C = model.A, model.B, model.C
    n = A.shape[0]
    Ad, Bd = zoh(A, B, Ts)
    # LQR on the augmented system [x; q]
    Aa = np.zeros((n + 2, n + 2))
    Aa[:n, :n] = Ad
    Aa[n:, :n] = -Ts * C
    Aa[n:, n:] = (1.0 - leak) * np.eye(2)
    Ba = np.vstack([Bd, np.zeros((2, 2))])
    Q = np.zeros((n + 2, n + 2))
    Q[:n, :n] = C.T @ np.diag(q_angle) @ C + 1e-6 * np.eye(n)
    Q[n:, n:] = np.diag(q_integral)
    R = np.diag(r_input)
    P = scipy.linalg.solve_discrete_are(Aa, Ba, Q, R)
    K = np.linalg.solve(R + Ba.T @ P @ Ba, Ba.T @ P @ Aa)
    Kx, Kq = K[:, :n], K[:, n:]
    # Kalman predictor gain
    W = process_noise * (Bd @ Bd.T) + 1e-9 * np.eye(n)
    V = measurement_noise * np.eye(2)
    S = scipy.linalg.solve_discrete_are(Ad.T, C.T, W, V)
    L = Ad @ S @ C.T @ np.linalg.inv(C @ S @ C.T + V)
    Ak = np.zeros((n + 2, n + 2))
    Ak[:n, :n] = Ad - Bd @ Kx - L @ C
    Ak[:n, n:] = -Bd @ Kq
    Ak[n:, n:] = (1.0 - leak) * np.eye(2)
    Bk = np.zeros((n + 2, 4))
    Bk[:n, 2:] = L
    Bk[n:, :2] = Ts * np.eye(2)
    Bk[n:, 2:] = -Ts * np.eye(2)
    Ck = -np.hstack([Kx, Kq])
    Dk = np.zeros((2, 4))
    if feedforward:
        # 2-DOF LQ servo: u = -Kx (x̂ - Nx r) + Nu r - Kq q with (Nx, Nu) the steady state
        # of the design plant at y = r: [[Ad - I, Bd], [C, 0]] [Nx; Nu] = [0; I]
        S = np.block([[Ad - np.eye(n), Bd], [C, np.zeros((2, 2))]])
        N = np.linalg.lstsq(S, np.vstack([np.zeros((n, 2)), np.eye(2)]), rcond=None)[0]
        Nr = Kx @ N[:n] + N[n:]
        Bk[:n, :2] += Bd @ Nr
        Dk[:, :2] = Nr
    return ControllerArtifact(
        kind="lqi",
        Ts=Ts,
        A=Ak,
        B=Bk,
        C=Ck,
        D=Dk,
        design_plant=DesignPlant(A=Ad, B=Bd, C=C.copy(), D=np.zeros((2, 2))),
        gamma=None,
        structure=structure,
        u0=(float(model.u0[0]), float(model.u0[1])),
        antiwindup=AntiWindupSpec(L=antiwindup_gain(Ak, Ck)),  # stored: no Riccati at load
        weights={
            "q_angle": list(q_angle),
            "q_integral": list(q_integral),
            "r_input": list(r_input),
            "process_noise": process_noise,
            "measurement_noise": measurement_noise,
            "leak": leak,
            "feedforward": feedforward,
        },
        versions={"numpy": np.__version__, "scipy": scipy.__version__},
        created_utc=datetime.now(UTC).isoformat(timespec="seconds"),
    )
