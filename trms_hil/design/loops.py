"""Linear figures of a controller artifact on its discrete design loop: loop-at-a-time
and disk margins at the plant input, and step responses.

Margins are computed on the discrete loop at the plant input (the loop the rig closes):
``L(z) = -Ky(z)·G(z)`` with ``G`` the artifact's design plant and ``Ky`` the controller's
measurement part (``u = Kr r + Ky y``). Per input channel, the loop-at-a-time transfer
``l_i`` (the other channel closed) follows from the MIMO input sensitivity
``S = (I + L)^-1`` as ``l_i = 1/S_ii − 1``; from it the classical gain and phase
margins, and the symmetric disk margin ``α = 1/||S_ii − 1/2||∞`` (Seiler, Packard &
Gahinet 2020, skew 0), i.e. simultaneous gain in ``[(1−α/2)/(1+α/2), (1+α/2)/(1−α/2)]``
and phase ``±2·atan(α/2)``. The multi-loop disk margin uses ``σ̄(S − I/2)``.
(:mod:`trms_hil.design.margins` computes the margins of the loop the runtime closes, NDI
and delay included.)
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from trms_hil.design.lti import StateSpace, freqresp
from trms_hil.linsys import step_response

__all__ = ["Margins", "StepResponse", "linear_step_response", "loop_margins"]


@dataclass(frozen=True)
class Margins:
    """Loop-at-a-time margins of one input channel (or the multi-loop disk margin)."""

    channel: str
    gain_margin_db: float
    phase_margin_deg: float
    disk_alpha: float
    disk_gain_margin_db: float
    disk_phase_margin_deg: float

    def as_dict(self) -> dict[str, Any]:
        def j(x: float) -> float | None:
            return round(float(x), 6) if math.isfinite(x) else None

        return {
            "channel": self.channel,
            "gain_margin_db": j(self.gain_margin_db),
            "phase_margin_deg": j(self.phase_margin_deg),
            "disk_alpha": j(self.disk_alpha),
            "disk_gain_margin_db": j(self.disk_gain_margin_db),
            "disk_phase_margin_deg": j(self.disk_phase_margin_deg),
        }


def _disk(alpha: float) -> tuple[float, float]:
    if not math.isfinite(alpha) or alpha <= 0:
        return 0.0, 0.0
    if alpha >= 2.0:
        return math.inf, 180.0
    gm = (1 + alpha / 2) / (1 - alpha / 2)
    return 20 * math.log10(gm), math.degrees(2 * math.atan(alpha / 2))


def _classic(l: np.ndarray, w: np.ndarray) -> tuple[float, float]:
    """Gain margin (dB) at the -180° crossings and phase margin (deg) at |l| = 1."""
    mag = np.abs(l)
    ph = np.angle(l)
    gms: list[float] = []
    # phase crossings of -180 deg: imag changes sign with negative real part
    im = l.imag
    for k in range(len(w) - 1):
        if im[k] == 0 or im[k] * im[k + 1] < 0:
            f = im[k] / (im[k] - im[k + 1]) if im[k] != im[k + 1] else 0.0
            re = l.real[k] + f * (l.real[k + 1] - l.real[k])
            if re < 0:
                gms.append(-20 * math.log10(-re))
    # the crossing nearest 0 dB (negative: a gain *reduction* margin of a conditionally
    # stable loop)
    gm = min(gms, key=abs) if gms else math.inf
    pm = math.inf
    for k in range(len(w) - 1):
        if (mag[k] - 1.0) * (mag[k + 1] - 1.0) <= 0 and mag[k] != mag[k + 1]:
            f = (1.0 - mag[k]) / (mag[k + 1] - mag[k])
            p = ph[k] + f * np.angle(np.exp(1j * (ph[k + 1] - ph[k])))
            pm = min(pm, 180.0 - abs(math.degrees(p)))
    return gm, pm


def _parts(art: Any) -> tuple[StateSpace, StateSpace, StateSpace]:
    """The design plant G, the measurement part Ky and the reference part Kr of ``art``.

    Ky is every column after the references: [y] (4-input artifact) or, with rate
    feedback, [y; ẏ] against the design plant's outputs [θ, φ, θ̇, φ̇]; -Ky·G is the 2x2
    loop at the plant input either way."""
    Ts = art.Ts
    G = StateSpace(
        art.design_plant.A, art.design_plant.B, art.design_plant.C, art.design_plant.D, Ts
    )
    Ky = StateSpace(art.A, art.B[:, 2:], art.C, art.D[:, 2:], Ts)
    Kr = StateSpace(art.A, art.B[:, :2], art.C, art.D[:, :2], Ts)
    return G, Ky, Kr


def _grid(Ts: float, n: int = 800) -> np.ndarray:
    return np.logspace(-2, math.log10(0.999 * math.pi / Ts), n)


def loop_margins(art: Any, w: np.ndarray | None = None) -> list[Margins]:
    """Loop-at-a-time margins per input channel (u1, u2) and the multi-loop disk margin."""
    G, Ky, _ = _parts(art)
    w = _grid(art.Ts) if w is None else w
    Gf = freqresp(G, w)
    Kf = freqresp(Ky, w)
    L = -np.einsum("wij,wjk->wik", Kf, Gf)
    S = np.linalg.inv(np.eye(2)[None] + L)
    out = []
    for i, name in enumerate(("u1", "u2")):
        sii = S[:, i, i]
        li = 1.0 / sii - 1.0
        gm, pm = _classic(li, w)
        alpha = 1.0 / float(np.max(np.abs(sii - 0.5)))
        dgm, dpm = _disk(alpha)
        out.append(Margins(name, gm, pm, alpha, dgm, dpm))
    smax = float(np.max(np.linalg.svd(S - 0.5 * np.eye(2)[None], compute_uv=False)[:, 0]))
    alpha = 1.0 / smax
    dgm, dpm = _disk(alpha)
    out.append(Margins("multiloop", math.nan, math.nan, alpha, dgm, dpm))
    return out


@dataclass(frozen=True, eq=False)
class StepResponse:
    """Discrete closed-loop step response of the design plant with the controller.

    ``y`` (N, 2) plant outputs and ``u`` (N, 2) controller outputs for a step on reference
    ``axis`` (0 pitch, 1 yaw) at k = 0, times ``t_s`` (N,). No saturation.
    """

    t_s: NDArray[np.float64]
    y: NDArray[np.float64]
    u: NDArray[np.float64]
    axis: int


def linear_step_response(
    artifact: Any, duration_s: float, axis: int, amplitude: float = 1.0
) -> StepResponse:
    """Step response of the linear closed loop (design plant + controller, no saturation).

    Parameters
    ----------
    artifact : ControllerArtifact
    duration_s : float
        Length of the response [s].
    axis : {0, 1}
        Reference that steps (0 pitch, 1 yaw).
    amplitude : float
        Step size [rad].
    """
    from trms_hil.control.artifact import closed_loop_matrices

    if axis not in (0, 1):
        raise ValueError(f"axis must be 0 (pitch) or 1 (yaw), got {axis!r}")
    A, B, C, D = closed_loop_matrices(artifact)
    n_steps = round(duration_s / artifact.Ts)
    out = step_response(StateSpace(A, B, C, D, artifact.Ts), n_steps, axis, amplitude)
    return StepResponse(
        t_s=np.arange(n_steps, dtype=np.float64) * artifact.Ts,
        y=out[:, :2].copy(),
        u=out[:, 2:].copy(),
        axis=axis,
    )
