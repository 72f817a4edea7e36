"""``trms-hil doctor [--rate HZ] [--json]``: is this machine ready for a real-time run?

Checks, in this order:

- **scheduling latency**: a short cyclictest-like probe. A thread sleeps to absolute
  deadlines at 100 Hz and 1 kHz for ``--duration`` seconds each and records how late it
  wakes (p50, p99, p99.9, max, in µs); again under SCHED_FIFO when that is permitted;
- **real-time privileges**: whether SCHED_FIFO and locked memory are granted to this user
  (:func:`sim.realtime.acquire`, what the service and the virtual rig ask for, tried in a
  child process and undone there at once), with RLIMIT_RTPRIO / RLIMIT_MEMLOCK;
- **kernel**: the preemption model (PREEMPT_RT, PREEMPT, PREEMPT_DYNAMIC, none), the
  real-time throttling budget, the number of CPUs;
- **ports** on 127.0.0.1: UDP 14550 (ground station), UDP 14560 (the rig link of the
  examples), TCP 9876 (Rerun gRPC), TCP 9090 (Rerun web viewer): free, or held by another
  program (named, with its pid, when /proc says which);
- **display**: ``DISPLAY`` / ``WAYLAND_DISPLAY`` (``--viewer spawn`` needs one; else
  ``--viewer web``);
- **SocketCAN**: whether the kernel has CAN sockets and python-can is installed, the CAN
  interfaces in ``/sys/class/net`` (type 280: can0, vcan0 ...) and whether they are up;
- **Rerun viewer**: the binary ``--viewer spawn|web`` would start, and its version.

Then it recommends, for ``--rate``, the service's ``[safety] sensor_timeout_periods``
and the rig's ``command_timeout_s`` from the worst lateness measured under the policy
the service will get (formulas in :func:`recommend` and ``docs/service.md``).

Exit codes: 0 nothing to report; 1 findings (listed: latency too high for the rate,
a port held, no display, no viewer ...); 2 bad input (e.g. ``--rate 0``).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

#: (port, protocol, what uses it)
PORTS: tuple[tuple[int, str, str], ...] = (
    (14550, "udp", "ground station (QGroundControl/MAVProxy listen here; the service sends)"),
    (14560, "udp", "rig link of the examples (mavlink:udpin:0.0.0.0:14560)"),
    (9876, "tcp", "Rerun gRPC (--viewer spawn/web/connect)"),
    (9090, "tcp", "Rerun web viewer (--viewer web)"),
)
PROBE_RATES_HZ = (100.0, 1000.0)
ARPHRD_CAN = 280


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``trms-hil doctor``."""
    parser.add_argument("--rate", type=float, default=100.0, metavar="HZ",
                        help="control rate to recommend timeouts for (default 100)")  # fmt: skip
    parser.add_argument("--duration", type=float, default=1.5, metavar="S",
                        help="seconds of each latency probe (default 1.5; 4 probes at most)")  # fmt: skip
    parser.add_argument("--json", action="store_true", help="print one JSON object")


# ----------------------------------------------------------------------------- latency
@dataclass(frozen=True)
class Lateness:
    """Wake-up lateness of a sleep-to-deadline loop (µs)."""

    rate_hz: float
    policy: str
    cycles: int
    p50_us: float
    p99_us: float
    p999_us: float
    max_us: float
    over_period: int

    def to_json(self) -> dict[str, Any]:
        """JSON-ready dict."""
        return asdict(self)


def lateness_stats(late_s: list[float], rate_hz: float, policy: str) -> Lateness:
    """Percentiles of a list of lateness values [s] (µs in the result)."""
    import numpy as np

    a = np.asarray(late_s, dtype=np.float64) * 1e6
    if a.size == 0:
        nan = math.nan
        return Lateness(rate_hz, policy, 0, nan, nan, nan, nan, 0)
    p50, p99, p999 = np.percentile(a, [50, 99, 99.9])
    return Lateness(rate_hz, policy, int(a.size), float(p50), float(p99), float(p999),
                    float(a.max()), int(np.count_nonzero(a > 1e6 / rate_hz)))  # fmt: skip


