"""MAVLink 2 message signing: key files, signatures, replay protection.

A signed frame carries 13 extra bytes: ``link_id`` (1), ``timestamp`` (6, little endian, in
10 µs units since 2015-01-01 00:00:00 UTC) and the first 6 bytes of
``sha256(key + frame[:-6])`` (the frame up to and including the timestamp).
"""

from __future__ import annotations

import hashlib
import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from firmware_iface.errors import SigningKeyError

#: Unix time of the MAVLink signing epoch, 2015-01-01 00:00:00 UTC.
SIGNING_EPOCH_UNIX_S = 1420070400
#: Signature block length (link id + timestamp + signature).
SIGNATURE_LEN = 13
#: A new stream is accepted if its timestamp is at most this far behind ours (60 s).
NEW_STREAM_WINDOW = 6_000_000
KEY_LEN = 32


def load_key(path: str | os.PathLike[str]) -> bytes:
    """Read a 32-byte signing key file.

    The file holds either exactly 32 raw bytes or 64 hexadecimal characters (whitespace
    around them is ignored).

    Raises
    ------
    SigningKeyError
        If the file is missing or holds anything else.
    """
    p = Path(path)
    try:
        data = p.read_bytes()
    except OSError as exc:
        raise SigningKeyError(f"signing key {p}: cannot read ({exc.strerror})") from None
    if len(data) == KEY_LEN:
        return data
    text = data.strip()
    if len(text) == 2 * KEY_LEN:
        try:
            return bytes.fromhex(text.decode("ascii"))
        except (UnicodeDecodeError, ValueError):
            pass
    raise SigningKeyError(
        f"signing key {p}: expected 32 raw bytes or 64 hex characters, got {len(data)} bytes"
    )


def write_key(path: str | os.PathLike[str], key: bytes | None = None) -> bytes:
    """Write ``key`` (or a fresh random one) as 32 raw bytes with mode 0600; return it."""
    key = os.urandom(KEY_LEN) if key is None else key
    if len(key) != KEY_LEN:
        raise SigningKeyError(f"signing key must be 32 bytes, got {len(key)}")
    p = Path(path)
    fd = os.open(p, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "wb") as fh:
        fh.write(key)
    return key


def unix_to_signing_timestamp(unix_s: float) -> int:
    """Unix time in s -> MAVLink signing timestamp (10 µs units since 2015-01-01)."""
    return max(0, int((unix_s - SIGNING_EPOCH_UNIX_S) * 100_000))


@dataclass(frozen=True)
class SigningConfig:
    """Signing settings of one codec.

    Attributes
    ----------
    key : bytes
        The 32-byte secret key.
    link_id : int
        Link id put into outgoing signatures (0..255).
    sign_outgoing : bool
        Sign every outgoing frame.
    allow_unsigned : bool
        Accept unsigned incoming frames (default False: they are refused and counted).
    """

    key: bytes
    link_id: int = 0
    sign_outgoing: bool = True
    allow_unsigned: bool = False

    def __post_init__(self) -> None:
        if len(self.key) != KEY_LEN:
            raise SigningKeyError(f"signing key must be 32 bytes, got {len(self.key)}")
        if not 0 <= self.link_id <= 255:
            raise SigningKeyError(f"signing link_id {self.link_id} not in 0..255")

    @classmethod
    def from_file(cls, path: str | os.PathLike[str], **kw: object) -> SigningConfig:
        """Build from a key file (see :func:`load_key`)."""
        return cls(key=load_key(path), **kw)  # type: ignore[arg-type]


@dataclass
class SigningState:
    """Mutable signing state: our next timestamp and the last one seen per stream.

    ``clock_unix_s`` is injected so tests can control time.
    """

    config: SigningConfig
    clock_unix_s: Callable[[], float] = time.time
    timestamp: int = 0
    streams: dict[tuple[int, int, int], int] = field(default_factory=dict)

    def next_timestamp(self) -> int:
        """Timestamp for the next outgoing frame: max(now, last + 1)."""
        now = unix_to_signing_timestamp(self.clock_unix_s())
        self.timestamp = max(self.timestamp + 1, now)
        return self.timestamp

    def sign(self, frame: bytes) -> bytes:
        """Return the 13-byte signature block for ``frame`` (header..CRC, signed flag set)."""
        ts = self.next_timestamp()
        block = bytes((self.config.link_id,)) + ts.to_bytes(6, "little")
        digest = hashlib.sha256(self.config.key + frame + block).digest()[:6]
        return block + digest

    def check(self, frame_and_sig: bytes | memoryview, sysid: int, compid: int) -> str | None:
        """Verify a signed frame; return None if accepted, else ``"bad_signature"``/``"replayed"``.

        The stream timestamp is only advanced by frames whose signature is valid.
        """
        data = bytes(frame_and_sig)
        link_id = data[-13]
        ts = int.from_bytes(data[-12:-6], "little")
        digest = hashlib.sha256(self.config.key + data[:-6]).digest()[:6]
        if digest != data[-6:]:
            return "bad_signature"
        key = (link_id, sysid, compid)
        last = self.streams.get(key)
        if last is not None:
            if ts <= last:
                return "replayed"
        else:
            now = max(self.timestamp, unix_to_signing_timestamp(self.clock_unix_s()))
            if ts + NEW_STREAM_WINDOW < now:
                return "replayed"
        self.streams[key] = ts
        self.timestamp = max(self.timestamp, ts)
        return None
