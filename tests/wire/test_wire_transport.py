"""Transports over real sockets, a real pty and python-can; link URL parsing; units."""

from __future__ import annotations

import os
import socket
import tty

import pytest
from hypothesis import given
from hypothesis import strategies as st

from firmware_iface.errors import LinkUrlError, NoPeerError, TransportError
from firmware_iface.frames import ActuatorFrame, ModeFlags, SensorFrame, StatusFlags
from firmware_iface.mavlink.codec import MavlinkCodec
from firmware_iface.transport import (
    LinkUrl,
    SerialEndpoint,
    TcpClientEndpoint,
    TcpServerEndpoint,
    UdpInEndpoint,
    UdpOutEndpoint,
    open_can_bus,
    open_endpoint,
    parse_link_url,
)
from firmware_iface.units import CAN_ROTOR, MAV_ANGLE, unwrap

SENSOR = SensorFrame(3, 30, 0.1, 0.2, 0.3, 0.4, 5.0, 6.0, StatusFlags.ARMED)


# ------------------------------------------------------------------ URLs
@pytest.mark.parametrize(
    "url,expected",
    [
        ("mavlink:udpin:127.0.0.1:14560", LinkUrl("mavlink", "udpin", "127.0.0.1", 14560)),
        ("mavlink:udpout:localhost:14550", LinkUrl("mavlink", "udpout", "localhost", 14550)),
        ("mavlink:tcp:127.0.0.1:5760", LinkUrl("mavlink", "tcp", "127.0.0.1", 5760)),
        ("mavlink:tcpin:[::1]:5760", LinkUrl("mavlink", "tcpin", "::1", 5760)),
        ("mavlink:serial:/dev/ttyUSB0:921600",
         LinkUrl("mavlink", "serial", device="/dev/ttyUSB0", baudrate=921600)),
        ("mavlink:serial:/dev/pts/4",
         LinkUrl("mavlink", "serial", device="/dev/pts/4", baudrate=921600)),
        ("can:virtual:trms", LinkUrl("can", "virtual", device="trms")),
        ("can:slcan:/dev/pts/7", LinkUrl("can", "slcan", device="/dev/pts/7")),
        ("can:socketcan:can0@500000", LinkUrl("can", "socketcan", device="can0", baudrate=500000)),
    ],
)  # fmt: skip
def test_parse_link_url(url: str, expected: LinkUrl) -> None:
    u = parse_link_url(url)
    assert u == expected
    assert parse_link_url(str(u)) == u


@pytest.mark.parametrize(
    "url,match",
    [
        ("udp:127.0.0.1:1", "protocol"),
        ("mavlink:udp:127.0.0.1:1", "unknown MAVLink transport"),
        ("mavlink:udpin:127.0.0.1:x", "not a number"),
        ("mavlink:udpin:127.0.0.1:70000", "not in 0..65535"),
        ("mavlink:udpout:127.0.0.1:0", "port 0"),
        ("mavlink:udpin:14560", "HOST:PORT"),
        ("mavlink", "expected"),
        ("can:virtual:", "missing address"),
        ("can:bad-name:x", "interface name"),
    ],
)
def test_bad_link_urls_give_one_line_errors(url: str, match: str) -> None:
    with pytest.raises(LinkUrlError, match=match) as info:
        parse_link_url(url)
    assert "\n" not in str(info.value)


# ------------------------------------------------------------------ UDP
def test_udpin_cannot_send_before_hearing_a_peer() -> None:
    with UdpInEndpoint("127.0.0.1", 0) as ep:
        with pytest.raises(NoPeerError):
            ep.send(b"x")
    with UdpInEndpoint("127.0.0.1", 0, drop_without_peer=True) as ep:
        ep.send(b"x")
        assert ep.dropped_no_peer == 1


def test_udp_udpin_udpout_exchange_frames() -> None:
    rig_codec, host_codec = MavlinkCodec(1, peer_system=255), MavlinkCodec(255, peer_system=1)
    with UdpInEndpoint("127.0.0.1", 0) as host:
        port = host.local_address[1]
        with open_endpoint(f"mavlink:udpout:127.0.0.1:{port}") as rig:
            assert not rig.is_stream
            rig.send(rig_codec.encode_sensor(SENSOR) + rig_codec.encode_sensor(SENSOR))
            got = host_codec.decode(host.recv(2.0))
            assert len(got) == 2 and got[0].seq == 3
            host.send(host_codec.encode_actuator(ActuatorFrame(0, 3, 1.0, 2.0, ModeFlags.ARMED)))
            (a,) = rig_codec.decode(rig.recv(2.0))
            assert a.sensor_seq_echo == 3 and a.u2_v == 2.0
            assert host.recv(0.0) == b""
    # closed endpoints: close() is idempotent, use raises a WireError
    rig.close()
    with pytest.raises(TransportError):
        rig.send(b"x")


