"""MAVLink codec: round trips, byte equality with pymavlink, range checks, fuzzing."""

from __future__ import annotations

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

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
from firmware_iface.mavlink.codec import MAV, MavlinkCodec
from firmware_iface.units import ANGLE_MAX_RAD, RATE_MAX_RAD_S, ROTOR_MAX_RAD_S, VOLTAGE_MAX_V

RIG, HOST = 1, 255


def fl(limit: float) -> st.SearchStrategy[float]:
    return st.floats(-limit, limit, allow_nan=False, allow_infinity=False)


u32 = st.integers(0, 2**32 - 1)
sensor_frames = st.builds(
    SensorFrame,
    u32,
    st.integers(0, 2**64 - 1),
    fl(ANGLE_MAX_RAD),
    fl(ANGLE_MAX_RAD),
    fl(RATE_MAX_RAD_S),
    fl(RATE_MAX_RAD_S),
    fl(ROTOR_MAX_RAD_S),
    fl(ROTOR_MAX_RAD_S),
    st.integers(0, 255).map(StatusFlags),
)
actuator_frames = st.builds(
    ActuatorFrame, u32, u32, fl(VOLTAGE_MAX_V), fl(VOLTAGE_MAX_V), st.integers(0, 7).map(ModeFlags)
)
heartbeats = st.builds(
    Heartbeat,
    st.integers(1, 255),
    st.integers(0, 255),
    st.sampled_from(NodeRole),
    st.sampled_from(NodeState),
    st.booleans(),
    st.integers(0, 255).map(StatusFlags),
)
arms = st.builds(ArmCommand, st.booleans(), st.sampled_from([0, RIG]), st.integers(0, 255))
acks = st.builds(
    CommandAck,
    st.integers(0, 65535),
    st.sampled_from(AckResult),
    st.sampled_from([0, HOST]),
    st.integers(0, 255),
)


def pair() -> tuple[MavlinkCodec, MavlinkCodec]:
    """(rig codec, host codec) that accept each other."""
    return (
        MavlinkCodec(RIG, 1, peer_system=HOST),
        MavlinkCodec(HOST, 190, peer_system=RIG),
    )


def close(a: float, b: float, lsb: float) -> bool:
    return abs(a - b) <= lsb / 2 + 1e-12 * max(1.0, abs(a))


@given(sensor_frames)
def test_sensor_round_trip_within_quantization(f: SensorFrame) -> None:
    rig, host = pair()
    (g,) = host.decode(rig.encode_sensor(f))
    assert (g.seq, g.rig_time_us, g.status) == (f.seq, f.rig_time_us, f.status)
    for a, b, lsb in (
        (f.pitch_rad, g.pitch_rad, 1e-6),
        (f.yaw_rad, g.yaw_rad, 1e-6),
        (f.pitch_rate_rad_s, g.pitch_rate_rad_s, 1e-6),
        (f.yaw_rate_rad_s, g.yaw_rate_rad_s, 1e-6),
        (f.main_rotor_rad_s, g.main_rotor_rad_s, 1e-3),
        (f.tail_rotor_rad_s, g.tail_rotor_rad_s, 1e-3),
    ):
        assert close(a, b, lsb)
    # encoding the decoded frame again gives the same bytes (quantization is idempotent)
    rig2, _ = pair()
    rig3, _ = pair()
    assert rig2.encode_sensor(g) == rig3.encode_sensor(f)
    assert host.counters.frames_ok == 1


@given(actuator_frames)
def test_actuator_round_trip_within_quantization(f: ActuatorFrame) -> None:
    rig, host = pair()
    (g,) = rig.decode(host.encode_actuator(f))
    assert (g.seq, g.sensor_seq_echo, g.flags) == (f.seq, f.sensor_seq_echo, f.flags)
    assert close(f.u1_v, g.u1_v, 1e-3) and close(f.u2_v, g.u2_v, 1e-3)


@given(heartbeats)
def test_heartbeat_round_trip_exact(hb: Heartbeat) -> None:
    rig = MavlinkCodec(RIG, 1)
    assert MavlinkCodec(HOST).decode(rig.encode_heartbeat(hb)) == [hb]


@given(arms)
def test_arm_round_trip_exact(cmd: ArmCommand) -> None:
    _, host = pair()
    rig = MavlinkCodec(RIG, 1, peer_system=HOST)
    assert rig.decode(host.encode_arm(cmd)) == [cmd]


@given(acks)
def test_ack_round_trip_exact(ack: CommandAck) -> None:
    rig, host = pair()
    assert host.decode(rig.encode_ack(ack)) == [ack]


