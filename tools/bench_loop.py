"""Benchmark group ``loop``: the HIL service loop.

Keys
----
cycle_us_median, cycle_us_p99 : decode-to-encode compute time of one cycle inside the
    service (the archive's ``compute_s``), lockstep run over MAVLink UDP.
lockstep_rtf_mavlink, lockstep_rtf_inproc : simulated seconds per wall second of the
    default 80 s scenario (rig process over MAVLink UDP loopback / rig core in-process).
    The wall time is the service's (summary ``wall_s``): it includes the wait for the
    rig's first sample (the rig process starting up). Beside them
    ``lockstep_first_sample_ms_mavlink`` (that wait) and ``lockstep_rtf_mavlink_stepping``
    (simulated seconds per wall second without it: the loop's own speed).
rt1k_late_vs_bare : late cycles of the service loop at 1 kHz (real-time demos over UDP
    loopback, ``RT1K_S`` seconds in all, default 30) over those of a bare timer loop (the
    same pacer, the same privileges, nothing else) in the same run: the two alternate in
    ``RT1K_BLOCKS`` blocks each (default 6; bare first in even blocks, the loop first in
    odd ones), so a change of the machine's load meets both; the ratio of their late
    fractions (a cycle is late when it starts more than 10 % of a period after its
    deadline: the pacer's overrun). A bare loop with no late cycle counts as one.
    ``rt1k_late``, ``rt1k_cycles``, ``rt1k_bare_late``, ``rt1k_bare_cycles`` beside
    it, and per block (in order) ``rt1k_late_per_block``,
    ``rt1k_bare_late_per_block``; ``rt1k_overruns`` is ``rt1k_late`` (its old name),
    ``rt1k_jitter_p99_us`` the 99th percentile of |period - 1 ms| from the archive,
    ``rt1k_max_lateness_ms``, ``rt1k_bare_max_lateness_ms``.
rt100_failsafes, rt100_spurious_failsafes : failsafes of a fault-free real-time demo at
    100 Hz with the default configuration (the service's 3-period sensor timeout, the
    rig's 100 ms command timeout), the default scenario's steps repeated, ``RT100_S``
    seconds (default 60; 600 with ``--long``, the issue's 10-minute figure). A failsafe
    is *explained* when a process was in fact stalled past the timeout that tripped,
    in the second before it: SENSOR_TIMEOUT when the rig process woke at least
    (periods - 1) periods late for a sample (the host then heard nothing for the whole timeout;
    ``rt100_rig_max_stall_ms``), MOTOR_CUT when the service's cycles stopped for the
    rig's command timeout (``rt100_max_cycle_gap_ms``); the safety envelope did its job
    there, on a machine that froze a process. *Spurious* ones are the rest (a timeout
    that tripped while both processes ran). Beside them: ``rt100_seconds``,
    ``rt100_failsafe_reason``, ``rt100_failsafe_at_s``, ``rt100_explained`` (the evidence,
    a line per explained failsafe), ``rt100_overruns``,
    ``rt100_max_lateness_ms``, and the rig's ``rt100_rig_stalls`` /
    ``rt100_rig_late_samples`` (samples it owed after a stall of its process and sent
    late, stamped).
rt_privileges : what the real-time runs were granted (SCHED_FIFO, locked memory).
spin_gaps_over_1ms_per_s, spin_gap_max_ms : how often, and how long, a bare Python spin
    loop is descheduled on this machine; the floor under the real-time figures.

The controller is the reference LQI servo (trms_hil.design.lqi), discretized at the
loop period; the loop cost does not depend on which artifact is loaded beyond its order.
The machine is shared: quote the ratios (measured in one run), the absolute figures with
the load (``load_avg_1m`` at the start and the end).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

CLI = [sys.executable, "-m", "trms_hil"]
ROOT = Path(__file__).resolve().parents[1]


def _artifact(dirpath: Path, Ts: float) -> Path:
    from sim.model import TRMSParams
    from trms_hil.control.artifact import save_artifact
    from trms_hil.control.ndi import ndi_design_model
    from trms_hil.design.lqi import lqi_artifact

    path = dirpath / f"servo_{Ts}.json"
    art = lqi_artifact(ndi_design_model(), Ts).replace(plant_hash=TRMSParams().hash())
    save_artifact(art, path)
    return path


def _demo(link: str, ctrl: Path, out: Path, extra: list[str] | None = None) -> dict:
    t0 = time.perf_counter()
    proc = subprocess.run(
        [*CLI, "demo", "--link", link, "--controller", str(ctrl), "--no-rerun", "--out",
         str(out), "--json", *(extra or [])],
        capture_output=True, text=True,
    )  # fmt: skip
    if proc.returncode not in (0, 1):  # 1: the run ended in FAILSAFE (reported, not fatal)
        raise RuntimeError(f"demo failed: {proc.stderr.strip()[-500:]}")
    res = json.loads(proc.stdout)
    res["_wall"] = time.perf_counter() - t0
    return res


_BARE = """
import json, sys
from sim.realtime import acquire
from trms_hil.runtime.pacing import RealTimePacer
seconds, period = float(sys.argv[1]), float(sys.argv[2])
acquire()
pacer = RealTimePacer(period)
pacer.start()
for _ in range(int(seconds / period)):
    pacer.wait()
