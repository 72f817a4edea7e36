"""MAVLink 2 message signing: key files, signatures, replay protection that survives restarts.

A signed frame carries 13 extra bytes: ``link_id`` (1), ``timestamp`` (6, little endian, in
10 µs units since 2015-01-01 00:00:00 UTC) and the first 6 bytes of
``sha256(key + frame[:-6])`` (the frame up to and including the timestamp).

Replay protection (the MAVLink 2 signing spec): per stream (link id, system id, component
id) a frame is accepted only if its timestamp is newer than the last one accepted; a
stream heard for the first time only if its timestamp is within ``window_s`` (default 5 s;
the spec's minute let a frame captured 13 s earlier arm a restarted service) of our
clock, where our clock never runs below the newest timestamp we have seen or sent. The
spec asks for the timestamps to be stored persistently: with a ``state_path``, the stream
table and our own timestamp are written there (atomically, by a background thread: when
a new stream appears, when the timestamps moved a second on, and at close) and read back
at start, one second on, so a restarted end refuses what it accepted before it stopped.

Key files hold exactly 32 raw bytes or 64 hexadecimal characters. They are read with a
bound (no ``/dev/zero``), must be regular files, and must not be readable or writable by
group or others (like an ssh key).
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import stat
import tempfile
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from firmware_iface.errors import SigningKeyError

#: Unix time of the MAVLink signing epoch, 2015-01-01 00:00:00 UTC.
SIGNING_EPOCH_UNIX_S = 1420070400
#: Signature block length (link id + timestamp + signature).
SIGNATURE_LEN = 13
KEY_LEN = 32
#: Timestamp units per second (10 µs).
TS_PER_S = 100_000
#: Default acceptance window of a new stream, s.
DEFAULT_WINDOW_S = 5.0
#: Streams remembered (the oldest is forgotten beyond this: memory is bounded).
MAX_STREAMS = 256
_MAX_KEY_FILE = 4096  # bytes read at most from a key file


def load_key(path: str | os.PathLike[str], *, check_permissions: bool = True) -> bytes:
    """Read a 32-byte signing key file.

    The file holds either exactly 32 raw bytes or 64 hexadecimal characters (whitespace
    around them is ignored). It must be a regular file, and (``check_permissions``) not
    accessible to group or others.

    Raises
    ------
    SigningKeyError
        One line: missing, not a regular file, too open, or not a key.
    """
    p = Path(path)
    try:
        fd = os.open(p, os.O_RDONLY | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_NONBLOCK", 0))
    except OSError as exc:
        raise SigningKeyError(f"signing key {p}: cannot read ({exc.strerror})") from None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise SigningKeyError(f"signing key {p}: not a regular file")
        if check_permissions and st.st_mode & 0o077:
            raise SigningKeyError(
                f"signing key {p}: mode {stat.S_IMODE(st.st_mode):04o} lets group or others "
                f"access it (chmod 600)"
            )
        data = os.read(fd, _MAX_KEY_FILE + 1)
    except OSError as exc:
        raise SigningKeyError(f"signing key {p}: cannot read ({exc.strerror})") from None
    finally:
        os.close(fd)
    if len(data) == KEY_LEN:
        return data
    text = data.strip()
    if len(text) == 2 * KEY_LEN:
        try:
            return bytes.fromhex(text.decode("ascii"))
        except (UnicodeDecodeError, ValueError):
            pass
    size = f"more than {_MAX_KEY_FILE}" if len(data) > _MAX_KEY_FILE else str(len(data))
    raise SigningKeyError(
        f"signing key {p}: expected 32 raw bytes or 64 hex characters, got {size} bytes"
    )


def write_key(path: str | os.PathLike[str], key: bytes | None = None) -> bytes:
    """Write ``key`` (or a fresh random one) as 32 raw bytes with mode 0600; return it."""
    key = os.urandom(KEY_LEN) if key is None else key
    if len(key) != KEY_LEN:
        raise SigningKeyError(f"signing key must be 32 bytes, got {len(key)}")
    p = Path(path)
    fd = os.open(p, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    os.fchmod(fd, 0o600)
    with os.fdopen(fd, "wb") as fh:
        fh.write(key)
    return key


def unix_to_signing_timestamp(unix_s: float) -> int:
    """Unix time in s -> MAVLink signing timestamp (10 µs units since 2015-01-01)."""
    return max(0, int((unix_s - SIGNING_EPOCH_UNIX_S) * TS_PER_S))


def default_state_path(key_path: str | os.PathLike[str], name: str = "") -> Path:
    """Where the timestamps of a key are kept by default: ``KEY[.NAME].state`` beside it
    (one file per use of the key in a process: the rig link and the ground station)."""
    p = Path(key_path)
    return p.with_name(p.name + (f".{name}" if name else "") + ".state")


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
    window_s : float
        A stream heard for the first time must be within this of our clock (default 5 s).
    state_path : path or None
        Where the timestamps persist across restarts (None: memory only).
    """

    key: bytes = field(repr=False)
    link_id: int = 0
    sign_outgoing: bool = True
    allow_unsigned: bool = False
    window_s: float = DEFAULT_WINDOW_S
    state_path: Path | None = None

    def __post_init__(self) -> None:
        if len(self.key) != KEY_LEN:
            raise SigningKeyError(f"signing key must be 32 bytes, got {len(self.key)}")
        if not 0 <= self.link_id <= 255:
            raise SigningKeyError(f"signing link_id {self.link_id} not in 0..255")
        if not 0.0 < self.window_s <= 60.0:
            raise SigningKeyError(f"signing window_s {self.window_s!r} not in (0, 60] s")

    @classmethod
    def from_file(
        cls, path: str | os.PathLike[str], *, persist: bool = True, name: str = "", **kw: Any
    ) -> SigningConfig:
        """Build from a key file (see :func:`load_key`); with ``persist`` the timestamps
        are kept in ``state_path`` (default :func:`default_state_path` of ``name``)."""
        if persist:
            kw.setdefault("state_path", default_state_path(path, name))
        return cls(key=load_key(path), **kw)


