"""``trms-hil compare``: every shipped controller side by side, through the service.

Runs PID, H∞ loop shaping, H∞ mixed sensitivity and H∞ MOI (``trms_hil/controllers/``)
on the same scenario through the HIL service loop and the virtual rig (in-process
lockstep by default, ``--link mavlink`` for the rig process over UDP), one run directory
each, then writes the paper's Tables 4 and 5 beside ours (report.md, report.json) and
the figures like the paper's Figs 16, 17, 19, 20 and 21. Then, for the same four:

- the ``experimental`` scenario (``--experimental``; the rig-like conditions: 7-state
  perturbed plant, 0.1° noise, disturbances, 10 ms delay each way, actuator filter),
  through the service as well (``experimental/NAME``, its Table 5 and figures);
- margins and noise-to-u of the loop the runtime closes (``trms_hil.design.margins``, no
  delay and a 20 ms loop delay) and linear stability over the ±10 % box;
- the box campaign on the engine (``--box-plants`` interior plants and ``--box-corners``
  corners, the 7- and 6-state plants, ``box-7state/``, ``box-6state/``);

as tables in report.md/report.json and the figures fig_margins.png, fig_box_*.png.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any

#: (report name, artifact file) in column order; the names match the paper's columns
CONTROLLERS = (
    ("pid", "pid.json"),
    ("loop_shaping", "lsc.json"),
    ("mixed_sensitivity", "mixsyn.json"),
    ("moi", "moi.json"),
)

#: each controller's own target, (settling pitch, settling yaw [s], overshoot [%]): the
#: paper's Table 4 rows for loop shaping and mixed sensitivity, issue 10's rows for PID and
#: the MOI controller (its must)
TARGETS = {
    "pid": (5.0, 5.0, 10.0),
    "loop_shaping": (3.5, 4.0, 5.0),
    "mixed_sensitivity": (3.2, 3.6, 5.0),
    "moi": (2.0, 2.5, 2.0),
}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--scenario", default="default", metavar="NAME|FILE")
    parser.add_argument("--link", choices=("inproc", "mavlink"), default="inproc")
    parser.add_argument("--out", metavar="DIR", help="output directory (default runs/compare-TIME)")
    parser.add_argument("--no-plots", action="store_true", help="tables only")
    parser.add_argument("--experimental", default="experimental", metavar="NAME|FILE",
                        help="the experimental-condition scenario ('' to skip)")  # fmt: skip
    parser.add_argument("--box-plants", type=int, default=1000,
                        help="interior plants of the box campaign (0: no campaign)")  # fmt: skip
    parser.add_argument("--box-corners", type=int, default=256, help="corners of the box campaign")
    parser.add_argument("--workers", type=int, default=None,
                        help="LocalCluster workers for the box campaign (default in process)")  # fmt: skip
    parser.add_argument("--no-margins", action="store_true", help="skip the linear margins")
    parser.add_argument("--no-limit", action="store_true",
                        help="skip the minimum-time bound (about 1 min) and the multiples of it")  # fmt: skip
    parser.add_argument("--json", action="store_true", help="print one JSON object")


def _run_all(args: argparse.Namespace, available: list[tuple[str, Path]], scenario: Any,
             scenario_arg: str, out: Path) -> tuple[dict[str, Any], dict[str, str]]:  # fmt: skip
    import subprocess
    import sys

    from trms_hil.core.errors import LinkError, TrmsError
    from trms_hil.runtime.service import ServiceConfig
    from trms_hil.telemetry.archive import read_run

    runs = {}
    failsafes = {}
    for name, path in available:
        run_dir = out / name
        if args.link == "inproc":
            from trms_hil.links.base import open_link
            from trms_hil.runtime.session import config_for_scenario, run_session

            cfg = config_for_scenario(ServiceConfig(), scenario, pacing="lockstep", rerun=False)
            with open_link("inproc", scenario=scenario) as link:
                summary = run_session(link, controller_path=path, scenario=scenario, config=cfg,
                                      run_dir=run_dir, duration_s=scenario.duration_s,
                                      gcs_url="")  # fmt: skip
            failsafes[name] = summary.failsafe_reason
        else:
            proc = subprocess.run(
                [sys.executable, "-m", "trms_hil", "demo", "--controller", str(path),
                 "--scenario", scenario_arg, "--no-rerun", "--out", str(run_dir), "--json"],
                capture_output=True, text=True,
            )  # fmt: skip
            if proc.returncode in (2, 3):  # bad input / rig unreachable: the demo said why
                err = proc.stderr.strip().splitlines()
                exc = LinkError if proc.returncode == 3 else TrmsError
                raise exc(f"{name}: {err[-1] if err else f'demo exit {proc.returncode}'}")
            failsafes[name] = "NONE" if proc.returncode == 0 else f"exit {proc.returncode}"
        runs[name] = read_run(run_dir)
    return runs, failsafes


def margins_of(art: Any) -> dict[str, Any]:
    """The margin figures of one artifact for the report (see
    :func:`trms_hil.telemetry.report.robustness_markdown`)."""
    from trms_hil.design.margins import box_stability, robustness

    def summ(r: Any) -> dict[str, Any]:
        if not r.stable:
            return {"stable": False}
        loop = {}
        for pt in ("input", "sensor", "output"):
            a = [c.disk_alpha for c in r.channels if c.point == pt]
            loop[pt] = min(a) if a else None
        ins = [r.channel("input", "u1"), r.channel("input", "u2")]
        return {
            "stable": True,
            "sim_alpha": {s.point: s.alpha for s in r.simultaneous},
            "loop_alpha": loop,
            "gm_db": [c.gain_margin_db for c in ins],
            "pm_deg": [c.phase_margin_deg for c in ins],
            "delay_margin_ms": [c.delay_margin_s * 1e3 for c in ins] + [r.common_delay_margin_s * 1e3],
            "ms": max(r.ms_input, r.ms_output),
            "mt": max(r.mt_input, r.mt_output),
            "noise_u_rms_v": [float(x) for x in r.noise.u_rms_v] if r.noise else [None, None],
        }  # fmt: skip

    out = summ(robustness(art))
    out["gamma"] = art.gamma
    out["delay20"] = summ(robustness(art, delay_s=0.02))
    out["box_linear"] = {str(v): box_stability(art, n_interior=1000, max_corners=1024, variant=v)
                         .as_dict() for v in (6, 7)}  # fmt: skip
    if not out["stable"]:
        out.update({"sim_alpha": {}, "loop_alpha": {}, "gm_db": [None] * 2, "pm_deg": [None] * 2,
                    "delay_margin_ms": [None] * 3, "ms": None, "mt": None,
                    "noise_u_rms_v": [None] * 2})  # fmt: skip
    return out


def experimental_true_angles(arts: dict[str, Any], scenario: Any) -> dict[str, Any]:
    """Table 5 metrics of the *true* angles of each controller on ``scenario`` (the engine,
    the scenario's own perturbed plant and noise seed). With the paper's 0.1° noise the
    measured angle leaves a 0.2 rad step's 2 % band (2.3σ) every few dozen samples; the
    service run's figures, on what the rig reports, are judged on a smoothed signal
    (trms_hil.metrics, "Noisy recordings"), and the true angle is the check on them."""
    import numpy as np

    from trms_hil.engine.batch import simulate_batch
    from trms_hil.metrics import compute_metrics

    names = list(arts)
    p = scenario.plant_params()
    b = simulate_batch([arts[n] for n in names], scenario, [p] * len(names),
                       controller_index=list(range(len(names))))  # fmt: skip
    out = {}
    for i, n in enumerate(names):
        run = np.flatnonzero(b.state[i] == 2)
        k = int(run[0]) if run.size else 0
        out[n] = compute_metrics(b.t_s[k:], b.ref[k:, 0], b.y_true[i, k:, 0], b.ref[k:, 1],
                                 b.y_true[i, k:, 1], b.u[i, k:, 0], b.u[i, k:, 1],
                                 state=b.state[i, k:], end_s=scenario.duration_s)  # fmt: skip
    return out


def run(args: argparse.Namespace) -> int:
    import dataclasses

    from sim.scenario import load_scenario
    from trms_hil.cli.paths import check_output_dir
    from trms_hil.core.errors import ConfigError, TrmsError
    from trms_hil.runtime.session import DEFAULT_CONTROLLER
    from trms_hil.telemetry.report import (
        ControllerResult,
        build_figures,
        four_way_summary,
        robustness_figures,
        robustness_markdown,
        summary_markdown,
        write_report,
    )

    t0 = time.perf_counter()
    out = Path(args.out) if args.out else Path("runs") / time.strftime("compare-%Y%m%d-%H%M%S")
    check_output_dir(out, "--out")
    if args.box_plants < 0 or args.box_corners < 0:
        raise ConfigError("--box-plants and --box-corners: must be >= 0")
    scenario = load_scenario(args.scenario)
    exp_sc = load_scenario(args.experimental) if args.experimental else None
    folder = DEFAULT_CONTROLLER.parent
    available = [(name, folder / f) for name, f in CONTROLLERS if (folder / f).exists()]
    missing = [f for _, f in CONTROLLERS if not (folder / f).exists()]
    if not available:
        raise TrmsError(f"no controller artifacts in {folder}")
    names = [n for n, _ in available]
    runs, failsafes = _run_all(args, available, scenario, args.scenario, out)
    files = write_report(runs, out, scenario=scenario.name, plots=not args.no_plots,
                         saturation_v=scenario.actuators.saturation_v)  # fmt: skip
    report = json.loads(files.json.read_text())
    extra_figs: list[Path] = []
    experimental = None
    exp_failsafes: dict[str, str] = {}
    if exp_sc is not None:
        exp_runs, exp_failsafes = _run_all(args, available, exp_sc, args.experimental,
                                           out / "experimental")  # fmt: skip
        experimental = {n: ControllerResult.from_run(n, r) for n, r in exp_runs.items()}
        if not args.no_plots:
            figs = build_figures(list(experimental.values()), exp_sc.actuators.saturation_v)
            for fname, fig in figs.items():
                p = out / f"experimental_{fname}"
                fig.savefig(p, dpi=90)
                extra_figs.append(p)
    from trms_hil.control.artifact import load_artifact

    arts = {n: load_artifact(p) for n, p in available}
    exp_true = None if exp_sc is None else experimental_true_angles(arts, exp_sc)
    margins = None if args.no_margins else {n: margins_of(a) for n, a in arts.items()}
    box: dict[str, Any] = {}
    box_rows: dict[str, Any] = {}
    if args.box_plants or args.box_corners:
        from trms_hil.engine.campaign import CampaignSpec, run_campaign, summary_json, write_outputs
        from trms_hil.engine.dist import open_executor

        with open_executor(args.workers if args.workers and args.workers > 1 else None) as ex:
            for variant in (7, 6):
                sc = dataclasses.replace(scenario, plant_variant=variant)
                spec = CampaignSpec(sc, plants=args.box_plants, corners=args.box_corners)
                res = run_campaign([arts[n] for n in names], names, spec, executor=ex)
                label = f"{variant}-state"
                write_outputs(res, out / f"box-{variant}state")
                box[label] = summary_json(res)
                box_rows[label] = res.rows
    limit = None
    if not args.no_limit:
        from trms_hil.design.analysis import limit_report

        limit = limit_report(arts, scenario)
    nominal = {n: ControllerResult.from_run(n, r) for n, r in runs.items()}
    summary = four_way_summary(names, TARGETS, nominal=nominal, margins=margins, box=box or None,
                               box_rows=box_rows, experimental=experimental, limit=limit,
                               experimental_true=exp_true)  # fmt: skip
    md = robustness_markdown(names, margins=margins, box=box or None, experimental=experimental,
                             experimental_name=exp_sc.name if exp_sc else "", limit=limit)  # fmt: skip
    tables = files.markdown.read_text(encoding="utf-8")
    title, _, rest = tables.partition("\n")
    files.markdown.write_text(f"{title}\n\n{summary_markdown(names, summary)}{rest}"
                              + ("\n" + md if md.strip() else ""), encoding="utf-8")  # fmt: skip
    if not args.no_plots:
        extra_figs += robustness_figures(names, out, margins=margins, box_rows=box_rows,
                                         targets=TARGETS)  # fmt: skip
    report["summary"] = summary
    report["robustness"] = {
        "margins": margins,
        "box": box,
        "experimental": {n: r.metrics.to_json() for n, r in (experimental or {}).items()},
        "experimental_failsafes": exp_failsafes,
        "experimental_true_angles": {n: m.to_json() for n, m in (exp_true or {}).items()},
        "limit": limit,
    }
    report = _clean(report)
    files.json.write_text(json.dumps(report, indent=2, allow_nan=False) + "\n")
    result = {
        "out_dir": str(out),
        "controllers": names,
        "missing_artifacts": missing,
        "failsafes": failsafes,
        "report": report,
        "figures": [str(p) for p in [*files.plots, *extra_figs]],
        "wall_s": round(time.perf_counter() - t0, 3),
    }
    if args.json:
        print(json.dumps(_clean(result), allow_nan=False))
    else:
        print(files.markdown.read_text())
        if missing:
            print(f"(not run: {', '.join(missing)} not found in {folder})")
        print(f"written: {files.markdown}, {files.json}, {len(result['figures'])} figures")
    return 0


def _clean(v: Any) -> Any:
    """JSON-ready copy: numpy scalars as Python numbers, non-finite floats as None."""
    import math

    import numpy as np

    if isinstance(v, dict):
        return {str(k): _clean(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_clean(x) for x in v]
    if isinstance(v, np.generic):
        v = v.item()
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v
