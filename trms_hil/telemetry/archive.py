"""The archive sink (source of truth) and its reader.

A run directory holds

    telemetry.arrows   Arrow IPC *stream* of the loop rows, one record batch per writer
                       batch; run metadata (config, scenario, controller artifact,
                       versions, seed) as JSON in the schema metadata ``trms_hil.run``,
                       the column specs (units, descriptions) in ``trms_hil.schema``.
    events.arrows      Arrow IPC stream of the events (t_s, kind, text).
    recorder.json      the recorder's final counters (rows written/dropped/bad, sink
                       errors), written on a clean close only.

Every batch is serialised in memory and handed to the kernel with ``write(2)`` at once
(no user-space buffer), so a process killed by SIGKILL leaves every batch it handed over
(the writer hands one over every 50 ms, at most 100 ms). A clean close writes the
end-of-stream marker. No fsync is done: the data survive a killed process, not a power
cut (pass ``fsync_period_s`` for that).

Nothing is lost or faked silently:

- The files are created through :class:`~trms_hil.telemetry.rundir.RunDir` (new files
  only, no symlink followed).
- A batch whose write fails (a full disk, an I/O error) is cut off again
  (``ftruncate`` to the end of the last good batch, so the stream stays readable), the
  sink raises, and the recorder counts and reports it; ``rows_written`` counts only rows
  that reached the file.
- Every batch carries a CRC-32 (custom metadata ``trms.crc32``) over the schema message
  and the batch's buffers. :func:`read_run` checks it and reports corrupted batches
  (``Run.corrupt_batches``, and a note) instead of returning their rows; it reads message
  by message and resynchronises on the next message after a damaged one.

:func:`read_run` reads a directory or either file and tolerates a file truncated at any
byte: it returns the complete batches before the cut and says so (``Run.truncated``).
"""

from __future__ import annotations

import contextlib
import errno
import json
import os
import platform
import struct
import sys
import time
import zlib
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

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


CRC_KEY = "trms.crc32"
#: Arrow arrays built per step of :meth:`ArchiveSink.write_batch_steps` (~7 us each cold)
ARROW_CHUNK = 13
_EOS = _IPC_CONTINUATION + b"\x00\x00\x00\x00"


def batch_crc(schema_bytes: bytes, batch: Any) -> int:
    """CRC-32 of a record batch: the schema message, the row count, and for every column
    its length, null count, offset and buffers."""
    return _batch_crc_from(zlib.crc32(schema_bytes), batch.num_rows, batch.columns)


_HEAD = struct.Struct("<qqq")  # a column's length, null count, offset (8-byte signed LE)


def _batch_crc_from(schema_crc: int, num_rows: int, columns: Any) -> int:
    """:func:`batch_crc` continued from the CRC of the schema message (the writer computes
    that once per file), over the batch's ``columns`` (the arrays it was built from: a
    batch's ``.columns`` wraps every array anew, ~1 µs each). One ``crc32`` over the
    pieces joined: the same value as one call per piece."""
    parts = [num_rows.to_bytes(8, "little")]
    add, head = parts.append, _HEAD.pack
    for col in columns:
        add(head(len(col), col.null_count, col.offset))
        for buf in col.buffers():
            add(b"\0" if buf is None else buf)
    return zlib.crc32(b"".join(parts), schema_crc)


def _schema_message(schema: Any) -> bytes:
    """The IPC stream bytes of ``schema`` alone (its schema message), without the
    end-of-stream marker."""
    import pyarrow as pa

    sink = pa.BufferOutputStream()
    pa.ipc.new_stream(sink, schema).close()
    data = sink.getvalue().to_pybytes()
    return data[: -len(_EOS)] if data.endswith(_EOS) else data


def _bare_schema(schema: Any) -> Any:
    """``schema`` without its metadata (schema and fields): a record batch message does not
    refer to them, so it serialises to the same bytes under either."""
    import pyarrow as pa

    return pa.schema([pa.field(f.name, f.type, nullable=f.nullable) for f in schema])


