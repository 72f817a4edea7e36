"""One call to set up a run's recording: archive (always), Rerun (optional), viewer.

rec = open_recorder(run_dir, metadata=run_metadata(...), rerun=True,
                    viewer=parse_viewer(args.viewer))
... rec.record(row) once per cycle, rec.record_event(t, kind, text) ...
stats = rec.close()       # flushes, finalizes telemetry.arrows/.rrd, writes recorder.json
"""

from __future__ import annotations

import argparse
import os
from collections.abc import Callable, Mapping, Sequence
from typing import Any

from trms_hil.telemetry.archive import ArchiveSink
from trms_hil.telemetry.recorder import Recorder, Sink
from trms_hil.telemetry.schema import LOOP_SCHEMA, TelemetrySchema

__all__ = ["add_viewer_argument", "open_recorder"]


def open_recorder(
    run_dir: str | os.PathLike[str],
    *,
    metadata: Mapping[str, Any] | None = None,
    schema: TelemetrySchema = LOOP_SCHEMA,
    rerun: bool = True,
    viewer: Any = None,
    saturation_v: float = 2.5,
    period_s: float | None = None,
    capacity: int = 65536,
    flush_period_s: float = 0.05,
    extra_sinks: Sequence[Sink] = (),
    start: bool = True,
    on_error: Callable[[str], None] | None = None,
) -> Recorder:
    """A :class:`Recorder` writing ``run_dir/telemetry.arrows`` (+ ``telemetry.rrd``).

    Parameters
    ----------
    run_dir : RunDir or path
        Run directory (a path is created new: an existing one is refused).
    metadata : mapping, optional
        Run metadata (:func:`~trms_hil.telemetry.archive.run_metadata`).
    rerun : bool
        Also log to Rerun and save ``telemetry.rrd``.
    viewer : ViewerSpec, optional
        Live viewer (implies ``rerun``); see
        :func:`~trms_hil.telemetry.rerun_sink.parse_viewer`.
    saturation_v : float
        Saturation limit drawn in the Rerun control view.
    period_s : float, optional
        The loop's nominal period, drawn as the deadline of the Rerun timing view (default:
        the median measured period of the first batch).
    capacity, flush_period_s, start
        Passed to :class:`Recorder` (``start=False`` for lockstep runs that call
        ``flush()`` themselves).
    extra_sinks : sequence
        More sinks (closed by the recorder).
    on_error : callable, optional
        Told every sink failure at once (one line).
    """
    sinks: list[Sink] = [ArchiveSink(run_dir, schema, metadata)]
    if rerun or viewer is not None:
        from trms_hil.telemetry.rerun_sink import RerunSink

        sinks.append(RerunSink(os.fspath(run_dir), schema, saturation_v=saturation_v,
                               viewer=viewer, period_s=period_s))
    sinks.extend(extra_sinks)
    return Recorder(schema, sinks, capacity=capacity, flush_period_s=flush_period_s, start=start,
                    on_error=on_error)


def add_viewer_argument(parser: argparse.ArgumentParser) -> None:
    """Add ``--viewer spawn|web|connect [URL]`` (parse the value with ``parse_viewer``)."""
    parser.add_argument(
        "--viewer",
        nargs="+",
        metavar="MODE",
        default=None,
        help="live Rerun viewer: spawn (native, 127.0.0.1), web (web viewer on "
        "127.0.0.1:9090), or connect [URL] (default rerun+http://127.0.0.1:9876/proxy)",
    )
