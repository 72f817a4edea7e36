"""CAN codec: round trips, reassembly, unwrapping, range checks, fuzzing, virtual bus."""

from __future__ import annotations

import itertools
import math

import can
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_iface.can.codec import (
    ID_ACTUATOR,
    ID_SENSOR_A,
    ID_SENSOR_B,
    ID_SENSOR_C,
    CanCodec,
)
from firmware_iface.errors import EncodeRangeError
from firmware_iface.frames import (
    AckResult,
    ActuatorFrame,
    ArmCommand,
    CommandAck,
    Heartbeat,
    ModeFlags,
    NodeRole,
    NodeState,
    SensorFrame,
    StatusFlags,
)
from firmware_iface.transport import open_can_bus
from firmware_iface.units import ANGLE_MAX_RAD, RATE_MAX_RAD_S, ROTOR_MAX_RAD_S, VOLTAGE_MAX_V


def fl(limit: float) -> st.SearchStrategy[float]:
    return st.floats(-limit, limit, allow_nan=False, allow_infinity=False)


sensor_frames = st.builds(
    SensorFrame,
    st.integers(0, 2**16 - 1),
    st.integers(0, 2**32 - 1),
    fl(ANGLE_MAX_RAD),
    fl(ANGLE_MAX_RAD),
    fl(RATE_MAX_RAD_S),
    fl(RATE_MAX_RAD_S),
    fl(ROTOR_MAX_RAD_S),
    fl(ROTOR_MAX_RAD_S),
    st.integers(0, 255).map(StatusFlags),
)


def close(a: float, b: float, lsb: float) -> bool:
    return abs(a - b) <= lsb / 2 + 1e-9 * max(1.0, abs(a))


@given(sensor_frames)
def test_sensor_round_trip_within_quantization(f: SensorFrame) -> None:
    msgs = CanCodec(1).encode_sensor(f)
    assert [m.arbitration_id for m in msgs] == [ID_SENSOR_A, ID_SENSOR_B, ID_SENSOR_C]
    assert all(len(m.data) == 8 and not m.is_extended_id for m in msgs)
    rx = CanCodec(2)
    out = [rx.decode(m) for m in msgs]
    assert out[:2] == [None, None]
    g = out[2]
    assert isinstance(g, SensorFrame)
    assert (g.seq, g.rig_time_us, g.status) == (f.seq, f.rig_time_us, f.status)
    assert close(f.pitch_rad, g.pitch_rad, 1e-6) and close(f.yaw_rad, g.yaw_rad, 1e-6)
    assert close(f.pitch_rate_rad_s, g.pitch_rate_rad_s, 1e-3)
    assert close(f.yaw_rate_rad_s, g.yaw_rate_rad_s, 1e-3)
    assert close(f.main_rotor_rad_s, g.main_rotor_rad_s, 0.5)
    assert close(f.tail_rotor_rad_s, g.tail_rotor_rad_s, 0.5)


@given(
    st.builds(
        ActuatorFrame,
        st.integers(0, 2**16 - 1),
        st.integers(0, 2**16 - 1),
        fl(VOLTAGE_MAX_V),
        fl(VOLTAGE_MAX_V),
        st.integers(0, 7).map(ModeFlags),
    )
)
def test_actuator_round_trip_within_quantization(f: ActuatorFrame) -> None:
    g = CanCodec(1).decode(CanCodec(2).encode_actuator(f))
    assert isinstance(g, ActuatorFrame)
    assert (g.seq, g.sensor_seq_echo, g.flags) == (f.seq, f.sensor_seq_echo, f.flags)
    assert close(f.u1_v, g.u1_v, 1e-3) and close(f.u2_v, g.u2_v, 1e-3)


@given(
    st.builds(
        Heartbeat,
        st.integers(1, 255),
        st.integers(0, 255),
        st.sampled_from(NodeRole),
        st.sampled_from(NodeState),
        st.booleans(),
        st.integers(0, 255).map(StatusFlags),
    )
)
def test_heartbeat_round_trip_exact(hb: Heartbeat) -> None:
    assert CanCodec(9).decode(CanCodec(1).encode_heartbeat(hb)) == hb


