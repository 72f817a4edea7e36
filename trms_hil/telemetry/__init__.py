"""Telemetry: row schema, recorder, archive (source of truth), Rerun sink, raw logs, report.

Public API (import from the submodules; this package imports only the light ones)::

    from trms_hil.telemetry import LOOP_SCHEMA, Recorder, ArchiveSink, read_run
    from trms_hil.telemetry.rerun_sink import RerunSink, parse_viewer
    from trms_hil.telemetry.rawlog import TlogWriter, CandumpWriter
    from trms_hil.telemetry.report import write_report
"""

from trms_hil.telemetry.archive import (
    EVENTS_FILE,
    TELEMETRY_FILE,
    ArchiveError,
    ArchiveSink,
    Run,
    read_run,
    run_metadata,
)
from trms_hil.telemetry.recorder import Event, Recorder, RecorderStats, Sink
from trms_hil.telemetry.schema import (
    EVENT_COLUMNS,
    LOOP_COLUMNS,
    LOOP_SCHEMA,
    ColumnSpec,
    LoopStateCode,
    TelemetrySchema,
)

__all__ = [
    "EVENTS_FILE",
    "EVENT_COLUMNS",
    "LOOP_COLUMNS",
    "LOOP_SCHEMA",
    "TELEMETRY_FILE",
    "ArchiveError",
    "ArchiveSink",
    "ColumnSpec",
    "Event",
    "LoopStateCode",
    "Recorder",
    "RecorderStats",
    "Run",
    "Sink",
    "TelemetrySchema",
    "read_run",
    "run_metadata",
]
