"""CAN link: the firmware_iface CAN codec (cantools) on a python-can bus, either role.

``can:socketcan:can0`` on a lab PC; ``can:virtual:CHANNEL`` in-process;
``can:slcan:/dev/pts/N`` across processes without kernel CAN. CAN frames carry no source
address and, except heartbeats, no node id: the peer is locked on its first heartbeat
(node and component id), frames before that are dropped (``not_peer``), and a second
sender of the peer's stream shows up as a sequence conflict (``stream_conflicts``). Raw
traffic can be tapped (``tap``: ``write(arbitration_id, data, t_unix_s=...)``,
``close()``, e.g. a candump ``.log`` writer).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

from firmware_iface.can.codec import CanCodec
from firmware_iface.errors import LinkError, LinkUrlError, WireError
from firmware_iface.frames import Frame, Heartbeat
from firmware_iface.link.base import Link, ReadBudget, Role, TapClock
from firmware_iface.transport import open_can_bus, parse_link_url

#: (own node id, expected peer node id) per role.
DEFAULT_NODES: dict[Role, tuple[int, int | None]] = {Role.HOST: (200, 1), Role.RIG: (1, None)}
_UNSET: Any = object()


class CanLink(Link):
    """CAN link, host or rig side.

    Parameters
    ----------
    url : str
        ``can:INTERFACE:CHANNEL``.
    role : Role or str
        ``host`` (default) or ``rig``.
    node_id : int, optional
        Our node id (default: host 200, rig 1).
    peer_node : int or None, optional
        Only this node can become the peer (default: node 1 for a host, any for a rig).
    component_id : int
        Component id in our heartbeats (1).
    tap, tap_time, tx_filter, rx_filter
        As for :class:`~firmware_iface.link.mavlink.MavlinkLink` (items are
        ``can.Message`` objects).
    bus_options : dict
        Extra keywords for ``can.Bus``.
    budget, track_sequence, peer_timeout_s, clock
        See :class:`~firmware_iface.link.base.Link`.
    """

    lockstep_capable = True

    def __init__(
        self,
        url: str,
        role: Role | str = Role.HOST,
        *,
        node_id: int | None = None,
        peer_node: Any = _UNSET,
        component_id: int = 1,
        tap: Any = None,
        tap_time: str = "wall",
        tx_filter: Any = None,
        rx_filter: Any = None,
        bus_options: dict[str, Any] | None = None,
        budget: ReadBudget | None = None,
        track_sequence: bool = True,
        peer_timeout_s: float = 3.0,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        role = Role.parse(role)
        own, default_peer = DEFAULT_NODES[role]
        peer = default_peer if peer_node is _UNSET else peer_node
        super().__init__(url, role, peer_system=peer, peer_timeout_s=peer_timeout_s,
                         budget=budget, track_sequence=track_sequence, clock=clock)  # fmt: skip
        parsed = parse_link_url(url)
        if parsed.protocol != "can":
            raise LinkUrlError(f"link URL {url!r}: not a CAN URL")
        self.node_id = self.system_id = own if node_id is None else node_id
        self.component_id = component_id
        try:
            self.codec = CanCodec(self.node_id, peer_node=peer)
            self.bus = open_can_bus(parsed, **(bus_options or {}))
        except LinkUrlError:  # bad input (exit 2), not an unreachable link
            raise
        except WireError as exc:
            raise LinkError(f"{url}: {exc}") from None
        self.channel = parsed.device or "can0"
        self._tap = tap
        self._tap_clock = TapClock(tap_time)
        self._tx_filter = tx_filter
        self._rx_filter = rx_filter

    def _transmit(self, msg: Any) -> None:
        import can

        try:
            self.bus.send(msg)
        except can.CanError as exc:
            raise OSError(str(exc)) from None
        if self._tap is not None:
            self._tap.write(msg.arbitration_id, bytes(msg.data), t_unix_s=self._tap_clock.now())

    def _send_frame(self, frame: Frame) -> None:
        if self._tap is not None:
            self._tap_clock.saw(frame)
        msgs = self.codec.encode(frame)
        self.t_encoded = time.perf_counter()
        flt = self._tx_filter
        for msg in msgs:
            if flt is None:
                self._transmit(msg)
            else:
                for m in flt.apply(msg, self.clock()):
                    self._transmit(m)

    def _drain(self) -> int:
        n = 0
        recv = self.bus.recv
        while n < self.budget.drain and recv(0.0) is not None:
            n += 1
        return n

    def _recv(self, timeout_s: float) -> list[Any]:
        import can

        lock = self.peer_lock
        lock.expire(self.clock())
        tfl = self._tx_filter
        if tfl is not None:
            for m in tfl.due(self.clock()):
                self._transmit(m)
        out: list[Any] = []
        decode = self.codec.decode
        admit = lock.admit
        flt = self._rx_filter
        pending: list[Any] = [] if flt is None else list(flt.due(self.clock()))
        try:
            msg = self.bus.recv(self._wait_for_filters(timeout_s))
            if flt is not None and msg is None:  # the wait may have been for a delayed item
                pending.extend(flt.due(self.clock()))
            while msg is not None or pending:
                if msg is not None:
                    if flt is None:
                        pending.append(msg)
                    else:
                        pending.extend(flt.apply(msg, self.clock()))
                tap = self._tap
                for m in pending:
                    frame = decode(m)
                    if frame is not None:
                        ident = (
                            frame.system_id << 8 | frame.component_id
                            if type(frame) is Heartbeat
                            else -1
                        )
                        if admit(frame, None, ident):
                            out.append(frame)
                            if tap is not None:
                                self._tap_clock.saw(frame)
                if tap is not None:  # after the decode: a sample's messages get its rig time
                    now = self._tap_clock.now
                    for m in pending:
                        tap.write(m.arbitration_id, bytes(m.data), t_unix_s=now(m.timestamp or None))
                n = len(pending)
                pending.clear()
                if not self._take_budget(8 * n, max(1, n)):
                    self.counters.budget_dropped += self._drain()
                    break
                if msg is None:
                    break
                msg = self.bus.recv(0.0)
            if tfl is not None:  # delayed frames of ours that came due while we waited
                for m in tfl.due(self.clock()):
                    self._transmit(m)
        except can.CanError as exc:
            raise OSError(str(exc)) from None
        return out

    def _close(self) -> None:
        self.bus.shutdown()
        if self._tap is not None:
            self._tap.close()


def open(url: str, role: Role | str = Role.HOST, **options: Any) -> CanLink:
    """Open a CAN link (``options``: the keywords of :class:`CanLink`)."""
    return CanLink(url, role, **options)
