"""MAVLink link: the firmware_iface codec on a UDP, TCP or serial byte endpoint.

Decoding works on whole datagrams / stream chunks with the codec's buffer scanner, never
byte by byte. Raw traffic can be logged to a .tlog (``tlog=PATH``).
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

from firmware_iface.errors import WireError
from firmware_iface.frames import Frame
from firmware_iface.mavlink.codec import MavlinkCodec
from firmware_iface.mavlink.signing import SigningConfig
from firmware_iface.transport import open_endpoint, parse_link_url
from trms_hil.core.errors import LinkError
from trms_hil.links.base import Link, check_options

#: The service's MAVLink identity on the rig link (host 200; the rig is system 1 by default).
DEFAULT_SYSTEM_ID = 200
DEFAULT_RIG_SYSTEM_ID = 1


class FrameSplitter:
    """Cut a byte stream into whole MAVLink frames by their headers (for the .tlog only:
    frames are logged as received; decoding and validation are the codec's job).

    Bytes before a start marker are skipped; an incomplete frame waits for the next chunk.
    """

    def __init__(self) -> None:
        self._buf = b""

    def feed(self, chunk: bytes) -> list[bytes]:
        buf = self._buf + bytes(chunk)
        out: list[bytes] = []
        i = 0
        n = len(buf)
        while i < n:
            stx = buf[i]
            if stx not in (0xFD, 0xFE):
                i += 1
                continue
            if i + 3 > n:
                break
            if stx == 0xFD:
                total = 12 + buf[i + 1] + (13 if buf[i + 2] & 0x01 else 0)
            else:
                total = 8 + buf[i + 1]
            if i + total > n:
                break
            out.append(buf[i : i + total])
            i += total
        self._buf = buf[i:][-280:]  # never more than one frame's worth is kept
        return out


class MavlinkLink(Link):
    """MAVLink 2 link to a rig.

    Parameters
    ----------
    url : str
        ``mavlink:udpin:HOST:PORT`` etc. (see :mod:`firmware_iface.transport`).
    system_id, component_id : int
        Our identity.
    rig_system_id : int or None
        Accept frames only from this system (None: any).
    signing_key : path or None
        32-byte key file; turns signing on (unsigned or wrong-key input refused).
    tlog : path or None
        Write every frame sent and received to this .tlog file.
    """

    lockstep_capable = True

    def __init__(
        self,
        url: str,
        *,
        system_id: int = DEFAULT_SYSTEM_ID,
        component_id: int = 1,
        rig_system_id: int | None = DEFAULT_RIG_SYSTEM_ID,
        signing_key: str | Path | None = None,
        tlog: str | Path | None = None,
    ) -> None:
        super().__init__(url)
        try:
            parsed = parse_link_url(url)
            signing = None if signing_key is None else SigningConfig.from_file(signing_key)
            self.codec = MavlinkCodec(
                system_id, component_id, peer_system=rig_system_id, signing=signing
            )
            self.endpoint = open_endpoint(parsed)
        except WireError as exc:
            raise LinkError(f"{url}: {exc}") from None
        self._stream = bool(getattr(self.endpoint, "is_stream", False))
        self._tlog: Any = None
        if tlog is not None:
            from trms_hil.telemetry.rawlog import BackgroundWriter, TlogWriter

            # the file I/O runs on its own thread; the loop only appends to a queue
            self._tlog = BackgroundWriter(TlogWriter(tlog))
        self._rx_split = FrameSplitter()

    def _log_rx(self, data: bytes) -> None:
        """One .tlog record per received MAVLink frame (a datagram or a stream chunk may
        carry several frames, or part of one)."""
        t = time.time()
        for raw in self._rx_split.feed(data):
            self._tlog.write(raw, t_unix_s=t)

    def _send_frame(self, frame: Frame) -> None:
        data = self.codec.encode(frame)
        self.t_encoded = time.perf_counter()
        self.endpoint.send(data)
        if self._tlog is not None:
            self._tlog.write(data, t_unix_s=time.time())

    def _recv(self, timeout_s: float) -> list[Any]:
        out: list[Any] = []
        decode = self.codec.feed if self._stream else self.codec.decode
        data = self.endpoint.recv(timeout_s)
        while data:
            if self._tlog is not None:
                self._log_rx(data)
            out.extend(decode(data))
            data = self.endpoint.recv(0.0)
        return out

    def _close(self) -> None:
        self.endpoint.close()
        if self._tlog is not None:
            self._tlog.close()


def open(url: str, **options: Any) -> MavlinkLink:
    check_options("mavlink", options, {"system_id", "component_id", "rig_system_id", "signing_key", "tlog"})
    return MavlinkLink(url, **options)