def probe_lateness(
    rate_hz: float,
    duration_s: float,
    *,
    clock: Callable[[], float] = time.monotonic,
    sleep: Callable[[float], None] = time.sleep,
) -> list[float]:
    """Sleep to absolute deadlines at ``rate_hz`` for ``duration_s``; the lateness of
    every wake-up [s]. A wake-up later than a whole period skips the missed deadlines
    (as the service's pacing does) and counts once."""
    period = 1.0 / rate_hz
    n = max(1, int(round(duration_s * rate_hz)))
    out: list[float] = []
    t0 = clock()
    k = 1
    while k <= n:
        deadline = t0 + k * period
        d = deadline - clock()
        if d > 0:
            sleep(d)
        late = clock() - deadline
        out.append(max(0.0, late))
        k += 1 + int(late // period) if late > 0 else 1
    return out


def _probe_in_thread(rate_hz: float, duration_s: float, fifo_priority: int | None) -> list[float]:
    result: list[float] = []
    error: list[BaseException] = []

    def target() -> None:
        try:
            if fifo_priority is not None:
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(fifo_priority))
            result.extend(probe_lateness(rate_hz, duration_s))
        except BaseException as exc:  # reported by the caller
            error.append(exc)

    th = threading.Thread(target=target, name="trms-doctor-probe", daemon=True)
    th.start()
    th.join()
    if error:
        raise error[0]
    return result


# ----------------------------------------------------------------------------- privileges
_PRIV_SCRIPT = r"""
import json, resource
from sim.realtime import acquire
p = acquire()
p.release()
out = {"sched_fifo": p.sched_fifo, "mlockall": p.mlockall, "text": p.describe()}
if p.sched_error:
    out["sched_fifo_error"] = p.sched_error
if p.mlock_error:
    out["mlockall_error"] = p.mlock_error
def lim(r):
    soft, hard = resource.getrlimit(r)
    return None if soft == resource.RLIM_INFINITY else soft
out["rlimit_rtprio"] = lim(resource.RLIMIT_RTPRIO)
out["rlimit_memlock_bytes"] = lim(resource.RLIMIT_MEMLOCK)
print(json.dumps(out))
"""


def check_privileges() -> dict[str, Any]:
    """SCHED_FIFO and locked memory asked for as the service does (:mod:`sim.realtime`),
    in a child process (undone there at once)."""
    try:
        proc = subprocess.run([sys.executable, "-c", _PRIV_SCRIPT], capture_output=True,
                              text=True, timeout=20)  # fmt: skip
        value: dict[str, Any] = json.loads(proc.stdout.strip().splitlines()[-1])
    except (subprocess.SubprocessError, ValueError, IndexError, OSError) as exc:
        return {"sched_fifo": False, "mlockall": False, "error": " ".join(str(exc).split())}
    return value


# ----------------------------------------------------------------------------- kernel
def kernel_info(proc: str | os.PathLike[str] = "/proc") -> dict[str, Any]:
    """Preemption model (from the kernel's version string), the real-time throttling
    budget (``sched_rt_runtime_us`` of ``sched_rt_period_us``) and the CPU count."""
    root = Path(proc)

    def read(name: str) -> str:
        try:
            return (root / name).read_text().strip()
        except OSError:
            return ""

    version = read("sys/kernel/version") or os.uname().version
    words = version.replace("_", " ").split()
    if "PREEMPT RT" in " ".join(words):
        preempt = "PREEMPT_RT"
    elif "PREEMPT DYNAMIC" in " ".join(words):
        preempt = "PREEMPT_DYNAMIC"
    elif "PREEMPT" in words:
        preempt = "PREEMPT"
    else:
        preempt = "none"
    rt_runtime, rt_period = read("sys/kernel/sched_rt_runtime_us"), read("sys/kernel/sched_rt_period_us")
    return {"release": os.uname().release, "preempt": preempt,
            "rt_runtime_us": int(rt_runtime) if rt_runtime.lstrip("-").isdigit() else None,
            "rt_period_us": int(rt_period) if rt_period.isdigit() else None,
            "cpus": os.cpu_count()}  # fmt: skip


# ----------------------------------------------------------------------------- ports
def check_port(port: int, proto: str, host: str = "127.0.0.1") -> dict[str, Any]:
    """Whether ``port`` can be bound on ``host`` (free) or is held by another program
    (with ``holder``, "NAME (pid N)", when :func:`port_holder` finds it)."""
    kind = socket.SOCK_DGRAM if proto == "udp" else socket.SOCK_STREAM
    s = socket.socket(socket.AF_INET, kind)
    try:
        s.bind((host, port))
    except OSError as exc:
        out = {"port": port, "proto": proto, "free": False, "error": exc.strerror or str(exc)}
        holder = port_holder(port, proto)
        if holder:
            out["holder"] = holder
        return out
    finally:
        s.close()
    return {"port": port, "proto": proto, "free": True}


