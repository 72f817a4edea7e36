#!/usr/bin/env python3
"""Regenerate the fault table of ``docs/reliability.md``: Table 5 under each ``--fault``.

    python tools/reliability.py            # every fault, rewrite the table in the doc
    python tools/reliability.py --json     # print the results as one JSON object too
    python tools/reliability.py --check    # the doc's table against this script (cheap)

Runs ``trms-hil demo`` (the shipped MOI controller, the default 80 s scenario, lockstep
over MAVLink on UDP loopback: virtual rig process + service) once without a fault and
once per fault below, and real time over MAVLink for the faults whose cost is time (loss,
delay). Each run's Table 5 (mean settling, rise, overshoot per axis, from the archive)
and its outcome go into the table between ``<!-- BEGIN fault table -->`` and
``<!-- END fault table -->``. Minutes of wall time; never part of the tests (their
counterparts are in tests/service/test_faults.py, on short scenarios).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DOC = ROOT / "docs" / "reliability.md"
BEGIN, END = "<!-- BEGIN fault table -->", "<!-- END fault table -->"
CLI = [sys.executable, "-m", "trms_hil"]

#: (spec, pacing) of every run; "" is the fault-free reference.
LOCKSTEP = ["", "loss:p=0.3", "dup:p=0.2", "reorder:p=0.2", "delay:ms=5,jitter_ms=2",
            "corrupt:p=0.05", "stuck:sensor=pitch,at=30,for=1", "rotor:which=main,at=45",
            "rotor:which=main,at=45,report=no", "reboot:at=45", "restart:at=45"]  # fmt: skip
REALTIME = ["", "loss:p=0.05", "delay:ms=3,jitter_ms=1"]
REALTIME_SCENARIO = """
[scenario]
name = "rt25"
description = "the default scenario's first pitch and yaw steps, 25 s, real time"
duration_s = 25.0
rate_hz = 100.0
seed = 1
[reference.pitch]
times_s = [2.0]
values_rad = [0.2]
[reference.yaw]
times_s = [12.0]
values_rad = [0.4]
[sensors]
encoder_resolution_rad = 0.0015339807878856412
noise_std_rad = [0.0003, 0.0003]
"""


def _run(out: Path, spec: str, realtime: bool, scenario: str, cfg: Path, rig: Path) -> dict:
    argv = [*CLI, "demo", "--no-rerun", "--out", str(out), "--json", "--scenario", scenario,
            "--config", str(cfg), "--rig-config", str(rig)]  # fmt: skip
    if realtime:
        argv.append("--realtime")
    if spec:
        argv += ["--fault", spec]
    t0 = time.perf_counter()
    proc = subprocess.run(argv, capture_output=True, text=True, cwd=ROOT)
    wall = time.perf_counter() - t0
    if not proc.stdout.strip():
        raise RuntimeError(f"demo {spec!r} failed ({proc.returncode}): {proc.stderr.strip()[-400:]}")
    res = json.loads(proc.stdout)
    summary = json.loads((out / "summary.json").read_text())
    m = res["metrics"] or {}
    link = res["counters"]["link"]
    codec = res["counters"].get("codec", {})
    return {
        "spec": spec or "(none)",
        "pacing": "realtime" if realtime else "lockstep",
        "exit": proc.returncode,
        "final": summary["final_state"],
        "failsafe": summary["failsafe_reason"],
        "failsafe_t_s": next((t["t_s"] for t in summary["transitions"] if t["to"] == "FAILSAFE"), None),
        "metrics": {ax: {k: (m.get(ax) or {}).get(k) for k in
                         ("settling_time_s", "rise_time_s", "overshoot_pct")}
                    for ax in ("pitch", "yaw")},
        "dropped": link["duplicates"] + link["stale"] + link["seq_jumps"],
        "missed": res["counters"]["loop"]["missed_periods"] + link["seq_gaps"],
        "bad": sum(v for k, v in codec.items() if k not in ("frames_ok", "garbage_bytes")),
        "resends": res["counters"]["pacing"].get("lockstep_resends", 0),
        "wall_s": round(wall, 1),
    }


def _cell(v: float | None) -> str:
    return "n/a" if v is None else f"{v:.2f}"


def table(rows: list[dict]) -> str:
    lines = ["| pacing | fault | outcome | pitch settling / rise / overshoot | "
             "yaw settling / rise / overshoot | dropped (dup, stale, jumps) / bad / missed | wall s |",
             "|---|---|---|---|---|---|---|"]  # fmt: skip
    for r in rows:
        out = r["final"] if r["failsafe"] == "NONE" else f"FAILSAFE {r['failsafe']} at {r['failsafe_t_s']} s"
        mp, my = r["metrics"]["pitch"], r["metrics"]["yaw"]
        lines.append(
            f"| {r['pacing']} | `{r['spec']}` | {out} | "
            f"{_cell(mp['settling_time_s'])} / {_cell(mp['rise_time_s'])} / {_cell(mp['overshoot_pct'])} | "
            f"{_cell(my['settling_time_s'])} / {_cell(my['rise_time_s'])} / {_cell(my['overshoot_pct'])} | "
            f"{r['dropped']} / {r['bad']} / {r['missed']} | {r['wall_s']} |"
        )
    return "\n".join(lines) + "\n"


def doc_rows(doc: str) -> list[list[str]]:
    """The fault table's rows in ``doc`` (cells stripped)."""
    i, j = doc.index(BEGIN), doc.index(END)
    rows = []
    for line in doc[i:j].splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if line.startswith("| ") and cells[0] in ("lockstep", "realtime"):
            rows.append(cells)
    return rows