@pytest.mark.parametrize(
    "field,value",
    [
        ("pitch_rad", ANGLE_MAX_RAD + 1e-6),
        ("yaw_rad", -ANGLE_MAX_RAD - 1e-6),
        ("pitch_rate_rad_s", 33.0),
        ("tail_rotor_rad_s", -1024.0),
        ("pitch_rad", math.nan),
        ("yaw_rate_rad_s", math.inf),
        ("seq", -1),
        ("seq", 2**32),
        ("rig_time_us", -5),
    ],
)
def test_sensor_out_of_range_rejected_at_encode(field: str, value: float) -> None:
    base = dict(seq=1, rig_time_us=0, pitch_rad=0.0, yaw_rad=0.0, pitch_rate_rad_s=0.0,
                yaw_rate_rad_s=0.0, main_rotor_rad_s=0.0, tail_rotor_rad_s=0.0,
                status=StatusFlags.NONE)  # fmt: skip
    base[field] = value
    with pytest.raises(EncodeRangeError, match=field):
        MavlinkCodec(RIG).encode_sensor(SensorFrame(**base))  # type: ignore[arg-type]


@pytest.mark.parametrize("u1", [8.2, -8.2, math.nan, -math.inf])
def test_actuator_out_of_range_rejected_at_encode(u1: float) -> None:
    with pytest.raises(EncodeRangeError, match="u1_v"):
        MavlinkCodec(HOST).encode_actuator(ActuatorFrame(0, 0, u1, 0.0, ModeFlags.NONE))


def test_encoding_equals_pymavlink_pack_byte_for_byte() -> None:
    """pymavlink's own generated ``pack`` is an independent encoder of the same dialect."""
    mav = MAV.MAVLink(None, RIG, 1)
    codec = MavlinkCodec(RIG, 1, target_system=RIG, target_component=1)
    for seq in range(3):
        mav.seq = seq
        ours = codec.encode_sensor(
            SensorFrame(
                seq,
                10_000 * seq,
                0.25,
                -0.5,
                1.5,
                -2.0,
                300.0,
                -120.5,
                StatusFlags.ARMED | StatusFlags.SATURATED,
            )
        )
        theirs = MAV.MAVLink_trms_sensor_message(
            seq, 10_000 * seq, 250_000, -500_000, 1_500_000, -2_000_000, 300_000, -120_500, 9
        ).pack(mav)
        assert ours == theirs
    mav.seq = 3
    ours = codec.encode_actuator(ActuatorFrame(7, 2, 1.25, -2.5, ModeFlags.ARMED))
    theirs = MAV.MAVLink_trms_actuator_message(RIG, 1, 7, 2, 1250, -2500, 1).pack(mav)
    assert ours == theirs


def test_pymavlink_parser_reads_our_frames() -> None:
    rig, _ = pair()
    f = SensorFrame(42, 123, 0.1, 0.2, 0.3, 0.4, 5.0, 6.0, StatusFlags.ARMED)
    msgs = MAV.MAVLink(None, HOST, 190).parse_buffer(rig.encode_sensor(f))
    assert msgs is not None and len(msgs) == 1
    m = msgs[0]
    assert (m.get_type(), m.seq, m.pitch, m.yaw_rate, m.main_rotor) == (
        "TRMS_SENSOR",
        42,
        100_000,
        400_000,
        5_000,
    )


def test_zero_payload_is_trimmed_and_decodes() -> None:
    """MAVLink 2 strips trailing zero bytes; an all-zero sensor frame keeps 1 byte."""
    rig, host = pair()
    zero = SensorFrame(0, 0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, StatusFlags.NONE)
    data = rig.encode_sensor(zero)
    assert data[1] == 1 and len(data) == 10 + 1 + 2
    assert host.decode(data) == [zero]


def test_standard_messages_pass_through_as_pymavlink_objects() -> None:
    rig, host = pair()
    text = MAV.MAVLink_statustext_message(MAV.MAV_SEVERITY_INFO, b"rig ready", 0, 0)
    (m,) = host.decode(rig.encode_message(text))
    assert m.get_type() == "STATUSTEXT" and m.text == "rig ready"
    assert m.get_srcSystem() == RIG
    ps = MAV.MAVLink_param_set_message(RIG, 1, b"KP_PITCH", 1.5, MAV.MAV_PARAM_TYPE_REAL32)
    (p,) = rig.decode(host.encode_message(ps))
    assert p.param_id == "KP_PITCH" and p.param_value == 1.5


def sample_stream(n: int = 5) -> tuple[list[bytes], list[SensorFrame]]:
    rig, _ = pair()
    frames = [
        SensorFrame(i, 1000 * i, 0.01 * i, -0.02 * i, 0.0, 0.1, 10.0 * i, -3.0, StatusFlags.ARMED)
        for i in range(n)
    ]
    datas = [rig.encode_sensor(f) for f in frames]
    # the frames as the wire quantizes them (what a decoder must return)
    _, host = pair()
    wire_frames = host.decode(b"".join(datas))
    assert len(wire_frames) == n
    return datas, wire_frames


def test_frame_after_truncated_one_survives() -> None:
    datas, frames = sample_stream(3)
    _, host = pair()
    buf = datas[0][:-5] + datas[1] + datas[2]
    assert host.decode(buf) == frames[1:]
    assert host.counters.frames_ok == 2
    assert host.counters.dropped >= 1


def test_truncated_tail_counted() -> None:
    datas, frames = sample_stream(2)
    _, host = pair()
    assert host.decode(datas[0] + datas[1][:20]) == frames[:1]
    assert host.counters.truncated == 1


