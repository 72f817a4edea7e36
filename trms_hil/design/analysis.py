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


def _sv_db(M: np.ndarray) -> np.ndarray:
    """Singular values (largest first) per frequency, in dB."""
    return 20 * np.log10(np.maximum(np.linalg.svd(M, compute_uv=False), 1e-300))


def _crossovers_rad_s(w: np.ndarray, db: np.ndarray) -> list[float]:
    """Frequencies where a curve crosses 0 dB downward (log-linear interpolation)."""
    out = []
    for k in np.nonzero((db[:-1] >= 0) & (db[1:] < 0))[0]:
        f = db[k] / (db[k] - db[k + 1])
        out.append(float(w[k] * (w[k + 1] / w[k]) ** f))
    return out


def _sv_panel(ax: Any, w: np.ndarray, M: np.ndarray, color: str, label: str,
              ls: str = "-") -> np.ndarray:  # fmt: skip
    """σ̄ (solid/``ls``) and σ̲ (dotted) of ``M`` with labels; returns the dB values."""
    db = _sv_db(M)
    ax.semilogx(w, db[:, 0], color=color, ls=ls, label=f"σ̄({label})")
    ax.semilogx(w, db[:, -1], color=color, ls=":", label=f"σ̲({label})")
    return db


def _nyquist(ax: Any, Ts: float) -> None:
    wn = math.pi / Ts
    ax.axvline(wn, color="0.4", lw=1.0, ls="-.", label=f"Nyquist π/Ts = {wn:.0f} rad/s")


def _mark_crossovers(ax: Any, w: np.ndarray, db: np.ndarray, name: str) -> list[float]:
    """0 dB line and the crossover marks of σ̄ and σ̲ of a loop."""
    ax.axhline(0.0, color="k", lw=0.6)
    xs = []
    for col, tag in ((0, "σ̄"), (db.shape[1] - 1, "σ̲")):
        for wc in _crossovers_rad_s(w, db[:, col]):
            ax.plot([wc], [0.0], "kv", ms=6)
            ax.annotate(f"{tag}({name}) ωc = {wc:.3g} rad/s", (wc, 0.0), textcoords="offset points",
                        xytext=(6, 8 if col == 0 else -14), fontsize=7)  # fmt: skip
            xs.append(wc)
    return xs


def _settling_s(t: np.ndarray, y: np.ndarray, target: float, band: float) -> float:
    """First sample time after which ``y`` stays within ``±band·|target|`` of ``target``
    (inf if the last sample is outside)."""
    out = np.abs(y - target) > band * abs(target)
    if out[-1]:
        return math.inf
    idx = np.nonzero(out)[0]
    return float(t[idx[-1] + 1]) if idx.size else float(t[0])


def _runtime_step(art: Any, axis: int, amplitude: float, duration_s: float) -> tuple[Any, ...]:
    """Step of the linear loop the runtime closes (NDI linearized, nominal plant, no delay,
    no saturation): times, angles (n, 2) and the applied voltages u (n, 2)."""
    from trms_hil.design.margins import runtime_loop
    from trms_hil.linsys import step_response

    loop = runtime_loop(art)
    n = round(duration_s / art.Ts)
    out = step_response(loop.closed, n, axis, amplitude)
    return np.arange(n) * art.Ts, out[:, 0:2], out[:, 6:8]