st = pacer.stats
print(json.dumps({"cycles": st.cycles, "late": st.overruns, "max_lateness_s": st.max_lateness_s}))
"""


def _bare_timer(seconds: float, period_s: float) -> dict:
    """A bare timer loop: the service's pacer and privileges, no work, its own process."""
    proc = subprocess.run([sys.executable, "-c", _BARE, str(seconds), str(period_s)],
                          capture_output=True, text=True, check=True)  # fmt: skip
    return json.loads(proc.stdout)


def _repeated_default(path: Path, seconds: float) -> None:
    """The default scenario with its 80 s of steps repeated for ``seconds``."""
    import re

    text = (ROOT / "sim" / "scenarios" / "default.toml").read_text()
    reps = int(np.ceil(seconds / 80.0))
    pitch_t = [t + 80.0 * k for k in range(reps) for t in (2.0, 22.0, 42.0, 62.0)]
    yaw_t = [t + 80.0 * k for k in range(reps) for t in (12.0, 32.0, 52.0, 72.0)]
    text = re.sub(r"(?m)^duration_s = .*$", f"duration_s = {seconds}", text)
    text = re.sub(r"(?m)^name = .*$", 'name = "rt100"', text)
    text = re.sub(r"(?s)\[reference\.pitch\].*?(?=\n\[reference\.yaw\])",
                  f"[reference.pitch]\ntimes_s = {pitch_t}\nvalues_rad = {[0.2, 0.0, -0.2, 0.0] * reps}\n",
                  text)  # fmt: skip
    text = re.sub(r"(?s)\[reference\.yaw\].*?(?=\n\[sensors\])",
                  f"[reference.yaw]\ntimes_s = {yaw_t}\nvalues_rad = {[0.4, 0.0, -0.4, 0.0] * reps}\n",
                  text)  # fmt: skip
    path.write_text(text)


