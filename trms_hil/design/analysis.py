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
from pathlib import Path
from typing import Any

import numpy as np

from trms_hil.design.loops import (  # noqa: F401  (re-exported)
    Margins,
    _classic,
    _disk,
    _grid,
    _parts,
    linear_step_response,
    loop_margins,
)
from trms_hil.design.lti import freqresp

__all__ = [
    "Margins",
    "analyze_artifact",
    "limit_report",
    "loop_margins",
    "plot_artifact",
    "robustness_report",
]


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


def robustness_report(
    art: Any,
    delay_s: float = 0.0,
    *,
    box_corners: int = 1024,
    box_plants: int = 1000,
    rel: float = 0.1,
    seed: int = 0,
) -> dict[str, Any]:
    """The robustness figures of the loop the runtime closes (JSON-ready).

    ``robustness``: :func:`trms_hil.design.margins.robustness` at the lockstep loop
    (no delay) and, if ``delay_s`` > 0, ``robustness_delay`` with that loop delay; ``box``:
    linear stability over the ±``rel`` box (:func:`margins.box_stability`, ``box_corners``
    corners of the parameters that change the linearization, or all of them, and
    ``box_plants`` interior plants) for the 6- and the 7-state plant, and the linear box
    screen of the step responses (:func:`trms_hil.design.robust.box_steps`: nominal, 256
    corners and 256 interior plants of the ``ParameterBox``).
    """
    from trms_hil.design.margins import box_stability, robustness
    from trms_hil.design.robust import BoxSet, box_steps

    out: dict[str, Any] = {"robustness": robustness(art).as_dict()}
    if delay_s > 0:
        out["robustness_delay"] = robustness(art, delay_s=delay_s).as_dict()
    box: dict[str, Any] = {}
    for variant in (6, 7):
        b = box_stability(art, rel, n_interior=box_plants, max_corners=box_corners, seed=seed,
                          variant=variant)  # fmt: skip
        box[f"stability_{variant}"] = b.as_dict()
    bs = BoxSet.from_box(256, 256, rel=rel, seed=seed, Ts=art.Ts)
    box["steps"] = box_steps(art, bs).summary()
    out["box"] = box
    return out


def limit_report(
    controllers: dict[str, Any], scenario: Any = None, other_band_rad: float = 0.02
) -> dict[str, Any]:
    """Each controller's nominal settling as a multiple of the minimum-time bound.

    The bound (:func:`trms_hil.design.limit.minimum_time_settling`) is computed for the
    scenario's largest pitch and yaw steps under its saturation on the nominal plant of its
    variant: pitch with yaw free, yaw with pitch held within ``other_band_rad`` (the spec's
    coupling limit). The controllers run the scenario on the engine (nominal plant, the
    service's loop); their worst-step settling is divided by the bound.
    """
    from sim.scenario import load_scenario
    from trms_hil.design.limit import minimum_time_settling
    from trms_hil.engine.evaluate import evaluate_loops

    sc = scenario if scenario is not None else load_scenario("default")
    steps = {}
    for i, axis in enumerate(("pitch", "yaw")):
        a = getattr(sc.reference, axis)
        diffs = np.abs(np.diff([a.initial_rad, *a.values_rad]))
        steps[axis] = float(diffs.max()) if diffs.size else (0.2, 0.4)[i]
    sat = sc.actuators.saturation_v
    bounds = {
        "pitch": minimum_time_settling("pitch", steps["pitch"], sat, Ts=1.0 / sc.rate_hz,
                                       variant=sc.plant_variant, substeps=sc.substeps),
        "yaw": minimum_time_settling("yaw", steps["yaw"], sat, Ts=1.0 / sc.rate_hz,
                                     variant=sc.plant_variant, substeps=sc.substeps,
                                     other_band_rad=other_band_rad),
    }  # fmt: skip
    names = list(controllers)
    arts = [controllers[n] for n in names]
    recs = evaluate_loops(arts, sc, [sc.plant_params()] * len(arts),
                          controller_index=list(range(len(arts))))  # fmt: skip
    rows = []
    for n, rec in zip(names, recs):
        row: dict[str, Any] = {"controller": n}
        for axis in ("pitch", "yaw"):
            ts = rec.values.get(f"{axis}.settling_time_s", math.inf)
            unsettled = rec.values.get(f"{axis}.n_unsettled", 0.0) > 0
            b = bounds[axis].settling_time_s
            row[f"{axis}.settling_time_s"] = None if unsettled or not math.isfinite(ts) else ts
            row[f"{axis}.multiple"] = (None if unsettled or not math.isfinite(ts)
                                       else ts / b)  # fmt: skip
            row[f"{axis}.overshoot_pct"] = rec.values.get(f"{axis}.overshoot_pct")
        rows.append(row)
    return {
        "scenario": sc.name,
        "bound": {a: bounds[a].as_dict() for a in bounds},
        "bound_note": (f"pitch with yaw free; yaw with pitch within {other_band_rad} rad; "
                       "nominal plant, sampled, |u| <= saturation"),
        "controllers": rows,
    }


def plot_artifact(art: Any, out_dir: str | Path) -> list[str]:
    """Singular-value plots (open loop, closed loop, sensitivities, weights) and step responses."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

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
