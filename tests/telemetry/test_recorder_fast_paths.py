"""The recorder's and the archive's fast paths write what the plain paths wrote.

The archive serialises a batch under the metadata-free schema and computes its CRC in one
``crc32`` call; the file must stay byte for byte what a pyarrow stream writer on the full
schema writes, with the CRC of the format's definition (computed here piece by piece, as
``docs/telemetry.md`` states it). The writer drains right after the loop's next row once
its period has passed (in the cycle's slack), and on its own when no row comes.
"""

from __future__ import annotations

import itertools
import struct
import threading
import time
import zlib
from pathlib import Path

import numpy as np
import pyarrow as pa

from trms_hil.telemetry.archive import TELEMETRY_FILE, ArchiveSink, read_run, run_metadata
from trms_hil.telemetry.recorder import Event, Recorder
from trms_hil.telemetry.schema import LOOP_SCHEMA


def _rows(n: int, k0: int = 0) -> list[tuple]:
    return [
        LOOP_SCHEMA.make_row(t_s=(k0 + k) * 1e-3, pitch_rad=np.sin(k0 + k), sensor_seq=k0 + k,
                             latency_s=float("nan") if k % 5 == 0 else 1e-4,
                             rx_frames=2**40 + k, failsafe_reason=-1 if k == 2 else 0)
        for k in range(n)
    ]  # fmt: skip


def _crc_by_definition(schema_msg: bytes, batch: pa.RecordBatch) -> int:
    """The format's CRC: the schema message, the row count, and per column its length,
    null count, offset (8-byte signed little-endian each) and buffers (a missing one as
    one zero byte), each fed to crc32 in turn."""
    crc = zlib.crc32(schema_msg)
    crc = zlib.crc32(struct.pack("<q", batch.num_rows), crc)
    for col in batch.columns:
        for v in (len(col), col.null_count, col.offset):
            crc = zlib.crc32(struct.pack("<q", v), crc)
        for buf in col.buffers():
            crc = zlib.crc32(b"\0" if buf is None else buf.to_pybytes(), crc)
    return crc


def test_archive_bytes_are_a_full_schema_stream_with_the_defined_crc(tmp_path: Path):
    meta = run_metadata(config={"loop": {"rate_hz": 1000}}, controller={"big": "x" * 20000})
    batches = [_rows(50), _rows(1, 50), _rows(333, 51)]
    with Recorder(LOOP_SCHEMA, [ArchiveSink(tmp_path, LOOP_SCHEMA, meta)], start=False) as rec:
        for b in batches:
            for r in b:
                rec.record(r)
            rec.flush()
    data = (tmp_path / TELEMETRY_FILE).read_bytes()
    # the same stream, written the plain way: a pyarrow stream writer on the full schema
    schema = LOOP_SCHEMA.arrow_schema(meta)
    head = pa.BufferOutputStream()
    pa.ipc.new_stream(head, schema).close()
    schema_msg = head.getvalue().to_pybytes()[:-8]  # without the end-of-stream marker
    want = pa.BufferOutputStream()
    w = pa.ipc.new_stream(want, schema)
    for b in batches:
        cols = LOOP_SCHEMA.rows_to_columns(b)
        batch = pa.RecordBatch.from_arrays(
            [pa.array(cols[c.name], type=c.arrow_type()) for c in LOOP_SCHEMA], schema=schema)
        w.write_batch(batch, custom_metadata={"trms.crc32": f"{_crc_by_definition(schema_msg, batch):08x}"})
    w.close()
    assert data == want.getvalue().to_pybytes()
    run = read_run(tmp_path)
    assert run.n_rows == 384 and run.corrupt_batches == 0 and not run.truncated
    np.testing.assert_array_equal(run["sensor_seq"], np.arange(384))


