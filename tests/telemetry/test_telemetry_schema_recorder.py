"""Row schema and the recorder: order, types, drops, bad rows, failing sinks, lifecycle."""

from __future__ import annotations

import math
import threading

import numpy as np
import pytest

from trms_hil.telemetry.recorder import Event, Recorder
from trms_hil.telemetry.schema import LOOP_COLUMNS, LOOP_SCHEMA, LoopStateCode, TelemetrySchema

EXPECTED = (
    "t_s ref_pitch_rad ref_yaw_rad pitch_rad yaw_rad pitch_rate_rad_s yaw_rate_rad_s "
    "main_rotor_rad_s tail_rotor_rad_s u1_cmd_v u2_cmd_v u1_v u2_v ndi_v1 ndi_v2 period_s "
    "compute_s latency_s state sensor_seq rx_frames rx_bad rx_dropped_stale tx_frames "
    "overruns failsafe_reason"
).split()


class ListSink:
    """A real in-memory sink (the recorder's interface, nothing stubbed)."""

    def __init__(self) -> None:
        self.batches: list[dict[str, np.ndarray]] = []
        self.events: list[Event] = []
        self.closed = 0

    def write_batch(self, columns: dict[str, np.ndarray]) -> None:
        self.batches.append(columns)

    def write_events(self, events: list[Event]) -> None:
        self.events.extend(events)

    def close(self) -> None:
        self.closed += 1

    def column(self, name: str) -> np.ndarray:
        return np.concatenate([b[name] for b in self.batches])


class BrokenSink(ListSink):
    def write_batch(self, columns: dict[str, np.ndarray]) -> None:
        raise OSError("disk full\nsecond line")


def test_loop_schema_order_and_types():
    assert list(LOOP_COLUMNS) == EXPECTED
    ints = {"sensor_seq", "rx_frames", "rx_bad", "rx_dropped_stale", "tx_frames", "overruns"}
    for c in LOOP_SCHEMA:
        if c.name in ("state", "failsafe_reason"):
            assert c.dtype == "int8"
        elif c.name in ints:
            assert c.dtype == "int64"
        else:
            assert c.dtype == "float64", c.name
        assert c.unit and c.description
    assert LoopStateCode.FAILSAFE == 3 and LoopStateCode.DISARMED == 0


def test_make_row_defaults_and_unknown_names():
    row = LOOP_SCHEMA.make_row(t_s=1.5, state=2)
    assert len(row) == len(LOOP_SCHEMA)
    assert row[0] == 1.5 and row[LOOP_SCHEMA.index("state")] == 2
    assert math.isnan(row[LOOP_SCHEMA.index("latency_s")])
    assert row[LOOP_SCHEMA.index("rx_bad")] == 0
    with pytest.raises(ValueError, match="unknown columns"):
        LOOP_SCHEMA.make_row(pitch=1.0)


def test_schema_rejects_duplicates_and_bad_types():
    from trms_hil.telemetry.schema import ColumnSpec

    with pytest.raises(ValueError, match="duplicate"):
        TelemetrySchema((ColumnSpec("a", "float64", "s", ""), ColumnSpec("a", "int8", "1", "")))
    with pytest.raises(ValueError, match="dtype"):
        ColumnSpec("a", "complex128", "1", "")


def test_arrow_schema_roundtrip_keeps_units():
    arrow = LOOP_SCHEMA.arrow_schema({"seed": 3})
    back = TelemetrySchema.from_arrow(arrow)
    assert back == LOOP_SCHEMA
    assert arrow.field("pitch_rad").metadata[b"unit"] == b"rad"


def test_recorder_writes_all_rows_in_order():
    sink = ListSink()
    rec = Recorder(LOOP_SCHEMA, [sink], start=False)
    for i in range(250):
        assert rec.record(LOOP_SCHEMA.make_row(t_s=i * 1e-3, sensor_seq=i, state=2))
        if i % 100 == 99:
            rec.flush()
    rec.record_event(0.1, "state", "ARMED -> RUNNING")
    stats = rec.close()
    assert stats.rows_written == 250 and stats.batches == 3 and stats.rows_dropped == 0
    np.testing.assert_array_equal(sink.column("sensor_seq"), np.arange(250))
    assert sink.column("state").dtype == np.int8
    assert sink.events == [Event(0.1, "state", "ARMED -> RUNNING")]
    assert sink.closed == 1


def test_recorder_counts_drops_when_full():
    sink = ListSink()
    rec = Recorder(LOOP_SCHEMA, [sink], capacity=10, start=False)
    accepted = [rec.record(LOOP_SCHEMA.make_row(t_s=float(i))) for i in range(15)]
    assert accepted == [True] * 10 + [False] * 5
    rec.flush()
    assert rec.record(LOOP_SCHEMA.make_row(t_s=99.0))
    stats = rec.close()
    assert stats.rows_dropped == 5 and stats.rows_written == 11
    # the newest rows are the ones dropped: no hole before the drop counter starts
    np.testing.assert_array_equal(sink.column("t_s"), [*range(10), 99.0])