def test_udpout_without_listener_counts_errors_and_never_raises() -> None:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()  # nobody listens there now
    with UdpOutEndpoint("127.0.0.1", port) as ep:
        for _ in range(3):
            ep.send(b"hello")
            assert ep.recv(0.05) == b""
        assert ep.peer_unreachable >= 1


# ------------------------------------------------------------------ TCP
def test_tcp_stream_with_feed() -> None:
    rig_codec, host_codec = MavlinkCodec(1), MavlinkCodec(255)
    with TcpServerEndpoint("127.0.0.1", 0) as server:
        port = server.local_address[1]
        assert server.is_stream
        with pytest.raises(NoPeerError):
            server.send(b"x")
        with TcpClientEndpoint("127.0.0.1", port) as client:
            assert server.accept(2.0)
            blob = b"".join(rig_codec.encode_sensor(SENSOR) for _ in range(20))
            client.send(blob[:33])
            client.send(blob[33:])
            got: list[object] = []
            while len(got) < 20:
                chunk = server.recv(2.0)
                assert chunk
                got += host_codec.feed(chunk)
            assert all(g == SENSOR for g in got)
        # the peer left: recv returns b"" and the server waits for the next one
        assert server.recv(1.0) == b""
        assert not server.connected


def test_tcp_client_refused_gives_clear_error() -> None:
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    with pytest.raises(TransportError, match="cannot connect"):
        TcpClientEndpoint("127.0.0.1", port, connect_timeout_s=1.0)


# ------------------------------------------------------------------ serial over a pty
def test_serial_over_pty_pair() -> None:
    master, slave = os.openpty()
    tty.setraw(master)
    path = os.ttyname(slave)
    codec = MavlinkCodec(255)
    try:
        with SerialEndpoint(path, 115200) as ep:
            assert ep.is_stream
            data = MavlinkCodec(1).encode_sensor(SENSOR)
            os.write(master, data[:10])
            os.write(master, data[10:])
            got: list[object] = []
            while not got:
                chunk = ep.recv(2.0)
                assert chunk
                got += codec.feed(chunk)
            assert got == [SENSOR]
            ep.send(b"\x01\x02\x03")
            assert os.read(master, 3) == b"\x01\x02\x03"
            assert ep.recv(0.0) == b""
    finally:
        os.close(master)
        os.close(slave)


def test_serial_missing_device_gives_clear_error() -> None:
    with pytest.raises(TransportError, match="cannot open"):
        SerialEndpoint("/dev/does-not-exist-trms")


# ------------------------------------------------------------------ CAN buses
def test_unknown_can_interface_rejected() -> None:
    """A bad URL (exit 2 in every command), not an unreachable bus (exit 3)."""
    with pytest.raises(LinkUrlError, match="unknown to python-can"):
        open_can_bus("nosuchbus", "x")


def _socketcan_channel() -> str | None:
    for name in ("vcan0", "can0"):
        if os.path.exists(f"/sys/class/net/{name}"):
            return name
    return None


@pytest.mark.socketcan
@pytest.mark.skipif(_socketcan_channel() is None, reason="no can0/vcan0 on this machine")
def test_socketcan_round_trip() -> None:  # pragma: no cover - needs kernel SocketCAN
    from firmware_iface.can.codec import CanCodec

    ch = _socketcan_channel()
    a = open_can_bus("socketcan", ch, receive_own_messages=False)
    b = open_can_bus("socketcan", ch)
    try:
        tx, rx = CanCodec(1), CanCodec(2)
        for m in tx.encode_sensor(SENSOR):
            a.send(m)
        got = None
        while got is None:
            m = b.recv(2.0)
            assert m is not None
            got = rx.decode(m)
        assert got.seq == SENSOR.seq
    finally:
        a.shutdown()
        b.shutdown()


# ------------------------------------------------------------------ units
@given(st.integers(0, 2**40), st.integers(-30000, 30000))
def test_unwrap_recovers_running_counter(last: int, delta: int) -> None:
    value = last + delta
    if value < 0:
        return
    assert unwrap(last, value % 2**16, 16) == value


def test_scales_quantize_and_check_range() -> None:
    assert MAV_ANGLE.to_counts(0.1234564) == 123456
    assert MAV_ANGLE.from_counts(123456) == 0.123456
    assert CAN_ROTOR.to_counts(-1023.5) == -2047
    assert CAN_ROTOR.lsb == 0.5
    assert not CAN_ROTOR.counts_in_range(-2048)