class _BatchSerializer:
    """The IPC message bytes of a record batch (with its custom metadata), as they follow
    the schema message in a stream.

    pyarrow writes them into a native buffer under the metadata-free schema (the run
    metadata, tens of kB, is not serialised again for every batch, and no Python file
    object is called back for every piece); the bytes are those that a stream writer on
    the full schema writes after its schema message (tests/telemetry check it)."""

    def __init__(self, schema: Any) -> None:
        import pyarrow as pa

        self._pa = pa
        self._bare = _bare_schema(schema)
        self._skip = len(_schema_message(self._bare))

    def __call__(self, batch: Any, metadata: dict[str, str]) -> Any:
        pa = self._pa
        sink = pa.BufferOutputStream()
        w = pa.ipc.new_stream(sink, self._bare)
        w.write_batch(batch, custom_metadata=metadata)
        w.close()
        buf = sink.getvalue()
        return buf.slice(self._skip, buf.size - self._skip - len(_EOS))


class _StreamFile:
    """One Arrow IPC stream file written with ``write(2)``: every batch whole, or cut off.

    ``write`` raises OSError when the bytes did not all reach the file; the file is then
    truncated back to the end of the last complete batch, so later batches can follow.
    """

    def __init__(self, fd: int, path: Path, schema: Any, fsync_period_s: float | None) -> None:
        self.path = path
        self._fd = fd
        self.schema = schema
        self.schema_bytes = _schema_message(schema)
        self._schema_crc = zlib.crc32(self.schema_bytes)
        self._batch_bytes = _BatchSerializer(schema)
        self._good = 0
        self._fsync_period_s = fsync_period_s
        self._last_sync = time.monotonic()
        self._closed = False
        self.errors = 0
        self._write_all(self.schema_bytes)  # an error here is an error at open

    def _write_all(self, data: Any) -> None:
        view = memoryview(data)
        try:
            while view:
                n = os.write(self._fd, view)
                if n <= 0:  # pragma: no cover - write(2) returns >= 1 or raises
                    raise OSError(errno.EIO, "short write")
                view = view[n:]
        except OSError:
            self.errors += 1
            with contextlib.suppress(OSError):
                os.ftruncate(self._fd, self._good)
                os.lseek(self._fd, self._good, os.SEEK_SET)
            raise
        self._good += len(data)

    def write(self, batch: Any, columns: Any = None) -> None:
        """Append ``batch`` (``columns``: the arrays it was built from, if at hand)."""
        for _ in self.write_steps(batch, columns):
            pass

    def write_steps(self, batch: Any, columns: Any = None) -> Iterator[None]:
        """:meth:`write` in three steps (CRC, serialisation, ``write(2)``; ~70, ~200 and
        ~80 us when the caches are cold): the recorder's writer may pause between them."""
        cols = batch.columns if columns is None else columns
        crc = _batch_crc_from(self._schema_crc, batch.num_rows, cols)
        yield
        data = self._batch_bytes(batch, {CRC_KEY: f"{crc:08x}"})
        yield
        self._write_all(data)
        if self._fsync_period_s is not None:
            now = time.monotonic()
            if now - self._last_sync >= self._fsync_period_s:
                os.fsync(self._fd)
                self._last_sync = now

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        try:
            self._write_all(_EOS)
            if self._fsync_period_s is not None:
                os.fsync(self._fd)
        finally:
            os.close(self._fd)