def run(long: bool = False) -> dict:
    from trms_hil.telemetry.archive import read_run

    out: dict = {"load_avg_1m_start": round(os.getloadavg()[0], 2)}
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        ctrl = _artifact(tmp, 0.01)
        for link in ("mavlink", "inproc"):
            _demo(link, ctrl, tmp / link)
            run = read_run(tmp / link)
            sim_s = float(run["t_s"][-1])
            # the service's own wall time (summary): no process start-up, but the wait for the
            # rig's first sample (apart below, lockstep_first_sample_ms_mavlink)
            summary = json.loads((tmp / link / "summary.json").read_text())
            out[f"lockstep_rtf_{link}"] = round(sim_s / summary["wall_s"], 1)
            if link == "mavlink":
                first = summary["counters"]["pacing"].get("first_sample_wait_s", 0.0)
                out["lockstep_first_sample_ms_mavlink"] = round(first * 1e3, 1)
                out["lockstep_rtf_mavlink_stepping"] = round(sim_s / (summary["wall_s"] - first), 1)
                c = run["compute_s"][np.isfinite(run["compute_s"])] * 1e6
                out["cycle_us_median"] = round(float(np.median(c)), 1)
                out["cycle_us_p99"] = round(float(np.percentile(c, 99)), 1)
        # 1 kHz real time over UDP loopback, alternating with a bare timer loop
        seconds = float(os.environ.get("RT1K_S", "30"))
        blocks = max(1, int(os.environ.get("RT1K_BLOCKS", "6")))
        block_s = seconds / blocks
        ctrl1k = _artifact(tmp, 0.001)
        sc = tmp / "rt1k.toml"
        sc.write_text(
            f"[scenario]\nname='rt1k'\nduration_s={block_s}\nrate_hz=1000.0\nsubsteps=1\n"
            "[reference.pitch]\ntimes_s=[1.0]\nvalues_rad=[0.1]\n"
        )
        cfg = tmp / "rt1k_service.toml"
        # 1 kHz: a 3 ms sensor timeout would end the run at the machine's first stall; keep
        # it running and count overruns instead
        cfg.write_text("[safety]\nsensor_timeout_periods = 1000\n")
        rig_cfg = tmp / "rt1k_rig.toml"  # likewise the rig's 100 ms command timeout
        rig_cfg.write_text("[rig]\ncommand_timeout_s = 1.0\n")
        bare: list[dict] = []
        loops: list[dict] = []
        periods: list[np.ndarray] = []
        for b in range(blocks):
            for what in (("bare", "loop") if b % 2 == 0 else ("loop", "bare")):
                if what == "bare":
                    bare.append(_bare_timer(block_s, 1e-3))
                    continue
                d = tmp / f"rt1k_{b}"
                _demo("mavlink", ctrl1k, d,
                      ["--realtime", "--scenario", str(sc), "--config", str(cfg),
                       "--rig-config", str(rig_cfg)])  # fmt: skip
                summary = json.loads((d / "summary.json").read_text())
                run = read_run(d)
                periods.append(run["period_s"][np.isfinite(run["period_s"])])
                loops.append(summary)
        period = np.concatenate(periods)
        pacings = [s["counters"]["pacing"] for s in loops]
        late = sum(int(p["overruns"]) for p in pacings)
        cycles = sum(int(p["cycles"]) for p in pacings)
        bare_late = sum(b["late"] for b in bare)
        bare_cycles = sum(b["cycles"] for b in bare)
        out["rt1k_late_vs_bare"] = round((late / cycles) / (max(bare_late, 1) / bare_cycles), 2)
        out["rt1k_late"] = late
        out["rt1k_cycles"] = cycles
        out["rt1k_bare_late"] = bare_late
        out["rt1k_bare_cycles"] = bare_cycles
        out["rt1k_blocks"] = blocks
        out["rt1k_late_per_block"] = [int(p["overruns"]) for p in pacings]
        out["rt1k_bare_late_per_block"] = [int(b["late"]) for b in bare]
        out["rt1k_overruns"] = late
        out["rt1k_jitter_p99_us"] = round(float(np.percentile(np.abs(period - 1e-3), 99)) * 1e6, 1)
        out["rt1k_seconds"] = seconds
        out["rt1k_max_lateness_ms"] = round(max(p["max_lateness_s"] for p in pacings) * 1e3, 1)
        out["rt1k_bare_max_lateness_ms"] = round(max(b["max_lateness_s"] for b in bare) * 1e3, 1)
        summary = next((s for s in loops if s["failsafe_reason"] != "NONE"), loops[-1])
        out["rt1k_failsafe"] = summary["failsafe_reason"]
        out["rt_privileges"] = summary.get("realtime", {}).get("text", "")
        # 100 Hz, fault-free, the default configuration: every failsafe is spurious
        seconds = 600.0 if long else float(os.environ.get("RT100_S", "60"))
        sc = tmp / "rt100.toml"
        _repeated_default(sc, seconds)
        res = _demo("mavlink", ctrl, tmp / "rt100", ["--realtime", "--scenario", str(sc)])
        summary = json.loads((tmp / "rt100" / "summary.json").read_text())
        pacing = summary["counters"]["pacing"]
        rig = res["counters"].get("rig") or {}
        failsafes = int(summary["counters"]["loop"]["failsafes"])
        rt100 = read_run(tmp / "rt100")
        events = _failsafe_events(rt100)
        t = rt100["t_s"]
        explained = _explained_failsafes(events, t, rig.get("stats", {}))
        out["rt100_failsafes"] = failsafes
        out["rt100_spurious_failsafes"] = failsafes - len(explained)
        out["rt100_failsafe_reason"] = summary["failsafe_reason"]
        out["rt100_failsafe_at_s"] = [round(at, 3) for at, _ in events]
        out["rt100_explained"] = explained
        out["rt100_max_cycle_gap_ms"] = round(float(np.max(np.diff(t))) * 1e3, 1) if len(t) > 1 else 0.0
        out["rt100_rig_max_stall_ms"] = round(float(rig.get("stats", {}).get("max_stall_s", 0.0)) * 1e3, 1)
        out["rt100_seconds"] = round(float(summary["sim_s"]), 2)
        out["rt100_overruns"] = int(pacing["overruns"])
        out["rt100_max_lateness_ms"] = round(pacing["max_lateness_s"] * 1e3, 1)
        out["rt100_rig_stalls"] = int(rig.get("stats", {}).get("stalls", -1))
        out["rt100_rig_late_samples"] = int(rig.get("stats", {}).get("late_samples", -1))
    out.update(_machine_stalls(5.0))
    out["load_avg_1m_end"] = round(os.getloadavg()[0], 2)
    return out


