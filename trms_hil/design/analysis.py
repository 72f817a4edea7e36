"""Analysis of a controller artifact: γ, closed-loop poles, margins, plots.

Margins are computed on the discrete loop at the plant input (the loop the rig closes):
``L(z) = -Ky(z)·G(z)`` with ``G`` the artifact's design plant and ``Ky`` the controller's
measurement part (``u = Kr r + Ky y``). Per input channel, the loop-at-a-time transfer
``l_i`` (the other channel closed) follows from the MIMO input sensitivity
``S = (I + L)^-1`` as ``l_i = 1/S_ii − 1``; from it the classical gain and phase
margins, and the symmetric disk margin ``α = 1/||S_ii − 1/2||∞`` (Seiler, Packard &
Gahinet 2020, skew 0), i.e. simultaneous gain in ``[(1−α/2)/(1+α/2), (1+α/2)/(1−α/2)]``
and phase ``±2·atan(α/2)``. The multi-loop disk margin uses ``σ̄(S − I/2)``.

Plots (PNG, matplotlib Agg) after the paper's Figs 11-15: singular values of the open
loop (plant and loop), the reference model and the achieved reference response, the
sensitivities, the noise weight, and the linear step responses.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from trms_hil.design.lti import StateSpace, freqresp

__all__ = ["Margins", "analyze_artifact", "loop_margins", "plot_artifact"]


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


def analyze_artifact(art: Any) -> dict[str, Any]:
    """γ, closed-loop poles, margins and linear step metrics of an artifact (JSON-ready)."""
    from trms_hil.control.artifact import closed_loop_matrices
    from trms_hil.design.evaluate import linear_metrics

    Acl = closed_loop_matrices(art)[0]
    z = np.linalg.eigvals(Acl)
    s = np.log(z.astype(complex)) / art.Ts  # continuous equivalents
    order = np.argsort(-np.abs(z))
    lin = linear_metrics(art)
    return {
        "kind": art.kind,
        "structure": art.structure,
        "gamma": art.gamma,
        "Ts": art.Ts,
        "controller_order": art.n_states,
        "controller_spectral_radius": float(np.max(np.abs(np.linalg.eigvals(art.A))))
        if art.n_states
        else 0.0,
        "closed_loop_spectral_radius": float(np.max(np.abs(z))),
        "closed_loop_poles": [
            {"z": [float(z[k].real), float(z[k].imag)], "s": [float(s[k].real), float(s[k].imag)]}
            for k in order[: min(12, len(order))]
        ],
        "slowest_pole_s": float(np.max(s.real)),
        "margins": [m.as_dict() for m in loop_margins(art)],
        "linear_step": {
            k.split(".", 1)[1]: (v if math.isfinite(v) else None) for k, v in lin.items()
        },
    }


def plot_artifact(art: Any, out_dir: str | Path) -> list[str]:
    """Singular-value plots (open loop, closed loop, sensitivities, weights) and step responses."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from trms_hil.engine.closedloop import linear_step_response

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    G, Ky, Kr = _parts(art)
    w = _grid(art.Ts, 600)
    Gf = freqresp(G, w)
    Kyf = freqresp(Ky, w)
    Krf = freqresp(Kr, w)
    L = -np.einsum("wij,wjk->wik", Gf, Kyf)  # output loop
    So = np.linalg.inv(np.eye(2)[None] + L)
    T_ref = np.einsum("wij,wjk,wkl->wil", So, Gf, Krf)  # r -> y
    KS = np.einsum("wij,wjk->wik", Kyf, So)

    def sv(M: np.ndarray) -> np.ndarray:
        return 20 * np.log10(np.maximum(np.linalg.svd(M, compute_uv=False), 1e-300))

    files = []

    def save(fig: Any, name: str) -> None:
        p = out / name
        fig.tight_layout()
        fig.savefig(p, dpi=90)
        plt.close(fig)
        files.append(str(p))

    fig, ax = plt.subplots(figsize=(7, 4.5))
    ax.semilogx(w, sv(Gf), "C0", label="design plant G")
    ax.semilogx(w, sv(L), "C1", label="loop G·Ky")
    ax.set(xlabel="ω (rad/s)", ylabel="singular values (dB)", title="Open loop (cf. Fig. 11)")
    ax.grid(True, which="both", alpha=0.3)
    _dedupe_legend(ax)
    save(fig, "sv_open_loop.png")

    fig, ax = plt.subplots(figsize=(7, 4.5))
    ax.semilogx(w, sv(T_ref), "C0", label="r → y achieved")
    wm = art.weights.get("M") if isinstance(art.weights, dict) else None
    if wm:
        from trms_hil.design.weights import ReferenceModel, diag_ss

        Mss = diag_ss([ReferenceModel(**m).to_ss() for m in wm])
        ax.semilogx(w, sv(freqresp(Mss, w)), "k--", label="reference model M")
    ax.set(xlabel="ω (rad/s)", ylabel="dB", title="Reference response vs model (cf. Fig. 12)")
    ax.grid(True, which="both", alpha=0.3)
    _dedupe_legend(ax)
    save(fig, "sv_reference.png")

    fig, ax = plt.subplots(figsize=(7, 4.5))
    ax.semilogx(w, sv(So), "C0", label="S (output sensitivity)")
    ax.semilogx(w, sv(np.eye(2)[None] - So), "C2", label="T = I - S")
    ax.semilogx(w, sv(KS), "C3", label="Ky·S")
    wp = art.weights.get("Wp") if isinstance(art.weights, dict) else None
    if wp:
        from trms_hil.design.weights import PerformanceWeight, diag_ss

        Wps = diag_ss([PerformanceWeight(**p).to_ss() for p in wp])
        ax.semilogx(w, -sv(freqresp(Wps, w)), "k--", label="1/Wp")
    ax.set(xlabel="ω (rad/s)", ylabel="dB", title="Closed loop (cf. Figs 13, 15)")
    ax.grid(True, which="both", alpha=0.3)
    _dedupe_legend(ax)
    save(fig, "sv_closed_loop.png")

    wn = art.weights.get("Wn") if isinstance(art.weights, dict) else None
    if wn:
        from trms_hil.design.weights import NoiseWeight, diag_ss

        Wns = diag_ss([NoiseWeight(**p).to_ss() for p in wn])
        fig, ax = plt.subplots(figsize=(7, 4.5))
        ax.semilogx(w, sv(freqresp(Wns, w)), "C4", label="Wn")
        ax.set(xlabel="ω (rad/s)", ylabel="dB", title="Noise weight (cf. Fig. 14)")
        ax.grid(True, which="both", alpha=0.3)
        _dedupe_legend(ax)
        save(fig, "noise_weight.png")

    fig, axs = plt.subplots(2, 2, figsize=(10, 6), sharex=True)
    for axis, amp in ((0, 0.2), (1, 0.4)):
        r = linear_step_response(art, 8.0, axis, amp)
        axs[0, axis].plot(r.t_s, r.y[:, 0], label="pitch")
        axs[0, axis].plot(r.t_s, r.y[:, 1], label="yaw")
        axs[0, axis].axhline(amp, color="k", lw=0.5, ls=":")
        axs[0, axis].set(title=f"{('pitch', 'yaw')[axis]} step {amp} rad (linear)", ylabel="rad")
        axs[1, axis].plot(r.t_s, r.u[:, 0], label="u1/v1")
        axs[1, axis].plot(r.t_s, r.u[:, 1], label="u2/v2")
        axs[1, axis].set(xlabel="t (s)", ylabel="V")
        for a in axs[:, axis]:
            a.grid(True, alpha=0.3)
            a.legend(fontsize=8)
    save(fig, "step_linear.png")
    return files


def _dedupe_legend(ax: Any) -> None:
    h, lab = ax.get_legend_handles_labels()
    seen: dict[str, Any] = {}
    for hh, ll in zip(h, lab):
        seen.setdefault(ll, hh)
    ax.legend(seen.values(), seen.keys(), fontsize=8)
