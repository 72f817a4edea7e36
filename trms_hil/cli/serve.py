"""``trms-hil serve``: the HIL service against a rig (or a virtual rig started by hand).

    trms-hil serve --link mavlink:serial:/dev/ttyUSB0:921600 --controller moi.json
    trms-hil serve --link can:socketcan:can0 --controller moi.json --config service.toml

The rig stays disarmed until a ground station arms it (COMMAND_LONG
MAV_CMD_COMPONENT_ARM_DISARM on the ``[gcs]`` URL), or ``--arm`` is given. SIGINT/SIGTERM:
the safe command goes out, the rig is disarmed, telemetry is flushed, exit 0.

On a terminal a live status line shows the state, the cycle's lateness, the last pitch
and yaw and the link counters (not with ``--quiet`` or ``--json``). In real time the loop
asks for SCHED_FIFO and locked memory where permitted; the end-of-run line says what was
granted (docs/service.md).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from trms_hil.cli import seconds

    parser.add_argument("--link", required=True, help="link URL, e.g. mavlink:udpin:0.0.0.0:14560")
    parser.add_argument("--controller", required=True, metavar="FILE", help="controller artifact")
    parser.add_argument("--config", metavar="FILE", help="service config TOML")
    parser.add_argument("--scenario", default="default", metavar="NAME|FILE",
                        help="reference steps to run (default: the default scenario)")
    parser.add_argument("--duration", type=seconds, metavar="S",
                        help="stop after S seconds (default: until stopped; --lockstep: the "
                        "scenario's duration)")  # fmt: skip
    parser.add_argument("--arm", action="store_true", help="arm at start (no ground station)")
    parser.add_argument("--lockstep", action="store_true", help="lockstep with a virtual rig")
    parser.add_argument("--gcs", metavar="URL", help="ground-station URL ('' to disable)")
    # the same words as trms_hil.telemetry.session.add_viewer_argument (not imported here:
    # it pulls in numpy and pyarrow, and every command's arguments are built at start-up)
    parser.add_argument("--viewer", nargs="+", metavar="MODE",
                        help="live Rerun viewer: spawn | web | connect [URL] (127.0.0.1 only)")
    parser.add_argument("--out", metavar="DIR", help="run directory, created new (default runs/serve-TIME)")
    parser.add_argument("--force", action="store_true",
                        help="reuse an existing --out directory (its run files are removed first)")
    parser.add_argument("--json", action="store_true", help="print the summary as JSON")
    parser.add_argument("--quiet", action="store_true",
                        help="no live status line (it is drawn only on a terminal anyway)")


def run(args: argparse.Namespace) -> int:
    import dataclasses

    from sim.scenario import load_scenario
    from trms_hil.links.base import open_link
    from trms_hil.runtime.service import EXIT_TELEMETRY, load_service_config
    from trms_hil.runtime.session import build_controller, choose_viewer, run_session, signing_for
    from trms_hil.runtime.status import StatusLine
    from trms_hil.telemetry.rundir import RunDir

    cfg = load_service_config(args.config)
    if args.lockstep:
        cfg = dataclasses.replace(cfg, loop=dataclasses.replace(cfg.loop, pacing="lockstep"))
    scenario = load_scenario(args.scenario)
    viewer = choose_viewer(args.viewer, cfg.telemetry.viewer)
    run_path = Path(args.out) if args.out else Path("runs") / time.strftime("serve-%Y%m%d-%H%M%S")
    options: dict[str, object] = {}
    signing = signing_for(args.link, cfg.link, "host")
    if signing is not None:
        options["signing"] = signing
    build_controller(args.controller, cfg)  # a bad artifact is refused before anything starts
    run_dir = RunDir.create(run_path, force=args.force)
    if cfg.link.raw_log:
        options["tap_time"] = "rig" if args.lockstep else "wall"  # lockstep: the rig's clock
        if args.link.startswith("mavlink:"):
            options["tlog"] = str(run_dir / "traffic.tlog")
        elif args.link.startswith("can:"):
            options["candump"] = str(run_dir / "traffic.log")
    try:
        link = open_link(args.link, **options)
    except BaseException:
        run_dir.discard_if_empty()
        raise
    with link:
        summary = run_session(
            link,
            controller_path=args.controller,
            scenario=scenario,
            config=cfg,
            run_dir=run_dir,
            duration_s=args.duration if args.duration is not None or not args.lockstep
            else scenario.duration_s,
            arm=args.arm,
            viewer=viewer,
            gcs_url=args.gcs,
            status=StatusLine.wanted(args.quiet or args.json),
        )
    run_dir.close()
    if args.json:
        print(json.dumps(summary.to_json()))
    else:
        print(f"trms-hil serve: {summary.cycles} cycles, {summary.sim_s:.2f} s, final state "
              f"{summary.final_state}, exit: {summary.exit_reason}; run directory {summary.run_dir}")  # fmt: skip
        if summary.realtime:
            print(f"  {summary.realtime_text()}")
    return EXIT_TELEMETRY if summary.telemetry_errors else 0
