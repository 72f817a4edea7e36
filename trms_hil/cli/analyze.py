"""``trms-hil analyze --controller FILE [FILE ...] [--out DIR] [--json] [--limit]``.

For each artifact: γ, controller order, closed-loop poles, the margins of the design loop,
the robustness of the loop the runtime closes (``trms_hil.design.margins``: disk margins at
the input, the sensors and the angle-only output, loop at a time and simultaneous; GM/PM;
delay margins; Ms, Mt; noise-to-u), linear stability over the ±10 % box (6- and 7-state)
and the linear box screen of the step responses; ``--out`` writes the plots.
``--limit`` adds the minimum-time settling bound of the scenario's steps under the
saturation (``trms_hil.design.limit``) and every controller's nominal settling as a
multiple of it (without ``--controller``: the four shipped controllers).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Any


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--controller", nargs="+", metavar="FILE",
                        help="controller artifact(s) (JSON); with --limit, default the shipped ones")  # fmt: skip
    parser.add_argument("--out", default=None, help="directory for the PNG plots (none if omitted)")
    parser.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    parser.add_argument("--delay-s", type=float, default=0.0, metavar="S",
                        help="also the robustness with this loop delay (e.g. 0.02 for 10 ms each way)")  # fmt: skip
    parser.add_argument("--limit", action="store_true",
                        help="minimum-time settling bound and each controller's settling as a multiple")  # fmt: skip
    parser.add_argument("--scenario", default="default", metavar="NAME|FILE",
                        help="scenario of --limit (steps, saturation, nominal runs)")  # fmt: skip


def _fmt(x: Any, spec: str = ".3g") -> str:
    return "n/a" if x is None else format(x, spec)


def _print_one(res: dict[str, Any]) -> None:
    g = res["gamma"]
    print(
        f"{res['controller']}: kind {res['kind']} ({res['structure']}), order {res['controller_order']}, "
        f"gamma {'-' if g is None else f'{g:.4f}'}, Ts {res['Ts']} s"
    )
    print(
        f"closed-loop spectral radius {res['closed_loop_spectral_radius']:.5f}, "
        f"slowest pole {res['slowest_pole_s']:.4g} 1/s"
    )
    print("design loop (controller + design plant), at the plant input:")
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
            f"  linear {ax}: rise {_fmt(ls.get(f'{ax}.rise_time_s'))} s, settling "
            f"{_fmt(ls.get(f'{ax}.settling_time_s'))} s, overshoot "
            f"{_fmt(ls.get(f'{ax}.overshoot_pct'))} %"
        )
    for key, label in (("robustness", "runtime loop (NDI + controller + plant), no delay"),
                       ("robustness_delay", "runtime loop with the loop delay")):  # fmt: skip
        r = res.get(key)
        if r is None:
            continue
        suffix = "" if key == "robustness" else f" {r['delay_s']} s"
        print(f"{label}{suffix}:")
        if not r["stable"]:
            print(f"  UNSTABLE (spectral radius {r['spectral_radius']})")
            continue
        for sm in r["simultaneous"]:
            print(f"  simultaneous {sm['point']:>6}: alpha {_fmt(sm['alpha'])} "
                  f"(±{_fmt(sm['gain_margin_db'], '.1f')} dB, ±{_fmt(sm['phase_margin_deg'], '.1f')} deg)")  # fmt: skip
        for c in r["channels"]:
            dm = c.get("delay_margin_s")
            print(f"  {c['point']:>6} {c['channel']:>5}: alpha {_fmt(c['disk_alpha'])}, "
                  f"GM {_fmt(c['gain_margin_db'], '.1f')} dB, PM {_fmt(c['phase_margin_deg'], '.1f')} deg"
                  + (f", delay margin {dm * 1e3:.1f} ms" if dm is not None else ""))  # fmt: skip
        n = r["noise"]
        print(f"  Ms {_fmt(r['ms_input'])}/{_fmt(r['ms_output'])} (in/out), Mt "
              f"{_fmt(r['mt_input'])}/{_fmt(r['mt_output'])}; noise {n['noise_std_rad']:.3g} rad -> "
              f"u1 {_fmt(n['u_rms_v'][0])} V rms, u2 {_fmt(n['u_rms_v'][1])} V rms")  # fmt: skip
        ur = n.get("u_rms_rate_v")
        if ur is not None:
            tot = [math.hypot(a, b) for a, b in zip(n["u_rms_v"], ur)]
            print(f"  rate noise {n['rate_noise_std_rad_s']:.3g} rad/s -> u1 {_fmt(ur[0])} V rms, "
                  f"u2 {_fmt(ur[1])} V rms; both noises -> u1 {_fmt(tot[0])}, u2 {_fmt(tot[1])} V rms")  # fmt: skip
    box = res.get("box")
    if box:
        for v in (6, 7):
            b = box[f"stability_{v}"]
            print(f"box ±{b['rel']:.0%} ({v}-state, linear): {b['n_corners_unstable']}/{b['n_corners']} "
                  f"corners{' (all)' if b['all_corners'] else ''} and {b['n_interior_unstable']}/"
                  f"{b['n_interior']} interior plants unstable, worst radius {b['worst_radius']:.5f}")  # fmt: skip
        st = box["steps"]
        print(f"box step screen (linear, {st['n_plants']} plants): {st['fraction_meeting_spec']:.1%} meet "
              f"2.0/2.5 s and 2 % (corners {st.get('fraction_meeting_spec_corner', 0):.1%}, interior "
              f"{st.get('fraction_meeting_spec_random', 0):.1%}); worst settling "
              f"{_fmt(st['pitch.settling_time_s'])}/{_fmt(st['yaw.settling_time_s'])} s")  # fmt: skip


def run(args: argparse.Namespace) -> int:
    from trms_hil.cli.paths import check_output_dir
    from trms_hil.control.artifact import load_artifact
    from trms_hil.core.errors import ConfigError
    from trms_hil.design.analysis import (
        analyze_artifact,
        limit_report,
        plot_artifact,
        robustness_report,
    )

    if args.out:
        check_output_dir(args.out, "--out")
    if not (args.delay_s >= 0 and args.delay_s < 1):
        raise ConfigError(f"--delay-s: must be in [0, 1) s (got {args.delay_s!r})")
    files = list(args.controller or [])
    if not files and not args.limit:
        raise ConfigError("--controller: give at least one artifact (or --limit)")
    if not files:
        from trms_hil.cli.compare import CONTROLLERS
        from trms_hil.runtime.session import DEFAULT_CONTROLLER

        folder = DEFAULT_CONTROLLER.parent
        files = [str(folder / f) for _, f in CONTROLLERS if (folder / f).exists()]
    arts = {f: load_artifact(f) for f in files}
    results = []
    for f, art in arts.items():
        res = analyze_artifact(art)
        res["controller"] = str(f)
        res.update(robustness_report(art, args.delay_s))
        if args.out:
            sub = Path(args.out) if len(arts) == 1 else Path(args.out) / Path(f).stem
            res["plots"] = plot_artifact(art, sub)
        results.append(res)
    limit = None
    if args.limit:
        from sim.scenario import load_scenario

        limit = limit_report({Path(f).stem: a for f, a in arts.items()},
                             load_scenario(args.scenario))  # fmt: skip
    if args.json:
        if len(results) == 1 and limit is None:
            out: dict[str, Any] = results[0]
        else:
            out = {"controllers": results}
            if limit is not None:
                out["limit"] = limit
        print(json.dumps(out, allow_nan=False))
        return 0
    for res in results:
        _print_one(res)
        for p in res.get("plots", []):
            print(f"  wrote {p}", file=sys.stdout)
    if limit is not None:
        b = limit["bound"]
        print(f"minimum-time bound ({limit['scenario']}; {limit['bound_note']}): pitch "
              f"{b['pitch']['step_rad']} rad {b['pitch']['settling_time_s']:.2f} s, yaw "
              f"{b['yaw']['step_rad']} rad {b['yaw']['settling_time_s']:.2f} s")  # fmt: skip
        print(f"  {'controller':<14} {'pitch s':>8} {'x bound':>8} {'yaw s':>8} {'x bound':>8}")
        for row in limit["controllers"]:
            print(f"  {row['controller']:<14} {_fmt(row['pitch.settling_time_s']):>8} "
                  f"{_fmt(row['pitch.multiple']):>8} {_fmt(row['yaw.settling_time_s']):>8} "
                  f"{_fmt(row['yaw.multiple']):>8}")  # fmt: skip
    return 0
