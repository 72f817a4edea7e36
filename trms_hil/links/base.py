"""The Link protocol (in the spirit of python-can's BusABC).

A backend implements two primitives, :meth:`Link._send_frame` and :meth:`Link._recv`,
plus optionally :meth:`Link._close`. The base class gives idempotent :meth:`close`, the
context manager and the counters. Bad input never raises out of :meth:`recv`: the
backend's codec counts and drops it.
"""

from __future__ import annotations

import importlib
import time
from abc import ABC, abstractmethod
from dataclasses import asdict, dataclass
from typing import Any

from firmware_iface.errors import TransportError
from firmware_iface.frames import Frame
from trms_hil.core.errors import ConfigError, LinkError

#: scheme -> module implementing ``open(url_rest, **options) -> Link``
BACKENDS = {
    "mavlink": "trms_hil.links.mavlink",
    "can": "trms_hil.links.can",
    "inproc": "trms_hil.links.inproc",
}


@dataclass
class LinkCounters:
    """Frames through a link, as the service sees them."""

    tx_frames: int = 0
    rx_frames: int = 0
    send_errors: int = 0
    recv_errors: int = 0

    def to_json(self) -> dict[str, int]:
        return asdict(self)


class Link(ABC):
    """One end of the service-rig connection, exchanging :mod:`firmware_iface.frames`."""

    #: True if the peer advances only when it receives an actuator frame (lockstep).
    lockstep_capable: bool = False
    #: The backend's decoder, if it has one with ``counters`` (firmware_iface codecs).
    codec: Any = None

    def __init__(self, url: str) -> None:
        self.url = url
        self.counters = LinkCounters()
        self._closed = False
        #: perf_counter time at which the last frame was encoded, just before the
        #: transmit syscall (backends set it; the loop's compute time ends there)
        self.t_encoded = 0.0

    # ---- primitives a backend implements
    @abstractmethod
    def _send_frame(self, frame: Frame) -> None:
        """Encode and transmit one frame."""

    @abstractmethod
    def _recv(self, timeout_s: float) -> list[Any]:
        """Wait up to ``timeout_s`` for input; return every frame decoded (maybe none)."""

    def _close(self) -> None:  # noqa: B027 - optional hook
        """Release resources (called once)."""

    def bad_frames(self) -> int:
        """Input frames counted as bad and dropped by the codec."""
        return 0 if self.codec is None else int(self.codec.counters.dropped)

    def codec_counters(self) -> dict[str, int]:
        """The codec's detailed counters (backend specific)."""
        return {} if self.codec is None else dict(asdict(self.codec.counters))

    # ---- public API
    def send(self, frame: Frame) -> bool:
        """Send ``frame``; returns False (and counts) if the transport refused it."""
        if self._closed:
            raise LinkError(f"link {self.url} is closed")
        self.t_encoded = time.perf_counter()
        try:
            self._send_frame(frame)
        except (OSError, TransportError):
            self.counters.send_errors += 1
            return False
        self.counters.tx_frames += 1
        return True

    def recv(self, timeout_s: float = 0.0) -> list[Any]:
        """Frames that arrived within ``timeout_s`` (0: only what is already there)."""
        if self._closed:
            raise LinkError(f"link {self.url} is closed")
        try:
            frames = self._recv(timeout_s)
        except (OSError, TransportError):
            self.counters.recv_errors += 1
            return []
        self.counters.rx_frames += len(frames)
        return frames

    def close(self) -> None:
        """Close the link; safe to call more than once."""
        if not self._closed:
            self._closed = True
            self._close()

    @property
    def closed(self) -> bool:
        return self._closed

    def __enter__(self) -> Link:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def check_options(backend: str, options: dict[str, Any], known: set[str]) -> None:
    """Refuse backend options the backend does not know (one-line ConfigError)."""
    unknown = set(options) - known
    if unknown:
        raise ConfigError(f"{backend} link: unknown option {sorted(unknown)[0]!r}")


def open_link(url: str, **options: Any) -> Link:
    """Open a link by URL; the backend module is imported only now.

    Raises
    ------
    ConfigError
        Unknown scheme or malformed URL.
    LinkError
        The backend could not open its transport.
    """
    scheme = url.split(":", 1)[0]
    module_name = BACKENDS.get(scheme)
    if module_name is None:
        raise ConfigError(f"unknown link {url!r}; use one of: {', '.join(BACKENDS)}")
    module = importlib.import_module(module_name)
    link: Link = module.open(url, **options)
    return link