@given(st.builds(ArmCommand, st.booleans(), st.sampled_from([0, 1]), st.integers(0, 255)))
def test_arm_round_trip_exact(cmd: ArmCommand) -> None:
    assert CanCodec(1).decode(CanCodec(2).encode_arm(cmd)) == cmd


@given(
    st.builds(
        CommandAck,
        st.integers(0, 65535),
        st.sampled_from(AckResult),
        st.sampled_from([0, 2]),
        st.integers(0, 255),
    )
)
def test_ack_round_trip_exact(ack: CommandAck) -> None:
    assert CanCodec(2).decode(CanCodec(1).encode_ack(ack)) == ack


@pytest.mark.parametrize(
    "field,value",
    [
        ("pitch_rad", 8.5),
        ("pitch_rate_rad_s", -32.8),
        ("main_rotor_rad_s", 1024.0),
        ("yaw_rad", math.nan),
        ("seq", -1),
    ],
)
def test_sensor_out_of_range_rejected_at_encode(field: str, value: float) -> None:
    base = dict(seq=1, rig_time_us=0, pitch_rad=0.0, yaw_rad=0.0, pitch_rate_rad_s=0.0,
                yaw_rate_rad_s=0.0, main_rotor_rad_s=0.0, tail_rotor_rad_s=0.0,
                status=StatusFlags.NONE)  # fmt: skip
    base[field] = value
    with pytest.raises(EncodeRangeError, match=field):
        CanCodec(1).encode_sensor(SensorFrame(**base))  # type: ignore[arg-type]


def test_actuator_voltage_and_flags_range() -> None:
    with pytest.raises(EncodeRangeError, match="u2_v"):
        CanCodec(1).encode_actuator(ActuatorFrame(0, 0, 0.0, -8.3, ModeFlags.NONE))
    with pytest.raises(EncodeRangeError, match="flags"):
        CanCodec(1).encode_actuator(ActuatorFrame(0, 0, 0.0, 0.0, ModeFlags(16)))


def frames(n: int, start: int = 0) -> list[SensorFrame]:
    return [
        SensorFrame(
            start + i,
            10_000 * (start + i),
            0.001 * i,
            0.0,
            0.0,
            0.0,
            0.5 * i,
            0.0,
            StatusFlags.ARMED,
        )
        for i in range(n)
    ]


def test_reassembly_tolerates_interleaving_and_reports_incomplete() -> None:
    tx, rx = CanCodec(1), CanCodec(2)
    f0, f1, f2 = frames(3)
    a0, b0, c0 = tx.encode_sensor(f0)
    a1, b1, c1 = tx.encode_sensor(f1)
    _a2, b2, c2 = tx.encode_sensor(f2)
    order = [a0, a1, c1, b0, b1, c0, b2, c2]  # f1 completes first; f2 loses its part A
    out = [f for f in (rx.decode(m) for m in order) if f is not None]
    assert out == [f1, f0]
    for m in tx.encode_sensor(frames(5, start=3)[0]):
        rx.decode(m)
    for f in frames(4, start=4):  # push the incomplete f2 out of the pending window
        for m in tx.encode_sensor(f):
            rx.decode(m)
    assert rx.counters.incomplete == 1
    assert rx.counters.frames_ok == 2 + 1 + 4


def test_sequence_and_time_unwrap_across_wrap() -> None:
    tx, rx = CanCodec(1), CanCodec(2)
    out = []
    for seq in range(65_530, 65_545):
        f = SensorFrame(seq, seq * 1_000_000, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, StatusFlags.NONE)
        for m in tx.encode_sensor(f):
            g = rx.decode(m)
            if g is not None:
                out.append(g)
    # the first frame fixes the epoch: its seq and time modulo 2**16 / 2**32
    first = out[0]
    assert first.seq == 65_530 and first.rig_time_us == (65_530 * 1_000_000) % 2**32
    assert [g.seq for g in out] == list(range(65_530, 65_545))
    deltas = {b.rig_time_us - a.rig_time_us for a, b in itertools.pairwise(out)}
    assert deltas == {1_000_000}


