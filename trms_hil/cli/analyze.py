"""``trms-hil analyze --controller FILE [--out DIR] [--json]``: γ, poles, margins, plots."""

from __future__ import annotations

import argparse
import json
import sys


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--controller", required=True, help="controller artifact (JSON)")
    parser.add_argument("--out", default=None, help="directory for the PNG plots (none if omitted)")
    parser.add_argument("--json", action="store_true", help="print one JSON object on stdout")


def run(args: argparse.Namespace) -> int:
    from trms_hil.control.artifact import load_artifact
    from trms_hil.design.analysis import analyze_artifact, plot_artifact

    art = load_artifact(args.controller)
    res = analyze_artifact(art)
    res["controller"] = str(args.controller)
    if args.out:
        res["plots"] = plot_artifact(art, args.out)
    if args.json:
        print(json.dumps(res, allow_nan=False))
        return 0
    g = res["gamma"]
    print(
        f"{args.controller}: kind {res['kind']} ({res['structure']}), order {res['controller_order']}, "
        f"gamma {'-' if g is None else f'{g:.4f}'}, Ts {res['Ts']} s"
    )
    print(
        f"closed-loop spectral radius {res['closed_loop_spectral_radius']:.5f}, "
        f"slowest pole {res['slowest_pole_s']:.4g} 1/s"
    )
    for m in res["margins"]:
        gm, pm = m["gain_margin_db"], m["phase_margin_deg"]
        print(
            f"  {m['channel']:>9}: GM {'n/a' if gm is None else f'{gm:.1f}'} dB, "
            f"PM {'n/a' if pm is None else f'{pm:.1f}'} deg, disk alpha {m['disk_alpha']:.3f} "
            f"(±{m['disk_gain_margin_db']:.1f} dB, ±{m['disk_phase_margin_deg']:.1f} deg)"
        )
    ls = res["linear_step"]
    for ax in ("pitch", "yaw"):
        print(
            f"  linear {ax}: rise {ls.get(f'{ax}.rise_time_s')} s, settling "
            f"{ls.get(f'{ax}.settling_time_s')} s, overshoot {ls.get(f'{ax}.overshoot_pct')} %"
        )
    for p in res.get("plots", []):
        print(f"  wrote {p}", file=sys.stdout)
    return 0