class ArchiveSink:
    """Recorder sink writing the run directory's Arrow IPC stream files.

    Parameters
    ----------
    run_dir : RunDir or path
        The run directory; a path is created as a new :class:`RunDir` (an existing one
        is refused). ``telemetry.arrows`` and ``events.arrows`` are created new in it.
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

        from trms_hil.telemetry.rundir import RunDir, RunDirError

        self._pa = pa
        self._own_dir = not isinstance(run_dir, RunDir)
        self.dir: RunDir = run_dir if isinstance(run_dir, RunDir) else RunDir.create(run_dir)
        self.run_dir = self.dir.path
        self.schema = schema
        self._arrow_schema = schema.arrow_schema(metadata)
        self._column_types = [(c.name, c.arrow_type()) for c in schema]
        self._event_arrow_schema = _event_schema()
        try:
            self._telemetry = _StreamFile(self.dir.open_fd(TELEMETRY_FILE),
                                          self.run_dir / TELEMETRY_FILE,
                                          self._arrow_schema, fsync_period_s)  # fmt: skip
            self._events = _StreamFile(self.dir.open_fd(EVENTS_FILE), self.run_dir / EVENTS_FILE,
                                       self._event_arrow_schema, fsync_period_s)  # fmt: skip
        except OSError as exc:
            raise RunDirError(f"{self.run_dir}: cannot start the archive ({exc.strerror})") from None
        #: rows that reached the file (a failed batch is not counted)
        self.rows_written = 0
        #: rows handed over whose write failed
        self.rows_lost = 0
        #: the recorder never detaches this sink: it is the source of truth
        self.primary = True

    @property
    def path(self) -> Path:
        """Path of the telemetry stream file."""
        return self._telemetry.path

    def write_batch(self, columns: dict[str, np.ndarray]) -> None:
        """Append one batch (one Arrow record batch) and flush it to the kernel."""
        for _ in self.write_batch_steps(columns):
            pass

    def write_batch_steps(self, columns: dict[str, np.ndarray]) -> Iterator[None]:
        """:meth:`write_batch` in steps of ~0.1-0.2 ms (the recorder's writer may pause at
        each yield, see :mod:`trms_hil.telemetry.recorder`)."""
        array = self._pa.array
        arrays = []
        for i, (name, t) in enumerate(self._column_types):
            if i and i % ARROW_CHUNK == 0:
                yield
            arrays.append(array(columns[name], type=t))
        yield
        batch = self._pa.RecordBatch.from_arrays(arrays, schema=self._arrow_schema)
        try:
            yield from self._telemetry.write_steps(batch, arrays)
        except OSError:
            self.rows_lost += batch.num_rows
            raise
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
        self.dir.write_text(SUMMARY_FILE, json.dumps(data, indent=1) + "\n")

    def close(self) -> None:
        """Write the end-of-stream markers and close both files (idempotent)."""
        try:
            self._telemetry.close()
        finally:
            try:
                self._events.close()
            finally:
                if self._own_dir:
                    self.dir.close()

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
        What the reader noticed (header cut short, corrupted batches, unreadable
        events ...).
    recorder_stats : dict or None
        ``recorder.json`` (the recorder's final counters) if the run closed cleanly.
    corrupt_batches : int
        Batches whose CRC failed or that did not parse; their rows are not in
        ``columns`` (a reader of the run should say so).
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
    corrupt_batches: int = 0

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
    corrupt: int = 0
    unchecked: int = 0
    notes: tuple[str, ...] = ()


def _read_stream(path: Path) -> _Stream:
    """Read an IPC stream file message by message: complete batches whose CRC holds.

    A file cut off inside a message is ``truncated`` (a killed writer). A batch whose CRC
    does not match, or a region that does not parse, is counted in ``corrupt`` and
    skipped; reading goes on at the next message start. Batches without a CRC (archives
    of older versions) are kept and counted in ``unchecked``.
    """
    import pyarrow as pa

    data = path.read_bytes()
    if not data:
        return _Stream(None, [], True)
    if not data.startswith(_IPC_CONTINUATION[: len(data)]):
        raise ArchiveError(f"{path}: not an Arrow IPC stream (bad magic)")
    buf = pa.py_buffer(data)
    reader = pa.BufferReader(buf)
    try:
        head = pa.ipc.read_message(reader)
    except (pa.ArrowInvalid, OSError, EOFError) as exc:
        if len(data) < 8 or _is_short_read(exc):
            return _Stream(None, [], True)
        raise ArchiveError(f"{path}: unreadable Arrow stream: {_one_line(exc)}") from exc
    if head.type != "schema":
        raise ArchiveError(f"{path}: the stream does not start with a schema")
    schema_bytes = data[: reader.tell()]
    try:
        schema = pa.ipc.read_schema(head)
        schema.names  # noqa: B018 - decodes every field name (a damaged one fails here)
    except Exception as exc:  # a damaged schema message can fail in many ways
        raise ArchiveError(f"{path}: unreadable schema: {_one_line(exc)}") from exc
    batches: list[Any] = []
    corrupt = unchecked = 0
    notes: list[str] = []
    truncated = False
    pos = reader.tell()
    n = len(data)
    while pos < n:
        if data.startswith(_EOS, pos) and pos + len(_EOS) == n:
            break  # a clean end
        if n - pos < len(_EOS) and _EOS.startswith(data[pos:]):
            truncated = True  # cut inside the end-of-stream marker
            break
        reader.seek(pos)
        try:
            msg = pa.ipc.read_message(reader)
            end = reader.tell()
            if msg.type != "record batch":
                raise pa.ArrowInvalid(f"unexpected {msg.type} message")
            one = pa.ipc.open_stream(pa.py_buffer(schema_bytes + data[pos:end] + _EOS))
            batch, meta = one.read_next_batch_with_custom_metadata()
        except (pa.ArrowInvalid, OSError, EOFError, StopIteration, ValueError) as exc:
            nxt = data.find(_IPC_CONTINUATION, pos + 1)
            if nxt < 0:
                if _is_short_read(exc) or isinstance(exc, EOFError):
                    truncated = True  # the writer was killed inside this message
                else:
                    corrupt += 1
                    notes.append(f"unreadable data from byte {pos} to the end")
                break
            corrupt += 1
            notes.append(f"unreadable message at byte {pos}: {_one_line(exc)[:80]}")
            pos = nxt
            continue
        pos = end
        want = None if meta is None else meta.get(CRC_KEY.encode())
        if want is None:
            unchecked += 1
            batches.append(batch)
            continue
        if not _intact(batch, want, schema_bytes):
            corrupt += 1
            continue
        batches.append(batch)
    else:
        truncated = True  # no end-of-stream marker: killed between batches
    if corrupt:
        notes.insert(0, f"{corrupt} corrupted batch(es) skipped (CRC or structure)")
    return _Stream(schema, batches, truncated, corrupt, unchecked, tuple(notes))


def _intact(batch: Any, want: bytes, schema_bytes: bytes) -> bool:
    """The CRC holds, the batch is structurally sound and has no nulls (every archive
    column is non-nullable). Any failure to even look at it is damage too."""
    try:
        if want != f"{batch_crc(schema_bytes, batch):08x}".encode():
            return False
        batch.validate(full=True)
        return all(col.null_count == 0 for col in batch.columns)
    except Exception:  # a damaged batch can fail in pyarrow (or decode) in many ways
        return False


def _is_short_read(exc: BaseException) -> bool:
    text = str(exc).lower()
    return (
        "expected to read" in text
        or "expected to be able to read" in text
        or ("end of stream" in text)
        or "tried reading" in text
        or "not enough" in text
        or "bytes available" in text  # cut inside a message's 8-byte length prefix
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
    notes: list[str] = list(stream.notes)
    if stream.schema is None:
        schema = LOOP_SCHEMA
        metadata: dict[str, Any] = {}
        columns = schema.empty_columns()
        notes.append("file ends inside the stream header: no data")
    else:
        try:
            schema = TelemetrySchema.from_arrow(stream.schema)
            metadata = _metadata(stream.schema)
        except Exception as exc:  # a damaged schema that still parsed
            raise ArchiveError(f"{tel_path}: unreadable schema: {_one_line(exc)}") from exc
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
            if ev.corrupt:
                notes.append(f"events: {ev.corrupt} corrupted batch(es) skipped")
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
        corrupt_batches=stream.corrupt,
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
