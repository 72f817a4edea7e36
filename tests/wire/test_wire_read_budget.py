"""The byte side of the read budget (64 KiB per cycle): large datagrams from the locked
rig's own address, over real UDP loopback. Each 20 KB datagram carries one genuine sensor
frame and filler; a cycle decodes datagrams until 64 KiB are spent (the fourth crosses it)
and drops the rest of the queue unread (budget_dropped); the next cycle starts afresh."""

from __future__ import annotations

import socket

from firmware_iface.frames import SensorFrame
from firmware_iface.link import ReadBudget, open_link
from firmware_iface.mavlink.codec import MavlinkCodec
from support.net import lock_as_rig, udp_drops

SIZE = 20_000


def test_the_byte_budget_bounds_a_cycle_of_large_datagrams():
    host = open_link("mavlink:udpin:127.0.0.1:0", "host")
    port = host.endpoint.local_address[1]
    rig = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rig.bind(("127.0.0.1", 0))
    codec = MavlinkCodec(1, 1)
    try:
        lock_as_rig(host, rig, codec)

        def big(seq: int) -> bytes:
            frame = codec.encode_sensor(SensorFrame(seq, (seq + 1) * 10_000, 0.1, 0.2, 0, 0, 0, 0, 1))
            return frame + b"\x00" * (SIZE - len(frame))  # filler: no start marker

        drops0 = udp_drops(port)
        for seq in range(6):  # 120 KB queued (loopback: queued when sendto returns)
            rig.sendto(big(seq), ("127.0.0.1", port))
        assert udp_drops(port) == drops0  # the kernel kept them all
        host.begin_cycle()
        got = [f.seq for f in host.recv(0.0) if isinstance(f, SensorFrame)]
        # 20 000 B each against 65 536 B: the fourth crosses the budget, the rest is dropped
        assert got == [0, 1, 2, 3], got
        assert host.counters.budget_dropped == 2
        # a new cycle, a new budget
        for seq in (6, 7):
            rig.sendto(big(seq), ("127.0.0.1", port))
        host.begin_cycle()
        assert [f.seq for f in host.recv(0.0) if isinstance(f, SensorFrame)] == [6, 7]
        assert host.counters.budget_dropped == 2
    finally:
        host.close()
        rig.close()


def test_a_smaller_byte_budget_is_honoured():
    host = open_link("mavlink:udpin:127.0.0.1:0", "host", budget=ReadBudget(bytes=SIZE + 1))
    port = host.endpoint.local_address[1]
    rig = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rig.bind(("127.0.0.1", 0))
    codec = MavlinkCodec(1, 1)
    try:
        lock_as_rig(host, rig, codec)
        for seq in range(3):
            f = codec.encode_sensor(SensorFrame(seq, (seq + 1) * 10_000, 0, 0, 0, 0, 0, 0, 1))
            rig.sendto(f + b"\x00" * (SIZE - len(f)), ("127.0.0.1", port))
        host.begin_cycle()
        assert [f.seq for f in host.recv(0.0) if isinstance(f, SensorFrame)] == [0, 1]
        assert host.counters.budget_dropped == 1
    finally:
        host.close()
        rig.close()
