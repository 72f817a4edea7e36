"""``trms-hil campaign``: controllers side by side over plants of the ±rel parameter box.

    trms-hil campaign --controller trms_hil/controllers/moi.json lsc=trms_hil/controllers/lsc.json
        [--plants 100] [--corners 2|all] [--perturbation 0.1] [--variant 6|7]
        [--scenario default] [--seed 0] [--vary k1,k2,...] [--settling 2.0,2.5]
        [--overshoot 2.0] [--workers N] [--scheduler tcp://HOST:PORT] [--out DIR] [--json]

Writes ``plants.parquet`` (one row per plant and controller), ``summary.json``,
``histograms.png`` and the worst plant of each controller as a scenario that replays it
(``trms-hil demo --scenario DIR/worst-NAME.scenario.toml``); prints a summary table, or
one JSON object with ``--json``. See ``docs/engine.md``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--controller", nargs="+", required=True, metavar="[NAME=]FILE",
                        help="controller artifacts, side by side (name: the file stem)")
    parser.add_argument("--plants", type=int, default=100, metavar="M",
                        help="random interior plants (default 100)")
    parser.add_argument("--corners", default="2", metavar="K|all",
                        help="box corners: a number (slow and fast first) or all (default 2)")
    parser.add_argument("--perturbation", type=float, default=0.1, metavar="REL",
                        help="half-width of the box (default 0.1 = ±10 %%)")
    parser.add_argument("--variant", type=int, choices=(6, 7), default=7,
                        help="plant model (default 7, the truth plant)")
    parser.add_argument("--scenario", default="default", metavar="NAME|FILE")
    parser.add_argument("--seed", type=int, default=0, help="plant draws and sensor noise")
    parser.add_argument("--vary", metavar="NAMES",
                        help="comma-separated parameters to vary (default: all physical)")
    parser.add_argument("--settling", default="2.0,2.5", metavar="PITCH,YAW",
                        help="spec: worst-step settling bounds [s] (default 2.0,2.5)")
    parser.add_argument("--overshoot", type=float, default=2.0, metavar="PCT",
                        help="spec: worst-step overshoot bound [%%] (default 2)")
    parser.add_argument("--workers", type=int, metavar="N",
                        help="run on a LocalCluster of N processes on 127.0.0.1")
    parser.add_argument("--scheduler", metavar="ADDR",
                        help="run on a dask scheduler, e.g. tcp://HOST:8786")
    parser.add_argument("--out", metavar="DIR", help="output directory (default runs/campaign-TIME)")
    parser.add_argument("--json", action="store_true", help="print one JSON object")


def _controllers(words: list[str], period_s: float):  # type: ignore[no-untyped-def]
    from trms_hil.control.artifact import load_artifact
    from trms_hil.core.errors import ConfigError

    names, arts = [], []
    for w in words:
        name, _, path = w.rpartition("=") if "=" in w else ("", "", w)
        name = name or Path(path).stem
        if name in names:
            raise ConfigError(f"--controller: two controllers named {name!r} (use NAME=FILE)")
        names.append(name)
        arts.append(load_artifact(path, expected_Ts=period_s))
    return names, arts


def _pair(text: str, what: str) -> tuple[float, float]:
    import math

    from trms_hil.core.errors import ConfigError

    try:
        a, b = (float(v) for v in text.split(","))
    except ValueError:
        raise ConfigError(f"{what}: expected PITCH,YAW (two numbers), got {text!r}") from None
    if not (math.isfinite(a) and math.isfinite(b) and a > 0 and b > 0):
        raise ConfigError(f"{what}: bounds must be finite and > 0, got {text!r}")
    return a, b


def run(args: argparse.Namespace) -> int:
    import dataclasses
    import math

    from sim.scenario import load_scenario
    from trms_hil.core.errors import ConfigError
    from trms_hil.engine.campaign import CampaignSpec, run_campaign, summary_json, write_outputs
    from trms_hil.engine.dist import open_executor

    if args.plants < 0:
        raise ConfigError(f"--plants must be >= 0, got {args.plants}")
    corners: int | str = args.corners
    if corners != "all":
        try:
            corners = int(args.corners)
        except ValueError:
            raise ConfigError(f"--corners: a number or 'all', got {args.corners!r}") from None
        if corners < 0:
            raise ConfigError(f"--corners must be >= 0, got {corners}")
    if not (math.isfinite(args.perturbation) and 0.0 <= args.perturbation < 1.0):
        raise ConfigError(f"--perturbation must be in [0, 1), got {args.perturbation}")
    if not (math.isfinite(args.overshoot) and args.overshoot > 0):
        raise ConfigError(f"--overshoot must be > 0, got {args.overshoot}")
    if args.workers is not None and args.workers < 1:
        raise ConfigError(f"--workers must be >= 1, got {args.workers}")
    scenario = dataclasses.replace(load_scenario(args.scenario), plant_variant=args.variant)
    names, arts = _controllers(args.controller, scenario.period_s)
    spec = CampaignSpec(scenario, args.plants, corners, args.perturbation, seed=args.seed,  # type: ignore[arg-type]
                        settling_s=_pair(args.settling, "--settling"),
                        overshoot_pct=args.overshoot)  # fmt: skip
    if args.vary:
        spec = dataclasses.replace(
            spec, vary=tuple(v.strip() for v in args.vary.split(",") if v.strip())
        )
    spec.box()  # validates the varied names and the perturbation
    out = Path(args.out) if args.out else Path("runs") / time.strftime("campaign-%Y%m%d-%H%M%S")
    from trms_hil.cli.paths import check_output_dir

    check_output_dir(out)  # a file there is one line, before the campaign runs
    bar = None
    progress = None
    if sys.stderr.isatty():
        from rich.progress import (
            BarColumn,
            MofNCompleteColumn,
            Progress,
            TextColumn,
            TimeElapsedColumn,  # fmt: skip
            TimeRemainingColumn,
        )

        bar = Progress(TextColumn("campaign"), BarColumn(), MofNCompleteColumn(),
                       TextColumn("loops"), TimeElapsedColumn(), TextColumn("ETA"),
                       TimeRemainingColumn(), transient=True)  # fmt: skip
        task = bar.add_task("campaign", total=None)

        def progress(done: int, total: int) -> None:
            bar.update(task, completed=done, total=total)

        bar.start()
    try:
        with open_executor(args.workers, args.scheduler) as ex:
            res = run_campaign(arts, names, spec, ex, progress)
    finally:
        if bar is not None:
            bar.stop()
    files = write_outputs(res, out)
    doc = summary_json(res, files)
    if args.json:
        print(json.dumps(doc, allow_nan=False))
    else:
        _print(doc)
    return 0


def _print(doc: dict) -> None:  # type: ignore[type-arg]
    from rich.console import Console
    from rich.table import Table

    def f(v: object) -> str:
        return "n/a" if v is None else f"{v:.3g}"  # type: ignore[str-format]

    t = Table(title=f"campaign: {doc['plants']} plants ({doc['corners']} corners) of the "
                    f"±{doc['perturbation']:.0%} box, scenario {doc['scenario']}, "
                    f"{doc['variant']}-state plant")  # fmt: skip
    t.add_column("figure")
    names = list(doc["controllers"])
    for n in names:
        t.add_column(n + " (median / p95 / max)")
    t.add_row("stable", *[f"{doc['controllers'][n]['fraction_stable']:.1%}" for n in names])
    t.add_row("meets spec", *[f"{doc['controllers'][n]['fraction_meeting_spec']:.1%}"
                              for n in names])  # fmt: skip
    for key in ("pitch.settling_time_s", "yaw.settling_time_s", "pitch.overshoot_pct",
                "yaw.overshoot_pct", "pitch.rise_time_s", "yaw.rise_time_s",
                "pitch.steady_state_error_rad", "yaw.steady_state_error_rad",
                "pitch.u_cmd_peak_v", "yaw.u_cmd_peak_v"):  # fmt: skip
        t.add_row(key, *[" / ".join(f(doc["controllers"][n]["figures"][key][s])
                                    for s in ("median", "p95", "max")) for n in names])  # fmt: skip
    t.add_row("worst plant", *[f"{doc['controllers'][n]['worst_plant']['label']}"
                               for n in names])  # fmt: skip
    console = Console()
    console.print(t)
    for n in names:
        w = doc["controllers"][n]["worst_plant"]
        console.print(f"{n}: replay the worst plant: trms-hil demo --scenario "
                      f"{w['replay_scenario']}")  # fmt: skip
    console.print(f"files: {doc['files']['table']}, {doc['files']['summary']}, "
                  f"{doc['files']['histograms']}")  # fmt: skip