def port_holder(port: int, proto: str, proc: str | os.PathLike[str] = "/proc") -> str:
    """The program holding local ``port`` ("NAME (pid N)"), from ``/proc/net/{udp,tcp}[6]``
    (the socket's inode) and ``/proc/PID/fd`` (who has it open); "" if not found (another
    user's process, another network namespace)."""
    root = Path(proc)
    inodes = set()
    for table in (proto, proto + "6"):
        try:
            lines = (root / "net" / table).read_text().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            f = line.split()
            if len(f) > 9 and int(f[1].rsplit(":", 1)[1], 16) == port and f[9] != "0":
                inodes.add(f"socket:[{f[9]}]")
    if not inodes:
        return ""
    try:
        pids = [d for d in os.listdir(root) if d.isdigit()]
    except OSError:
        return ""
    for pid in pids:
        try:
            fds = os.listdir(root / pid / "fd")
        except OSError:
            continue
        for fd in fds:
            try:
                if os.readlink(root / pid / "fd" / fd) in inodes:
                    name = (root / pid / "comm").read_text().strip()
                    return f"{name} (pid {pid})"
            except OSError:
                continue
    return ""


# ----------------------------------------------------------------------------- CAN, viewer
def socketcan_interfaces(sys_class_net: str | os.PathLike[str] = "/sys/class/net") -> list[dict]:
    """CAN interfaces (ARPHRD_CAN) listed in ``sys_class_net`` with their state."""
    root = Path(sys_class_net)
    out = []
    try:
        entries = sorted(root.iterdir())
    except OSError:
        return []
    for d in entries:
        try:
            kind = int((d / "type").read_text().strip())
        except (OSError, ValueError):
            continue
        if kind != ARPHRD_CAN:
            continue
        try:
            state = (d / "operstate").read_text().strip()
        except OSError:
            state = "unknown"
        out.append({"name": d.name, "operstate": state})
    return out


def socketcan_support() -> dict[str, Any]:
    """Whether this kernel has CAN sockets (``socket(AF_CAN, SOCK_RAW, CAN_RAW)``) and
    python-can is installed (``can:socketcan:IFACE`` needs both)."""
    import importlib.util

    kernel, error = False, ""
    try:
        socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW).close()
        kernel = True
    except (OSError, AttributeError) as exc:
        error = getattr(exc, "strerror", None) or str(exc)
    out: dict[str, Any] = {"kernel": kernel, "python_can": importlib.util.find_spec("can") is not None}
    if error:
        out["error"] = error
    return out


def check_viewer(timeout_s: float = 10.0) -> dict[str, Any]:
    """The Rerun viewer binary ``--viewer spawn|web`` would start, and its version."""
    from trms_hil.telemetry.rerun_sink import rerun_executable

    exe = rerun_executable()
    if not (os.path.isfile(exe) and os.access(exe, os.X_OK)):
        return {"path": exe, "found": False}
    try:
        proc = subprocess.run([exe, "--version"], capture_output=True, text=True,
                              timeout=timeout_s, stdin=subprocess.DEVNULL,
                              env={**os.environ, "RUST_LOG": "off"})  # fmt: skip
    except (subprocess.SubprocessError, OSError) as exc:
        return {"path": exe, "found": True, "runs": False, "error": " ".join(str(exc).split())}
    text = (proc.stdout or proc.stderr).split()
    return {"path": exe, "found": True, "runs": proc.returncode == 0,
            "version": " ".join(text[:2])}  # fmt: skip