def _failsafe_events(run) -> list[tuple[float, str]]:
    """(loop time, reason) of each entry into FAILSAFE in the run's archive (the state
    event "RUNNING -> FAILSAFE: sensor_timeout: no sensor frame for 3 periods")."""
    out = []
    for e in run.events:
        if e.kind == "state" and "-> FAILSAFE:" in e.text:
            out.append((float(e.t_s), e.text.split("-> FAILSAFE:", 1)[1].strip().split(":")[0].upper()))
    return out


def _explained_failsafes(events: list[tuple[float, str]], t: np.ndarray, rig_stats: dict) -> list[str]:
    """The failsafes (``events``, :func:`_failsafe_events`) of a fault-free real-time run
    that a measured stall explains (see the module docstring), one line of evidence each;
    ``t``: the run's cycle start times."""
    from sim.rig import RigConfig  # the defaults: the rt100 demo gets no --config/--rig-config
    from trms_hil.runtime.config import ServiceConfig

    period = 0.01  # the default scenario's 100 Hz
    periods = ServiceConfig().safety.sensor_timeout_periods
    command_timeout_s = RigConfig().command_timeout_s
    gaps = np.diff(t)
    lines = []
    for at, reason in events:
        if reason == "SENSOR_TIMEOUT":
            # the stall came first: the rig fell silent, the host timed out after it
            stalls = [(a, late) for a, late in rig_stats.get("long_stalls", [])
                      if late >= (periods - 1) * period and at - 1.0 <= a <= at + period]  # fmt: skip
            if stalls:
                a, late = max(stalls, key=lambda x: x[1])
                lines.append(f"{reason} at {at:.2f} s: the rig process stalled {late * 1e3:.1f} ms at {a:.2f} s")
        elif reason == "MOTOR_CUT" and len(gaps):
            # the gap came first: the service learns of the cut when its cycles resume
            near = (t[1:] >= at - 1.0) & (t[1:] <= at + period)
            if near.any() and float(gaps[near].max()) >= command_timeout_s:
                g = float(gaps[near].max())
                lines.append(f"{reason} at {at:.2f} s: the service's cycles stopped for {g * 1e3:.1f} ms")
    return lines


def _machine_stalls(seconds: float) -> dict:
    """Context for the real-time figures: the gaps a bare Python spin loop sees on this
    machine (a VM's preemptions show up here, whatever the service does)."""
    t0 = last = time.perf_counter()
    gaps = []
    while last - t0 < seconds:
        now = time.perf_counter()
        if now - last > 1e-3:
            gaps.append(now - last)
        last = now
    return {
        "spin_gaps_over_1ms_per_s": round(len(gaps) / seconds, 1),
        "spin_gap_max_ms": round(max(gaps, default=0.0) * 1e3, 1),
    }
