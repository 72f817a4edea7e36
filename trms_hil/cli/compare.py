"""``trms-hil compare``: every shipped controller on one scenario, through the service.

Runs PID, H∞ loop shaping, H∞ mixed sensitivity and H∞ MOI (``trms_hil/controllers/``)
on the same scenario through the HIL service loop and the virtual rig (in-process
lockstep by default, ``--link mavlink`` for the rig process over UDP), one run directory
each, then writes the paper's Tables 4 and 5 beside ours (report.md, report.json) and
the figures like the paper's Figs 16, 17, 19, 20 and 21.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

#: (report name, artifact file) in column order; the names match the paper's columns
CONTROLLERS = (
    ("pid", "pid.json"),
    ("loop_shaping", "lsc.json"),
    ("mixed_sensitivity", "mixsyn.json"),
    ("moi", "moi.json"),
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--scenario", default="default", metavar="NAME|FILE")
    parser.add_argument("--link", choices=("inproc", "mavlink"), default="inproc")
    parser.add_argument("--out", metavar="DIR", help="output directory (default runs/compare-TIME)")
    parser.add_argument("--no-plots", action="store_true", help="tables only")
    parser.add_argument("--json", action="store_true", help="print one JSON object")


def run(args: argparse.Namespace) -> int:
    import subprocess
    import sys

    from sim.scenario import load_scenario
    from trms_hil.cli.paths import check_output_dir
    from trms_hil.core.errors import LinkError, TrmsError
    from trms_hil.runtime.service import ServiceConfig
    from trms_hil.runtime.session import DEFAULT_CONTROLLER
    from trms_hil.telemetry.archive import read_run
    from trms_hil.telemetry.report import write_report

    t0 = time.perf_counter()
    out = Path(args.out) if args.out else Path("runs") / time.strftime("compare-%Y%m%d-%H%M%S")
    check_output_dir(out, "--out")
    scenario = load_scenario(args.scenario)
    folder = DEFAULT_CONTROLLER.parent
    available = [(name, folder / f) for name, f in CONTROLLERS if (folder / f).exists()]
    missing = [f for _, f in CONTROLLERS if not (folder / f).exists()]
    if not available:
        raise TrmsError(f"no controller artifacts in {folder}")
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
                 "--scenario", args.scenario, "--no-rerun", "--out", str(run_dir), "--json"],
                capture_output=True, text=True,
            )  # fmt: skip
            if proc.returncode in (2, 3):  # bad input / rig unreachable: the demo said why
                err = proc.stderr.strip().splitlines()
                exc = LinkError if proc.returncode == 3 else TrmsError
                raise exc(f"{name}: {err[-1] if err else f'demo exit {proc.returncode}'}")
            failsafes[name] = "NONE" if proc.returncode == 0 else f"exit {proc.returncode}"
        runs[name] = read_run(run_dir)
    files = write_report(runs, out, scenario=scenario.name, plots=not args.no_plots,
                         saturation_v=scenario.actuators.saturation_v)  # fmt: skip
    report = json.loads(files.json.read_text())
    result = {
        "out_dir": str(out),
        "controllers": [n for n, _ in available],
        "missing_artifacts": missing,
        "failsafes": failsafes,
        "report": report,
        "wall_s": round(time.perf_counter() - t0, 3),
    }
    if args.json:
        print(json.dumps(result))
    else:
        print(files.markdown.read_text())
        if missing:
            print(f"(not run: {', '.join(missing)} not found in {folder})")
        print(f"written: {files.markdown}, {files.json}, {len(files.plots)} figures")
    return 0
