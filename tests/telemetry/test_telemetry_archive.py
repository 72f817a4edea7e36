"""Arrow IPC archive: round trip, truncation at any byte, SIGKILL of a real writer."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from trms_hil.core.errors import TrmsError
from trms_hil.telemetry.archive import (
    EVENTS_FILE,
    TELEMETRY_FILE,
    ArchiveError,
    ArchiveSink,
    read_run,
    run_metadata,
)
from trms_hil.telemetry.recorder import Recorder
from trms_hil.telemetry.schema import LOOP_SCHEMA

ROOT = Path(__file__).resolve().parents[2]


def _write(run_dir: Path, n_batches: int = 5, rows: int = 20) -> None:
    meta = run_metadata(
        config={"loop": {"period_s": 0.01}},
        scenario="default",
        controller={"path": "moi.json", "gamma": 0.52},
        seed=42,
    )
    with Recorder(LOOP_SCHEMA, [ArchiveSink(run_dir, LOOP_SCHEMA, meta)], start=False) as rec:
        for b in range(n_batches):
            for i in range(rows):
                k = b * rows + i
                rec.record(
                    LOOP_SCHEMA.make_row(
                        t_s=k * 0.01,
                        pitch_rad=np.sin(k),
                        latency_s=float("nan") if k % 7 == 0 else 1e-3,
                        state=k % 4,
                        sensor_seq=k,
                        rx_frames=2**40 + k,
                        failsafe_reason=-1 if k == 3 else 0,
                    )
                )
            rec.flush()
        rec.record_event(0.0, "state", "DISARMED -> ARMED")
        rec.record_event(0.5, "operator", "arm ✓")


def test_round_trip(tmp_path: Path):
    _write(tmp_path)
    run = read_run(tmp_path)
    assert run.n_rows == 100 and run.n_batches == 5 and not run.truncated
    k = np.arange(100)
    np.testing.assert_array_equal(run["t_s"], k * 0.01)
    np.testing.assert_array_equal(run["pitch_rad"], np.sin(k))
    lat = run["latency_s"]
    assert np.isnan(lat[k % 7 == 0]).all() and (lat[k % 7 != 0] == 1e-3).all()
    assert run["state"].dtype == np.int8 and run["state"].tolist() == (k % 4).tolist()
    assert run["rx_frames"].dtype == np.int64 and run["rx_frames"][-1] == 2**40 + 99
    assert run["failsafe_reason"][3] == -1
    assert [(e.t_s, e.kind, e.text) for e in run.events] == [
        (0.0, "state", "DISARMED -> ARMED"),
        (0.5, "operator", "arm ✓"),
    ]
    assert run.metadata["seed"] == 42
    assert run.metadata["controller"]["gamma"] == 0.52
    assert run.metadata["config"] == {"loop": {"period_s": 0.01}}
    assert "pyarrow" in run.metadata["versions"] and "numpy" in run.metadata["versions"]
    assert run.schema == LOOP_SCHEMA
    # the file itself is also accepted
    assert read_run(tmp_path / TELEMETRY_FILE).n_rows == 100


@pytest.fixture(scope="module")
def archive_bytes(tmp_path_factory: pytest.TempPathFactory) -> tuple[bytes, list[int]]:
    d = tmp_path_factory.mktemp("arch")
    _write(d, n_batches=4, rows=10)
    data = (d / TELEMETRY_FILE).read_bytes()
    # byte offset at which each batch ends: read prefixes until the row count grows
    return data, [10, 20, 30, 40]


@settings(
    max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(frac=st.floats(0.0, 1.0))
def test_truncated_at_any_byte_returns_complete_batches(archive_bytes, tmp_path: Path, frac: float):
    data, _ = archive_bytes
    cut = int(frac * len(data))
    f = tmp_path / f"cut_{cut}.arrows"
    f.write_bytes(data[:cut])
    run = read_run(f)
    assert run.n_rows % 10 == 0  # complete batches only
    assert run.truncated == (cut < len(data))
    np.testing.assert_array_equal(run["sensor_seq"], np.arange(run.n_rows))
    for name in LOOP_SCHEMA.names:
        assert len(run[name]) == run.n_rows
    if cut == len(data):
        assert run.n_rows == 40


def test_truncation_loses_at_most_the_cut_batch(archive_bytes, tmp_path: Path):
    data, _ = archive_bytes
    full = len(data)
    rows_at = []
    for cut in range(0, full + 1, 97):
        f = tmp_path / "c.arrows"
        f.write_bytes(data[:cut])
        rows_at.append(read_run(f).n_rows)
    assert rows_at == sorted(rows_at)  # monotone in the cut position
    assert rows_at[-1] == 30 or rows_at[-1] == 40
    # cutting only the end-of-stream marker keeps every row
    f = tmp_path / "c.arrows"
    f.write_bytes(data[:-8])
    run = read_run(f)
    assert run.n_rows == 40 and run.truncated


def test_missing_and_garbage_files_raise_one_line_errors(tmp_path: Path):
    with pytest.raises(ArchiveError, match="no such run directory"):
        read_run(tmp_path / "nope")
    with pytest.raises(ArchiveError, match=f"no {TELEMETRY_FILE}"):
        read_run(tmp_path)
    g = tmp_path / "garbage.arrows"
    g.write_bytes(b"PK\x03\x04 this is a zip, not arrow" * 10)
    with pytest.raises(ArchiveError, match="not an Arrow IPC stream") as exc:
        read_run(g)
    assert "\n" not in str(exc.value)
    assert isinstance(exc.value, TrmsError)
    corrupt = tmp_path / "corrupt.arrows"
    corrupt.write_bytes(b"\xff\xff\xff\xff" + b"\x10\x00\x00\x00" + b"\x07" * 200)
    with pytest.raises(ArchiveError):
        read_run(corrupt)


def test_empty_file_reads_as_empty_truncated_run(tmp_path: Path):
    f = tmp_path / TELEMETRY_FILE
    f.write_bytes(b"")
    run = read_run(tmp_path)
    assert run.n_rows == 0 and run.truncated and run.schema == LOOP_SCHEMA


def test_events_file_is_optional(tmp_path: Path):
    _write(tmp_path, n_batches=1)
    (tmp_path / EVENTS_FILE).unlink()
    run = read_run(tmp_path)
    assert run.n_rows == 20 and run.events == ()


CHILD = textwrap.dedent(
    """
    import sys, time
    from trms_hil.telemetry.archive import ArchiveSink, run_metadata
    from trms_hil.telemetry.rawlog import CandumpWriter
    from trms_hil.telemetry.recorder import Recorder
    from trms_hil.telemetry.schema import LOOP_SCHEMA
    run_dir = sys.argv[1]
    rec = Recorder(LOOP_SCHEMA, [ArchiveSink(run_dir, LOOP_SCHEMA, run_metadata(seed=1))],
                   flush_period_s=0.02)
    can = CandumpWriter(run_dir + "/can.log")
    k = 0
    while True:
        rec.record(LOOP_SCHEMA.make_row(t_s=k * 1e-3, sensor_seq=k))
        can.write(0x123, k.to_bytes(4, "big"), 1.7e9 + k * 1e-3)
        k += 1
        if k == 500:
            rec.flush()
            print(k, flush=True)
        time.sleep(0.0002)
    """
)


def test_sigkill_of_a_real_writer_leaves_a_readable_archive(tmp_path: Path):
    proc = subprocess.Popen(
        [sys.executable, "-c", CHILD, str(tmp_path)],
        stdout=subprocess.PIPE,
        cwd=ROOT,
        env={**os.environ, "PYTHONPATH": str(ROOT)},
    )
    try:
        assert proc.stdout is not None
        line = proc.stdout.readline()  # blocks until the child flushed 500 rows
        assert line.strip() == b"500"
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    assert proc.returncode == -signal.SIGKILL
    run = read_run(tmp_path)
    assert run.truncated
    assert run.n_rows >= 500
    np.testing.assert_array_equal(run["sensor_seq"], np.arange(run.n_rows))
    assert run.metadata["seed"] == 1
    import can

    msgs = list(can.LogReader(str(tmp_path / "can.log")))
    assert len(msgs) >= 500
    assert [int.from_bytes(m.data, "big") for m in msgs] == list(range(len(msgs)))


def test_metadata_with_numpy_paths_and_nan_is_embedded(tmp_path: Path):
    from dataclasses import dataclass

    @dataclass
    class Weights:
        wb_rad_s: float
        order: int

    meta = run_metadata(
        controller={"path": tmp_path / "k.json", "Ts": np.float64(0.01), "A": np.eye(2)},
        extra={"weights": Weights(2.0, 1), "gamma": float("nan"), "tags": {"b", "a"}},
    )
    with Recorder(LOOP_SCHEMA, [ArchiveSink(tmp_path, LOOP_SCHEMA, meta)], start=False) as rec:
        rec.record(LOOP_SCHEMA.make_row(t_s=0.0))
    m = read_run(tmp_path).metadata
    assert m["controller"] == {
        "path": str(tmp_path / "k.json"),
        "Ts": 0.01,
        "A": [[1.0, 0.0], [0.0, 1.0]],
    }
    assert m["weights"] == {"wb_rad_s": 2.0, "order": 1}
    assert np.isnan(m["gamma"]) and m["tags"] == ["a", "b"]
