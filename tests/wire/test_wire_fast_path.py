"""The MAVLink link's datagram fast path gives what the general path gives.

``MavlinkLink.recv`` has two implementations: one function for datagram links without
fault filters or traffic log (every lockstep step goes through it) and the general one
(filters, logs, byte streams). Here two host links get the very same datagrams on real
127.0.0.1 sockets: one plain (the fast path), one with a pass-through receive filter
(which makes it take the general path and changes nothing else). Every ``recv`` must
return the same frames, and every counter (link, sequence, codec) must agree, through
the peer lock, in-order frames, duplicates, stale and far-off frames, a resynchronised
stream, strangers with and without the rig's ids, garbage and a flood beyond the read
budget.
"""

from __future__ import annotations

import socket
import time
from typing import Any

from firmware_iface.frames import Heartbeat, NodeRole, NodeState, SensorFrame, StatusFlags
from firmware_iface.link import ReadBudget, open_link
from firmware_iface.mavlink.codec import MavlinkCodec


class PassThrough:
    """A receive filter that passes every datagram at once (forces the general path)."""

    def apply(self, item: Any, now: float) -> list[Any]:
        return [item]

    def due(self, now: float) -> list[Any]:
        return []


def _sensor(codec: MavlinkCodec, seq: int, t_us: int) -> bytes:
    return codec.encode_sensor(
        SensorFrame(seq, t_us, 0.1, 0.2, 0.0, 0.0, 1.0, 1.0, StatusFlags.ARMED)
    )


def test_fast_path_equals_general_path():
    budget = ReadBudget(frames=8, bytes=4096, drain=64)
    fast = open_link("mavlink:udpin:127.0.0.1:0", budget=budget)
    general = open_link("mavlink:udpin:127.0.0.1:0", budget=budget, rx_filter=PassThrough())
    assert fast._plain and not general._plain  # the two paths under test
    ports = [fast.endpoint.local_address[1], general.endpoint.local_address[1]]
    rig = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rig.bind(("127.0.0.1", 0))
    stranger = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    stranger.bind(("127.0.0.1", 0))
    rig_codec = MavlinkCodec(1, 1)  # the rig's ids
    other_codec = MavlinkCodec(7, 1)  # nobody's

    def both(sock: socket.socket, data: bytes) -> None:
        for port in ports:
            sock.sendto(data, ("127.0.0.1", port))

    def compare() -> list[Any]:
        time.sleep(0.02)  # loopback delivery of what was just sent
        got_fast, got_general = fast.recv(0.0), general.recv(0.0)
        assert got_fast == got_general
        assert fast.all_counters() == general.all_counters()
        assert fast.codec_counters() == general.codec_counters()
        return got_fast

    try:
        # before any lock: a stranger's sensor frame is not the peer
        both(stranger, _sensor(other_codec, 5, 50_000))
        assert compare() == []
        # the rig's heartbeat locks both
        both(rig, rig_codec.encode_heartbeat(Heartbeat(1, 1, NodeRole.RIG, NodeState.STANDBY, False)))
        assert len(compare()) == 1 and fast.peer is not None
        # in order, a duplicate, a stale one, a far jump, then in order again
        for seq, t in ((1, 10_000), (2, 20_000), (2, 20_000), (1, 10_000), (10**6, 10**9), (3, 30_000)):
            both(rig, _sensor(rig_codec, seq, t))
        assert [f.seq for f in compare()] == [1, 2, 3]
        # a restarted rig: a new stream, confirmed by its own frames
        for seq in range(100, 104):
            both(rig, _sensor(rig_codec, seq, 5_000 + seq))
        compare()
        assert fast.seq_counters.resyncs == 1
        # strangers on the locked port: with the rig's ids (a conflict), without, garbage
        both(stranger, _sensor(rig_codec, 104, 6_000))
        both(stranger, _sensor(other_codec, 104, 6_000))
        both(stranger, b"\x00garbage")
        both(rig, _sensor(rig_codec, 104, 5_300))
        assert [f.seq for f in compare()] == [104]
        assert fast.counters.peer_conflicts == 1 and fast.counters.not_peer >= 2
        # garbage from the peer itself, then a flood beyond the read budget
        both(rig, b"\xfd\x01garbage")
        for k in range(40):
            both(rig, _sensor(rig_codec, 105 + k, 5_400 + 100 * k))
        compare()
        assert fast.counters.budget_dropped > 0
        compare()  # what is left after the drain
    finally:
        for s in (rig, stranger):
            s.close()
        fast.close()
        general.close()
