"""``trms-hil demo``: the main job on the simulated rig.

Starts the virtual rig (by default as its own process over MAVLink UDP loopback), arms it,
runs the scenario in lockstep with the shipped MOI controller through the HIL service,
writes the run directory (archive, .rrd, summary.json) and prints Table 5 measured from
the archive.

    --link mavlink   rig process, MAVLink 2 over UDP on 127.0.0.1 (default)
    --link can       rig thread on a python-can virtual bus (CAN frames via cantools)
    --link inproc    rig core called directly (no wire; fastest)

With ``--realtime`` the service also serves a ground station on the ``[gcs]`` URL
(default ``mavlink:udpout:127.0.0.1:14550``, where MAVProxy and QGroundControl listen;
``--gcs none`` turns it off; docs/ground-station.md). A lockstep run lasts a fraction of
a second: it serves one only when ``--gcs URL`` asks.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from trms_hil.cli import seconds

    parser.add_argument("--link", choices=("mavlink", "can", "inproc"), default="mavlink")
    parser.add_argument("--scenario", default="default", metavar="NAME|FILE")
    parser.add_argument("--controller", metavar="FILE", help="artifact (default: shipped MOI)")
    parser.add_argument("--config", metavar="FILE", help="service config TOML")
    parser.add_argument("--rig-config", metavar="FILE",
                        help="virtual rig config TOML ([rig], [faults]; see trms-hil sim)")
    parser.add_argument("--realtime", action="store_true", help="run at wall-clock speed")
    parser.add_argument("--duration", type=seconds, metavar="S",
                        help="stop after S seconds of loop time (default: the scenario's duration)")  # fmt: skip
    # the same words as trms_hil.telemetry.session.add_viewer_argument (not imported here:
    # it pulls in numpy and pyarrow, and every command's arguments are built at start-up)
    parser.add_argument("--viewer", nargs="+", metavar="MODE",
                        help="live Rerun viewer: spawn | web | connect [URL] (127.0.0.1 only)")
    parser.add_argument("--no-rerun", action="store_true", help="do not write the .rrd")
    parser.add_argument("--gcs", metavar="URL|none", default=None,
                        help="ground-station URL (default with --realtime: the config's [gcs] "
                        "url, mavlink:udpout:127.0.0.1:14550; lockstep: none); none: off")  # fmt: skip
    parser.add_argument("--out", metavar="DIR", help="run directory, created new (default runs/demo-TIME)")
    parser.add_argument("--force", action="store_true",
                        help="reuse an existing --out directory (its run files are removed first)")
    parser.add_argument("--fault", action="append", default=[], metavar="SPEC",
                        help="inject a fault (repeatable): the rig's wire and rig faults of "
                        "trms-hil sim, or restart:at=S[,down_s=S] (the service restarts "
                        "while the rig runs); docs/reliability.md")  # fmt: skip
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument("--quiet", action="store_true",
                        help="no live status line in real time (drawn only on a terminal)")


def _rig_cmd(link: str, scenario: str, realtime: bool, rig_config: str | None,
             signing_key: str = "", faults: list[str] | None = None) -> list[str]:  # fmt: skip
    cmd = [sys.executable, "-m", "trms_hil", "sim", "--link", link, "--scenario", scenario,
           "--realtime" if realtime else "--lockstep", "--exit-with-parent", str(os.getpid()),
           "--json"]  # fmt: skip
    cmd += ["--signing-key", signing_key] if signing_key else []
    for spec in faults or []:
        cmd += ["--fault", spec]
    return cmd + (["--config", rig_config] if rig_config else [])


def _rig_fault_specs(specs: list[str]) -> list[str]:
    """The rig process's ``--fault`` specs: the user's own text (parsed again by the rig),
    every kind but the demo's ``restart``, the kind read as :func:`sim.faults.parse_fault`
    reads it."""
    return [s for s in specs if s.strip().partition(":")[0] != "restart"]


def _gcs_url(arg: str | None, realtime: bool, configured: str) -> str:
    """The ground-station URL of a demo ("": none); see the module docstring."""
    if arg is None:
        return configured if realtime else ""
    return "" if arg.strip().lower() in ("", "none") else arg


def _check_rate(config: str | None, scenario: Any) -> None:
    """The demo runs at the scenario's rate: a ``[loop] rate_hz`` in the configuration
    that says otherwise is refused (one line), never silently overridden."""
    if config is None:
        return
    from sim.validate import read_toml
    from trms_hil.core.errors import ConfigError

    loop = read_toml(config, "config file", ConfigError).get("loop", {})
    rate = loop.get("rate_hz") if isinstance(loop, dict) else None
    if isinstance(rate, (int, float)) and not isinstance(rate, bool) and rate != scenario.rate_hz:
        raise ConfigError(
            f"{config}: [loop] rate_hz = {rate:g} Hz, but the demo runs at its scenario's rate "
            f"({scenario.name!r}: {scenario.rate_hz:g} Hz); remove the key or pick a scenario "
            "at that rate"
        )


class _EarlyRig:
    """The virtual rig's process, started before anything else of a lockstep MAVLink demo.

    A rig process takes ~0.2 s to its first sample (interpreter, numpy, codec); so does
    the demo to its loop. Started first, the two start-ups overlap, and a lockstep run's
    loop waits far less for the first sample (docs/service.md). What it needs is read
    first, without numpy:
    the ``[link]`` configuration (signing), the host link's port. Whatever the demo then
    refuses (one line, exit 2) stops the rig again (:meth:`abort`). With ``raw_log`` the
    host link's traffic log lives in the run directory, which exists only after the
    checks: the rig then starts at its usual place. Not in real time: a real-time rig
    streams from its start, while the service's clock starts at its first read.
    """

    def __init__(self, link: Any, proc: subprocess.Popen[str], url: str, opts: dict[str, object]) -> None:
        self.link = link
        self.proc = proc
        self.reopen_url = url
        self.reopen_opts = opts

    @classmethod
    def start(cls, args: argparse.Namespace) -> _EarlyRig | None:
        from trms_hil.core.errors import ConfigError
        from trms_hil.runtime.config import load_service_config

        try:
            link_cfg = load_service_config(args.config).link
        except ConfigError:
            # judged later at the scenario's rate (a limit in periods may hold only at its
            # rate), or refused there in one line: the rig starts at its usual place
            return None
        if link_cfg.raw_log:
            return None
        return cls(*_open_with_rig(args, link_cfg, {}))

    def abort(self) -> None:
        """Stop the rig and close the link (the demo refused its input, or failed); safe
        to call more than once."""
        self.link.close()
        _kill(self.proc)


def _open_with_rig(args: argparse.Namespace, link_cfg: Any, opts: dict[str, object]
                   ) -> tuple[Any, subprocess.Popen[str], str, dict[str, object]]:  # fmt: skip
    """Open the host's MAVLink link on a free loopback port (``opts``: the link's options;
    signing added from ``[link]``) and start the rig process on it; return the link, the
    process, and the URL and options that open the same link again (a restart)."""
    from trms_hil.links.base import open_link
    from trms_hil.runtime.config import signing_for

    signing = signing_for("mavlink:udpin:127.0.0.1:0", link_cfg, "host")
    if signing is not None:
        opts["signing"] = signing
    link = open_link("mavlink:udpin:127.0.0.1:0", **opts)
    port = link.endpoint.local_address[1]  # type: ignore[attr-defined]
    try:
        proc = subprocess.Popen(
            _rig_cmd(f"mavlink:udpout:127.0.0.1:{port}", args.scenario, args.realtime,
                     args.rig_config, link_cfg.signing_key if signing is not None else "",
                     _rig_fault_specs(args.fault)),
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        )  # fmt: skip
    except BaseException:
        link.close()
        raise
    return link, proc, f"mavlink:udpin:127.0.0.1:{port}", opts


def _kill(proc: subprocess.Popen[str]) -> None:
    """Kill a rig process that still runs and wait for it."""
    if proc.poll() is None:
        proc.kill()
        proc.communicate()


def run(args: argparse.Namespace) -> int:
    # lockstep only: a real-time rig streams from its start, and the service's clock
    # starts at its first read (an early rig would run ahead of the loop's time)
    early = _EarlyRig.start(args) if args.link == "mavlink" and not args.realtime else None
    late: list[subprocess.Popen[str]] = []  # the rig process _run starts, if it does
    try:
        return _run(args, early, late)
    except BaseException:
        if early is not None:
            early.abort()
        for proc in late:  # stopped on any failure too, never left to its parent watch
            _kill(proc)
        raise


def _run(args: argparse.Namespace, early: _EarlyRig | None,
         late: list[subprocess.Popen[str]]) -> int:  # fmt: skip
    from sim.faults import WIRE_KINDS, parse_fault
    from sim.scenario import load_scenario
    from trms_hil.core.errors import TrmsError
    from trms_hil.links.base import open_link
    from trms_hil.metrics import format_table, metrics_from_run
    from trms_hil.runtime.service import EXIT_TELEMETRY, load_service_config
    from trms_hil.runtime.session import (
        DEFAULT_CONTROLLER,
        build_controller,
        choose_viewer,
        config_for_scenario,
        run_session,
    )
    from trms_hil.telemetry.archive import read_run
    from trms_hil.telemetry.rundir import RunDir, RunDirError

    wall0 = time.perf_counter()
    faults = [parse_fault(spec) for spec in args.fault]
    restart = next((f for f in faults if f.kind == "restart"), None)
    if args.link == "inproc" and any(f.kind in WIRE_KINDS or f.kind == "restart" for f in faults):
        raise TrmsError("--link inproc has no wire: wire faults and restart need --link mavlink or can")
    if args.link == "inproc" and args.realtime:
        raise TrmsError("--link inproc runs in lockstep only")
    scenario = load_scenario(args.scenario)
    if args.duration is not None:  # the run's intended end (its metrics judge windows by it)
        scenario = dataclasses.replace(scenario, duration_s=args.duration)
    _check_rate(args.config, scenario)
    cfg = load_service_config(args.config, rate_hz=scenario.rate_hz)  # runs at the scenario's rate
    pacing = "realtime" if args.realtime else "lockstep"
    # the CAN demo's rig is a thread of this process: no spinning against the GIL
    cfg = config_for_scenario(cfg, scenario, pacing=pacing, rerun=not args.no_rerun,
                              spin=args.link != "can")  # fmt: skip
    viewer = choose_viewer(args.viewer, cfg.telemetry.viewer)
    gcs_url = _gcs_url(args.gcs, args.realtime, cfg.gcs.url)
    if gcs_url:
        from firmware_iface.transport import parse_link_url

        parse_link_url(gcs_url)  # a malformed URL is refused before anything starts
    controller = Path(args.controller) if args.controller else DEFAULT_CONTROLLER
    run_path = Path(args.out) if args.out else Path("runs") / time.strftime("demo-%Y%m%d-%H%M%S")
    build_controller(controller, cfg)  # a bad artifact is refused before anything starts
    run_dir = RunDir.create(run_path, force=args.force)
    rig_proc: subprocess.Popen[str] | None = None
    rig_thread: threading.Thread | None = None
    rig_runner = None
    rig_faults = [f for f in faults if f.kind != "restart"]
    if args.link == "inproc":
        rig_opts: dict[str, Any] = {"faults": rig_faults}
        if args.rig_config:
            from sim.rig import load_rig_config

            rig_opts["rig_config"] = load_rig_config(args.rig_config).replace(pacing="lockstep")
        link = open_link("inproc", scenario=scenario, **rig_opts)
    elif early is not None:  # started first (see _EarlyRig)
        link, rig_proc = early.link, early.proc
        reopen_url, reopen_opts = early.reopen_url, early.reopen_opts
    elif args.link == "mavlink":
        # a lockstep run's traffic log carries the rig's clock (the run's time line)
        tap_time = "rig" if pacing == "lockstep" else "wall"
        opts: dict[str, object] = ({"tlog": str(run_dir / "traffic.tlog"), "tap_time": tap_time}
                                   if cfg.link.raw_log else {})  # fmt: skip
        link, rig_proc, reopen_url, reopen_opts = _open_with_rig(args, cfg.link, opts)
        late.append(rig_proc)
    else:
        from sim.rig import RigConfig, RigCore, RigRunner, open_rig_link

        channel = f"trms-demo-{os.getpid()}"
        opts = ({"candump": str(run_dir / "traffic.log"),
                 "tap_time": "rig" if pacing == "lockstep" else "wall"} if cfg.link.raw_log else {})  # fmt: skip
        link = open_link(f"can:virtual:{channel}", **opts)
        reopen_url, reopen_opts = f"can:virtual:{channel}", {}
        from sim.rig import load_rig_config

        base = load_rig_config(args.rig_config) if args.rig_config else RigConfig()
        # a rig thread in this process runs at the loop's priority (RigConfig's docstring)
        rcfg = base.replace(pacing=pacing, rt_priority=cfg.loop.rt_priority)
        rig_link = open_rig_link(f"can:virtual:{channel}", rcfg, rig_faults)
        rig_runner = RigRunner(RigCore(scenario, rcfg, lockstep=not args.realtime,
                                       faults=rig_faults), rig_link)  # fmt: skip
        rig_thread = threading.Thread(target=rig_runner.run, name="virtual-rig", daemon=True)
        rig_thread.start()
    from trms_hil.runtime.status import StatusLine

    session = {"controller_path": controller, "scenario": scenario, "config": cfg,
               "viewer": viewer, "gcs_url": gcs_url,
               "status": args.realtime and StatusLine.wanted(args.quiet or args.json),
               "metadata_extra": {"demo_link": args.link, "faults": args.fault}}  # fmt: skip
    try:
        if restart is not None:
            # the first service runs until the restart and dies (no safe command, no
            # disarm); the rig goes on; a new service takes over on the same address
            first = RunDir.create(run_dir.path / "before-restart")
            before = run_session(link, run_dir=first, duration_s=restart.get("at"),
                                 crash=True, **session)  # fmt: skip
            first.close()
            link.close()
            time.sleep(restart.get("down_s"))  # the service is down (the rig runs on)
            link = open_link(reopen_url, **reopen_opts)
        summary = run_session(link, run_dir=run_dir, duration_s=scenario.duration_s, **session)
        if restart is not None:
            summary.counters["before_restart"] = {"cycles": before.cycles,
                                                  "final_state": before.final_state}  # fmt: skip
    finally:
        link.close()
        if rig_runner is not None:
            rig_runner.stop()
            if rig_thread is not None:
                rig_thread.join(timeout=5)
            rig_runner.link.close()
    rig_summary = None
    if rig_proc is not None:
        # The service has sent the safe command and disarmed the rig; stop the rig now
        # rather than waiting for its idle timeout (it cuts its motors on SIGTERM too).
        if rig_proc.poll() is None:
            rig_proc.send_signal(signal.SIGTERM)
        try:
            out, err = rig_proc.communicate(timeout=10)
        except subprocess.TimeoutExpired:
            rig_proc.kill()
            out, err = rig_proc.communicate()
        if rig_proc.returncode not in (0, None) and not out.strip():
            print(f"trms-hil: warning: virtual rig exited {rig_proc.returncode}: "
                  f"{err.strip().splitlines()[-1] if err.strip() else ''}", file=sys.stderr)
        try:
            rig_summary = json.loads(out.strip().splitlines()[-1]) if out.strip() else None
        except json.JSONDecodeError:
            rig_summary = None
    run = read_run(run_dir.path)
    metrics = None
    try:  # RUNNING windows only; the scenario's duration is the run's intended end
        metrics = metrics_from_run(run)
    except (KeyError, ValueError) as exc:
        if not summary.telemetry_errors:
            raise TrmsError(f"{run_dir.path}: no metrics: {exc}") from None
        print(f"trms-hil: warning: no metrics from an incomplete archive: {exc}", file=sys.stderr)
    mjson = metrics.to_json() if metrics is not None else None
    if mjson is not None:
        try:
            run_dir.write_text("metrics.json", json.dumps(mjson, indent=2) + "\n")
        except RunDirError as exc:
            summary.telemetry_errors.append(str(exc))
            print(f"trms-hil: telemetry write error: {exc}", file=sys.stderr)
    run_dir.close()
    wall = time.perf_counter() - wall0
    counters = dict(summary.counters)
    if rig_summary is not None:
        counters["rig"] = rig_summary
    result = {"run_dir": str(run_dir.path), "metrics": mjson, "counters": counters,
              "wall_s": round(wall, 3)}  # fmt: skip
    if args.json:
        print(json.dumps(result))
    else:
        _print_table(scenario.name, args.link, controller, summary, wall)
        if metrics is not None:
            print(format_table(metrics, source="simulation"))
        if summary.failsafe_reason != "NONE":
            print(f"  FAILSAFE: {summary.failsafe_reason}")
    not_armed = _not_armed(summary)
    if not_armed:
        print(f"trms-hil: demo: the rig was never armed: {not_armed}", file=sys.stderr)
    if summary.telemetry_errors:
        return EXIT_TELEMETRY
    return 0 if summary.failsafe_reason == "NONE" and not not_armed else 1


def _not_armed(summary) -> str:
    """Why the demo's controller never ran ("" when it did): the demo asks to arm at
    the start, so a run with no transition to RUNNING did not do its job."""
    if any(t["to"] == "RUNNING" for t in summary.transitions):
        return ""
    refused = [a["why"] for a in summary.arm_results if not a["accepted"]]
    return refused[-1] if refused else f"the run ended ({summary.exit_reason}) before the rig armed"


def _print_table(scenario: str, link: str, controller: Path, summary, wall: float) -> None:
    print(f"trms-hil demo: scenario {scenario!r}, link {link}, controller {controller.name}")
    print(f"  run directory  {summary.run_dir}")
    print(f"  {summary.cycles} cycles, {summary.sim_s:.2f} s simulated in {wall:.2f} s wall "
          f"({summary.sim_s / max(wall, 1e-9):.0f}x real time), final state {summary.final_state}")  # fmt: skip
    if summary.realtime:
        print(f"  {summary.realtime_text()}")
    print()
