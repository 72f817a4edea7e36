"""Raw traffic logs: MAVLink ``.tlog`` and CAN candump ``.log``.

``.tlog`` is what MAVProxy/QGroundControl write and pymavlink reads
(``mavutil.mavlink_connection("x.tlog")``, ``mavlogdump.py``): each record is an 8-byte
big-endian timestamp in microseconds since the Unix epoch followed by the raw frame
bytes (MAVLink 1 or 2, as received or sent).

candump ``.log`` is the text format of can-utils' ``candump -l`` that python-can's
``can.LogReader`` (``CanutilsLogReader``) reads::

    (1700000000.123456) can0 123#DEADBEEF        standard id, 3 hex digits
    (1700000000.123456) can0 12345678#01         extended id, 8 hex digits
    (1700000000.123456) can0 123#R               remote frame
    (1700000000.123456) can0 123##1DEADBEEF      CAN FD (flags nibble, then data)

Both writers flush every record to the kernel, so a killed process loses nothing it
wrote (unlike BLF, whose compressed container is only valid when closed): one ``write``
syscall per frame, a few µs. To keep even that off the control loop, wrap either in
:class:`BackgroundWriter`: the caller's cost is a deque append (timestamp taken at the
call), a thread writes and flushes every ``flush_period_s`` (so a SIGKILL loses at most
that much). Timestamps come from the caller (``t_unix_s``) or ``time.time()``.
"""

from __future__ import annotations

import os
import struct
import threading
import time
from collections import deque
from pathlib import Path
from typing import Any

__all__ = ["BackgroundWriter", "CandumpWriter", "TlogWriter"]

_TLOG_TS = struct.Struct(">Q")


def _create(path: Path) -> int:
    """A new file (never an existing one, never through a symlink); its fd.

    Raises
    ------
    trms_hil.telemetry.rundir.RunDirError
        It exists or cannot be created (one line).
    """
    from trms_hil.telemetry.rundir import RunDirError

    flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_NOFOLLOW", 0)
    try:
        return os.open(path, flags, 0o644)
    except FileExistsError:
        raise RunDirError(f"{path}: exists (a run file is never overwritten)") from None
    except OSError as exc:
        raise RunDirError(f"{path}: cannot create it ({exc.strerror})") from None