def test_bad_rows_are_counted_and_dropped_not_fatal():
    sink = ListSink()
    rec = Recorder(LOOP_SCHEMA, [sink], start=False)
    rec.record(LOOP_SCHEMA.make_row(t_s=0.0))
    rec.record((1.0, 2.0))  # wrong length
    bad = list(LOOP_SCHEMA.make_row(t_s=2.0))
    bad[LOOP_SCHEMA.index("sensor_seq")] = "not a number"
    rec.record(tuple(bad))
    rec.record(LOOP_SCHEMA.make_row(t_s=3.0))
    stats = rec.close()
    assert stats.rows_bad == 2 and stats.rows_written == 2
    np.testing.assert_array_equal(sink.column("t_s"), [0.0, 3.0])


def test_failing_sink_does_not_stop_the_others():
    good, broken = ListSink(), BrokenSink()
    rec = Recorder(LOOP_SCHEMA, [broken, good], start=False)
    for i in range(8):
        rec.record(LOOP_SCHEMA.make_row(t_s=float(i)))
        rec.flush()
    stats = rec.close()
    assert len(good.batches) == 8
    # detached after MAX_SINK_FAILURES consecutive failures
    from trms_hil.telemetry.recorder import MAX_SINK_FAILURES

    assert stats.sink_errors == MAX_SINK_FAILURES
    assert stats.last_sink_error == "BrokenSink.write_batch: disk full second line"
    assert broken.closed == 1


def test_writer_thread_drains_and_close_is_idempotent():
    sink = ListSink()
    with Recorder(LOOP_SCHEMA, [sink], flush_period_s=0.01) as rec:
        for i in range(5000):
            rec.record(LOOP_SCHEMA.make_row(t_s=float(i), sensor_seq=i))
    assert rec.closed
    first = rec.stats()
    second = rec.close()
    assert first == second and second.rows_written == 5000
    np.testing.assert_array_equal(sink.column("sensor_seq"), np.arange(5000))
    assert sink.closed == 1
    assert not any(t.name == "trms-telemetry-writer" for t in threading.enumerate())


def test_recorder_parameter_validation():
    with pytest.raises(ValueError):
        Recorder(LOOP_SCHEMA, [], flush_period_s=0.5, start=False)
    with pytest.raises(ValueError):
        Recorder(LOOP_SCHEMA, [], capacity=0, start=False)


def test_out_of_range_integers_are_bad_rows_not_a_dead_writer():
    sink = ListSink()
    rec = Recorder(LOOP_SCHEMA, [sink], start=False)
    rec.record(LOOP_SCHEMA.make_row(t_s=0.0, state=300))  # int8 overflow
    rec.record(LOOP_SCHEMA.make_row(t_s=1.0, sensor_seq=2**70))  # int64 overflow
    rec.record(LOOP_SCHEMA.make_row(t_s=2.0, rx_bad=float("nan")))  # NaN in an int column
    rec.record(LOOP_SCHEMA.make_row(t_s=3.0, state=1))
    stats = rec.close()
    assert stats.rows_bad == 3 and stats.rows_written == 1
    np.testing.assert_array_equal(sink.column("t_s"), [3.0])


def test_open_recorder_writes_archive_rrd_and_summary(tmp_path):
    from trms_hil.telemetry.archive import SUMMARY_FILE, read_run, run_metadata
    from trms_hil.telemetry.session import open_recorder

    rec = open_recorder(tmp_path, metadata=run_metadata(seed=9), rerun=True, start=False)
    for i in range(30):
        rec.record(LOOP_SCHEMA.make_row(t_s=i * 0.01, sensor_seq=i))
    rec.record((0.0,))  # a bad row shows up in the summary
    stats = rec.close()
    assert (tmp_path / "telemetry.rrd").stat().st_size > 0
    assert (tmp_path / SUMMARY_FILE).exists()
    run = read_run(tmp_path)
    assert run.n_rows == 30 and run.metadata["seed"] == 9
    assert run.recorder_stats is not None
    assert run.recorder_stats["rows_written"] == stats.rows_written == 30
    assert run.recorder_stats["rows_bad"] == 1


def test_add_viewer_argument_parses_to_viewer_spec():
    import argparse

    from trms_hil.telemetry.rerun_sink import parse_viewer
    from trms_hil.telemetry.session import add_viewer_argument

    p = argparse.ArgumentParser()
    add_viewer_argument(p)
    assert parse_viewer(p.parse_args([]).viewer) is None
    spec = parse_viewer(
        p.parse_args(["--viewer", "connect", "rerun+http://127.0.0.1:1/proxy"]).viewer
    )
    assert spec is not None and spec.mode == "connect" and spec.url.endswith(":1/proxy")


def test_schema_markdown_lists_every_column_in_order():
    md = LOOP_SCHEMA.to_markdown().splitlines()
    assert md[0] == "| column | type | unit | description |"
    assert [line.split("`")[1] for line in md[2:]] == EXPECTED
    assert "| `state` | int8 | 1 |" in md[2 + EXPECTED.index("state")]
