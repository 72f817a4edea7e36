"""MAVLink link: the firmware_iface codec on a UDP, TCP or serial byte endpoint, either role.

Decoding works on whole datagrams / stream chunks with the codec's buffer scanner, never
byte by byte. The peer is locked by address and ids (see :mod:`firmware_iface.link.base`);
a ``udpin`` endpoint is then *connected* to the peer, so that the kernel drops every other
sender's datagrams and replies can never be redirected. Raw traffic can be tapped
(``tap``: an object with ``write(frame_bytes, t_unix_s=...)`` and ``close()``, e.g. a
``.tlog`` writer), one record per frame.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

from firmware_iface.errors import LinkError, LinkUrlError, TransportError, WireError
from firmware_iface.frames import Frame
from firmware_iface.link.base import Link, Peer, ReadBudget, Role, TapClock
from firmware_iface.mavlink.codec import MAX_FRAME_LEN, MavlinkCodec
from firmware_iface.mavlink.signing import SigningConfig
from firmware_iface.transport import (
    PENDING_PEER,
    PENDING_STRANGERS,
    UdpInEndpoint,
    open_endpoint,
    parse_link_url,
)

#: (own system id, own component id, expected peer system id) per role.
DEFAULT_IDS: dict[Role, tuple[int, int, int | None]] = {
    Role.HOST: (200, 1, 1),
    Role.RIG: (1, 1, None),
}
_UNSET: Any = object()
#: Datagrams from strangers decoded per read once locked (the rest: dropped and counted).
STRANGERS_PER_READ = 16


class FrameSplitter:
    """Cut a byte stream into whole MAVLink frames by their headers (for the raw log only:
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
        self._buf = buf[i:][-MAX_FRAME_LEN:]  # never more than one frame's worth is kept
        return out


class MavlinkLink(Link):
    """MAVLink 2 link, host or rig side.

    Parameters
    ----------
    url : str
        ``mavlink:udpin:HOST:PORT`` etc. (see :mod:`firmware_iface.transport`).
    role : Role or str
        ``host`` (the service; default) or ``rig``.
    system_id, component_id : int, optional
        Our identity (default: host 200/1, rig 1/1).
    peer_system : int or None, optional
        Only this system can become the peer (default: the rig, system 1, for a host;
        any host for a rig).
    signing : SigningConfig, optional
        MAVLink 2 signing: outgoing frames signed, unsigned or wrong-key input refused,
        and the peer may lock on any authenticated frame.
    tap : object, optional
        Raw traffic log (``write(frame, t_unix_s=...)``, ``close()``), closed with the link.
    tx_filter, rx_filter : object, optional
        Fault injection: ``apply(item, now) -> list`` of the items to send / decode now
        and ``due(now) -> list`` of delayed ones (see ``sim.faults``); items are the
        encoded bytes (tx) and ``(datagram, address)`` pairs (rx).
    budget, track_sequence, peer_timeout_s, clock
        See :class:`~firmware_iface.link.base.Link`.
    """

    lockstep_capable = True

    def __init__(
        self,
        url: str,
        role: Role | str = Role.HOST,
        *,
        system_id: int | None = None,
        component_id: int | None = None,
        peer_system: Any = _UNSET,
        signing: SigningConfig | None = None,
        tap: Any = None,
        tap_time: str = "wall",
        tx_filter: Any = None,
        rx_filter: Any = None,
        budget: ReadBudget | None = None,
        track_sequence: bool = True,
        peer_timeout_s: float = 3.0,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        role = Role.parse(role)
        own_sys, own_comp, default_peer = DEFAULT_IDS[role]
        peer = default_peer if peer_system is _UNSET else peer_system
        super().__init__(url, role, peer_system=peer, peer_timeout_s=peer_timeout_s,
                         lock_on_any=signing is not None, budget=budget,
                         track_sequence=track_sequence, clock=clock)  # fmt: skip
        parsed = parse_link_url(url)  # LinkUrlError (exit 2) for a malformed URL
        if parsed.protocol != "mavlink":
            raise LinkUrlError(f"link URL {url!r}: not a MAVLink URL")
        self.system_id = own_sys if system_id is None else system_id
        self.component_id = own_comp if component_id is None else component_id
        try:
            self.codec = MavlinkCodec(
                self.system_id, self.component_id, peer_system=peer, signing=signing
            )
            kw = {"drop_without_peer": True, "auto_peer": False} if parsed.transport == "udpin" else {}
            self.endpoint = open_endpoint(parsed, **kw)
        except LinkUrlError:  # bad input (exit 2), not an unreachable link
            raise
        except WireError as exc:
            raise LinkError(f"{url}: {exc}") from None
        self._udpin = isinstance(self.endpoint, UdpInEndpoint)
        self._stream = bool(getattr(self.endpoint, "is_stream", False))
        self._recv_from = getattr(self.endpoint, "recv_from", None)
        self._tap = tap
        self._tap_clock = TapClock(tap_time)
        self._tx_filter = tx_filter
        self._rx_filter = rx_filter
        self._rx_split = FrameSplitter() if (tap is not None and self._stream) else None
        self._src: list[int] = []
        # the datagram hot path (no fault filters, no traffic log): see recv()
        pending = getattr(self.endpoint, "pending", None)
        self._plain = (tx_filter is None and rx_filter is None and tap is None
                       and not self._stream and pending is not None
                       and self._recv_from is not None)  # fmt: skip
        # used only while _plain: the endpoint's poll of what waits, and its read
        self._pending: Any = pending
        self._read: Any = self._recv_from

    def input_waiting(self) -> bool:
        """Whether :meth:`recv` may find something now (one poll of the sockets; True
        when unsure: fault filters, a traffic log, a byte stream)."""
        if not self._plain or self._closed:
            return True
        return bool(self._pending())

    # ------------------------------------------------------------------ identity
    def _peer_changed(self, peer: Peer | None) -> None:
        if not self._udpin:
            return
        ep = self.endpoint
        try:
            if peer is not None and peer.address is not None:
                ep.lock_peer(peer.address)
            elif peer is None:
                ep.unlock_peer()
        except WireError:
            self.counters.recv_errors += 1

    # ------------------------------------------------------------------ I/O
    def _transmit(self, data: bytes) -> None:
        if self._udpin and self.endpoint.peer is None:
            self.counters.tx_no_peer += 1
            return
        self.endpoint.send(data)

    def _send_frame(self, frame: Frame) -> None:
        data = self.codec.encode(frame)
        self.t_encoded = time.perf_counter()
        flt = self._tx_filter
        if flt is None:
            self._transmit(data)
        else:
            for d in flt.apply(data, self.clock()):
                self._transmit(d)
        if self._tap is not None:
            self._tap_clock.saw(frame)
            self._tap.write(data, t_unix_s=self._tap_clock.now())

    def _rx(self, timeout_s: float) -> tuple[bytes, Any]:
        rf = self._recv_from
        if rf is not None:
            data, addr = rf(timeout_s)
            return data, addr
        return self.endpoint.recv(timeout_s), None

    def _log_rx(self, data: bytes) -> None:
        t = self._tap_clock.now()
        if self._rx_split is None:
            self._tap.write(data, t_unix_s=t)
            return
        for raw in self._rx_split.feed(data):
            self._tap.write(raw, t_unix_s=t)

    def _drain(self) -> int:
        discard = getattr(self.endpoint, "discard", None)
        return 0 if discard is None else int(discard(self.budget.drain))

    def recv(self, timeout_s: float = 0.0) -> list[Any]:
        """:meth:`Link.recv`; for datagrams without fault filters or traffic log (the hot
        path of every lockstep step) in one function: the same peer lock, read budget,
        drain, strangers' check and sequence tracking as the general path, with one
        read per datagram and one poll of both sockets to learn what else waits."""
        if not self._plain:
            return super().recv(timeout_s)
        if self._closed:
            raise LinkError(f"link {self.url} is closed")
        if self._per_call_budget:
            self._frames_left = self.budget.frames
            self._bytes_left = self.budget.bytes
        clock = self.clock
        now = clock()
        lock = self.peer_lock
        if lock.peer is not None and now - lock.last_heard > lock.timeout_s:
            lock.release()
        read = self._read
        pending = self._pending
        decode = self.codec.decode
        src = self._src
        out: list[Any] = []
        bits = -1  # what else waits: unknown
        try:
            data, addr = read(timeout_s)
            if timeout_s > 0.0 and data:
                now = clock()
            while data:
                bits = -1
                src.clear()
                frames = decode(data, src)
                peer = lock.peer
                for f, ident in zip(frames, src):
                    if peer is not None and ident == lock.ident and addr == peer.address:
                        lock.last_heard = now  # PeerLock.admit's case of the locked peer
                        out.append(f)
                    elif lock.admit(f, addr, ident):
                        out.append(f)
                        peer = lock.peer
                self._frames_left -= len(frames) or 1
                self._bytes_left -= len(data)
                if self._frames_left <= 0 or self._bytes_left <= 0:
                    self.counters.budget_dropped += self._drain()
                    break
                bits = pending()
                if not bits & PENDING_PEER:
                    break
                data, addr = read(0.0)
            if self._udpin and self.endpoint.locked:
                if bits < 0:
                    bits = pending()
                if bits & PENDING_STRANGERS:
                    self._check_strangers()
        except (OSError, TransportError):
            self.counters.recv_errors += 1
            return []
        if self.tracker is not None and out:
            out = self._in_sequence(out, now)
        self.counters.rx_frames += len(out)
        return out

    def _recv(self, timeout_s: float) -> list[Any]:
        lock = self.peer_lock
        lock.expire(self.clock())
        out: list[Any] = []
        decode = self.codec.feed if self._stream else self.codec.decode
        src = self._src
        admit = lock.admit
        tfl = self._tx_filter
        if tfl is not None:
            for d in tfl.due(self.clock()):
                self._transmit(d)
        flt = self._rx_filter
        pending: list[tuple[bytes, Any]] = [] if flt is None else list(flt.due(self.clock()))
        data, addr = self._rx(self._wait_for_filters(timeout_s))
        if flt is not None and not data:  # the wait may have been for a delayed item
            pending.extend(flt.due(self.clock()))
        while data or pending:
            if data:
                if flt is not None:
                    pending.extend(flt.apply((data, addr), self.clock()))
                else:
                    pending.append((data, addr))
            n = 0
            tap = self._tap
            for d, a in pending:
                src.clear()
                frames = decode(d, src)
                n += len(frames)
                for f, ident in zip(frames, src):
                    if admit(f, a, ident):
                        out.append(f)
                        if tap is not None:
                            self._tap_clock.saw(f)
                if tap is not None:  # logged as received, stamped after the decode (rig time)
                    self._log_rx(d)
            pending.clear()
            if not self._take_budget(len(data), max(1, n)):
                if not self._stream:
                    self.counters.budget_dropped += self._drain()
                break
            if not data:
                break
            data, addr = self._rx(0.0)
        if tfl is not None:  # delayed frames of ours that came due while we waited
            for d in tfl.due(self.clock()):
                self._transmit(d)
        if self._udpin and self.endpoint.locked:
            self._check_strangers()
        return out

    def _check_strangers(self) -> None:
        """Decode (a few of) the datagrams others sent to our port while we are locked:
        they are counted (``not_peer``), and one claiming the peer's ids is a conflict."""
        datagrams, dropped = self.endpoint.strangers(STRANGERS_PER_READ, self.budget.drain)
        self.counters.not_peer += dropped
        src = self._src
        lock = self.peer_lock
        for data, addr in datagrams:
            src.clear()
            frames = self.codec.decode(data, src)
            if not frames:
                self.counters.not_peer += 1
            for f, ident in zip(frames, src):
                lock.admit(f, addr, ident)  # never the peer's address: counted, dropped

    def _close(self) -> None:
        self.endpoint.close()
        self.codec.close()
        if self._tap is not None:
            self._tap.close()


def open(url: str, role: Role | str = Role.HOST, **options: Any) -> MavlinkLink:
    """Open a MAVLink link (``options``: the keywords of :class:`MavlinkLink`)."""
    return MavlinkLink(url, role, **options)
