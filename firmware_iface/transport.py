"""Byte endpoints (UDP, TCP, serial), python-can buses, and the link URL parser.

Every byte endpoint has the same tiny interface::

    send(data: bytes) -> None           one whole datagram / a chunk of the stream
    recv(timeout_s: float | None) -> bytes   one datagram or what the stream had; b"" on timeout
    fileno() -> int
    close() -> None                     idempotent
    is_stream: bool                     True: decode with codec.feed(), False: codec.decode()

and works as a context manager. Link URLs::

    mavlink:udpin:HOST:PORT     bind; answer whoever was heard last (cannot send before)
    mavlink:udpout:HOST:PORT    connected UDP socket to HOST:PORT
    mavlink:tcp:HOST:PORT       TCP client
    mavlink:tcpin:HOST:PORT     TCP server accepting one peer at a time
    mavlink:serial:DEVICE[:BAUD]   pyserial, default 921600 baud
    can:INTERFACE:CHANNEL       python-can bus, e.g. can:virtual:trms, can:slcan:/dev/pts/3,
                                can:socketcan:can0 (optional ``@BITRATE`` suffix on CHANNEL)

IPv6 hosts go in brackets: ``mavlink:udpin:[::1]:14560``.
"""

from __future__ import annotations

import contextlib
import math
import select
import socket
from collections import deque
from dataclasses import dataclass
from typing import Any, Protocol

from firmware_iface.errors import LinkUrlError, NoPeerError, TransportError

MAVLINK_TRANSPORTS = ("udpin", "udpout", "tcp", "tcpin", "serial")
DEFAULT_SERIAL_BAUD = 921600
_MAX_DATAGRAM = 65535


class Endpoint(Protocol):
    """What the codecs' users need from a byte transport."""

    is_stream: bool

    def send(self, data: bytes) -> None: ...

    def recv(self, timeout_s: float | None) -> bytes: ...

    def fileno(self) -> int: ...

    def close(self) -> None: ...


@dataclass(frozen=True)
class LinkUrl:
    """A parsed link URL.

    Attributes
    ----------
    protocol : str
        ``"mavlink"`` or ``"can"``.
    transport : str
        MAVLink: udpin, udpout, tcp, tcpin, serial. CAN: the python-can interface name.
    host : str or None
        UDP/TCP host.
    port : int or None
        UDP/TCP port (0 = let the OS choose, for udpin/tcpin).
    device : str or None
        Serial device, or the CAN channel.
    baudrate : int or None
        Serial baud rate, or the CAN bitrate if given.
    """

    protocol: str
    transport: str
    host: str | None = None
    port: int | None = None
    device: str | None = None
    baudrate: int | None = None

    @property
    def is_loopback(self) -> bool:
        """Whether the link stays on this machine: UDP/TCP to or on a loopback address
        (127.0.0.0/8, ::1, localhost). Serial lines and CAN buses leave it."""
        if self.host is None:
            return False
        if self.host == "localhost":
            return True
        import ipaddress

        try:
            return ipaddress.ip_address(self.host).is_loopback
        except ValueError:
            return False

    def __str__(self) -> str:
        if self.protocol == "can":
            suffix = f"@{self.baudrate}" if self.baudrate else ""
            return f"can:{self.transport}:{self.device}{suffix}"
        if self.transport == "serial":
            return f"mavlink:serial:{self.device}:{self.baudrate}"
        host = f"[{self.host}]" if self.host and ":" in self.host else self.host
        return f"mavlink:{self.transport}:{host}:{self.port}"


def _split_host_port(text: str, url: str) -> tuple[str, int]:
    if text.startswith("["):
        close = text.find("]")
        if close < 0 or text[close + 1 : close + 2] != ":":
            raise LinkUrlError(f"link URL {url!r}: bad IPv6 address, use [ADDR]:PORT")
        host, port_text = text[1:close], text[close + 2 :]
    else:
        host, sep, port_text = text.rpartition(":")
        if not sep or not host:
            raise LinkUrlError(f"link URL {url!r}: expected HOST:PORT")
    try:
        port = int(port_text)
    except ValueError:
        raise LinkUrlError(f"link URL {url!r}: port {port_text!r} is not a number") from None
    if not 0 <= port <= 65535:
        raise LinkUrlError(f"link URL {url!r}: port {port} not in 0..65535")
    return host, port


