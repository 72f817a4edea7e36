"""The comparison report: the paper's Tables 4 and 5 beside ours, and its figures.

``write_report({name: Run | ControllerResult}, out_dir)`` writes

    report.md                 Tables 4 and 5 (Markdown): our measured columns, then the
                              paper's reported figures in their own columns
    report.json               the same tables plus every controller's full metrics
    fig16_pitch.png           pitch of every controller with the reference (cf. Fig 16)
    fig17_yaw.png             yaw of every controller with the reference (cf. Fig 17)
    fig19_rotor_speeds.png    main and tail rotor speeds (cf. Fig 19)
    fig20_pitch_yaw.png       pitch and yaw of the proposed (MOI) controller (cf. Fig 20)
    fig21_control_inputs.png  u1 and u2 of every controller with ±saturation (cf. Fig 21)

The paper's figures (PLOS ONE 10.1371/journal.pone.0300305): Table 4 gives simulated
settling times (pitch/yaw, s; the paper prints "rad/s") of H∞ LSC 3.5/4, H∞ mixed
sensitivity 3.2/3.6 and H∞ mixed optimization (MOI) 2/2.5; Table 5 gives experimental
settling/rise/overshoot (θ/φ) of the proposed MOI controller 13.16/12.43 s,
4.17/3.23 s, 2.10/2.59 %, fractional-order PID 19.97/17.77, 5.87/8.79, 38.03/37.65,
model-free control 15.45/12.17, 3.51/1.97, 34.62/31.85 and iterative learning control
18.76/16.25, 8.36/5.23, 20.13/17.69. Our metric definitions: :mod:`trms_hil.metrics`.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from trms_hil.metrics import (
    PAPER_TABLE4,
    PAPER_TABLE5,
    RIG_CAVEAT,
    MetricsParams,
    RunMetrics,
    exclusion_lines,
    fmt_sig,
    metrics_from_columns,
    metrics_from_run,
)
from trms_hil.telemetry.archive import Run

__all__ = [
    "PAPER_TABLE4",
    "PAPER_TABLE5",
    "ControllerResult",
    "ReportFiles",
    "build_figures",
    "paper_key",
    "report_json",
    "report_markdown",
    "write_report",
]

def paper_key(name: str) -> str | None:
    """Which paper controller a name of ours corresponds to (None: no counterpart).

    ``moi``/``mixed_optimization`` -> "moi", ``mixed_sensitivity``/``ms`` ->
    "mixed_sensitivity", ``loop_shaping``/``lsc``/``glover`` -> "loop_shaping",
    ``fopid``/``fractional`` -> "fractional_pid"; a plain PID has no column in the paper.
    """
    n = name.lower().replace("-", "_").replace(" ", "_")
    if "moi" in n or "mixed_opt" in n:
        return "moi"
    if "mixed_sens" in n or n in ("ms", "hinf_ms", "s_ks"):
        return "mixed_sensitivity"
    if "loop_shap" in n or "lsc" in n or "glover" in n or "gmf" in n:
        return "loop_shaping"
    if "fractional" in n or "fopid" in n:
        return "fractional_pid"
    return None


@dataclass(frozen=True)
class ControllerResult:
    """One controller's run on the scenario: metrics and the signals to plot.

    Build with :meth:`from_run` or :meth:`from_columns`.
    """

    name: str
    metrics: RunMetrics
    signals: Mapping[str, np.ndarray]

    @classmethod
    def from_columns(
        cls, name: str, columns: Mapping[str, np.ndarray], params: MetricsParams | None = None
    ) -> ControllerResult:
        """From archive-named columns (t_s, ref_pitch_rad, pitch_rad, ...)."""
        return cls(name, metrics_from_columns(columns, params), dict(columns))

    @classmethod
    def from_run(cls, name: str, run: Run, params: MetricsParams | None = None) -> ControllerResult:
        """From a :class:`~trms_hil.telemetry.archive.Run` (RUNNING windows only)."""
        return cls(name, metrics_from_run(run, params), dict(run.columns))

    def signal(self, *names: str) -> np.ndarray | None:
        """The first present of ``names`` (archive or export naming)."""
        for n in names:
            if n in self.signals:
                return np.asarray(self.signals[n], dtype=np.float64)
        return None


@dataclass(frozen=True)
class ReportFiles:
    """Paths written by :func:`write_report`."""

    markdown: Path
    json: Path
    plots: tuple[Path, ...]


def _as_results(
    results: Mapping[str, Run | ControllerResult], params: MetricsParams | None
) -> list[ControllerResult]:
    out = []
    for name, r in results.items():
        if isinstance(r, ControllerResult):
            out.append(r)
        elif isinstance(r, Run):
            out.append(ControllerResult.from_run(name, r, params))
        else:
            raise TypeError(f"{name}: expected Run or ControllerResult, got {type(r).__name__}")
    if not out:
        raise ValueError("write_report needs at least one controller result")
    return out


def _num(x: float | None) -> float | None:
    return None if x is None or not math.isfinite(x) else float(x)


def _ours(r: ControllerResult) -> dict[str, float | None]:
    p, y = r.metrics.pitch, r.metrics.yaw
    return {
        "settling_pitch_s": _num(p.settling_time_s),
        "settling_yaw_s": _num(y.settling_time_s),
        "rise_pitch_s": _num(p.rise_time_s),
        "rise_yaw_s": _num(y.rise_time_s),
        "overshoot_pitch_pct": _num(p.overshoot_pct),
        "overshoot_yaw_pct": _num(y.overshoot_pct),
        "n_steps_pitch": len(p.steps),
        "n_steps_yaw": len(y.steps),
        "n_unsettled_pitch": p.n_unsettled,
        "n_unsettled_yaw": y.n_unsettled,
        "n_excluded_pitch": len(p.excluded),
        "n_excluded_yaw": len(y.excluded),
    }


def report_json(
    results: Mapping[str, Run | ControllerResult],
    *,
    scenario: str | None = None,
    params: MetricsParams | None = None,
) -> dict[str, Any]:
    """Tables 4 and 5 (ours and the paper's) and every controller's metrics as a dict."""
    res = _as_results(results, params)
    ours = {r.name: {**_ours(r), "paper_counterpart": paper_key(r.name)} for r in res}
    return {
        "scenario": scenario,
        "table4": {
            "description": "settling time pitch/yaw [s]; paper: simulation",
            "ours": {
                n: {
                    "settling_pitch_s": o["settling_pitch_s"],
                    "settling_yaw_s": o["settling_yaw_s"],
                    "overshoot_pitch_pct": o["overshoot_pitch_pct"],
                    "overshoot_yaw_pct": o["overshoot_yaw_pct"],
                }
                for n, o in ours.items()
            },
            "paper": {
                k: {
                    "label": v["label"],
                    "settling_pitch_s": v["settling_s"][0],
                    "settling_yaw_s": v["settling_s"][1],
                    "overshoot": v["overshoot"],
                }
                for k, v in PAPER_TABLE4.items()
            },
        },
        "table5": {
            "description": "settling [s], rise [s], overshoot [%] pitch/yaw; paper: experiment",
            "ours": ours,
            "paper": {
                k: {
                    "label": v["label"],
                    "settling_pitch_s": v["settling_s"][0],
                    "settling_yaw_s": v["settling_s"][1],
                    "rise_pitch_s": v["rise_s"][0],
                    "rise_yaw_s": v["rise_s"][1],
                    "overshoot_pitch_pct": v["overshoot_pct"][0],
                    "overshoot_yaw_pct": v["overshoot_pct"][1],
                }
                for k, v in PAPER_TABLE5.items()
            },
        },
        "controllers": {r.name: r.metrics.to_json() for r in res},
    }


def _cell(v: Any) -> str:
    if isinstance(v, str):
        return v
    return fmt_sig(v)


def _md_table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)


def _with_flags(value: float | None, n_unsettled: int = 0, n_excluded: int = 0) -> str:
    flags = []
    if n_unsettled:
        flags.append(f"{n_unsettled} not settled")
    if n_excluded:
        flags.append(f"{n_excluded} excluded")
    return _cell(value) + (f" ({', '.join(flags)})" if flags else "")


def report_markdown(
    results: Mapping[str, Run | ControllerResult],
    *,
    scenario: str | None = None,
    params: MetricsParams | None = None,
    title: str = "TRMS controller comparison",
) -> str:
    """Tables 4 and 5 side by side as Markdown (settling, rise, overshoot; 3 digits)."""
    res = _as_results(results, params)
    data = report_json({r.name: r for r in res}, scenario=scenario)
    ours = data["table5"]["ours"]
    names = list(ours)

    def settling(n: str, axis: str) -> str:
        o = ours[n]
        return _with_flags(o[f"settling_{axis}_s"], o[f"n_unsettled_{axis}"],
                           o[f"n_excluded_{axis}"])  # fmt: skip

    t4p = data["table4"]["paper"]
    header4 = (
        [""] + [f"{n} (ours)" for n in names] + [f"{v['label']} (paper)" for v in t4p.values()]
    )
    rows4 = [
        ["Settling time θ [s]"]
        + [settling(n, "pitch") for n in names]
        + [f"{v['settling_pitch_s']:g}" for v in t4p.values()],
        ["Settling time φ [s]"]
        + [settling(n, "yaw") for n in names]
        + [f"{v['settling_yaw_s']:g}" for v in t4p.values()],
        ["Overshoot θ [%]"]
        + [_cell(ours[n]["overshoot_pitch_pct"]) for n in names]
        + [str(v["overshoot"]) for v in t4p.values()],
        ["Overshoot φ [%]"]
        + [_cell(ours[n]["overshoot_yaw_pct"]) for n in names]
        + [str(v["overshoot"]) for v in t4p.values()],
    ]
    t5p = data["table5"]["paper"]
    header5 = (
        [""] + [f"{n} (ours)" for n in names] + [f"{v['label']} (paper, rig)" for v in t5p.values()]
    )
    rows5 = [
        ["Settling time θ [s]"]
        + [settling(n, "pitch") for n in names]
        + [f"{v['settling_pitch_s']:g}" for v in t5p.values()],
        ["Settling time φ [s]"]
        + [settling(n, "yaw") for n in names]
        + [f"{v['settling_yaw_s']:g}" for v in t5p.values()],
    ]
    for label, key in (
        ("Rise time θ [s]", "rise_pitch_s"),
        ("Rise time φ [s]", "rise_yaw_s"),
        ("Overshoot θ [%]", "overshoot_pitch_pct"),
        ("Overshoot φ [%]", "overshoot_yaw_pct"),
    ):
        rows5.append(
            [label] + [_cell(ours[n][key]) for n in names] + [f"{v[key]:g}" for v in t5p.values()]
        )
    details = []
    for r in res:
        lines = exclusion_lines(r.metrics)
        if lines:
            details.append(f"- {r.name}:")
            details += [f"  - {ln.strip()}" for ln in lines]
    parts = [
        f"# {title}",
        "",
        *([f"Scenario: {scenario}", ""] if scenario else []),
        "Our columns are measured on the recorded runs of the simulated rig: means over the "
        "steps measured while RUNNING (rise 10-90 % of the step, settling into the 2 % band of "
        "the step size and staying there over the window's last 10 %, overshoot in % of the "
        "step size; see `trms_hil.metrics`), three significant digits. The paper's columns are "
        "its reported figures as printed.",
        "",
        "## Table 4: control strategies (the paper's simulation; comparable with ours)",
        "",
        _md_table(header4, rows4),
        "",
        "## Table 5: response time specifications",
        "",
        f"The paper's columns here are {RIG_CAVEAT}; ours are simulated.",
        "",
        _md_table(header5, rows5),
        "",
    ]
    if details:
        parts += ["Steps not settled or not measured (excluded from the means):", ""]
        parts += [*details, ""]
    return "\n".join(parts) + "\n"


#: colours per controller, the same in every figure (matplotlib's tab10 order)
_COLORS = ("#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2")
_BAND_COLOR = "#2ca02c"


@dataclass(frozen=True)
class _Step:
    t0: float
    t1: float
    r0: float
    r1: float


def _steps_of(r: ControllerResult, axis: str) -> list[_Step]:
    """Every step of ``axis`` (measured or excluded), in time order."""
    a = r.metrics.axis(axis)
    found = [_Step(s.t_start_s, s.t_end_s, s.initial_rad, s.final_rad) for s in a.steps]
    found += [_Step(e.t_start_s, e.t_end_s, e.initial_rad, e.final_rad) for e in a.excluded]
    return sorted(found, key=lambda s: s.t0)


def _band_around_reference(t: np.ndarray, ref: np.ndarray, min_step: float) -> np.ndarray:
    """Half-width of the settling band per sample: 2 % of the last reference step."""
    d = np.diff(ref, prepend=ref[:1])
    with np.errstate(invalid="ignore"):
        k = np.flatnonzero(np.abs(d) > min_step)
    size = np.full(len(ref), np.nan)
    for i, j in enumerate(k):
        end = k[i + 1] if i + 1 < len(k) else len(ref)
        size[j:end] = abs(d[j])
    return 0.02 * size


def _zoom_span(s: _Step, max_s: float = math.inf) -> tuple[float, float]:
    """The zoom window of a step: 0.5 s before it to 80 % of its window (at most max_s)."""
    return s.t0 - 0.5, s.t0 + min(0.8 * (s.t1 - s.t0), max_s)


#: zoom length of the control-input panels [s] (the transients of u are short)
U_ZOOM_S = 4.0


def _plots(res: list[ControllerResult], out: Path, saturation_v: float) -> list[Path]:
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    written: list[Path] = []
    for name, fig in build_figures(res, saturation_v).items():
        FigureCanvasAgg(fig)
        path = out / name
        fig.savefig(path, dpi=100)
        written.append(path)
    return written


def build_figures(res: Sequence[ControllerResult], saturation_v: float = 2.5) -> dict[str, Any]:
    """The comparison figures (matplotlib ``Figure`` objects by file name).

    Each angle and input figure shows the whole run and, below it, a zoom panel per step
    of that axis (0.5 s before the step to 80 % of its window; 4 s for the inputs), the
    zoomed windows shaded on the whole-run panel. Where an angle is drawn: the reference
    and the ±2 % settling band around it (shaded), and in the zooms each controller's
    settling instant (dotted, its colour). Where a voltage is drawn: the ±saturation
    lines, inside the axes (±1.3 × saturation). One colour per controller in every figure.
    """
    from matplotlib.figure import Figure

    res = list(res)
    figures: dict[str, Any] = {}
    min_step = res[0].metrics.params.min_step
    color = {r.name: _COLORS[i % len(_COLORS)] for i, r in enumerate(res)}

    def save(fig: Figure, name: str) -> None:
        figures[name] = fig

    def t_of(r: ControllerResult) -> np.ndarray:
        t = r.signal("t_s", "t")
        assert t is not None
        return t

    def angle_panels(fig: Any, gs: Any, row: int, axis: str, label: str,
                     who: list[ControllerResult], legend: bool) -> None:  # fmt: skip
        steps = _steps_of(who[0], axis)
        top = fig.add_subplot(gs[row, :])
        zooms = [fig.add_subplot(gs[row + 1, i]) for i in range(len(steps))]
        t0 = t_of(who[0])
        ref = who[0].signal(f"ref_{axis}_rad", f"ref_{axis}")
        for ax in [top, *zooms]:
            if ref is not None:
                band = _band_around_reference(t0, ref, min_step)
                ax.fill_between(t0, ref - band, ref + band, color=_BAND_COLOR, alpha=0.25,
                                lw=0, label="±2 % settling band")  # fmt: skip
                ax.plot(t0, ref, color="k", ls="--", lw=1.0, label="reference")
            for r in who:
                y = r.signal(f"{axis}_rad", axis)
                if y is not None:
                    ax.plot(t_of(r), y, color=color[r.name], lw=1.2, label=r.name)
            ax.grid(True, alpha=0.3)
        top.set_ylabel(label)
        top.set_xlim(float(t0[0]), float(t0[-1]))
        for s, ax in zip(steps, zooms, strict=True):
            lo, hi = _zoom_span(s)
            ax.set_xlim(lo, hi)
            pad = 0.15 * abs(s.r1 - s.r0)
            ax.set_ylim(min(s.r0, s.r1) - pad, max(s.r0, s.r1) + pad)
            ax.set_title(f"step at {s.t0:g} s: {s.r0:g} → {s.r1:g} rad", fontsize=9)
            ax.set_xlabel("time [s]", fontsize=8)
            ax.tick_params(labelsize=8)
            for r in who:
                st = next((m for m in r.metrics.axis(axis).steps
                           if abs(m.t_start_s - s.t0) < 1e-9), None)  # fmt: skip
                if st is not None and st.settled:
                    ax.axvline(s.t0 + st.settling_time_s, color=color[r.name], ls=":", lw=1.0)
            top.axvspan(lo, hi, color="0.85", alpha=0.35, lw=0)
        if zooms:
            zooms[0].set_ylabel(f"{label} (zoom)", fontsize=8)
        if legend:
            top.legend(loc="upper left", bbox_to_anchor=(1.0, 1.0), fontsize=8)

    for axis, fname, label in (
        ("pitch", "fig16_pitch.png", "pitch θ [rad]"),
        ("yaw", "fig17_yaw.png", "yaw φ [rad]"),
    ):
        n = max(1, len(_steps_of(res[0], axis)))
        fig = Figure(figsize=(13, 7), layout="constrained")
        gs = fig.add_gridspec(2, n, height_ratios=[1.2, 1])
        angle_panels(fig, gs, 0, axis, label, res, legend=True)
        fig.suptitle(f"Comparison of controllers: {axis} angle (shaded: zoomed windows; "
                     "dotted: settling instants)")  # fmt: skip
        save(fig, fname)

    fig = Figure(figsize=(13, 6), layout="constrained")
    axes = fig.subplots(2, 1, sharex=True)
    for ax, rotor_col, label in (
        (axes[0], "main_rotor_rad_s", "main rotor [rad/s]"),
        (axes[1], "tail_rotor_rad_s", "tail rotor [rad/s]"),
    ):
        for r in res:
            w = r.signal(rotor_col)
            if w is not None:
                ax.plot(t_of(r), w, color=color[r.name], lw=1.0, label=r.name)
        ax.set_ylabel(label)
        ax.grid(True, alpha=0.3)
    axes[0].legend(loc="upper left", bbox_to_anchor=(1.0, 1.0), fontsize=8)
    axes[1].set_xlabel("time [s]")
    axes[0].set_title("Rotor speeds")
    save(fig, "fig19_rotor_speeds.png")

    main = next((r for r in res if paper_key(r.name) == "moi"), res[0])
    n = max(1, len(_steps_of(main, "pitch")), len(_steps_of(main, "yaw")))
    fig = Figure(figsize=(13, 11), layout="constrained")
    gs = fig.add_gridspec(4, n, height_ratios=[1.2, 1, 1.2, 1])
    angle_panels(fig, gs, 0, "pitch", "pitch θ [rad]", [main], legend=True)
    angle_panels(fig, gs, 2, "yaw", "yaw φ [rad]", [main], legend=True)
    fig.suptitle(f"Pitch and yaw response: {main.name} (dotted: settling instants)")
    save(fig, "fig20_pitch_yaw.png")

    sat = float(saturation_v)
    fig = Figure(figsize=(13, 11), layout="constrained")
    gs = fig.add_gridspec(4, n, height_ratios=[1.2, 1, 1.2, 1])
    for row, (names, axis, label) in enumerate(
        ((("u1_v", "u1"), "pitch", "u1 [V]"), (("u2_v", "u2"), "yaw", "u2 [V]"))
    ):
        steps = _steps_of(res[0], axis)
        top = fig.add_subplot(gs[2 * row, :])
        zooms = [fig.add_subplot(gs[2 * row + 1, i]) for i in range(len(steps))]
        for ax in [top, *zooms]:
            for r in res:
                u = r.signal(*names)
                if u is not None:
                    ax.plot(t_of(r), u, color=color[r.name], lw=0.9, alpha=0.9, label=r.name)
            for v in (sat, -sat):
                ax.axhline(v, color="r", ls="--", lw=1.0,
                           label=f"±{sat:g} V saturation" if v > 0 else None)  # fmt: skip
            ax.set_ylim(-1.3 * sat, 1.3 * sat)
            ax.grid(True, alpha=0.3)
        top.set_ylabel(label)
        top.set_xlim(float(t_of(res[0])[0]), float(t_of(res[0])[-1]))
        top.legend(loc="upper left", bbox_to_anchor=(1.0, 1.0), fontsize=8)
        for s, ax in zip(steps, zooms, strict=True):
            lo, hi = _zoom_span(s, U_ZOOM_S)
            ax.set_xlim(lo, hi)
            ax.set_title(f"{axis} step at {s.t0:g} s", fontsize=9)
            ax.set_xlabel("time [s]", fontsize=8)
            ax.tick_params(labelsize=8)
            top.axvspan(lo, hi, color="0.85", alpha=0.35, lw=0)
        if zooms:
            zooms[0].set_ylabel(f"{label} (zoom)", fontsize=8)
    fig.suptitle(f"Control inputs after saturation (±{sat:g} V lines; shaded: zoomed windows)")
    save(fig, "fig21_control_inputs.png")
    return figures


def write_report(
    results: Mapping[str, Run | ControllerResult],
    out_dir: str | os.PathLike[str],
    *,
    scenario: str | None = None,
    params: MetricsParams | None = None,
    plots: bool = True,
    saturation_v: float = 2.5,
    title: str = "TRMS controller comparison",
) -> ReportFiles:
    """Write ``report.md``, ``report.json`` and the PNG figures into ``out_dir``.

    Parameters
    ----------
    results : mapping
        ``{controller name: Run or ControllerResult}``, in column order. Names are
        matched to the paper's controllers by :func:`paper_key`.
    out_dir : path
        Created if missing.
    scenario : str, optional
        Name shown in the report.
    params : MetricsParams, optional
        Metric definitions for results given as ``Run``.
    plots : bool
        Write the PNG figures (matplotlib, Agg canvas).
    saturation_v : float
        Limit lines of the control-input figure.

    Returns
    -------
    ReportFiles
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    res = _as_results(results, params)
    by_name = {r.name: r for r in res}
    md = out / "report.md"
    md.write_text(report_markdown(by_name, scenario=scenario, title=title), encoding="utf-8")
    js = out / "report.json"
    js.write_text(
        json.dumps(report_json(by_name, scenario=scenario), indent=2, allow_nan=False) + "\n",
        encoding="utf-8",
    )
    written = _plots(res, out, saturation_v) if plots else []
    return ReportFiles(md, js, tuple(written))


# ------------------------------------------------------------------ robustness part
def _f(x: Any, fmt: str = "") -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "—"
    return format(x, fmt) if fmt else fmt_sig(float(x))


def robustness_markdown(
    names: Sequence[str],
    *,
    margins: Mapping[str, dict[str, Any]] | None = None,
    box: Mapping[str, dict[str, Any]] | None = None,
    experimental: Mapping[str, ControllerResult] | None = None,
    experimental_name: str = "experimental",
    limit: dict[str, Any] | None = None,
) -> str:
    """The four-way robustness tables (Markdown): margins and noise-to-u of the loop the
    runtime closes, the box campaign(s) on the engine, the experimental scenario, and
    (optionally) settling as a multiple of the minimum-time bound.

    ``margins[name]``: ``sim_alpha``/``loop_alpha`` {input, sensor, output}, ``gm_db``,
    ``pm_deg``, ``delay_margin_ms`` [u1, u2, both], ``ms``, ``mt``, ``noise_u_rms_v``,
    ``gamma``, ``box_linear`` {variant: {n_corners, n_corners_unstable, n_interior,
    n_interior_unstable}}, ``delay20`` (the same at a 20 ms loop delay). ``box[label]``:
    a campaign summary (``trms_hil.engine.campaign.summary_json``).
    """
    parts: list[str] = []
    if margins:
        parts += ["## Margins and noise-to-u (linear, the loop the runtime closes)", "",
                  "NDI linearized + controller + plant sampled at 100 Hz (no loop delay unless "
                  "stated). α: balanced disk margin (±gain, ±phase it guarantees); "
                  "simultaneous = both channels at once (μ with D-scales); *sensor* = the angle "
                  "and the rate of an axis scaled together; *angle-only output* = the angles "
                  "alone (harsh for an NDI loop, see `trms_hil.design.margins`). Noise: u rms "
                  "at 0.1° white noise on both angles.", ""]  # fmt: skip
        rows = []

        def row(label: str, fn: Any) -> None:
            rows.append([label] + [fn(margins[n]) if n in margins else "—" for n in names])

        row("γ", lambda m: _f(m.get("gamma")))
        for pt, lab in (("input", "input"), ("sensor", "sensors"), ("output", "angle-only output")):
            row(f"simultaneous α, {lab}", lambda m, pt=pt: _f(m["sim_alpha"].get(pt)))
        for pt, lab in (("input", "input"), ("sensor", "sensors")):
            row(f"weakest loop α, {lab}", lambda m, pt=pt: _f(m["loop_alpha"].get(pt)))
        row("GM u1 / u2 [dB]", lambda m: f"{_f(m['gm_db'][0], '.1f')} / {_f(m['gm_db'][1], '.1f')}")
        row("PM u1 / u2 [°]", lambda m: f"{_f(m['pm_deg'][0], '.1f')} / {_f(m['pm_deg'][1], '.1f')}")
        row("delay margin u1 / u2 / both [ms]",
            lambda m: " / ".join(_f(x) for x in m["delay_margin_ms"]))  # fmt: skip
        row("Ms / Mt", lambda m: f"{_f(m['ms'], '.2f')} / {_f(m['mt'], '.2f')}")
        row("u1 / u2 rms at 0.1° noise [V]",
            lambda m: f"{_f(m['noise_u_rms_v'][0], '.3f')} / {_f(m['noise_u_rms_v'][1], '.3f')}")  # fmt: skip
        row("with 20 ms loop delay: simultaneous α input",
            lambda m: _f(m.get("delay20", {}).get("sim_alpha", {}).get("input")))  # fmt: skip
        for v in (6, 7):
            row(f"linear box ({v}-state): unstable corners / interior",
                lambda m, v=v: "—" if str(v) not in m.get("box_linear", {}) else
                (f"{m['box_linear'][str(v)]['n_corners_unstable']}/{m['box_linear'][str(v)]['n_corners']}"
                 f" / {m['box_linear'][str(v)]['n_interior_unstable']}/{m['box_linear'][str(v)]['n_interior']}"))  # fmt: skip
        parts += [_md_table(["", *names], rows), ""]
    if box:
        for label, summ in box.items():
            ctl = summ["controllers"]
            parts += [f"## Box campaign: {label}", "",
                      f"{summ['plants']} plants ({summ['corners']} corners, {summ['random']} "
                      f"interior, the nominal) of the ±{summ['perturbation']:.0%} box, "
                      f"{summ['variant']}-state plant, scenario {summ['scenario']}, the service's "
                      "loop on the engine; spec: settling <= "
                      f"{summ['spec']['settling_s'][0]:g}/{summ['spec']['settling_s'][1]:g} s, "
                      f"overshoot <= {summ['spec']['overshoot_pct']:g} % (worst step).", ""]  # fmt: skip
            rows = []

            def brow(label: str, fn: Any, rows: list[list[str]] = rows,
                     ctl: dict[str, Any] = ctl) -> None:  # fmt: skip
                rows.append([label] + [fn(ctl[n]) if n in ctl else "—" for n in names])

            brow("stable (no divergence, no limit cycle)",
                 lambda c: f"{fmt_sig(100.0 * c['fraction_stable'])} %")  # fmt: skip
            brow("unstable plants (diverged / limit cycle)",
                 lambda c: f"{c['diverged']} / {c['limit_cycles']}")  # fmt: skip
            brow("meeting the campaign spec (the MOI's)",
                 lambda c: f"{fmt_sig(100.0 * c['fraction_meeting_spec'])} %")  # fmt: skip
            for key, lab in (("pitch.settling_time_s", "settling θ [s]"),
                             ("yaw.settling_time_s", "settling φ [s]"),
                             ("pitch.overshoot_pct", "overshoot θ [%]"),
                             ("yaw.overshoot_pct", "overshoot φ [%]")):  # fmt: skip
                brow(f"{lab} median / p95 / max",
                     lambda c, key=key: " / ".join(_f(c["figures"][key][s]) for s in ("median", "p95", "max")))  # fmt: skip
            brow("peak commanded |u| [V]", lambda c: _f(c.get("peak_u_cmd_v")))
            brow("worst plant", lambda c: c["worst_plant"]["label"])
            parts += [_md_table(["", *names], rows), ""]
    if experimental:
        data = {n: _ours(r) for n, r in experimental.items()}
        parts += [f"## The {experimental_name} scenario (Table 5 figures, simulated)", "",
                  "7-state plant with a seeded ±10 % perturbation, 0.1° noise, the paper's "
                  "0.2/0.1 V input disturbance, 10 ms transport delay each way and the "
                  "actuator filter (`sim/scenarios/experimental.toml`); the paper's rig: "
                  "13.16/12.43 s settling, 2.10/2.59 % overshoot (MOI).", ""]  # fmt: skip
        rows = []
        for lab, key, un in (("settling θ [s]", "settling_pitch_s", "n_unsettled_pitch"),
                             ("settling φ [s]", "settling_yaw_s", "n_unsettled_yaw"),
                             ("rise θ [s]", "rise_pitch_s", None),
                             ("rise φ [s]", "rise_yaw_s", None),
                             ("overshoot θ [%]", "overshoot_pitch_pct", None),
                             ("overshoot φ [%]", "overshoot_yaw_pct", None)):  # fmt: skip
            rows.append([lab] + [_with_flags(data[n][key], int(data[n][un] or 0) if un else 0)
                                 if n in data else "—" for n in names])  # fmt: skip
        parts += [_md_table(["", *names], rows), ""]
    if limit:
        b = limit["bound"]
        parts += ["## Settling as a multiple of the minimum-time bound", "",
                  f"Bound ({limit['bound_note']}): pitch {b['pitch']['step_rad']:g} rad "
                  f"{_f(b['pitch']['settling_time_s'])} s, yaw {b['yaw']['step_rad']:g} rad "
                  f"{_f(b['yaw']['settling_time_s'])} s (`trms_hil.design.limit`).", ""]  # fmt: skip
        by = {r["controller"]: r for r in limit["controllers"]}
        rows = [[lab] + [_f(by[n].get(key)) if n in by else "—" for n in names]
                for lab, key in (("settling θ [s]", "pitch.settling_time_s"),
                                 ("× bound θ", "pitch.multiple"),
                                 ("settling φ [s]", "yaw.settling_time_s"),
                                 ("× bound φ", "yaw.multiple"))]  # fmt: skip
        parts += [_md_table(["", *names], rows), ""]
    return "\n".join(parts) + ("\n" if parts else "")


def robustness_figures(
    names: Sequence[str],
    out_dir: str | os.PathLike[str],
    *,
    margins: Mapping[str, dict[str, Any]] | None = None,
    box_rows: Mapping[str, Sequence[dict[str, Any]]] | None = None,
    spec: tuple[float, float, float] = (2.0, 2.5, 2.0),
    targets: Mapping[str, tuple[float, float, float]] | None = None,
) -> list[Path]:
    """``fig_margins.png`` (disk margins, delay margins, noise-to-u side by side) and
    ``fig_box_<label>.png`` (per controller the distribution of the worst-step settling
    and overshoot over the box plants as empirical CDFs, the campaign spec's bounds dashed
    and, with ``targets``, each controller's own target dotted in its colour)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out_dir)
    files: list[Path] = []
    if margins:
        fig, axs = plt.subplots(1, 3, figsize=(15, 4.6))
        x = np.arange(len(names))
        width = 0.25
        ticks = [n.replace("_", "\n") for n in names]

        def bars(ax: Any, vals: list[Any], k: int, off: float, lab: str,
                 missing: str = "n/a") -> None:  # fmt: skip
            """Bars; a missing value is marked with ``missing``."""
            v = [float(x) if x is not None else 0.0 for x in vals]
            ax.bar(x + off, v, width, label=lab, color=_COLORS[k])
            for xi, raw in zip(x + off, vals):
                if raw is None:
                    ax.text(xi, 0.0, missing, ha="center", va="bottom", fontsize=7, rotation=90)

        for k, (pt, lab) in enumerate((("input", "input (motors)"), ("sensor", "sensors"),
                                       ("output", "angle-only output"))):  # fmt: skip
            bars(axs[0], [margins[n]["sim_alpha"].get(pt) for n in names], k,
                 (k - 1) * width, lab)  # fmt: skip
        axs[0].axhline(0.5, color="k", ls="--", lw=1, label="MOI must 0.5")
        axs[0].axhline(0.4, color="grey", ls=":", lw=1, label="baselines 0.4")
        axs[0].set(title="simultaneous disk margin α (runtime loop)", ylabel="α (–)",
                   xticks=x, xticklabels=ticks)  # fmt: skip
        for k, lab in enumerate(("u1", "u2", "both")):
            bars(axs[1], [margins[n]["delay_margin_ms"][k] for n in names], k,
                 (k - 1) * width, lab, missing="> 1 s")  # fmt: skip
        axs[1].axhline(60, color="k", ls="--", lw=1, label="MOI must 60 ms")
        axs[1].set(title="delay margin (extra loop delay)", ylabel="delay (ms)", xticks=x,
                   xticklabels=ticks)  # fmt: skip
        for k, lab in enumerate(("u1", "u2")):
            bars(axs[2], [margins[n]["noise_u_rms_v"][k] for n in names], k,
                 (k - 0.5) * width, lab)  # fmt: skip
        axs[2].axhline(0.25, color=_COLORS[0], ls="--", lw=1, label="MOI must u1 0.25 V")
        axs[2].axhline(0.15, color=_COLORS[1], ls="--", lw=1, label="MOI must u2 0.15 V")
        axs[2].set(title="u rms at 0.1° white sensor noise", ylabel="voltage rms (V)",
                   xticks=x, xticklabels=ticks)  # fmt: skip
        for a in axs:
            a.legend(fontsize=7)
            a.grid(axis="y", alpha=0.3)
        fig.tight_layout()
        p = out / "fig_margins.png"
        fig.savefig(p, dpi=90)
        plt.close(fig)
        files.append(p)
    for label, rows in (box_rows or {}).items():
        fig, axs = plt.subplots(1, 4, figsize=(16, 4))
        panels = (("pitch.settling_time_s", spec[0], "worst θ settling [s]", 10.0),
                  ("yaw.settling_time_s", spec[1], "worst φ settling [s]", 10.0),
                  ("pitch.overshoot_pct", spec[2], "worst θ overshoot [%]", 20.0),
                  ("yaw.overshoot_pct", spec[2], "worst φ overshoot [%]", 20.0))  # fmt: skip
        for j, (a, (key, bound, lab, cap)) in enumerate(zip(axs, panels)):
            for k, n in enumerate(names):
                v = np.array([float(r.get(key, math.inf)) for r in rows if r["controller"] == n])
                if v.size == 0:
                    continue
                v = np.sort(np.where(np.isfinite(v), np.minimum(v, cap), cap))
                own = (targets or {}).get(n)
                b = bound if own is None else own[min(j, 2)]
                frac = float(np.mean(v <= b))
                a.step(v, np.arange(1, v.size + 1) / v.size, where="post", color=_COLORS[k],
                       label=f"{n} ({fmt_sig(100.0 * frac)} % <= {b:g})")  # fmt: skip
                if own is not None:
                    a.axvline(b, color=_COLORS[k], ls=":", lw=1.2)
            a.axvline(bound, color="k", ls="--", lw=1)
            a.set(xlabel=f"{lab} (capped at {cap:g})", ylabel="fraction of box plants",
                  xlim=(0, cap), ylim=(0, 1.02))  # fmt: skip
            a.grid(alpha=0.3)
            a.legend(fontsize=7, loc="lower right")
        fig.suptitle(f"box campaign {label}: empirical CDF over the plants (dashed: the "
                     "campaign spec; dotted: each controller's own target)")  # fmt: skip
        fig.tight_layout()
        p = out / f"fig_box_{''.join(ch if ch.isalnum() else '_' for ch in label)}.png"
        fig.savefig(p, dpi=90)
        plt.close(fig)
        files.append(p)
    return files


# ------------------------------------------------------------------ four-way summary
def _own_row_fraction(rows: Sequence[dict[str, Any]], name: str,
                      target: tuple[float, float, float]) -> float | None:  # fmt: skip
    """Fraction of a campaign's plants on which ``name`` is stable and its worst step meets
    ``target`` = (settling pitch, settling yaw [s], overshoot [%])."""
    rs = [r for r in rows if r["controller"] == name]
    if not rs:
        return None
    ok = [float(r.get("stable", 0.0)) == 1.0
          and float(r["pitch.settling_time_s"]) <= target[0]
          and float(r["yaw.settling_time_s"]) <= target[1]
          and float(r["pitch.overshoot_pct"]) <= target[2]
          and float(r["yaw.overshoot_pct"]) <= target[2] for r in rs]  # fmt: skip
    return float(np.mean(ok))


def four_way_summary(
    names: Sequence[str],
    targets: Mapping[str, tuple[float, float, float]],
    *,
    nominal: Mapping[str, ControllerResult],
    margins: Mapping[str, dict[str, Any]] | None = None,
    box: Mapping[str, dict[str, Any]] | None = None,
    box_rows: Mapping[str, Sequence[dict[str, Any]]] | None = None,
    experimental: Mapping[str, ControllerResult] | None = None,
    limit: dict[str, Any] | None = None,
    experimental_true: Mapping[str, RunMetrics] | None = None,
) -> dict[str, dict[str, Any]]:
    """Per controller the headline figures of a comparison (JSON-ready, full floats):
    its own target row, nominal settling/overshoot (mean and worst step of the service
    run), settling as a multiple of the minimum-time bound, box fraction stable and meeting
    its own row per campaign, simultaneous α at the input and the sensors, the delay
    margin (both motors), noise-to-u, and the experimental scenario's settling/overshoot."""
    lim = {r["controller"]: r for r in (limit or {}).get("controllers", [])}
    out: dict[str, dict[str, Any]] = {}
    for n in names:
        t = targets.get(n)
        s: dict[str, Any] = {"target": None if t is None else
                             {"settling_s": [t[0], t[1]], "overshoot_pct": t[2]}}  # fmt: skip
        r = nominal.get(n)
        if r is not None:
            for ax in ("pitch", "yaw"):
                a = r.metrics.axis(ax)
                w = a.worst()
                s[f"nominal.{ax}.settling_time_s"] = _num(a.settling_time_s)
                s[f"nominal.{ax}.settling_time_worst_s"] = _num(w.get("settling_time_s"))
                s[f"nominal.{ax}.overshoot_pct"] = _num(w.get("overshoot_pct"))
                s[f"nominal.{ax}.n_unsettled"] = a.n_unsettled
        if n in lim:
            for ax in ("pitch", "yaw"):
                s[f"limit.{ax}.multiple"] = lim[n].get(f"{ax}.multiple")
        for label, summ in (box or {}).items():
            c = summ["controllers"].get(n)
            if c is None:
                continue
            s[f"box.{label}.fraction_stable"] = c["fraction_stable"]
            rows = (box_rows or {}).get(label)
            s[f"box.{label}.fraction_meeting_own_target"] = (
                None if rows is None or t is None else _own_row_fraction(rows, n, t))
        m = (margins or {}).get(n)
        if m is not None:
            s["alpha_sim.input"] = m["sim_alpha"].get("input")
            s["alpha_sim.sensor"] = m["sim_alpha"].get("sensor")
            s["delay_margin_ms.both"] = m["delay_margin_ms"][2]
            s["noise_u_rms_v"] = list(m["noise_u_rms_v"])
        e = (experimental or {}).get(n)
        if e is not None:
            for ax in ("pitch", "yaw"):
                a = e.metrics.axis(ax)
                s[f"experimental.{ax}.settling_time_s"] = _num(a.settling_time_s)
                s[f"experimental.{ax}.overshoot_pct"] = _num(a.overshoot_pct)
                s[f"experimental.{ax}.n_unsettled"] = a.n_unsettled
        et = (experimental_true or {}).get(n)
        if et is not None:
            for ax in ("pitch", "yaw"):
                a = et.axis(ax)
                s[f"experimental_true.{ax}.settling_time_s"] = _num(a.settling_time_s)
                s[f"experimental_true.{ax}.overshoot_pct"] = _num(a.overshoot_pct)
                s[f"experimental_true.{ax}.n_unsettled"] = a.n_unsettled
        out[n] = s
    return out


def summary_markdown(names: Sequence[str], summary: Mapping[str, dict[str, Any]]) -> str:
    """The four-way summary table (Markdown, 3 significant digits, controllers in
    ``names`` order)."""

    def pair(s: dict[str, Any], a: str, b: str, flags: str | None = None) -> str:
        if a not in s and b not in s:
            return "—"
        txt = f"{_f(s.get(a))} / {_f(s.get(b))}"
        if flags:
            nu = sum(int(s.get(flags.format(ax)) or 0) for ax in ("pitch", "yaw"))
            txt += f" ({nu} not settled)" if nu else ""
        return txt

    def pct(x: Any) -> str:
        return "—" if x is None else f"{fmt_sig(100.0 * float(x))} %"

    rows: list[list[str]] = []

    def row(label: str, fn: Any) -> None:
        rows.append([label] + [fn(summary[n]) if n in summary else "—" for n in names])

    row("target: settling θ / φ [s], overshoot [%]",
        lambda s: "—" if s["target"] is None else
        f"≤ {_f(s['target']['settling_s'][0])} / {_f(s['target']['settling_s'][1])}, "
        f"≤ {_f(s['target']['overshoot_pct'])}")  # fmt: skip
    row("nominal settling θ / φ, mean [s]",
        lambda s: pair(s, "nominal.pitch.settling_time_s", "nominal.yaw.settling_time_s",
                       "nominal.{}.n_unsettled"))  # fmt: skip
    row("nominal settling θ / φ, worst step [s]",
        lambda s: pair(s, "nominal.pitch.settling_time_worst_s", "nominal.yaw.settling_time_worst_s"))  # fmt: skip
    row("nominal overshoot θ / φ, worst step [%]",
        lambda s: pair(s, "nominal.pitch.overshoot_pct", "nominal.yaw.overshoot_pct"))
    if any("limit.pitch.multiple" in summary[n] for n in summary):
        row("× minimum-time bound θ / φ",
            lambda s: pair(s, "limit.pitch.multiple", "limit.yaw.multiple"))  # fmt: skip
    labels = sorted({k.split(".")[1] for n in summary for k in summary[n]
                     if k.startswith("box.")}, reverse=True)  # fmt: skip
    for lab in labels:
        row(f"box {lab}: stable", lambda s, lab=lab: pct(s.get(f"box.{lab}.fraction_stable")))
        row(f"box {lab}: meeting its target",
            lambda s, lab=lab: pct(s.get(f"box.{lab}.fraction_meeting_own_target")))  # fmt: skip
    row("simultaneous α input / sensors",
        lambda s: pair(s, "alpha_sim.input", "alpha_sim.sensor"))  # fmt: skip
    row("delay margin, both motors [ms]", lambda s: _f(s.get("delay_margin_ms.both")))
    row("u1 / u2 rms at 0.1° noise [V]",
        lambda s: "—" if "noise_u_rms_v" not in s else
        f"{_f(s['noise_u_rms_v'][0])} / {_f(s['noise_u_rms_v'][1])}")  # fmt: skip
    row("experimental settling θ / φ, mean [s]",
        lambda s: pair(s, "experimental.pitch.settling_time_s", "experimental.yaw.settling_time_s",
                       "experimental.{}.n_unsettled"))  # fmt: skip
    row("experimental overshoot θ / φ, mean [%]",
        lambda s: pair(s, "experimental.pitch.overshoot_pct", "experimental.yaw.overshoot_pct"))  # fmt: skip
    if any("experimental_true.pitch.settling_time_s" in summary[n] for n in summary):
        row("experimental, true angles: settling θ / φ, mean [s]",
            lambda s: pair(s, "experimental_true.pitch.settling_time_s",
                           "experimental_true.yaw.settling_time_s", "experimental_true.{}.n_unsettled"))  # fmt: skip
        row("experimental, true angles: overshoot θ / φ, mean [%]",
            lambda s: pair(s, "experimental_true.pitch.overshoot_pct",
                           "experimental_true.yaw.overshoot_pct"))  # fmt: skip
    head = ["## Summary: the four controllers side by side", "",
            "Each controller against its own target (the paper's row for it; the issue's for "
            "the MOI). Nominal: the service run on this scenario (lockstep). Box: the "
            "campaigns below (stable = no divergence, no limit cycle; meeting its target = "
            "stable and the worst step within the target). α, delay margin, noise: the linear "
            "loop the runtime closes (tables below). Experimental: the service run, measured "
            "on the reported (noisy) angles as Table 5 would be (0.1° noise is 2.3σ of a "
            "0.2 rad step's 2 % band: judged on a smoothed signal, trms_hil.metrics), and the "
            "same scenario on the engine measured on the true angles.", ""]  # fmt: skip
    return "\n".join([*head, _md_table(["", *names], rows), ""]) + "\n"
