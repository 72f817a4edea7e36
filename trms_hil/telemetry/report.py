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
        + [_cell(v["settling_pitch_s"]) for v in t4p.values()],
        ["Settling time φ [s]"]
        + [settling(n, "yaw") for n in names]
        + [_cell(v["settling_yaw_s"]) for v in t4p.values()],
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


def _plots(res: list[ControllerResult], out: Path, saturation_v: float) -> list[Path]:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    written: list[Path] = []

    def save(fig: Figure, name: str) -> None:
        FigureCanvasAgg(fig)
        path = out / name
        fig.savefig(path, dpi=110)
        written.append(path)

    def t_of(r: ControllerResult) -> np.ndarray:
        t = r.signal("t_s", "t")
        assert t is not None
        return t

    for axis, fname, label in (
        ("pitch", "fig16_pitch.png", "pitch θ [rad]"),
        ("yaw", "fig17_yaw.png", "yaw φ [rad]"),
    ):
        fig = Figure(figsize=(9, 4), layout="constrained")
        ax = fig.add_subplot()
        ref = res[0].signal(f"ref_{axis}_rad", f"ref_{axis}")
        if ref is not None:
            ax.plot(t_of(res[0]), ref, "k--", lw=1.2, label="reference")
        for r in res:
            y = r.signal(f"{axis}_rad", axis)
            if y is not None:
                ax.plot(t_of(r), y, lw=1.2, label=r.name)
        ax.set_xlabel("time [s]")
        ax.set_ylabel(label)
        ax.set_title(f"Comparison of controllers: {axis} angle")
        ax.grid(True, alpha=0.3)
        ax.legend(loc="best", fontsize=8)
        save(fig, fname)

    fig = Figure(figsize=(9, 6), layout="constrained")
    axes = fig.subplots(2, 1, sharex=True)
    for ax, rotor_col, label in (
        (axes[0], "main_rotor_rad_s", "main rotor [rad/s]"),
        (axes[1], "tail_rotor_rad_s", "tail rotor [rad/s]"),
    ):
        for r in res:
            w = r.signal(rotor_col)
            if w is not None:
                ax.plot(t_of(r), w, lw=1.0, label=r.name)
        ax.set_ylabel(label)
        ax.grid(True, alpha=0.3)
        ax.legend(loc="best", fontsize=8)
    axes[1].set_xlabel("time [s]")
    axes[0].set_title("Rotor speeds")
    save(fig, "fig19_rotor_speeds.png")

    main = next((r for r in res if paper_key(r.name) == "moi"), res[0])
    fig = Figure(figsize=(9, 6), layout="constrained")
    axes = fig.subplots(2, 1, sharex=True)
    for ax, axis in zip(axes, ("pitch", "yaw"), strict=True):
        ref = main.signal(f"ref_{axis}_rad", f"ref_{axis}")
        y = main.signal(f"{axis}_rad", axis)
        if ref is not None:
            ax.plot(t_of(main), ref, "k--", lw=1.2, label="reference")
        if y is not None:
            ax.plot(t_of(main), y, lw=1.2, label=f"{axis} ({main.name})")
        ax.set_ylabel(f"{axis} [rad]")
        ax.grid(True, alpha=0.3)
        ax.legend(loc="best", fontsize=8)
    axes[1].set_xlabel("time [s]")
    axes[0].set_title(f"Pitch and yaw response: {main.name}")
    save(fig, "fig20_pitch_yaw.png")

    fig = Figure(figsize=(9, 6), layout="constrained")
    axes = fig.subplots(2, 1, sharex=True)
    for ax, names, label in (
        (axes[0], ("u1_v", "u1"), "u1 [V]"),
        (axes[1], ("u2_v", "u2"), "u2 [V]"),
    ):
        for r in res:
            u = r.signal(*names)
            if u is not None:
                ax.plot(t_of(r), u, lw=1.0, label=r.name)
        for s in (saturation_v, -saturation_v):
            ax.axhline(s, color="r", ls=":", lw=1.0)
        ax.set_ylabel(label)
        ax.grid(True, alpha=0.3)
        ax.legend(loc="best", fontsize=8)
    axes[1].set_xlabel("time [s]")
    axes[0].set_title(f"Control inputs (±{saturation_v:g} V saturation)")
    save(fig, "fig21_control_inputs.png")
    return written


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