def test_bad_crc_counted_and_next_frame_survives() -> None:
    datas, frames = sample_stream(2)
    bad = bytearray(datas[0])
    bad[-1] ^= 0xFF
    _, host = pair()
    assert host.decode(bytes(bad) + datas[1]) == frames[1:]
    assert host.counters.bad_crc >= 1


def test_unknown_id_counted() -> None:
    # a syntactically valid MAVLink 2 frame with message id 0xABCDEF (not in the dialect)
    hdr = bytes([0xFD, 2, 0, 0, 0, RIG, 1, 0xEF, 0xCD, 0xAB])
    frame = hdr + b"\x01\x02" + b"\x00\x00"
    datas, frames = sample_stream(1)
    _, host = pair()
    assert host.decode(frame + datas[0]) == frames
    assert host.counters.unknown_id == 1


def test_wrong_source_system_dropped() -> None:
    other = MavlinkCodec(7, 1)
    _, host = pair()
    f = SensorFrame(1, 0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, StatusFlags.NONE)
    assert host.decode(other.encode_sensor(f)) == []
    assert host.counters.wrong_system == 1


def test_actuator_for_another_rig_dropped() -> None:
    host = MavlinkCodec(HOST, 190, target_system=9)
    rig = MavlinkCodec(RIG, 1)
    assert rig.decode(host.encode_actuator(ActuatorFrame(0, 0, 1.0, 1.0, ModeFlags.ARMED))) == []
    assert rig.counters.wrong_system == 1
    assert rig.decode(host.encode_arm(ArmCommand(True, 9, 1))) == []
    assert rig.counters.wrong_system == 2


def test_out_of_range_wire_value_counted_on_decode() -> None:
    mav = MAV.MAVLink(None, RIG, 1)
    raw = MAV.MAVLink_trms_sensor_message(1, 0, 9_000_000, 0, 0, 0, 0, 0, 0).pack(mav)
    _, host = pair()
    assert host.decode(raw) == []
    assert host.counters.out_of_range == 1


def test_mavlink1_frames_are_skipped_not_decoded() -> None:
    mav = MAV.MAVLink(None, RIG, 1)
    v1 = MAV.MAVLink_heartbeat_message(0, 0, 0, 0, 0, 3).pack(mav, force_mavlink1=True)
    datas, frames = sample_stream(1)
    _, host = pair()
    assert host.decode(v1 + datas[0]) == frames
    assert host.counters.garbage_bytes >= len(v1) - 2


def test_stream_feed_reassembles_across_chunks() -> None:
    datas, frames = sample_stream(5)
    blob = b"".join(datas)
    _, host = pair()
    out = []
    for i in range(0, len(blob), 7):
        out += host.feed(blob[i : i + 7])
    assert out == frames
    assert host.counters.truncated == 0 and host.counters.bad_crc == 0


@settings(max_examples=300)
@given(st.binary(max_size=600))
def test_random_bytes_never_raise(data: bytes) -> None:
    _, host = pair()
    out = host.decode(data)
    out += host.feed(data)
    assert all(isinstance(f, object) for f in out)
    c = host.counters
    assert c.frames_ok == len(out)


@settings(max_examples=300)
@given(st.data())
def test_bit_flips_never_raise_and_are_never_silent(data: st.DataObject) -> None:
    """Any single bit flip is dropped (CRC) or, for header bits that move the frame, counted;
    it never yields a frame that differs from the original."""
    datas, frames = sample_stream(2)
    buf = bytearray(datas[0] + datas[1])
    bit = data.draw(st.integers(0, len(datas[0]) * 8 - 1))
    buf[bit >> 3] ^= 1 << (bit & 7)
    _, host = pair()
    out = host.decode(bytes(buf))
    assert out == frames[1:] or out == frames  # the flipped frame is never returned altered
    assert frames[1] in out
    if out == frames[1:]:
        assert host.counters.dropped + host.counters.garbage_bytes > 0


def test_fuzz_mixture_counts_everything() -> None:
    """Garbage, truncations and corruptions between good frames: every good frame survives."""
    import random

    rnd = random.Random(1234)
    datas, frames = sample_stream(50)
    buf = bytearray()
    for d in datas:
        choice = rnd.random()
        if choice < 0.3:
            buf += rnd.randbytes(rnd.randint(1, 40)).replace(b"\xfd", b"\x00")
        elif choice < 0.5:
            junk = bytearray(d)
            junk[rnd.randrange(len(junk))] ^= 0x55
            buf += junk[: rnd.randint(3, len(junk))]
        buf += d
    _, host = pair()
    assert host.decode(bytes(buf)) == frames


def test_stream_frame_after_truncated_one_survives() -> None:
    """On a stream, a cut frame is disproved by its CRC once enough bytes arrived; every
    later frame is decoded, none is lost."""
    datas, frames = sample_stream(6)
    _, host = pair()
    out = host.feed(datas[0][:-7] + datas[1])
    for d in datas[2:]:
        out += host.feed(d)
    assert out == frames[1:]
    assert host.counters.bad_crc >= 1
