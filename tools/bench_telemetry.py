"""Benchmark group ``telemetry``: recorder cost, writer throughput, data lost on SIGKILL.

Keys
----
record_us_median : loop-thread cost of one ``Recorder.record(row)`` (a prebuilt 26-value
    row tuple), median over blocks of 100 calls, with the writer thread running and
    draining into the archive sink (aim <= 5 µs).
record_us_p999 : 99.9th percentile of a single ``record`` call in the same run (includes
    the times the writer thread held the GIL).
row_build_us_median : building the 26-value row tuple from loop variables (the loop's
    own cost, for comparison).
writer_rows_per_s : rows per second the writer turns into archive + Rerun (.rrd) output,
    in batches of 100 rows (1 kHz with a 100 ms drain); ``writer_rows_per_s_archive_only``
    without the Rerun sink.
writer_batch_ms_100 : time to write one 100-row batch to both sinks.
sigkill_lost_ms : a subprocess runs a real-time 1 kHz loop (absolute deadlines) recording
    into the archive (writer period 50 ms); the parent kills it with SIGKILL at a random
    moment and reads the archive back. Lost = kill time minus the last archived row's
    time (both CLOCK_MONOTONIC). Median over the trials; ``sigkill_lost_ms_max`` the worst.
sigkill_rows_per_s : rows per second of loop time actually archived by the child (1000
    means the real-time loop kept up).
"""

from __future__ import annotations

import os
import random
import shutil
import signal
import subprocess
import sys
import tempfile
import textwrap
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from trms_hil.telemetry.archive import ArchiveSink, read_run  # noqa: E402
from trms_hil.telemetry.recorder import Recorder  # noqa: E402
from trms_hil.telemetry.schema import LOOP_SCHEMA  # noqa: E402


def _row(k: int) -> tuple:
    return LOOP_SCHEMA.make_row(
        t_s=k * 1e-3,
        ref_pitch_rad=0.2,
        pitch_rad=0.1,
        yaw_rad=0.01,
        u1_v=1.0,
        u2_v=-0.2,
        period_s=1e-3,
        compute_s=5e-5,
        latency_s=2e-4,
        state=2,
        sensor_seq=k,
        rx_frames=k,
        tx_frames=k,
    )


def _record_cost(tmp: Path) -> dict:
    rows = [_row(k) for k in range(1000)]
    rec = Recorder(
        LOOP_SCHEMA, [ArchiveSink(tmp / "rec", LOOP_SCHEMA)], capacity=1 << 20, flush_period_s=0.05
    )
    record = rec.record
    per_block = []
    singles = []
    clock = time.perf_counter_ns
    try:
        for block in range(300):
            base = rows[block % 10 * 100 : block % 10 * 100 + 100]
            t0 = clock()
            for r in base:
                record(r)
            per_block.append((clock() - t0) / 100.0)
            for r in base[:20]:
                a = clock()
                record(r)
                singles.append(clock() - a)
            time.sleep(0.001)  # let the writer run between blocks, as a 1 kHz loop does
    finally:
        stats = rec.close()
    # building the tuple in the loop (26 values from locals)
    a, b, c = 0.1, 0.2, 3
    build = []
    for _ in range(200):
        t0 = clock()
        for _ in range(100):
            _ = (a, b, b, a, a, b, a, b, a, b, a, b, a, b, a, b, a, b, c, c, c, c, c, c, c, c)
        build.append((clock() - t0) / 100.0)
    return {
        "record_us_median": round(float(np.median(per_block)) / 1000.0, 3),
        "record_us_p999": round(float(np.percentile(singles, 99.9)) / 1000.0, 2),
        "row_build_us_median": round(float(np.median(build)) / 1000.0, 3),
        "record_rows_dropped": stats.rows_dropped,
    }


def _writer_rate(tmp: Path, with_rerun: bool, n_batches: int = 200, batch: int = 100) -> float:
    sinks: list = [ArchiveSink(tmp / f"w{int(with_rerun)}", LOOP_SCHEMA)]
    if with_rerun:
        from trms_hil.telemetry.rerun_sink import RerunSink

        sinks.append(RerunSink(tmp / f"w{int(with_rerun)}", LOOP_SCHEMA))
    rec = Recorder(LOOP_SCHEMA, sinks, capacity=1 << 22, start=False)
    rows = [_row(k) for k in range(n_batches * batch)]
    t_total = 0.0
    for b in range(n_batches):
        for r in rows[b * batch : (b + 1) * batch]:
            rec.record(r)
        t0 = time.perf_counter()
        rec.flush()
        t_total += time.perf_counter() - t0
    t0 = time.perf_counter()
    rec.close()
    t_total += time.perf_counter() - t0
    return n_batches * batch / t_total


CHILD = textwrap.dedent(
    """
    import sys, time
    from trms_hil.telemetry.archive import ArchiveSink, run_metadata
    from trms_hil.telemetry.recorder import Recorder
    from trms_hil.telemetry.schema import LOOP_SCHEMA
    rec = Recorder(LOOP_SCHEMA, [ArchiveSink(sys.argv[1], LOOP_SCHEMA, run_metadata(seed=0))],
                   flush_period_s=0.05)
    period = 1e-3
    t0 = time.monotonic()
    k = 0
    print("ready", flush=True)
    while True:
        deadline = t0 + k * period
        now = time.monotonic()
        if deadline > now:
            time.sleep(deadline - now)
        now = time.monotonic()
        rec.record(LOOP_SCHEMA.make_row(t_s=now, sensor_seq=k, state=2))
        k += 1
    """
)


def _sigkill_trial(tmp: Path, run_s: float) -> tuple[float, float]:
    run_dir = tmp / f"kill_{time.monotonic_ns()}"
    proc = subprocess.Popen(
        [sys.executable, "-c", CHILD, str(run_dir)],
        stdout=subprocess.PIPE,
        cwd=ROOT,
        env={**os.environ, "PYTHONPATH": str(ROOT)},
    )
    assert proc.stdout is not None
    proc.stdout.readline()
    t_start = time.monotonic()
    time.sleep(run_s)
    t_kill = time.monotonic()
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    run = read_run(run_dir)
    if run.n_rows == 0:
        return (t_kill - t_start) * 1000.0, 0.0
    t = run["t_s"]
    lost_ms = (t_kill - float(t[-1])) * 1000.0
    rate = run.n_rows / max(float(t[-1] - t[0]), 1e-9)
    return lost_ms, rate


def run() -> dict:
    tmp = Path(tempfile.mkdtemp(prefix="bench_telemetry_"))
    try:
        out = _record_cost(tmp)
        out["writer_rows_per_s"] = round(_writer_rate(tmp, with_rerun=True))
        out["writer_rows_per_s_archive_only"] = round(_writer_rate(tmp, with_rerun=False))
        out["writer_batch_ms_100"] = round(100.0 / out["writer_rows_per_s"] * 1000.0, 3)
        rng = random.Random(5)
        trials = [_sigkill_trial(tmp, 1.0 + rng.random()) for _ in range(5)]
        lost = [t[0] for t in trials]
        out["sigkill_lost_ms"] = round(float(np.median(lost)), 1)
        out["sigkill_lost_ms_max"] = round(float(np.max(lost)), 1)
        out["sigkill_rows_per_s"] = round(float(np.median([t[1] for t in trials])), 1)
        out["sigkill_trials"] = len(trials)
        return out
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    import json

    print(json.dumps(run()))
