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
wrote (unlike BLF, whose compressed container is only valid when closed). They are
meant for the link's receive/transmit path at loop rate: one ``write`` and one
``flush`` per frame. Timestamps come from the caller (``t_unix_s``) or ``time.time()``.
"""

from __future__ import annotations

import os
import struct
import time
from pathlib import Path
from typing import Any

__all__ = ["CandumpWriter", "TlogWriter"]

_TLOG_TS = struct.Struct(">Q")


class TlogWriter:
    """Append MAVLink frames to a ``.tlog`` file.

    Parameters
    ----------
    path : path
        Created (truncated) on open.
    """

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._fh = open(self.path, "wb")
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
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.channel = channel
        self._fh = open(self.path, "w", encoding="ascii", newline="\n")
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
