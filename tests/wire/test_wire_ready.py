"""Readiness without a read: ``Endpoint.ready()`` and ``Link.input_waiting()``.

A lockstep waiter polls these instead of an empty ``recv(0.0)`` (a raised BlockingIOError
per empty read, and for a locked udpin link a second one on the strangers' socket). They
must never say "nothing" when a read would find something: the peer's datagram, one
queued before the lock (the backlog), a stranger's datagram on a locked port, an ICMP
error. Real UDP sockets on 127.0.0.1; the waits below are for the kernel's loopback
delivery only, bounded, never asserted on.
"""

from __future__ import annotations

import socket
import time

from firmware_iface.frames import Heartbeat, NodeRole, NodeState, SensorFrame
from firmware_iface.link import open_link
from firmware_iface.mavlink.codec import MavlinkCodec
from firmware_iface.transport import (
    PENDING_PEER,
    PENDING_STRANGERS,
    UdpInEndpoint,
    UdpOutEndpoint,
)


def _until(pred, timeout_s: float = 2.0) -> bool:
    """Poll ``pred`` until it holds (loopback delivery is not instantaneous)."""
    end = time.monotonic() + timeout_s
    while not pred():
        if time.monotonic() > end:
            return False
        time.sleep(0.001)
    return True


def test_udpout_ready_follows_the_queue_and_reports_an_icmp_error():
    srv = UdpInEndpoint("127.0.0.1", 0)
    out = UdpOutEndpoint("127.0.0.1", srv.local_address[1])
    try:
        assert out.ready() is False and out.pending() == 0
        out.send(b"hello")
        assert _until(lambda: srv.ready())
        assert srv.recv(0.0) == b"hello" and srv.ready() is False
        srv.send(b"back")  # srv's peer is out (auto_peer)
        assert _until(out.ready)
        assert out.recv(0.0) == b"back" and out.ready() is False
        srv.close()  # nobody listens any more: the next send earns an ICMP error
        out.send(b"anyone?")
        assert _until(out.ready)  # the error is something a read must see
        assert out.pending() == PENDING_PEER
        assert out.recv_from(0.0) == (b"", None) and out.peer_unreachable == 1
    finally:
        out.close()
        srv.close()


def test_a_locked_udpin_sees_the_backlog_and_the_strangers():
    ep = UdpInEndpoint("127.0.0.1", 0, auto_peer=False)
    port = ep.local_address[1]
    peer = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    peer.bind(("127.0.0.1", 0))
    stranger = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    stranger.bind(("127.0.0.1", 0))
    try:
        peer.sendto(b"early", ("127.0.0.1", port))  # queued before the lock
        assert _until(ep.ready)
        ep.lock_peer(peer.getsockname()[:2])
        # the peer's early datagram moved to the backlog: ready says so
        assert ep.pending() == PENDING_PEER  # the backlog counts as the peer's
        assert ep.ready() and ep.recv_from(0.0)[0] == b"early" and not ep.ready()
        assert ep.strangers_waiting() is False
        stranger.sendto(b"junk", ("127.0.0.1", port))
        assert _until(ep.strangers_waiting) and ep.ready() is False
        assert ep.pending() == PENDING_STRANGERS  # one poll tells both sockets apart
        peer.sendto(b"both", ("127.0.0.1", port))
        assert _until(ep.ready) and ep.pending() == PENDING_PEER | PENDING_STRANGERS
        assert ep.recv_from(0.0)[0] == b"both" and ep.pending() == PENDING_STRANGERS
        assert ep.strangers(16, 16)[0][0][0] == b"junk" and not ep.strangers_waiting()
        assert ep.pending() == 0
        peer.sendto(b"next", ("127.0.0.1", port))
        assert _until(ep.ready) and ep.recv_from(0.0)[0] == b"next"
        ep.unlock_peer()
        assert ep.strangers_waiting() is False and ep.ready() is False
        stranger.sendto(b"again", ("127.0.0.1", port))
        assert _until(ep.ready)  # unlocked: everybody's datagrams are the main socket's
        assert ep.pending() == PENDING_PEER
    finally:
        ep.close()
        peer.close()
        stranger.close()
    assert ep.ready() is True  # closed: "read and see" (the read reports it)
    assert ep.pending() & PENDING_PEER


def test_link_input_waiting_for_the_peer_and_for_a_stranger():
    host = open_link("mavlink:udpin:127.0.0.1:0")
    port = host.endpoint.local_address[1]
    rig = open_link(f"mavlink:udpout:127.0.0.1:{port}", "rig")
    stranger = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        assert host.input_waiting() is False and rig.input_waiting() is False
        rig.send(Heartbeat(1, 1, NodeRole.RIG, NodeState.STANDBY, False))
        assert _until(host.input_waiting)
        assert _until(lambda: bool(host.recv(0.0)))
        assert host.peer is not None and host.input_waiting() is False
        rig.send(SensorFrame(0, 0, 0.1, 0.2, 0.0, 0.0, 1.0, 1.0, 1))
        assert _until(host.input_waiting) and len(host.recv(0.0)) == 1
        # a stranger's frame claiming the rig's ids: the link must read it (a conflict)
        fake = MavlinkCodec(1, 1).encode_sensor(SensorFrame(1, 10_000, 0.6, 0, 0, 0, 1, 1, 1))
        stranger.sendto(fake, ("127.0.0.1", port))
        assert _until(host.input_waiting)
        assert host.recv(0.0) == [] and host.counters.peer_conflicts == 1
        assert host.input_waiting() is False
    finally:
        host.close()
        rig.close()
        stranger.close()
    assert host.input_waiting() is True  # closed: recv says so