def parse_link_url(url: str) -> LinkUrl:
    """Parse a link URL (see the module docstring).

    Raises
    ------
    LinkUrlError
        With a one-line message naming what is wrong.
    """
    if not isinstance(url, str) or url.count(":") < 2:
        raise LinkUrlError(
            f"link URL {url!r}: expected mavlink:TRANSPORT:ADDRESS or can:INTERFACE:CHANNEL"
        )
    protocol, transport, rest = url.split(":", 2)
    if not rest:
        raise LinkUrlError(f"link URL {url!r}: missing address")
    if protocol == "mavlink":
        if transport not in MAVLINK_TRANSPORTS:
            raise LinkUrlError(
                f"link URL {url!r}: unknown MAVLink transport {transport!r} "
                f"(one of {', '.join(MAVLINK_TRANSPORTS)})"
            )
        if transport == "serial":
            device, baud = rest, DEFAULT_SERIAL_BAUD
            head, sep, tail = rest.rpartition(":")
            if sep and tail.isdigit():
                device, baud = head, int(tail)
            if not device or baud <= 0:
                raise LinkUrlError(f"link URL {url!r}: expected serial:DEVICE[:BAUD]")
            return LinkUrl("mavlink", "serial", device=device, baudrate=baud)
        host, port = _split_host_port(rest, url)
        if port == 0 and transport in ("udpout", "tcp"):
            raise LinkUrlError(f"link URL {url!r}: port 0 only makes sense for udpin/tcpin")
        return LinkUrl("mavlink", transport, host=host, port=port)
    if protocol == "can":
        if not transport.replace("_", "").isalnum():
            raise LinkUrlError(f"link URL {url!r}: bad CAN interface name {transport!r}")
        channel, sep, rate = rest.rpartition("@")
        bitrate = None
        if sep:
            if not rate.isdigit():
                raise LinkUrlError(f"link URL {url!r}: bitrate {rate!r} is not a number")
            bitrate = int(rate)
        else:
            channel = rest
        return LinkUrl("can", transport, device=channel, baudrate=bitrate)
    raise LinkUrlError(f"link URL {url!r}: protocol must be 'mavlink' or 'can', not {protocol!r}")


_DONTWAIT = getattr(socket, "MSG_DONTWAIT", 0)
#: Bits of ``pending()``: the peer's datagrams (unlocked: anyone's) wait to be read ...
PENDING_PEER = 1
#: ... and, on a locked ``udpin`` endpoint, datagrams of others than the peer.
PENDING_STRANGERS = 2
_SCRATCH: list[bytearray] = []


def _scratch() -> bytearray:
    """A reusable buffer for discarded datagrams (allocated once per process)."""
    if not _SCRATCH:
        _SCRATCH.append(bytearray(_MAX_DATAGRAM))
    return _SCRATCH[0]


def _discard(sock: socket.socket, limit: int) -> tuple[int, int]:
    """Read and drop up to ``limit`` queued datagrams without waiting: (how many, whether
    an ICMP port-unreachable ended it (0 or 1))."""
    n = 0
    buf = _scratch()
    try:
        while n < limit:
            sock.recv_into(buf, 0, _DONTWAIT)
            n += 1
    except (BlockingIOError, InterruptedError):
        pass
    except ConnectionRefusedError:
        return n, 1
    return n, 0


def _wait_readable(sock: socket.socket, timeout_s: float | None) -> bool:
    """Wait until ``sock`` is readable; µs-resolution timeout (select), poll for fd >= 1024."""
    fd = sock.fileno()
    if fd < 1024:
        r, _, _ = select.select([fd], [], [], timeout_s)
        return bool(r)
    p = select.poll()
    p.register(fd, select.POLLIN)
    return bool(p.poll(None if timeout_s is None else max(1, math.ceil(timeout_s * 1000))))