def test_a_flipped_byte_in_the_fast_path_archive_is_reported(tmp_path: Path):
    with Recorder(LOOP_SCHEMA, [ArchiveSink(tmp_path, LOOP_SCHEMA)], start=False) as rec:
        for k in range(2):
            for r in _rows(40, 40 * k):
                rec.record(r)
            rec.flush()
    path = tmp_path / TELEMETRY_FILE
    data = bytearray(path.read_bytes())
    data[-200] ^= 0x10  # inside the second batch's body
    path.write_bytes(bytes(data))
    run = read_run(tmp_path)
    assert run.corrupt_batches == 1 and run.n_rows == 40


class _Sink:
    def __init__(self) -> None:
        self.rows = 0
        self.events: list[Event] = []
        self.got = threading.Event()

    def write_batch(self, columns: dict[str, np.ndarray]) -> None:
        self.rows += len(columns["t_s"])
        self.got.set()

    def write_events(self, events: list[Event]) -> None:
        self.events.extend(events)
        self.got.set()

    def close(self) -> None:
        pass


def test_the_row_after_the_writers_period_wakes_it():
    sink = _Sink()
    rec = Recorder(LOOP_SCHEMA, [sink], start=False)
    row = _rows(1)[0]
    rec.record(row)
    assert not rec._kick.is_set()  # the period has not passed: nothing to wake
    rec._due = True  # what the writer thread sets when its period has passed
    rec.record(row)
    assert rec._kick.is_set() and not rec._due
    assert rec.flush() == 2 and sink.rows == 2
    rec.close()


def test_the_writer_drains_without_rows_too():
    sink = _Sink()
    with Recorder(LOOP_SCHEMA, [sink], flush_period_s=0.01) as rec:
        rec.record_event(0.0, "state", "DISARMED -> ARMED")  # an event, no row: no kick
        deadline = time.monotonic() + 10.0  # a bound for a loaded machine, not a timing
        while not sink.got.wait(0.05) and time.monotonic() < deadline:
            pass
        assert [e.text for e in sink.events] == ["DISARMED -> ARMED"]


class _SteppedSink(_Sink):
    """A sink whose write comes in steps; each step notes how many rows the loop had
    recorded by then (the loop's progress between the steps of one flush)."""

    def __init__(self, rec_box: list[Recorder], steps: int = 4) -> None:
        super().__init__()
        self.rec_box = rec_box
        self.steps = steps
        self.flushes: list[list[int]] = []
        self.seq: list[int] = []

    def write_batch_steps(self, columns: dict[str, np.ndarray]):
        seen = []
        for _ in range(self.steps):
            seen.append(self.rec_box[0]._recorded)
            yield
        seen.append(self.rec_box[0]._recorded)
        self.flushes.append(seen)
        self.rows += len(columns["t_s"])
        self.seq.extend(int(k) for k in columns["sensor_seq"])
        self.got.set()


def _stepped(idle_s: float, flush_period_s: float = 0.02, steps: int = 4) -> tuple[Recorder, _SteppedSink]:
    """A started recorder whose loop always has ``idle_s`` of slack, with a stepped sink."""
    box: list[Recorder] = []
    sink = _SteppedSink(box, steps)
    rec = Recorder(LOOP_SCHEMA, [sink], flush_period_s=flush_period_s, loop_idle_s=lambda: idle_s)
    box.append(rec)
    return rec, sink


def _record_for(rec: Recorder, rows: list[tuple], every_s: float) -> None:
    for r in rows:
        rec.record(r)
        time.sleep(every_s)


def test_without_slack_each_flush_step_waits_for_the_end_of_a_loop_cycle():
    # the loop is always about to wake (no slack): every step of a flush waits for the
    # loop's next row; the rows all arrive, in order, nothing is dropped
    rec, sink = _stepped(0.0)
    _record_for(rec, _rows(300), 1e-3)
    st = rec.close()
    assert st.rows_written == 300 == sink.rows and st.rows_dropped == 0
    assert sink.seq == list(range(300))
    assert rec.steps_deferred > 0
    # inside a flush the loop moved on between steps (a step started after a cycle);
    # on a stalled machine a wait may run out (the step then goes ahead), so: most pairs
    pairs = [(a, b) for f in sink.flushes[:-1] for a, b in itertools.pairwise(f)]  # the last: close()
    assert pairs and sum(b > a for a, b in pairs) >= 0.5 * len(pairs)


