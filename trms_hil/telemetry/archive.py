"""The archive sink (source of truth) and its reader.

A run directory holds

    telemetry.arrows   Arrow IPC *stream* of the loop rows, one record batch per writer
                       batch; run metadata (config, scenario, controller artifact,
                       versions, seed) as JSON in the schema metadata ``trms_hil.run``,
                       the column specs (units, descriptions) in ``trms_hil.schema``.
    events.arrows      Arrow IPC stream of the events (t_s, kind, text).
    recorder.json      the recorder's final counters (rows written/dropped/bad, sink
                       errors), written on a clean close only.

Every batch is written and the file object flushed to the kernel at once, so a process
killed by SIGKILL leaves every batch it handed over (the writer hands one over at least
every 100 ms). A clean close writes the end-of-stream marker. No fsync is done: the data
survive a killed process, not a power cut (pass ``fsync_period_s`` for that).

:func:`read_run` reads a directory or either file and tolerates a file truncated at any
byte: it returns the complete batches before the cut and says so (``Run.truncated``).
"""

from __future__ import annotations

import json
import os
import platform
import sys
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np

from trms_hil.core.errors import TrmsError
from trms_hil.telemetry.recorder import Event
from trms_hil.telemetry.schema import LOOP_SCHEMA, TelemetrySchema

__all__ = [
    "EVENTS_FILE",
    "SUMMARY_FILE",
    "TELEMETRY_FILE",
    "ArchiveError",
    "ArchiveSink",
    "Run",
    "read_run",
    "run_metadata",
]

TELEMETRY_FILE = "telemetry.arrows"
EVENTS_FILE = "events.arrows"
SUMMARY_FILE = "recorder.json"

_IPC_CONTINUATION = b"\xff\xff\xff\xff"


class ArchiveError(TrmsError):
    """A run archive is missing, unreadable or not an archive."""