# ----------------------------------------------------------------------------- advice
def recommend(rate_hz: float, worst_late_s: float) -> dict[str, Any]:
    """Timeouts for ``rate_hz`` given the worst wake-up lateness L measured, T the period.

    sensor_timeout_periods = max(3, ceil(L/T) + 2), at most 1 s of periods: the service's
    own lateness does not count against the rig (a late cycle drains the link first and
    counts one period; docs/service.md), but a virtual rig on this host stalls as long as
    the host does and then sends what it owed, late: the service sees ceil(L/T) cycles
    without a frame, and two more periods are margin. (A rig with its own CPU does not
    stall with the host: 3 is enough for it.) command_timeout_s (rig) = max(0.1,
    2·(T + L)) rounded up to 10 ms: it is what guards a stalled service, and must not
    cut the motors for the longest cycle the host can take, twice over.
    """
    from trms_hil.runtime.state import max_timeout_periods

    period = 1.0 / rate_hz
    late = worst_late_s if math.isfinite(worst_late_s) else 0.0
    top = max_timeout_periods(period)
    periods = min(top, max(3, math.ceil(late / period - 1e-9) + 2))
    cmd = max(0.1, math.ceil(2 * (period + late) * 100 - 1e-9) / 100)
    return {
        "rate_hz": rate_hz,
        "period_s": period,
        "worst_lateness_s": late,
        "sensor_timeout_periods": periods,
        "sensor_timeout_s": periods * period,
        "command_timeout_s": cmd,
    }


# ----------------------------------------------------------------------------- command
def run(args: argparse.Namespace) -> int:
    """Run the checks, print them; exit code as in the module docstring."""
    from trms_hil.core.errors import TrmsError

    if not (math.isfinite(args.rate) and 0 < args.rate <= 10_000):
        raise TrmsError(f"--rate must be in (0, 10000] Hz, got {args.rate:g}")
    if not (math.isfinite(args.duration) and 0 < args.duration <= 60):
        raise TrmsError(f"--duration must be in (0, 60] s, got {args.duration:g}")
    priv = check_privileges()
    latency: list[Lateness] = []
    for rate in PROBE_RATES_HZ:
        latency.append(lateness_stats(_probe_in_thread(rate, args.duration, None), rate,
                                      "SCHED_OTHER"))  # fmt: skip
        if priv.get("sched_fifo"):
            try:
                late = _probe_in_thread(rate, args.duration, 50)
            except OSError:
                continue
            latency.append(lateness_stats(late, rate, "SCHED_FIFO 50"))
    nearest = min(PROBE_RATES_HZ, key=lambda r: abs(math.log(r / args.rate)))
    worst = max((lt.max_us for lt in latency if lt.rate_hz == nearest), default=math.nan) * 1e-6
    # the service asks for SCHED_FIFO: recommend from the policy it will get
    at_rate = [lt for lt in latency if lt.rate_hz == nearest]
    basis = next((lt for lt in at_rate if lt.policy.startswith("SCHED_FIFO")), at_rate[0])
    rec = recommend(args.rate, basis.max_us * 1e-6)
    ports = [{**check_port(p, proto), "use": use} for p, proto, use in PORTS]
    display = {k: os.environ.get(k) for k in ("DISPLAY", "WAYLAND_DISPLAY")}
    cans = socketcan_interfaces()
    viewer = check_viewer()
    kernel = kernel_info()
    can_support = socketcan_support()
    findings = _findings(args.rate, latency, nearest, priv, ports, display, cans, viewer)
    if kernel["cpus"] is not None and kernel["cpus"] < 2:
        findings.append("one CPU: the service and a virtual rig share it (expect overruns)")
    report = {
        "rate_hz": args.rate,
        "latency": [lt.to_json() for lt in latency],
        "privileges": priv,
        "kernel": kernel,
        "ports": ports,
        "display": display,
        "socketcan": cans,
        "socketcan_support": can_support,
        "viewer": viewer,
        "recommended": {
            **rec,
            "measured_at_hz": nearest,
            "policy": basis.policy,
            "worst_lateness_any_policy_s": worst,
        },
        "findings": findings,
    }
    if args.json:
        print(json.dumps(report, allow_nan=False, default=_nan_none))
    else:
        _print(report)
    return 1 if findings else 0


def _nan_none(v: Any) -> Any:  # pragma: no cover - json default hook
    return None