def test_with_slack_a_flush_runs_straight_through():
    rec, sink = _stepped(1.0)
    _record_for(rec, _rows(100), 1e-3)
    rec.close()
    assert rec.steps_deferred == 0 and sink.rows == 100


def test_a_stalled_loop_does_not_hold_the_flush_back():
    # no slack and no more rows (the loop stopped or stalls): the writer waits a period
    # for a cycle that does not come, then writes everything
    rec, sink = _stepped(-1.0, flush_period_s=0.01, steps=10)
    for r in _rows(20):
        rec.record(r)
    deadline = time.monotonic() + 10.0  # a bound for a loaded machine, not a timing
    while rec.stats().rows_written < 20 and time.monotonic() < deadline:
        time.sleep(0.005)
    assert rec.stats().rows_written == 20 and sink.rows == 20
    assert rec.steps_deferred == 1  # one wait ran out; the rest of that flush went on
    rec.close()


def test_the_gated_writer_archives_what_a_straight_flush_does(tmp_path: Path):
    rows = _rows(400)
    straight = tmp_path / "straight"
    with Recorder(LOOP_SCHEMA, [ArchiveSink(straight)], start=False) as rec:
        for r in rows:
            rec.record(r)
        rec.flush()
    gated = tmp_path / "gated"
    rec = Recorder(LOOP_SCHEMA, [ArchiveSink(gated)], flush_period_s=0.01,
                   loop_idle_s=lambda: 0.0)  # fmt: skip
    _record_for(rec, rows, 2e-4)
    rec.close()
    a, b = read_run(straight), read_run(gated)
    assert b.n_batches > 1 and b.corrupt_batches == 0 and not b.truncated
    for name in a.columns:
        np.testing.assert_array_equal(a[name], b[name])


def test_a_broken_stepped_sink_is_counted_and_the_others_still_get_the_batch():
    class _Broken(_Sink):
        def write_batch_steps(self, columns):
            yield
            raise OSError(28, "No space left on device")

    good, bad = _Sink(), _Broken()
    rec = Recorder(LOOP_SCHEMA, [bad, good], start=False)
    for r in _rows(5):
        rec.record(r)
    assert rec.flush() == 5 and good.rows == 5
    st = rec.close()
    assert st.sink_errors == 1 and "_Broken.write_batch: [Errno 28]" in st.last_sink_error


def test_a_row_that_is_no_tuple_is_dropped_alone_by_the_stepped_conversion(tmp_path: Path):
    # the stepped conversion falls back to row by row like rows_to_columns did: the one
    # bad row is counted, the batch's other rows are archived
    with Recorder(LOOP_SCHEMA, [ArchiveSink(tmp_path)], start=False) as rec:
        for r in _rows(10):
            rec.record(r)
        rec.record(None)  # type: ignore[arg-type]
        rec.record(_rows(1, 10)[0])
        assert rec.flush() == 11
    assert rec.stats().rows_bad == 1
    np.testing.assert_array_equal(read_run(tmp_path)["sensor_seq"], np.arange(11))


def test_closing_a_gated_recorder_does_not_wait_for_a_cycle():
    # the loop has stopped and reports no slack (a direct user that left loop_idle_s set):
    # close() flushes at once, it does not wait a period for a cycle that will not come
    rec, sink = _stepped(-1.0, flush_period_s=0.1, steps=10)
    for r in _rows(20):
        rec.record(r)
    time.sleep(0.15)  # the writer is inside its wait for the loop's next row
    rec.close()
    assert sink.rows == 20
    assert rec.steps_deferred == 0  # no step waited for a cycle once closing began