def _rx(sock: socket.socket, timeout_s: float | None, method: Any) -> Any:
    """``method(_MAX_DATAGRAM, MSG_DONTWAIT)`` now, or after waiting up to ``timeout_s``.

    The socket itself stays blocking (for sends). Data already queued costs one system
    call; otherwise select() waits with µs resolution (SO_RCVTIMEO would round to kernel
    ticks, 4-8 ms here, and Python's own timeouts round up to whole ms). Raises
    BlockingIOError on timeout.
    """
    try:
        return method(_MAX_DATAGRAM, _DONTWAIT)
    except BlockingIOError:
        if timeout_s is not None and timeout_s <= 0.0:
            raise
    if not _wait_readable(sock, timeout_s):
        raise BlockingIOError
    return method(_MAX_DATAGRAM, _DONTWAIT)


class _SocketEndpoint:
    is_stream = False

    def __init__(self) -> None:
        self._sock: socket.socket | None = None
        self._timeout: float | str | None = "unset"
        self._poller: Any = None

    def _watch(self, *socks: socket.socket) -> None:
        """Poll these sockets in :meth:`ready` (a poll object: one system call, no
        exception, where an empty non-blocking read costs a raised BlockingIOError)."""
        poller = select.poll()
        for sock in socks:
            poller.register(sock.fileno(), select.POLLIN)
        self._poller = poller

    def ready(self) -> bool:
        """Whether a read would find something now (data, or an error to report)."""
        poller = self._poller
        return poller is None or bool(poller.poll(0))

    def pending(self) -> int:
        """What waits to be read, in one poll of the sockets: bit :data:`PENDING_PEER` (a
        read would find data, or an error to report); :class:`UdpInEndpoint` adds
        :data:`PENDING_STRANGERS`."""
        poller = self._poller
        return PENDING_PEER if poller is None or poller.poll(0) else 0

    def _s(self) -> socket.socket:
        if self._sock is None:
            raise TransportError(f"{type(self).__name__}: endpoint is closed")
        return self._sock

    def _set_timeout(self, sock: socket.socket, timeout_s: float | None) -> None:
        # used for accept() only; data sockets stay blocking and use _rx
        if timeout_s != self._timeout:
            sock.settimeout(timeout_s)
            self._timeout = timeout_s

    def fileno(self) -> int:
        return self._s().fileno()

    @property
    def local_address(self) -> tuple[str, int]:
        """The bound (host, port); useful with port 0."""
        addr = self._s().getsockname()
        return addr[0], addr[1]

    def close(self) -> None:
        sock, self._sock = self._sock, None
        self._poller = None
        if sock is not None:
            sock.close()

    def __enter__(self) -> Any:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _family(host: str) -> socket.AddressFamily:
    return socket.AF_INET6 if ":" in host else socket.AF_INET


