"""``trms-hil sim``: run the virtual rig alone on a link, as its own process.

Examples::

    trms-hil sim --link mavlink:udpout:127.0.0.1:14560 --lockstep
    trms-hil sim --link can:virtual:trms --realtime --duration 10
    trms-hil sim --link can:slcan:/dev/pts/5 --config rig.toml --scenario dropout

On exit (idle in lockstep, ``--duration``, SIGTERM/SIGINT, or the parent process gone with
``--exit-with-parent``) the rig cuts its motors first and prints a one-line summary on
stderr (or one JSON object on stdout with ``--json``).
"""

from __future__ import annotations

import argparse


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``trms-hil sim``."""
    parser.add_argument(
        "--link", required=True, help="link URL, e.g. mavlink:udpout:127.0.0.1:14560"
    )
    parser.add_argument("--config", metavar="FILE", help="rig config TOML ([rig], [faults])")
    parser.add_argument(
        "--scenario", default="default", metavar="NAME|FILE", help="scenario (default: default)"
    )
    pace = parser.add_mutually_exclusive_group()
    pace.add_argument(
        "--lockstep",
        dest="pacing",
        action="store_const",
        const="lockstep",
        help="one period per actuator frame (default)",
    )
    pace.add_argument(
        "--realtime",
        dest="pacing",
        action="store_const",
        const="realtime",
        help="own monotonic clock",
    )
    parser.add_argument(
        "--duration", type=float, metavar="S", help="stop after S seconds of rig time"
    )
    parser.add_argument("--system-id", type=int, metavar="N", help="override rig.system_id")
    parser.add_argument(
        "--signing-key", metavar="FILE", help="MAVLink 2 signing key file (32 bytes, mode 600)"
    )
    parser.add_argument(
        "--signing", choices=("auto", "on", "off"),
        help="MAVLink signing: auto (default: on with a key, required off loopback), on, off",
    )  # fmt: skip
    parser.add_argument("--armed", action="store_true", help="start armed (tests, open loop)")
    parser.add_argument(
        "--idle-timeout", type=float, metavar="S", help="lockstep wall-clock idle exit"
    )
    parser.add_argument(
        "--exit-with-parent",
        nargs="?",
        const=-1,
        type=int,
        metavar="PID",
        help="exit (motors cut) when PID (default: the parent process) is gone",
    )
    parser.add_argument(
        "--fault", action="append", default=[], metavar="SPEC",
        help="inject a fault (repeatable): loss|dup|reorder|delay|corrupt[:p=..,dir=tx|rx|both], "
        "stuck:sensor=pitch,at=S,for=S, rotor:which=main|tail,at=S, reboot:at=S "
        "(docs/reliability.md)",
    )  # fmt: skip
    parser.add_argument(
        "--json", action="store_true", help="print the run summary as one JSON object"
    )


def _parent_watch(pid: int) -> object:
    import os

    if pid == -1:
        ppid = os.getppid()
        _set_pdeathsig()
        return lambda: os.getppid() == ppid

    def alive() -> bool:
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return False
        except PermissionError:
            return True
        return True

    return alive


def _set_pdeathsig() -> None:
    """Linux: have the kernel send SIGTERM when the parent dies (best effort)."""
    import ctypes
    import signal
    import sys

    if not sys.platform.startswith("linux"):
        return
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(1, int(signal.SIGTERM), 0, 0, 0)  # PR_SET_PDEATHSIG = 1
    except (OSError, AttributeError):
        pass


def run(args: argparse.Namespace) -> int:
    """Run the virtual rig until it exits; return 0."""
    import json
    import signal
    import sys

    from threadpoolctl import threadpool_limits

    from sim.errors import ConfigError
    from sim.faults import parse_fault
    from sim.rig import RigConfig, RigCore, RigRunner, load_rig_config, open_rig_link
    from sim.scenario import load_scenario

    faults = [parse_fault(spec) for spec in args.fault]
    if any(f.kind == "restart" for f in faults):
        raise ConfigError("--fault restart: a service restart is a demo fault (trms-hil demo)")

    config = load_rig_config(args.config) if args.config else RigConfig()
    changes: dict[str, object] = {}
    if args.pacing:
        changes["pacing"] = args.pacing
    if args.duration is not None:
        changes["duration_s"] = args.duration
    if args.system_id is not None:
        changes["system_id"] = args.system_id
    if args.signing_key:
        changes["signing_key_file"] = args.signing_key
    if args.signing:
        changes["signing"] = args.signing
    if args.armed:
        changes["start_armed"] = True
    if args.idle_timeout is not None:
        changes["idle_timeout_s"] = args.idle_timeout
    if changes:
        config = config.replace(**changes)
    scenario = load_scenario(args.scenario)
    link = open_rig_link(args.link, config, faults)
    core = RigCore(scenario, config, lockstep=config.pacing == "lockstep", faults=faults)
    parent_alive = (
        _parent_watch(args.exit_with_parent) if args.exit_with_parent is not None else None
    )
    # a rig process polls briefly before sleeping (see RigRunner.spin_s)
    runner = RigRunner(core, link, parent_alive=parent_alive, spin_s=0.002)  # type: ignore[arg-type]

    def _stop(signum: int, frame: object) -> None:
        runner.stop()

    signal.signal(signal.SIGTERM, _stop)
    signal.signal(signal.SIGINT, _stop)
    try:
        with threadpool_limits(1):
            summary = runner.run()
    finally:
        link.close()
    if args.json:
        print(json.dumps(summary.as_dict()))
    else:
        s = summary.stats
        print(
            f"trms-hil sim: {summary.exit_reason} at rig time {summary.rig_time_s:.3f} s; "
            f"{s['sensor_frames']} sensor frames, {s['actuator_frames']} actuator frames, "
            f"{s['motor_cuts']} motor cuts",
            file=sys.stderr,
        )
    return 0