def plot_artifact(art: Any, out_dir: str | Path, saturation_v: float = 2.5,
                  band: float = 0.02) -> list[str]:  # fmt: skip
    """Singular-value plots (open loop, closed loop, reference, noise weight) and the linear
    step responses of an artifact, as PNG files in ``out_dir``.

    Every singular-value plot draws σ̄ (solid) and σ̲ (dotted) of each curve with its unit,
    the Nyquist frequency π/Ts and, for loops, the 0 dB crossovers of σ̄ and σ̲. The step
    plot (``step_linear.png``) is the loop the runtime closes (NDI linearized, nominal
    plant): angles with the reference and the ±``band`` settling band of the step, the
    settling instant marked, and the applied voltages with the ±``saturation_v`` rails (the
    linear loop does not saturate: a curve beyond them is what the rig would clip).
    """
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
    # the loop at the measurements: [θ, φ] or, with rate feedback, [θ, φ, θ̇, φ̇]
    ny = Gf.shape[1]
    meas = "angles" if ny == 2 else "[θ, φ, θ̇, φ̇]"
    L = -np.einsum("wij,wjk->wik", Gf, Kyf)  # output loop
    So = np.linalg.inv(np.eye(ny)[None] + L)
    T_ref = np.einsum("wij,wjk,wkl->wil", So, Gf, Krf)[:, :2]  # r -> y (the angles)
    KS = np.einsum("wij,wjk->wik", Kyf, So)
    # with rate feedback the 4x4 loop at the measurements has rank 2 (σ̲ = 0): the open loop
    # is drawn at the plant input (−Ky·G, 2x2) and S, T at the angles (S's angle block)
    L_plot, L_name = (L, "G·Ky") if ny == 2 else (-np.einsum("wij,wjk->wik", Kyf, Gf), "Ky·G")
    S_plot = So[:, :2, :2]
    vin = "v (NDI virtual input)" if art.structure == "ndi" else "u"
    files = []

    def save(fig: Any, name: str) -> None:
        p = out / name
        fig.tight_layout()
        fig.savefig(p, dpi=90)
        plt.close(fig)
        files.append(str(p))

    def finish(ax: Any, ylabel: str, title: str) -> None:
        ax.set(xlabel="ω (rad/s)", ylabel=ylabel, title=title)
        ax.set_xlim(w[0], 1.15 * math.pi / art.Ts)
        ax.grid(True, which="both", alpha=0.3)
        _dedupe_legend(ax)

    fig, axs = plt.subplots(1, 2, figsize=(12, 4.5))
    _sv_panel(axs[0], w, Gf, "C0", "G")
    _nyquist(axs[0], art.Ts)
    g_unit = "dB re 1 rad/V" if ny == 2 else "dB re 1 rad/V; rates: rad/s/V"
    finish(axs[0], f"gain ({g_unit})", f"Design plant G: {vin} → {meas} (cf. Fig. 11)")
    dbL = _sv_panel(axs[1], w, L_plot, "C1", L_name)
    _mark_crossovers(axs[1], w, dbL, "L")
    _nyquist(axs[1], art.Ts)
    where = "output" if ny == 2 else "input (rate feedback)"
    l_unit = "rad/rad" if ny == 2 else "V/V"  # at the angles, or at the (virtual) input
    finish(axs[1], f"gain (dB, {l_unit})", f"Loop at the {where} L = −{L_name}")
    save(fig, "sv_open_loop.png")

    fig, ax = plt.subplots(figsize=(7, 4.5))
    _sv_panel(ax, w, T_ref, "C0", "r → y")
    wm = art.weights.get("M") if isinstance(art.weights, dict) else None
    if wm:
        from trms_hil.design.weights import ReferenceModel, diag_ss

        Mss = diag_ss([ReferenceModel(**m).to_ss() for m in wm])
        _sv_panel(ax, w, freqresp(Mss, w), "k", "M", ls="--")
    _nyquist(ax, art.Ts)
    finish(ax, "gain (dB, rad/rad)", "Reference response r → y vs model (cf. Fig. 12)")
    save(fig, "sv_reference.png")

    fig, axs = plt.subplots(1, 2, figsize=(12, 4.5))
    _sv_panel(axs[0], w, S_plot, "C0", "S")
    _sv_panel(axs[0], w, np.eye(2)[None] - S_plot, "C2", "T")
    wp = None
    if isinstance(art.weights, dict):  # the MOI's Wp, or mixed sensitivity's W1 (the same form)
        wp = art.weights.get("Wp") or (art.weights.get("W1") if art.kind == "hinf_mixsyn" else None)
    if wp:
        from trms_hil.design.weights import PerformanceWeight, diag_ss

        Wps = diag_ss([PerformanceWeight(**p).to_ss() for p in wp])
        dbw = _sv_db(freqresp(Wps, w))
        axs[0].semilogx(w, -dbw[:, 0], "k--",
                        label="1/σ̄(W1)" if art.kind == "hinf_mixsyn" else "1/σ̄(Wp)")  # fmt: skip
    axs[0].axhline(0.0, color="k", lw=0.6)
    _nyquist(axs[0], art.Ts)
    finish(axs[0], "gain (dB, rad/rad)", "Output sensitivity S and T = I − S at the angles (cf. Fig. 13)")
    _sv_panel(axs[1], w, KS, "C3", "Ky·S")
    _nyquist(axs[1], art.Ts)
    finish(axs[1], "gain (dB re 1 V/rad)", f"Noise to control Ky·S: {meas} → {vin} (cf. Fig. 15)")
    save(fig, "sv_closed_loop.png")

    wn = art.weights.get("Wn") if isinstance(art.weights, dict) else None
    if wn:
        from trms_hil.design.weights import NoiseWeight, diag_ss

        Wns = diag_ss([NoiseWeight(**p).to_ss() for p in wn])
        fig, ax = plt.subplots(figsize=(7, 4.5))
        _sv_panel(ax, w, freqresp(Wns, w), "C4", "Wn")
        _nyquist(ax, art.Ts)
        finish(ax, "gain (dB re 1 rad)", "Noise weight Wn (cf. Fig. 14)")
        save(fig, "noise_weight.png")

    fig, axs = plt.subplots(2, 2, figsize=(12, 6.5), sharex="col")
    for axis, amp in ((0, 0.2), (1, 0.4)):
        t, y, u = _runtime_step(art, axis, amp, 8.0)
        name = ("pitch", "yaw")[axis]
        top, bot = axs[0, axis], axs[1, axis]
        top.plot(t, y[:, 0], "C0", label="pitch θ")
        top.plot(t, y[:, 1], "C1", label="yaw φ")
        top.axhline(amp, color="k", lw=0.8, ls="--", label="reference")
        top.axhspan(amp * (1 - band), amp * (1 + band), color="C2", alpha=0.2,
                    label=f"±{band:.0%} settling band")  # fmt: skip
        ts = _settling_s(t, y[:, axis], amp, band)
        if math.isfinite(ts):
            top.axvline(ts, color="C2", lw=1.0, label=f"settled {ts:.3g} s")
        top.set(title=f"{name} step {amp} rad, linear runtime loop (NDI, nominal plant)",
                ylabel="angle (rad)")  # fmt: skip
        # the linear loop has no saturation: a command beyond the rails is drawn as it is
        # and said (the nonlinear loop would clip it; e.g. moi_rate.json's pitch step)
        bot.plot(t, u[:, 0], "C0", label="u1 (main rotor)")
        bot.plot(t, u[:, 1], "C1", label="u2 (tail rotor)")
        for v in (saturation_v, -saturation_v):
            bot.axhline(v, color="r", lw=1.0, ls="--", label=f"±{saturation_v:g} V rails")
        peak = float(np.max(np.abs(u)))
        note = f"peak {peak:.3g} V" + (" > rails: clipped in the real loop" if peak > saturation_v else "")
        bot.set(xlabel="t (s)", ylabel="voltage (V)")
        bot.set_title(f"u, linear loop (unclipped): {note}", fontsize=10)
        for a in (top, bot):
            a.grid(True, alpha=0.3)
            _dedupe_legend(a)
    save(fig, "step_linear.png")
    return files


def _dedupe_legend(ax: Any) -> None:
    h, lab = ax.get_legend_handles_labels()
    seen: dict[str, Any] = {}
    for hh, ll in zip(h, lab):
        seen.setdefault(ll, hh)
    ax.legend(seen.values(), seen.keys(), fontsize=8)