class UdpInEndpoint(_SocketEndpoint):
    """``udpin``: bind to (host, port) and answer the peer.

    Parameters
    ----------
    host, port : str, int
        Address to bind (port 0: the OS picks one, see ``local_address``).
    drop_without_peer : bool
        If True, ``send`` before a peer is known drops the data and counts it in
        ``dropped_no_peer``; if False (default) it raises :class:`NoPeerError`.
    auto_peer : bool
        True (default): the peer is whoever sent the last datagram. False: the owner sets
        it with :meth:`lock_peer` (what a :class:`~firmware_iface.link.Link` does once it
        has validated a frame, so that garbage from a stranger cannot redirect replies).

    Notes
    -----
    :meth:`lock_peer` binds a second socket to the same address (``SO_REUSEPORT``) and
    *connects* it to the peer: from then on the kernel delivers the peer's datagrams to it
    alone, and everybody else's to the first socket, the *sentinel*, which
    :meth:`strangers` reads with a small budget (so strangers are counted, and a flood
    from them costs a bounded time and never crowds out the peer's frames).
    :meth:`unlock_peer` goes back to the sentinel alone. The port is first bound without
    ``SO_REUSEPORT``, so a port another process holds is still refused.
    """

    def __init__(
        self, host: str, port: int, *, drop_without_peer: bool = False, auto_peer: bool = True
    ) -> None:
        super().__init__()
        probe = self._bind(host, port, reuse=False)  # refused if anyone holds the port
        bound = probe.getsockname()[:2]
        probe.close()
        self._sock = self._bind(host, bound[1])
        self._both: Any = None  # one poll object over the main socket and the sentinel
        self._main_fd = -1
        self._watch_both(self._sock, None)
        self._bound = self._sock.getsockname()[:2]
        self._host = host
        self._sentinel: socket.socket | None = None
        self._backlog: deque[tuple[bytes, Any]] = deque()
        self._stranger_backlog: deque[tuple[bytes, Any]] = deque(maxlen=64)
        self.peer: tuple[Any, ...] | None = None
        self.locked = False
        self.auto_peer = auto_peer
        self.drop_without_peer = drop_without_peer
        self.dropped_no_peer = 0
        self.send_errors = 0

    @staticmethod
    def _bind(host: str, port: int, reuse: bool = True) -> socket.socket:
        sock = socket.socket(_family(host), socket.SOCK_DGRAM)
        if reuse and hasattr(socket, "SO_REUSEPORT"):
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEPORT, 1)
        try:
            sock.bind((host, port))
        except OSError as exc:
            sock.close()
            raise TransportError(f"udpin {host}:{port}: cannot bind ({exc.strerror})") from None
        return sock

    def lock_peer(self, addr: tuple[Any, ...]) -> None:
        """Answer only ``addr``; its datagrams alone reach :meth:`recv_from` from now on,
        everybody else's go to the sentinel (:meth:`strangers`)."""
        if self.locked:
            self.unlock_peer()
        sentinel = self._s()
        try:
            main = self._bind(self._host, self._bound[1])
            try:
                main.connect(addr)
            except OSError:
                main.close()
                raise
        except (OSError, TransportError) as exc:
            why = exc.strerror if isinstance(exc, OSError) else str(exc)
            raise TransportError(f"udpin: cannot lock to {addr} ({why})") from None
        # what was already queued: the peer's datagrams are handed out first, the others
        # go to the strangers' side
        self._backlog.clear()
        try:
            for _ in range(4096):
                data, src = sentinel.recvfrom(_MAX_DATAGRAM, _DONTWAIT)
                (self._backlog if src == addr else self._stranger_backlog).append((data, src))
        except (BlockingIOError, InterruptedError, ConnectionRefusedError):
            pass
        self._sentinel = sentinel
        self._sock = main
        self._watch_both(main, sentinel)
        self.peer = addr
        self.locked = True

    def unlock_peer(self) -> None:
        """Forget the peer and listen to everyone again."""
        if not self.locked:
            self.peer = None
            return
        main, self._sock = self._sock, self._sentinel
        self._sentinel = None
        self._backlog.clear()
        self._stranger_backlog.clear()
        if main is not None:
            main.close()
        if self._sock is not None:
            self._watch_both(self._sock, None)
        self.peer = None
        self.locked = False

    def _watch_both(self, main: socket.socket, sentinel: socket.socket | None) -> None:
        """The poll object of :meth:`pending`: the main socket and the sentinel at once."""
        poller = select.poll()
        poller.register(main.fileno(), select.POLLIN)
        if sentinel is not None:
            poller.register(sentinel.fileno(), select.POLLIN)
        self._both = poller
        self._main_fd = main.fileno()

    def ready(self) -> bool:
        """Whether :meth:`recv_from` would find a datagram (or an error) now."""
        return bool(self.pending() & PENDING_PEER)

    def pending(self) -> int:
        """What waits, in one poll of both sockets: :data:`PENDING_PEER` (for
        :meth:`recv_from`), :data:`PENDING_STRANGERS` (locked: for :meth:`strangers`)."""
        bits = PENDING_PEER if self._backlog else 0
        if self._stranger_backlog:
            bits |= PENDING_STRANGERS
        poller = self._both
        if poller is None:  # closed: a read reports it
            return bits | PENDING_PEER
        main = self._main_fd
        for fd, _ in poller.poll(0):
            bits |= PENDING_PEER if fd == main else PENDING_STRANGERS
        return bits

    def strangers_waiting(self) -> bool:
        """Locked: whether :meth:`strangers` would find something now."""
        return self._sentinel is not None and bool(self.pending() & PENDING_STRANGERS)

    def strangers(self, limit: int, drain: int) -> tuple[list[tuple[bytes, Any]], int]:
        """Locked: up to ``limit`` queued datagrams from others than the peer (with their
        addresses), and how many more were dropped unread (at most ``drain``)."""
        sock = self._sentinel
        if sock is None:
            return [], 0
        out: list[tuple[bytes, Any]] = []
        while self._stranger_backlog and len(out) < limit:
            out.append(self._stranger_backlog.popleft())
        try:
            while len(out) < limit:
                out.append(sock.recvfrom(_MAX_DATAGRAM, _DONTWAIT))
        except (BlockingIOError, InterruptedError, ConnectionRefusedError):
            return out, 0
        return out, _discard(sock, drain)[0]

    def close(self) -> None:
        sentinel, self._sentinel = self._sentinel, None
        self._both = None
        if sentinel is not None:
            sentinel.close()
        super().close()

    def send(self, data: bytes) -> None:
        """Send one datagram to the peer."""
        sock = self._s()
        if self.peer is None:
            if self.drop_without_peer:
                self.dropped_no_peer += 1
                return
            raise NoPeerError("udpin endpoint cannot send before it has heard a peer")
        try:
            if self.locked:
                sock.send(data)
            else:
                sock.sendto(data, self.peer)
        except OSError:
            self.send_errors += 1

    def recv(self, timeout_s: float | None) -> bytes:
        """Return one datagram, or b"" on timeout (``auto_peer``: its sender becomes the
        peer)."""
        return self.recv_from(timeout_s)[0]

    def recv_from(self, timeout_s: float | None) -> tuple[bytes, Any]:
        """Return one datagram and its sender's address, or (b"", None) on timeout."""
        if self._backlog:
            return self._backlog.popleft()
        sock = self._sock
        if sock is None:
            raise TransportError("UdpInEndpoint: endpoint is closed")
        try:  # what is queued: one system call (the hot path of a lockstep step)
            data, addr = sock.recvfrom(_MAX_DATAGRAM, _DONTWAIT)
        except BlockingIOError:
            if (timeout_s is not None and timeout_s <= 0.0) or not _wait_readable(sock, timeout_s):
                return b"", None
            try:
                data, addr = sock.recvfrom(_MAX_DATAGRAM, _DONTWAIT)
            except (BlockingIOError, ConnectionRefusedError):
                return b"", None
        except ConnectionRefusedError:
            return b"", None
        if self.auto_peer and not self.locked:
            self.peer = addr
        return data, addr

    def discard(self, limit: int) -> int:
        """Read and drop up to ``limit`` queued datagrams without waiting; return how many."""
        return _discard(self._s(), limit)[0]