class SigningStore:
    """The persisted timestamps of one key: a small JSON file written atomically.

    :meth:`save` only hands the snapshot over; a daemon thread writes it (the loop never
    waits for the disk). :meth:`close` writes what is pending and stops the thread.
    """

    def __init__(self, path: Path, min_save_interval_s: float = 0.05) -> None:
        self.path = Path(path)
        self.min_save_interval_s = min_save_interval_s
        self.errors = 0
        self.last_error = ""
        self._pending: dict[str, Any] | None = None
        self._cond = threading.Condition()
        self._closed = False
        self._thread: threading.Thread | None = None

    def load(self) -> dict[str, Any]:
        """The stored state (empty when there is none yet).

        Raises
        ------
        SigningKeyError
            The file exists but is not a state file, or the directory is not writable.
        """
        try:
            with open(self.path, "rb") as fh:
                raw = fh.read(1 << 20)
        except FileNotFoundError:
            raw = b""
        except OSError as exc:
            raise SigningKeyError(f"signing state {self.path}: cannot read ({exc.strerror})") from None
        state: dict[str, Any] = {}
        if raw:
            try:
                state = json.loads(raw)
                if not isinstance(state, dict):
                    raise ValueError
            except ValueError:
                raise SigningKeyError(f"signing state {self.path}: not a signing state file") from None
        self._write(state or {"timestamp": 0, "streams": []})  # writable? fail at start
        return state

    def save(self, state: dict[str, Any]) -> None:
        """Hand a snapshot to the writer thread (returns at once)."""
        with self._cond:
            if self._closed:
                return
            self._pending = state
            if self._thread is None:
                self._thread = threading.Thread(target=self._run, name="signing-store", daemon=True)
                self._thread.start()
            self._cond.notify()

    def _run(self) -> None:
        while True:
            with self._cond:
                while self._pending is None and not self._closed:
                    self._cond.wait()
                state, self._pending = self._pending, None
                closed = self._closed
            if state is not None:
                self._write(state, raise_errors=False)
            if closed:
                return
            time.sleep(self.min_save_interval_s)

    def _write(self, state: dict[str, Any], raise_errors: bool = True) -> None:
        text = json.dumps(state, separators=(",", ":"))
        try:
            fd, tmp = tempfile.mkstemp(prefix=self.path.name + ".", dir=self.path.parent)
            try:
                with os.fdopen(fd, "w") as fh:
                    fh.write(text)
                    fh.flush()
                    os.fsync(fh.fileno())
                os.replace(tmp, self.path)
            except BaseException:
                with contextlib.suppress(OSError):
                    os.unlink(tmp)
                raise
        except OSError as exc:
            if raise_errors:
                raise SigningKeyError(
                    f"signing state {self.path}: cannot write ({exc.strerror})"
                ) from None
            self.errors += 1
            self.last_error = f"signing state {self.path}: cannot write ({exc.strerror})"

    def close(self) -> None:
        """Write what is pending and stop the writer (idempotent)."""
        with self._cond:
            if self._closed:
                return
            self._closed = True
            self._cond.notify()
            thread = self._thread
        if thread is not None:
            thread.join(timeout=5.0)
        elif self._pending is not None:
            self._write(self._pending, raise_errors=False)


