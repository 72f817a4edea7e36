"""Loopback network helpers of the tests (this network namespace only)."""

from __future__ import annotations

import socket

from firmware_iface.frames import Heartbeat, NodeRole, NodeState
from firmware_iface.mavlink.codec import MavlinkCodec


def udp_drops(port: int) -> int:
    """The kernel's drop count (socket buffer full) of every UDP socket bound to
    ``127.0.0.1:port`` (``/proc/net/udp``, this network namespace)."""
    total = 0
    with open("/proc/net/udp") as f:
        next(f)
        for line in f:
            cols = line.split()
            if int(cols[1].rsplit(":", 1)[1], 16) == port:
                total += int(cols[-1])
    return total


def lock_as_rig(link, rig: socket.socket, codec: MavlinkCodec, timeout_s: float = 0.5) -> None:
    """Make ``rig`` (a bound UDP socket) the locked peer of the host ``link`` (a udpin
    MAVLink link): one rig heartbeat from it, received by the link."""
    port = link.endpoint.local_address[1]
    rig.sendto(codec.encode_heartbeat(Heartbeat(1, 1, NodeRole.RIG, NodeState.ACTIVE, False)),
               ("127.0.0.1", port))  # fmt: skip
    link.recv(timeout_s)
    assert link.peer is not None, "the link did not lock to the rig's heartbeat"