class UdpOutEndpoint(_SocketEndpoint):
    """``udpout``: a UDP socket connected to (host, port).

    ICMP "port unreachable" (nobody listening yet) is counted in ``peer_unreachable`` and
    never raised.
    """

    def __init__(self, host: str, port: int) -> None:
        super().__init__()
        sock = socket.socket(_family(host), socket.SOCK_DGRAM)
        try:
            sock.connect((host, port))
        except OSError as exc:
            sock.close()
            raise TransportError(f"udpout {host}:{port}: cannot connect ({exc.strerror})") from None
        self._sock = sock
        self._watch(sock)
        self.send_errors = 0
        self.peer_unreachable = 0

    def send(self, data: bytes) -> None:
        """Send one datagram."""
        try:
            self._s().send(data)
        except ConnectionRefusedError:
            self.peer_unreachable += 1
        except OSError:
            self.send_errors += 1

    def recv(self, timeout_s: float | None) -> bytes:
        """Return one datagram, or b"" on timeout."""
        sock = self._s()
        try:
            return _rx(sock, timeout_s, sock.recv)
        except (TimeoutError, BlockingIOError):
            return b""
        except ConnectionRefusedError:
            self.peer_unreachable += 1
            return b""

    def recv_from(self, timeout_s: float | None) -> tuple[bytes, Any]:
        """:meth:`recv` and None for the sender (a connected socket hears only its peer),
        as :meth:`UdpInEndpoint.recv_from` gives them."""
        sock = self._sock
        if sock is None:
            raise TransportError("UdpOutEndpoint: endpoint is closed")
        try:  # what is queued: one system call (the hot path of a lockstep step)
            return sock.recv(_MAX_DATAGRAM, _DONTWAIT), None
        except BlockingIOError:
            if (timeout_s is not None and timeout_s <= 0.0) or not _wait_readable(sock, timeout_s):
                return b"", None
        except ConnectionRefusedError:
            self.peer_unreachable += 1
            return b"", None
        try:
            return sock.recv(_MAX_DATAGRAM, _DONTWAIT), None
        except BlockingIOError:
            return b"", None
        except ConnectionRefusedError:
            self.peer_unreachable += 1
            return b"", None

    def discard(self, limit: int) -> int:
        """Read and drop up to ``limit`` queued datagrams without waiting; return how many."""
        n, refused = _discard(self._s(), limit)
        self.peer_unreachable += refused
        return n


