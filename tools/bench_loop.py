"""Benchmark group ``loop``: the HIL service loop.

Keys
----
cycle_us_median, cycle_us_p99 : decode-to-encode compute time of one cycle inside the
    service (the archive's ``compute_s``), lockstep run over MAVLink UDP.
lockstep_rtf_mavlink, lockstep_rtf_inproc : simulated seconds per wall second of the
    default 80 s scenario (rig process over MAVLink UDP loopback / rig core in-process).
rt1k_overruns, rt1k_jitter_p99_us : a real-time run at 1 kHz over UDP loopback
    (``RT1K_S`` seconds, default 30): deadline overruns, and the 99th percentile of
    |period - 1 ms| from the archive's ``period_s``; ``rt1k_max_lateness_ms`` beside them.
spin_gaps_over_1ms_per_s, spin_gap_max_ms : how often, and how long, a bare Python spin
    loop is descheduled on this machine; the floor under the real-time figures.

The controller is the reference LQI servo (trms_hil.design.lqi), discretized at the
loop period; the loop cost does not depend on which artifact is loaded beyond its order.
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


def run() -> dict:
    from trms_hil.telemetry.archive import read_run

    out: dict = {}
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        ctrl = _artifact(tmp, 0.01)
        for link in ("mavlink", "inproc"):
            _demo(link, ctrl, tmp / link)
            run = read_run(tmp / link)
            sim_s = float(run["t_s"][-1])
            # the service's own wall time (summary), without process start-up
            summary = json.loads((tmp / link / "summary.json").read_text())
            out[f"lockstep_rtf_{link}"] = round(sim_s / summary["wall_s"], 1)
            if link == "mavlink":
                c = run["compute_s"][np.isfinite(run["compute_s"])] * 1e6
                out["cycle_us_median"] = round(float(np.median(c)), 1)
                out["cycle_us_p99"] = round(float(np.percentile(c, 99)), 1)
        # 1 kHz real time over UDP loopback
        seconds = float(os.environ.get("RT1K_S", "30"))
        ctrl1k = _artifact(tmp, 0.001)
        sc = tmp / "rt1k.toml"
        sc.write_text(
            f"[scenario]\nname='rt1k'\nduration_s={seconds}\nrate_hz=1000.0\nsubsteps=1\n"
            "[reference.pitch]\ntimes_s=[1.0]\nvalues_rad=[0.1]\n"
        )
        cfg = tmp / "rt1k_service.toml"
        # 1 kHz: a 3 ms sensor timeout would end the run at the machine's first stall; keep
        # it running and count overruns instead
        cfg.write_text("[safety]\nsensor_timeout_periods = 1000\n")
        rig_cfg = tmp / "rt1k_rig.toml"  # likewise the rig's 100 ms command timeout
        rig_cfg.write_text("[rig]\ncommand_timeout_s = 1.0\n")
        _demo("mavlink", ctrl1k, tmp / "rt1k",
              ["--realtime", "--scenario", str(sc), "--config", str(cfg),
               "--rig-config", str(rig_cfg)])  # fmt: skip
        summary = json.loads((tmp / "rt1k" / "summary.json").read_text())
        run = read_run(tmp / "rt1k")
        period = run["period_s"][np.isfinite(run["period_s"])]
        out["rt1k_overruns"] = int(summary["counters"]["pacing"]["overruns"])
        out["rt1k_jitter_p99_us"] = round(float(np.percentile(np.abs(period - 1e-3), 99)) * 1e6, 1)
        out["rt1k_seconds"] = seconds
        out["rt1k_max_lateness_ms"] = round(summary["counters"]["pacing"]["max_lateness_s"] * 1e3, 1)
        out["rt1k_failsafe"] = summary["failsafe_reason"]
    out.update(_machine_stalls(5.0))
    return out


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