def test_wrong_target_and_peer_dropped() -> None:
    rx = CanCodec(1, peer_node=2)
    assert rx.decode(CanCodec(2).encode_arm(ArmCommand(True, 5, 1))) is None
    hb = Heartbeat(3, 1, NodeRole.HOST, NodeState.ACTIVE, True)
    assert rx.decode(CanCodec(3).encode_heartbeat(hb)) is None
    assert rx.counters.wrong_system == 2


def test_bad_frames_counted() -> None:
    rx = CanCodec(1)
    good = CanCodec(2).encode_actuator(ActuatorFrame(1, 1, 0.5, 0.5, ModeFlags.ARMED))
    assert (
        rx.decode(can.Message(arbitration_id=0x7FF, data=b"\x00" * 8, is_extended_id=False)) is None
    )
    assert (
        rx.decode(can.Message(arbitration_id=ID_ACTUATOR, data=good.data[:5], is_extended_id=False))
        is None
    )
    assert (
        rx.decode(
            can.Message(arbitration_id=ID_ACTUATOR, is_remote_frame=True, is_extended_id=False)
        )
        is None
    )
    assert (
        rx.decode(can.Message(arbitration_id=ID_ACTUATOR, data=good.data, is_extended_id=True))
        is None
    )
    # u1 raw = -8192 (bit pattern 0x2000 in 14 bits) is outside ±8.191 V
    raw = bytearray(good.data)
    raw[4] = 0x00
    raw[5] = (raw[5] & 0xC0) | 0x20
    assert (
        rx.decode(can.Message(arbitration_id=ID_ACTUATOR, data=raw, is_extended_id=False)) is None
    )
    c = rx.counters
    assert (c.unknown_id, c.truncated, c.out_of_range) == (3, 1, 1)
    assert rx.decode(good) is not None


@settings(max_examples=300)
@given(
    st.integers(0, 0x7FF),
    st.binary(min_size=0, max_size=8),
)
def test_random_frames_never_raise(arb_id: int, data: bytes) -> None:
    rx = CanCodec(1)
    out = rx.decode(can.Message(arbitration_id=arb_id, data=data, is_extended_id=False))
    assert out is None or rx.counters.frames_ok == 1


def test_sensor_parts_with_random_data_never_raise() -> None:
    import random

    rnd = random.Random(7)
    rx = CanCodec(1)
    for _ in range(2000):
        fid = rnd.choice([ID_SENSOR_A, ID_SENSOR_B, ID_SENSOR_C])
        rx.decode(can.Message(arbitration_id=fid, data=rnd.randbytes(8), is_extended_id=False))
    c = rx.counters
    assert c.frames_ok + c.out_of_range + c.incomplete > 0


def test_virtual_bus_in_process_round_trip() -> None:
    """python-can's virtual bus: two endpoints on one channel in this process."""
    rig_bus = open_can_bus("can:virtual:test_wire_can_rt")
    host_bus = open_can_bus("virtual", "test_wire_can_rt")
    try:
        rig, host = CanCodec(1, peer_node=2), CanCodec(2, peer_node=1)
        f = frames(1, start=77)[0]
        for m in rig.encode_sensor(f):
            rig_bus.send(m)
        got = []
        while (m := host_bus.recv(1.0)) is not None:
            g = host.decode(m)
            if g is not None:
                got.append(g)
                break
        assert got == [f]
        host_bus.send(host.encode_actuator(ActuatorFrame(0, 77, 1.0, -1.0, ModeFlags.ARMED)))
        m = rig_bus.recv(1.0)
        assert m is not None
        assert rig.decode(m) == ActuatorFrame(0, 77, 1.0, -1.0, ModeFlags.ARMED)
    finally:
        rig_bus.shutdown()
        host_bus.shutdown()