class TcpClientEndpoint(_SocketEndpoint):
    """``tcp``: a TCP client stream (TCP_NODELAY set)."""

    is_stream = True

    def __init__(self, host: str, port: int, *, connect_timeout_s: float = 5.0) -> None:
        super().__init__()
        try:
            sock = socket.create_connection((host, port), timeout=connect_timeout_s)
        except OSError as exc:
            raise TransportError(f"tcp {host}:{port}: cannot connect ({exc})") from None
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        sock.settimeout(None)
        self._sock = sock

    def send(self, data: bytes) -> None:
        """Send all of ``data``; raises :class:`TransportError` if the peer is gone."""
        try:
            self._s().sendall(data)
        except OSError as exc:
            raise TransportError(f"tcp: send failed ({exc})") from None

    def recv(self, timeout_s: float | None) -> bytes:
        """Return what the stream has (b"" on timeout); raises if the peer closed."""
        sock = self._s()
        try:
            data = _rx(sock, timeout_s, sock.recv)
        except (TimeoutError, BlockingIOError):
            return b""
        except OSError as exc:
            raise TransportError(f"tcp: receive failed ({exc})") from None
        if not data:
            raise TransportError("tcp: peer closed the connection")
        return data


class TcpServerEndpoint(_SocketEndpoint):
    """``tcpin``: listen on (host, port) and serve one peer at a time.

    Until a peer connects, ``recv`` waits for it (within the timeout) and ``send`` raises
    :class:`NoPeerError`. When the peer disconnects, the next one may connect.
    """

    is_stream = True

    def __init__(self, host: str, port: int) -> None:
        super().__init__()
        sock = socket.socket(_family(host), socket.SOCK_STREAM)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            sock.bind((host, port))
            sock.listen(1)
        except OSError as exc:
            sock.close()
            raise TransportError(f"tcpin {host}:{port}: cannot listen ({exc.strerror})") from None
        self._sock = sock
        self._conn: socket.socket | None = None

    def fileno(self) -> int:
        """The connected peer's fd if any, else the listening socket's."""
        return self._conn.fileno() if self._conn is not None else self._s().fileno()

    @property
    def connected(self) -> bool:
        """Whether a peer is connected."""
        return self._conn is not None

    def accept(self, timeout_s: float | None) -> bool:
        """Wait up to ``timeout_s`` for a peer; return whether one is connected."""
        if self._conn is not None:
            return True
        sock = self._s()
        self._set_timeout(sock, timeout_s)
        try:
            conn, _ = sock.accept()
        except (TimeoutError, BlockingIOError):
            return False
        conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        conn.settimeout(None)
        self._conn = conn
        return True

    def _drop_peer(self) -> None:
        conn, self._conn = self._conn, None
        if conn is not None:
            conn.close()

    def send(self, data: bytes) -> None:
        """Send to the connected peer (:class:`NoPeerError` if there is none)."""
        if self._conn is None:
            raise NoPeerError("tcpin endpoint has no connected peer")
        try:
            self._conn.sendall(data)
        except OSError:
            self._drop_peer()
            raise NoPeerError("tcpin peer went away") from None

    def recv(self, timeout_s: float | None) -> bytes:
        """Return what the peer sent (b"" on timeout, while no peer, or when it left)."""
        if self._conn is None and not self.accept(timeout_s):
            return b""
        conn = self._conn
        assert conn is not None
        try:
            data = _rx(conn, timeout_s, conn.recv)
        except (TimeoutError, BlockingIOError):
            return b""
        except OSError:
            data = b""
        if not data:
            self._drop_peer()
        return data

    def close(self) -> None:
        self._drop_peer()
        super().close()