class TlogWriter:
    """Append MAVLink frames to a ``.tlog`` file.

    Parameters
    ----------
    path : path
        Created (truncated) on open.
    """

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = Path(path)
        self._fh = os.fdopen(_create(self.path), "wb")
        self.frames = 0

    def write(self, frame: bytes, t_unix_s: float | None = None) -> None:
        """Append one raw frame with its timestamp (default: now)."""
        t = time.time() if t_unix_s is None else t_unix_s
        self._fh.write(_TLOG_TS.pack(int(round(t * 1e6))) + bytes(frame))
        self._fh.flush()
        self.frames += 1

    def close(self) -> None:
        """Close the file (idempotent)."""
        if not self._fh.closed:
            self._fh.close()

    def __enter__(self) -> TlogWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class CandumpWriter:
    """Append CAN frames to a candump ``.log`` file, one flushed line per frame.

    Parameters
    ----------
    path : path
        Created (truncated) on open.
    channel : str
        Interface name written on every line (``can0``).
    """

    def __init__(self, path: str | os.PathLike[str], channel: str = "can0") -> None:
        if not channel or any(c.isspace() for c in channel):
            raise ValueError(f"channel {channel!r} must be a non-empty word")
        self.path = Path(path)

        self.channel = channel
        self._fh = os.fdopen(_create(self.path), "w", encoding="ascii", newline="\n")
        self.frames = 0

    @staticmethod
    def format_line(
        t_unix_s: float,
        channel: str,
        arbitration_id: int,
        data: bytes,
        *,
        is_extended_id: bool = False,
        is_remote_frame: bool = False,
        is_fd: bool = False,
        fd_flags: int = 0,
    ) -> str:
        """One candump line (no newline)."""
        limit = 0x1FFFFFFF if is_extended_id else 0x7FF
        if not 0 <= arbitration_id <= limit:
            raise ValueError(f"arbitration id {arbitration_id:#x} out of range")
        if len(data) > (64 if is_fd else 8):
            raise ValueError(f"{len(data)} data bytes is too long")
        cid = f"{arbitration_id:08X}" if is_extended_id else f"{arbitration_id:03X}"
        if is_remote_frame:
            body = "R"
        elif is_fd:
            body = f"#{fd_flags & 0xF:X}{bytes(data).hex().upper()}"
        else:
            body = bytes(data).hex().upper()
        return f"({t_unix_s:.6f}) {channel} {cid}#{body}"

    def write(
        self,
        arbitration_id: int,
        data: bytes,
        t_unix_s: float | None = None,
        *,
        is_extended_id: bool = False,
        is_remote_frame: bool = False,
        is_fd: bool = False,
        fd_flags: int = 0,
    ) -> None:
        """Append one frame (timestamp default: now) and flush."""
        t = time.time() if t_unix_s is None else t_unix_s
        line = self.format_line(
            t,
            self.channel,
            arbitration_id,
            data,
            is_extended_id=is_extended_id,
            is_remote_frame=is_remote_frame,
            is_fd=is_fd,
            fd_flags=fd_flags,
        )
        self._fh.write(line + "\n")
        self._fh.flush()
        self.frames += 1

    def write_message(self, msg: Any) -> None:
        """Append a ``can.Message`` (its own timestamp when set, else now)."""
        flags = (1 if getattr(msg, "bitrate_switch", False) else 0) | (
            2 if getattr(msg, "error_state_indicator", False) else 0
        )
        self.write(
            int(msg.arbitration_id),
            bytes(msg.data),
            float(msg.timestamp) if msg.timestamp else None,
            is_extended_id=bool(msg.is_extended_id),
            is_remote_frame=bool(msg.is_remote_frame),
            is_fd=bool(msg.is_fd),
            fd_flags=flags,
        )

    def close(self) -> None:
        """Close the file (idempotent)."""
        if not self._fh.closed:
            self._fh.close()

    def __enter__(self) -> CandumpWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class BackgroundWriter:
    """Run a :class:`TlogWriter` / :class:`CandumpWriter` on a thread.

    Parameters
    ----------
    writer : TlogWriter or CandumpWriter
        Closed by :meth:`close`.
    capacity : int
        Queued frames before new ones are dropped (counted in :attr:`dropped`).
    flush_period_s : float
        Writer thread period (<= 0.1 s).
    start : bool
        Start the thread (False: call :meth:`drain` yourself).
    """

    def __init__(
        self,
        writer: TlogWriter | CandumpWriter,
        *,
        capacity: int = 65536,
        flush_period_s: float = 0.02,
        start: bool = True,
    ) -> None:
        if not 0.0 < flush_period_s <= 0.1:
            raise ValueError(f"flush_period_s must be in (0, 0.1], got {flush_period_s}")
        self.writer = writer
        self._q: deque[tuple[float, tuple[Any, ...], dict[str, Any]]] = deque()
        self._capacity = capacity
        self._period = flush_period_s
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self.dropped = 0
        self.errors = 0
        self.last_error = ""
        self._closed = False
        self._thread: threading.Thread | None = None
        if start:
            self._thread = threading.Thread(target=self._run, name="trms-rawlog", daemon=True)
            self._thread.start()

    def write(self, *args: Any, t_unix_s: float | None = None, **kwargs: Any) -> bool:
        """Queue ``writer.write(*args, t_unix_s=..., **kwargs)``; the time is taken now."""
        if len(self._q) >= self._capacity:
            self.dropped += 1
            return False
        self._q.append((time.time() if t_unix_s is None else t_unix_s, args, kwargs))
        return True

    def write_message(self, msg: Any) -> bool:
        """Queue a ``can.Message`` (CandumpWriter only)."""
        flags = (1 if getattr(msg, "bitrate_switch", False) else 0) | (
            2 if getattr(msg, "error_state_indicator", False) else 0
        )
        return self.write(
            int(msg.arbitration_id),
            bytes(msg.data),
            t_unix_s=float(msg.timestamp) if msg.timestamp else None,
            is_extended_id=bool(msg.is_extended_id),
            is_remote_frame=bool(msg.is_remote_frame),
            is_fd=bool(msg.is_fd),
            fd_flags=flags,
        )

    def drain(self) -> int:
        """Write everything queued now (not from the producer thread). Returns frames."""
        with self._lock:
            n = len(self._q)
            for _ in range(n):
                t, args, kwargs = self._q.popleft()
                try:
                    write: Any = self.writer.write
                    write(*args, t_unix_s=t, **kwargs)
                except (ValueError, TypeError, OSError) as exc:
                    self.errors += 1
                    self.last_error = " ".join(str(exc).split())
            return n

    def _run(self) -> None:
        while not self._stop.wait(self._period):
            self.drain()

    def close(self) -> None:
        """Stop the thread, write the rest, close the file (idempotent)."""
        if self._closed:
            return
        self._closed = True
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
        self.drain()
        self.writer.close()

    def __enter__(self) -> BackgroundWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