def _lockstep_files(tmp: Path) -> tuple[Path, Path]:
    """The lockstep runs' service and rig configs in ``tmp``: eager resends, so that a
    lost frame costs milliseconds."""
    cfg = tmp / "service.toml"
    cfg.write_text("[loop]\nlockstep_resend_s = 0.002\n")
    rig = tmp / "rig.toml"
    rig.write_text("[rig]\nresend_s = 0.005\n")
    return cfg, rig


def fault_free_row() -> list[str]:
    """The fault-free lockstep row's cells, from a run now (about 4 s)."""
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        cfg, rig = _lockstep_files(tmp)
        fresh = table([_run(tmp / "l0", "", False, "default", cfg, rig)]).splitlines()[2]
    return [c.strip() for c in fresh.strip().strip("|").split("|")]


def check(doc_path: Path, fresh: list[str] | None = None) -> list[str]:
    """What is wrong with the table in ``doc_path``: one row per run of this script, in
    order, and the fault-free lockstep row as a run regenerates it now (lockstep is
    deterministic: its Table 5 cells and outcome must be the very same; the counts and
    the wall time depend on the machine; ``fresh``: that row, if already run). Empty
    when it holds."""
    rows = doc_rows(doc_path.read_text())
    want = [("lockstep", s or "(none)") for s in LOCKSTEP] + [("realtime", s or "(none)") for s in REALTIME]
    got = [(r[0], r[1].strip("`")) for r in rows]
    problems = [] if got == want else [f"the table's runs {got} are not this script's {want}"]
    cells = fault_free_row() if fresh is None else fresh
    if rows and rows[0][:5] != cells[:5]:
        problems.append(f"the fault-free lockstep row is {rows[0][:5]}, a run now gives {cells[:5]}")
    return problems


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--check", action="store_true",
                    help="check the doc's table (its runs, and the fault-free lockstep row "
                         "regenerated); exit 1 with one line per problem")  # fmt: skip
    ap.add_argument("--doc", type=Path, default=DOC, help="the document (default docs/reliability.md)")
    args = ap.parse_args()
    if args.check:
        problems = check(args.doc)
        for p in problems:
            print(f"reliability: {p}", file=sys.stderr)
        return 1 if problems else 0
    rows = []
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        cfg, rig = _lockstep_files(tmp)
        rt = tmp / "rt25.toml"
        rt.write_text(REALTIME_SCENARIO)
        for k, spec in enumerate(LOCKSTEP):
            rows.append(_run(tmp / f"l{k}", spec, False, "default", cfg, rig))
            print(json.dumps(rows[-1]), file=sys.stderr, flush=True)
        rt_cfg = tmp / "rt_service.toml"  # the real-time runs ride out this VM's stalls
        rt_cfg.write_text("[safety]\nsensor_timeout_periods = 20\n")
        rt_rig = tmp / "rt_rig.toml"
        rt_rig.write_text("[rig]\ncommand_timeout_s = 0.5\n")
        for k, spec in enumerate(REALTIME):
            rows.append(_run(tmp / f"r{k}", spec, True, str(rt), rt_cfg, rt_rig))
            print(json.dumps(rows[-1]), file=sys.stderr, flush=True)
    doc = args.doc.read_text()
    i, j = doc.index(BEGIN), doc.index(END)
    stamp = (f"Generated by `tools/reliability.py` on {time.strftime('%Y-%m-%d')} "
             f"(load average {os.getloadavg()[0]:.1f} on this 2-core machine).\n\n")  # fmt: skip
    args.doc.write_text(doc[: i + len(BEGIN)] + "\n\n" + stamp + table(rows) + "\n" + doc[j:])
    if args.json:
        print(json.dumps({"runs": rows}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