class SerialEndpoint:
    """``serial``: a pyserial port (stream). Works on a pty too (tests use ``os.openpty``)."""

    is_stream = True

    def __init__(self, device: str, baudrate: int = DEFAULT_SERIAL_BAUD) -> None:
        import serial

        try:
            self._ser: Any = serial.Serial(device, baudrate=baudrate, timeout=0)
        except (serial.SerialException, OSError, ValueError) as exc:
            raise TransportError(f"serial {device}: cannot open ({exc})") from None
        self.device = device

    def _s(self) -> Any:
        if self._ser is None:
            raise TransportError("serial endpoint is closed")
        return self._ser

    def send(self, data: bytes) -> None:
        """Write all of ``data``."""
        import serial

        try:
            self._s().write(data)
        except serial.SerialException as exc:
            raise TransportError(f"serial {self.device}: write failed ({exc})") from None

    def recv(self, timeout_s: float | None) -> bytes:
        """Return the bytes available (waiting up to ``timeout_s`` for the first one)."""
        import serial

        ser = self._s()
        try:
            n = ser.in_waiting
            if n == 0:
                r, _, _ = select.select([ser.fileno()], [], [], timeout_s)
                if not r:
                    return b""
                n = max(1, ser.in_waiting)
            return bytes(ser.read(n))
        except (serial.SerialException, OSError) as exc:
            raise TransportError(f"serial {self.device}: read failed ({exc})") from None

    def fileno(self) -> int:
        return int(self._s().fileno())

    def close(self) -> None:
        ser, self._ser = self._ser, None
        if ser is not None:
            with contextlib.suppress(Exception):
                ser.close()

    def __enter__(self) -> SerialEndpoint:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def open_endpoint(url: LinkUrl | str, **kw: Any) -> Any:
    """Open the byte endpoint of a MAVLink link URL.

    Returns an :class:`Endpoint` (UdpInEndpoint, UdpOutEndpoint, TcpClientEndpoint,
    TcpServerEndpoint or SerialEndpoint). Extra keywords go to the endpoint's constructor.

    Raises
    ------
    LinkUrlError, TransportError
        Bad URL, or the endpoint cannot be opened.
    """
    u = parse_link_url(url) if isinstance(url, str) else url
    if u.protocol != "mavlink":
        raise LinkUrlError(f"link URL {u}: not a MAVLink URL (use open_can_bus for CAN)")
    if u.transport == "serial":
        assert u.device is not None and u.baudrate is not None
        return SerialEndpoint(u.device, u.baudrate, **kw)
    assert u.host is not None and u.port is not None
    cls = {
        "udpin": UdpInEndpoint,
        "udpout": UdpOutEndpoint,
        "tcp": TcpClientEndpoint,
        "tcpin": TcpServerEndpoint,
    }[u.transport]
    return cls(u.host, u.port, **kw)


def open_can_bus(interface: str | LinkUrl, channel: str | None = None, **kw: Any) -> Any:
    """Open a python-can bus by interface name (virtual, slcan, udp_multicast, socketcan...).

    ``interface`` may also be a ``can:`` :class:`LinkUrl` or URL string. For ``slcan`` the
    default bitrate is 1 Mbit/s and ``sleep_after_open`` is 0 (a pty needs no settling).

    Raises
    ------
    LinkUrlError
        If python-can does not know the interface.
    TransportError
        If it cannot open the channel.
    """
    import can

    if isinstance(interface, LinkUrl) or (isinstance(interface, str) and interface.count(":") >= 2):
        u = parse_link_url(interface) if isinstance(interface, str) else interface
        if u.protocol != "can":
            raise LinkUrlError(f"link URL {u}: not a CAN URL")
        interface, channel = u.transport, u.device
        if u.baudrate:
            kw.setdefault("bitrate", u.baudrate)
    if interface not in can.VALID_INTERFACES:  # a bad URL (exit 2), not an unreachable bus
        raise LinkUrlError(
            f"CAN interface {interface!r} unknown to python-can "
            f"(e.g. virtual, slcan, udp_multicast, socketcan)"
        )
    if interface == "slcan":
        kw.setdefault("bitrate", 1_000_000)
        kw.setdefault("sleep_after_open", 0)
    if interface == "virtual":
        kw.setdefault("receive_own_messages", False)
    try:
        return can.Bus(interface=interface, channel=channel, **kw)
    except (can.CanError, OSError, ValueError, ImportError) as exc:
        raise TransportError(f"CAN {interface}:{channel}: cannot open ({exc})") from None