def _findings(rate: float, latency: list[Lateness], nearest: float, priv: dict, ports: list,
              display: dict, cans: list, viewer: dict) -> list[str]:  # fmt: skip
    out = []
    period_us = 1e6 / nearest
    for lt in latency:
        if lt.rate_hz == nearest and lt.max_us > period_us:
            out.append(f"latency: a wake-up {lt.max_us / 1e3:.1f} ms late at {nearest:g} Hz "
                       f"({lt.policy}), more than a period: expect overruns at {rate:g} Hz")  # fmt: skip
    if not priv.get("sched_fifo"):
        out.append("SCHED_FIFO not permitted (CAP_SYS_NICE or RLIMIT_RTPRIO): the loop runs "
                   "with normal priority")  # fmt: skip
    if not priv.get("mlockall"):
        out.append("mlockall not permitted (RLIMIT_MEMLOCK): page faults can stall the loop")
    for p in ports:
        if not p["free"]:
            who = f" by {p['holder']}" if p.get("holder") else " by another program"
            out.append(f"port {p['proto'].upper()} 127.0.0.1:{p['port']} is held{who} "
                       f"({p['use']})")  # fmt: skip
    if not (display.get("DISPLAY") or display.get("WAYLAND_DISPLAY")):
        out.append("no DISPLAY: --viewer spawn cannot open a window here; use --viewer web")
    if not viewer.get("found"):
        out.append(f"Rerun viewer binary not found ({viewer.get('path')}): pip install rerun-sdk")
    elif not viewer.get("runs"):
        out.append(f"Rerun viewer binary does not run: {viewer.get('error', 'exit non-zero')}")
    del cans  # informational: no CAN interface is not a finding on a MAVLink setup
    return out


def _print(r: dict[str, Any]) -> None:
    print(f"trms-hil doctor (rate {r['rate_hz']:g} Hz)")
    print("  scheduling latency (sleep to absolute deadlines; wake-up lateness in µs):")
    print(f"    {'rate':>7} {'policy':<14} {'cycles':>6} {'p50':>8} {'p99':>8} {'p99.9':>8} "
          f"{'max':>9} {'>period':>7}")  # fmt: skip
    for lt in r["latency"]:
        print(f"    {lt['rate_hz']:>5g}Hz {lt['policy']:<14} {lt['cycles']:>6} "
              f"{lt['p50_us']:>8.0f} {lt['p99_us']:>8.0f} {lt['p999_us']:>8.0f} "
              f"{lt['max_us']:>9.0f} {lt['over_period']:>7}")  # fmt: skip
    pv = r["privileges"]
    print(f"  real-time privileges (what the service asks for): {pv.get('text', '?')} "
          f"(RLIMIT_RTPRIO {pv.get('rlimit_rtprio', '?')}, RLIMIT_MEMLOCK "
          f"{pv.get('rlimit_memlock_bytes', '?')})")  # fmt: skip
    k = r["kernel"]
    budget = (f"{k['rt_runtime_us'] / k['rt_period_us']:.0%} of each period"
              if k.get("rt_runtime_us") and k.get("rt_period_us") and k["rt_runtime_us"] > 0
              else "unlimited")  # fmt: skip
    print(f"  kernel {k['release']}: preemption {k['preempt']}, real-time throttling "
          f"{budget}, {k['cpus']} CPUs")  # fmt: skip
    for p in r["ports"]:
        state = "free" if p["free"] else f"HELD ({p.get('holder') or p.get('error')})"
        print(f"  port {p['proto']} 127.0.0.1:{p['port']:<5} {state:<28} {p['use']}")
    d = r["display"]
    print(f"  display: DISPLAY={d.get('DISPLAY') or '-'} WAYLAND_DISPLAY="
          f"{d.get('WAYLAND_DISPLAY') or '-'}")  # fmt: skip
    cans = ", ".join(f"{c['name']} ({c['operstate']})" for c in r["socketcan"]) or "none"
    cs = r["socketcan_support"]
    print(f"  SocketCAN interfaces: {cans} (kernel CAN sockets {'yes' if cs['kernel'] else 'no'}, "
          f"python-can {'installed' if cs['python_can'] else 'missing'})")  # fmt: skip
    v = r["viewer"]
    print(f"  Rerun viewer: {v['path']} "
          f"{v.get('version', '') if v.get('runs') else '(not usable)'}")  # fmt: skip
    rec = r["recommended"]
    print(f"  recommended at {rec['rate_hz']:g} Hz (worst lateness {rec['worst_lateness_s'] * 1e3:.1f}"
          f" ms at {rec['measured_at_hz']:g} Hz, {rec['policy']}):")  # fmt: skip
    print(f"    service [safety] sensor_timeout_periods = {rec['sensor_timeout_periods']}"
          f"   ({rec['sensor_timeout_s'] * 1e3:.0f} ms)")  # fmt: skip
    print(f"    rig command_timeout_s = {rec['command_timeout_s']:g}")
    if r["findings"]:
        print("  findings:")
        for f in r["findings"]:
            print(f"    - {f}")
    else:
        print("  no findings")