class SigningState:
    """Mutable signing state: our next timestamp and the last one seen per stream.

    ``clock_unix_s`` is injected so tests can control time. With ``config.state_path``
    the state is read at construction and written back after every change (see
    :class:`SigningStore`).
    """

    def __init__(
        self, config: SigningConfig, clock_unix_s: Callable[[], float] = time.time
    ) -> None:
        self.config = config
        self.clock_unix_s = clock_unix_s
        self.timestamp = 0
        self.streams: dict[tuple[int, int, int], int] = {}
        self._window = int(config.window_s * TS_PER_S)
        self.store: SigningStore | None = None
        self._saved_ts = 0
        if config.state_path is not None:
            self.store = SigningStore(config.state_path)
            state = self.store.load()
            self._restore(state)

    def _restore(self, state: dict[str, Any]) -> None:
        # The state is written at most a second of timestamps behind: everything restored
        # moves one second on, so that nothing accepted before the restart is accepted
        # again (a peer's genuine frames in the first second after a quick restart are
        # refused as well; its next ones pass).
        ts = state.get("timestamp", 0)
        if isinstance(ts, int) and not isinstance(ts, bool) and 0 <= ts < 1 << 48:
            self.timestamp = ts + TS_PER_S
        streams = state.get("streams", [])
        for item in streams[-MAX_STREAMS:] if isinstance(streams, list) else []:
            if (
                isinstance(item, list)
                and len(item) == 4
                and all(isinstance(v, int) and not isinstance(v, bool) for v in item)
            ):
                self.streams[(item[0], item[1], item[2])] = item[3] + TS_PER_S
        self._saved_ts = self.timestamp

    def _persist(self) -> None:
        if self.store is not None:
            self.store.save({
                "timestamp": self.timestamp,
                "streams": [[*k, v] for k, v in self.streams.items()],
            })  # fmt: skip
            self._saved_ts = self.timestamp

    def now(self) -> int:
        """Our clock in signing units: never below what we have seen or sent."""
        return max(self.timestamp, unix_to_signing_timestamp(self.clock_unix_s()))

    def next_timestamp(self) -> int:
        """Timestamp for the next outgoing frame: max(now, last + 1)."""
        now = unix_to_signing_timestamp(self.clock_unix_s())
        self.timestamp = max(self.timestamp + 1, now)
        # the stored timestamp is a floor for the next start: keep it within a second
        if self.store is not None and self.timestamp - self._saved_ts >= TS_PER_S:
            self._persist()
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
            now = self.now()
            if abs(ts - now) > self._window:
                return "replayed"
            if len(self.streams) >= MAX_STREAMS:
                del self.streams[next(iter(self.streams))]
        self.streams[key] = ts
        self.timestamp = max(self.timestamp, ts)
        if last is None or self.timestamp - self._saved_ts >= TS_PER_S:
            self._persist()
        return None

    def close(self) -> None:
        """Persist the state one last time and stop the writer (idempotent)."""
        if self.store is not None:
            self._persist()
            self.store.close()