def run_metadata(
    *,
    config: Mapping[str, Any] | None = None,
    scenario: Mapping[str, Any] | str | None = None,
    controller: Mapping[str, Any] | str | None = None,
    seed: int | None = None,
    link: str | None = None,
    extra: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """Build the run metadata dict embedded in the archive.

    Library versions, the host and the wall-clock start time are filled in here.

    Parameters
    ----------
    config, scenario, controller : mapping or str, optional
        JSON-serialisable descriptions (a parsed TOML as dict, a name or a path).
    seed : int, optional
        Random seed of the run.
    link : str, optional
        Link URL or kind.
    extra : mapping, optional
        Anything else, merged at top level.
    """
    from importlib import metadata as im

    versions: dict[str, str] = {"python": platform.python_version()}
    for dist in ("trms-hil", "numpy", "pyarrow", "pymavlink", "python-can", "rerun-sdk"):
        try:
            versions[dist] = im.version(dist)
        except im.PackageNotFoundError:
            pass
    meta: dict[str, Any] = {
        "format": "trms-hil-archive/1",
        "created_unix_s": time.time(),
        "host": platform.node(),
        "argv": list(sys.argv),
        "versions": versions,
        "config": dict(config) if isinstance(config, Mapping) else config,
        "scenario": dict(scenario) if isinstance(scenario, Mapping) else scenario,
        "controller": dict(controller) if isinstance(controller, Mapping) else controller,
        "seed": seed,
        "link": link,
    }
    if extra:
        meta.update(dict(extra))
    return meta


def _event_schema() -> Any:
    import pyarrow as pa

    return pa.schema(
        [
            pa.field("t_s", pa.float64(), nullable=False, metadata={"unit": "s"}),
            pa.field("kind", pa.string(), nullable=False),
            pa.field("text", pa.string(), nullable=False),
        ]
    )


class _StreamFile:
    """One Arrow IPC stream file, flushed to the kernel after every batch."""

    def __init__(self, path: Path, schema: Any, fsync_period_s: float | None) -> None:
        import pyarrow as pa

        self.path = path
        self._fh: BinaryIO = open(path, "wb")
        self._writer = pa.ipc.new_stream(self._fh, schema)
        self._fh.flush()
        self._fsync_period_s = fsync_period_s
        self._last_sync = time.monotonic()
        self._closed = False

    def write(self, batch: Any) -> None:
        self._writer.write_batch(batch)
        self._fh.flush()
        if self._fsync_period_s is not None:
            now = time.monotonic()
            if now - self._last_sync >= self._fsync_period_s:
                os.fsync(self._fh.fileno())
                self._last_sync = now

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        try:
            self._writer.close()
            self._fh.flush()
            if self._fsync_period_s is not None:
                os.fsync(self._fh.fileno())
        finally:
            self._fh.close()


class ArchiveSink:
    """Recorder sink writing the run directory's Arrow IPC stream files.

    Parameters
    ----------
    run_dir : path
        Created if missing; ``telemetry.arrows`` and ``events.arrows`` are written in it
        (overwritten if present).
    schema : TelemetrySchema
        Row layout, must match the recorder's.
    metadata : mapping, optional
        Run metadata (see :func:`run_metadata`), JSON-serialisable.
    fsync_period_s : float, optional
        Also fsync at most this often (default: never; a flush to the kernel is enough
        to survive SIGKILL).
    """

    def __init__(
        self,
        run_dir: str | os.PathLike[str],
        schema: TelemetrySchema = LOOP_SCHEMA,
        metadata: Mapping[str, Any] | None = None,
        *,
        fsync_period_s: float | None = None,
    ) -> None:
        import pyarrow as pa

        self._pa = pa
        self.run_dir = Path(run_dir)
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self.schema = schema
        self._arrow_schema = schema.arrow_schema(metadata)
        self._telemetry = _StreamFile(
            self.run_dir / TELEMETRY_FILE, self._arrow_schema, fsync_period_s
        )
        self._event_arrow_schema = _event_schema()
        self._events = _StreamFile(
            self.run_dir / EVENTS_FILE, self._event_arrow_schema, fsync_period_s
        )
        self.rows_written = 0

    @property
    def path(self) -> Path:
        """Path of the telemetry stream file."""
        return self._telemetry.path

    def write_batch(self, columns: dict[str, np.ndarray]) -> None:
        """Append one batch (one Arrow record batch) and flush it to the kernel."""
        pa = self._pa
        arrays = [pa.array(columns[c.name], type=c.arrow_type()) for c in self.schema]
        batch = pa.RecordBatch.from_arrays(arrays, schema=self._arrow_schema)
        self._telemetry.write(batch)
        self.rows_written += batch.num_rows

    def write_events(self, events: list[Event]) -> None:
        """Append events as one record batch."""
        if not events:
            return
        pa = self._pa
        batch = pa.RecordBatch.from_pydict(
            {
                "t_s": [e.t_s for e in events],
                "kind": [e.kind for e in events],
                "text": [e.text for e in events],
            },
            schema=self._event_arrow_schema,
        )
        self._events.write(batch)

    def write_summary(self, stats: Any) -> None:
        """Write the recorder's final counters to ``recorder.json`` (called by the recorder)."""
        data = stats.to_json() if hasattr(stats, "to_json") else dict(stats)
        (self.run_dir / SUMMARY_FILE).write_text(json.dumps(data, indent=1) + "\n")

    def close(self) -> None:
        """Write the end-of-stream markers and close both files (idempotent)."""
        try:
            self._telemetry.close()
        finally:
            self._events.close()

    def __enter__(self) -> ArchiveSink:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


@dataclass(frozen=True)
class Run:
    """A run read back from its archive.

    Attributes
    ----------
    columns : dict[str, numpy.ndarray]
        One array per schema column, all the same length.
    events : tuple[Event, ...]
        The event stream (empty if the events file is missing).
    metadata : dict
        The run metadata embedded at creation.
    schema : TelemetrySchema
        Column specs as stored in the file.
    path : Path
        The telemetry file read.
    n_batches : int
        Complete record batches read.
    truncated : bool
        True if the file ended without an end-of-stream marker or inside a batch
        (a killed writer); the data are the complete batches before the cut.
    notes : tuple of str
        What the reader noticed (header cut short, unreadable events ...).
    recorder_stats : dict or None
        ``recorder.json`` (the recorder's final counters) if the run closed cleanly.
    """

    columns: dict[str, np.ndarray]
    events: tuple[Event, ...]
    metadata: dict[str, Any]
    schema: TelemetrySchema
    path: Path
    n_batches: int
    truncated: bool
    notes: tuple[str, ...] = field(default=())
    recorder_stats: dict[str, Any] | None = None

    @property
    def n_rows(self) -> int:
        """Number of rows."""
        return len(next(iter(self.columns.values()))) if self.columns else 0

    def __getitem__(self, name: str) -> np.ndarray:
        try:
            return self.columns[name]
        except KeyError:
            raise KeyError(f"run has no column {name!r}") from None

    def __contains__(self, name: object) -> bool:
        return name in self.columns

    def to_arrow(self) -> Any:
        """The rows as a ``pyarrow.Table`` with the stored schema and metadata."""
        import pyarrow as pa

        arrow_schema = self.schema.arrow_schema(self.metadata)
        return pa.Table.from_arrays(
            [pa.array(self.columns[c.name], type=c.arrow_type()) for c in self.schema],
            schema=arrow_schema,
        )


@dataclass(frozen=True)
class _Stream:
    schema: Any
    batches: list[Any]
    truncated: bool


def _read_stream(path: Path) -> _Stream:
    """Read the complete batches of an IPC stream file, tolerating truncation."""
    import pyarrow as pa

    data = path.read_bytes()
    if not data:
        return _Stream(None, [], True)
    if not data.startswith(_IPC_CONTINUATION[: len(data)]):
        raise ArchiveError(f"{path}: not an Arrow IPC stream (bad magic)")
    try:
        reader = pa.ipc.open_stream(pa.BufferReader(data))
    except (pa.ArrowInvalid, OSError) as exc:
        # A header cut short reads as "Expected to read N bytes" or similar; garbage
        # after a valid continuation marker is a corrupt file.
        if len(data) < 8 or _is_short_read(exc):
            return _Stream(None, [], True)
        raise ArchiveError(f"{path}: unreadable Arrow stream: {_one_line(exc)}") from exc
    batches = []
    truncated = False
    while True:
        try:
            batch = reader.read_next_batch()
        except StopIteration:
            break
        except (pa.ArrowInvalid, OSError):
            truncated = True
            break
        batches.append(batch)
    if not truncated:
        # A clean close writes an end-of-stream marker (0xFFFFFFFF 0x00000000); a stream
        # that simply stops after a batch was killed between batches.
        truncated = not data.endswith(_IPC_CONTINUATION + b"\x00\x00\x00\x00")
    return _Stream(reader.schema, batches, truncated)


def _is_short_read(exc: BaseException) -> bool:
    text = str(exc).lower()
    return (
        "expected to read" in text
        or "expected to be able to read" in text
        or ("end of stream" in text)
        or "tried reading" in text
        or "not enough" in text
    )


def _one_line(exc: BaseException) -> str:
    return " ".join(str(exc).split()) or type(exc).__name__


def _resolve(path: str | os.PathLike[str]) -> tuple[Path, Path | None]:
    p = Path(path)
    if p.is_dir():
        tel = p / TELEMETRY_FILE
        if not tel.exists():
            raise ArchiveError(f"{p}: no {TELEMETRY_FILE} in run directory")
        return tel, p / EVENTS_FILE
    if not p.exists():
        raise ArchiveError(f"{p}: no such run directory or archive file")
    sibling = p.with_name(EVENTS_FILE)
    return p, (sibling if sibling != p else None)


def read_run(path: str | os.PathLike[str]) -> Run:
    """Read a run directory or a ``telemetry.arrows`` file.

    Parameters
    ----------
    path : path
        A run directory, or the telemetry stream file itself (events are read from an
        ``events.arrows`` beside it when present).

    Returns
    -------
    Run
        Columns as numpy arrays, events, metadata; complete batches only.

    Raises
    ------
    ArchiveError
        Missing path, or a file that is not an Arrow IPC stream.
    """
    import pyarrow as pa

    tel_path, ev_path = _resolve(path)
    stream = _read_stream(tel_path)
    notes: list[str] = []
    if stream.schema is None:
        schema = LOOP_SCHEMA
        metadata: dict[str, Any] = {}
        columns = schema.empty_columns()
        notes.append("file ends inside the stream header: no data")
    else:
        schema = TelemetrySchema.from_arrow(stream.schema)
        metadata = _metadata(stream.schema)
        if stream.batches:
            table = pa.Table.from_batches(stream.batches, schema=stream.schema)
            columns = {name: table.column(name).to_numpy() for name in stream.schema.names}
        else:
            columns = {f.name: np.empty(0, dtype=f.type.to_pandas_dtype()) for f in stream.schema}
    recorder_stats = None
    summary = tel_path.with_name(SUMMARY_FILE)
    if summary.exists():
        try:
            value = json.loads(summary.read_text())
            recorder_stats = value if isinstance(value, dict) else None
        except (ValueError, OSError, UnicodeDecodeError):
            notes.append(f"{SUMMARY_FILE} unreadable")
    events: tuple[Event, ...] = ()
    if ev_path is not None and ev_path.exists():
        try:
            ev = _read_stream(ev_path)
        except ArchiveError as exc:
            notes.append(f"events unreadable: {exc}")
        else:
            evs: list[Event] = []
            for b in ev.batches:
                d = b.to_pydict()
                evs.extend(
                    Event(float(t), str(k), str(x))
                    for t, k, x in zip(d["t_s"], d["kind"], d["text"], strict=True)
                )
            events = tuple(evs)
    return Run(
        columns=columns,
        events=events,
        metadata=metadata,
        schema=schema,
        path=tel_path,
        n_batches=len(stream.batches),
        truncated=stream.truncated,
        notes=tuple(notes),
        recorder_stats=recorder_stats,
    )


def _metadata(schema: Any) -> dict[str, Any]:
    raw = (schema.metadata or {}).get(b"trms_hil.run")
    if raw is None:
        return {}
    try:
        value = json.loads(raw)
    except ValueError:
        return {}
    return value if isinstance(value, dict) else {}
