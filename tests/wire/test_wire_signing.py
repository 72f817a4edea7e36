"""MAVLink 2 signing: signed traffic accepted; unsigned, wrong-key, replayed refused."""

from __future__ import annotations

from pathlib import Path

import pytest

from firmware_iface.errors import SigningKeyError
from firmware_iface.frames import SensorFrame, StatusFlags
from firmware_iface.mavlink.codec import MAV, MavlinkCodec
from firmware_iface.mavlink.signing import (
    SIGNING_EPOCH_UNIX_S,
    SigningConfig,
    load_key,
    write_key,
)

KEY = bytes(range(32))
OTHER_KEY = bytes(range(1, 33))
T0 = SIGNING_EPOCH_UNIX_S + 10 * 365 * 86400.0  # a fixed wall clock, injected


class Clock:
    def __init__(self, t: float = T0) -> None:
        self.t = t

    def __call__(self) -> float:
        return self.t


def frame(i: int) -> SensorFrame:
    return SensorFrame(i, 10 * i, 0.001 * i, 0.0, 0.0, 0.0, 0.0, 0.0, StatusFlags.ARMED)


def codec(key: bytes | None, clock: Clock, sysid: int = 1) -> MavlinkCodec:
    signing = SigningConfig(key) if key is not None else None
    return MavlinkCodec(sysid, 1, signing=signing, clock_unix_s=clock)


def test_signed_frames_accepted_and_flagged() -> None:
    clock = Clock()
    tx, rx = codec(KEY, clock), codec(KEY, clock, sysid=2)
    data = tx.encode_sensor(frame(1))
    assert data[2] & 1 and len(data) == 10 + data[1] + 2 + 13
    assert rx.decode(data) == [frame(1)]
    assert rx.counters.frames_ok == 1


def test_unsigned_refused_when_signing_on() -> None:
    clock = Clock()
    rx = codec(KEY, clock, sysid=2)
    assert rx.decode(codec(None, clock).encode_sensor(frame(1))) == []
    assert rx.counters.unsigned_refused == 1


def test_wrong_key_refused() -> None:
    clock = Clock()
    rx = codec(KEY, clock, sysid=2)
    assert rx.decode(codec(OTHER_KEY, clock).encode_sensor(frame(1))) == []
    assert rx.counters.bad_signature == 1


def test_replayed_frame_refused() -> None:
    clock = Clock()
    tx, rx = codec(KEY, clock), codec(KEY, clock, sysid=2)
    first = tx.encode_sensor(frame(1))
    second = tx.encode_sensor(frame(2))
    assert rx.decode(first + second) == [frame(1), frame(2)]
    assert rx.decode(first) == []
    assert rx.counters.replayed == 1


def test_stale_new_stream_refused() -> None:
    """A stream first heard with a timestamp over a minute old is a replay."""
    old, now = Clock(T0 - 120.0), Clock(T0)
    rx = codec(KEY, now, sysid=2)
    assert rx.decode(codec(KEY, old).encode_sensor(frame(1))) == []
    assert rx.counters.replayed == 1


def test_unsigned_accepted_when_allowed() -> None:
    rx = MavlinkCodec(2, signing=SigningConfig(KEY, allow_unsigned=True), clock_unix_s=Clock())
    assert rx.decode(MavlinkCodec(1).encode_sensor(frame(3))) == [frame(3)]


def test_interoperates_with_pymavlink_signing() -> None:
    """pymavlink's signer and verifier are an independent implementation."""
    clock = Clock()
    mav = MAV.MAVLink(None, 1, 1)
    mav.signing.secret_key = KEY
    mav.signing.sign_outgoing = True
    mav.signing.timestamp = 1000
    theirs = MAV.MAVLink_trms_sensor_message(5, 50, 5000, 0, 0, 0, 0, 0, 1).pack(mav)
    rx = codec(KEY, Clock(SIGNING_EPOCH_UNIX_S), sysid=2)
    assert rx.decode(theirs) == [
        SensorFrame(5, 50, 0.005, 0.0, 0.0, 0.0, 0.0, 0.0, StatusFlags.ARMED)
    ]
    verifier = MAV.MAVLink(None, 2, 1)
    verifier.signing.secret_key = KEY
    msgs = verifier.parse_buffer(codec(KEY, clock).encode_sensor(frame(4)))
    assert msgs is not None and msgs[0].seq == 4 and msgs[0]._signed


def test_key_files(tmp_path: Path) -> None:
    raw = tmp_path / "key.bin"
    write_key(raw, KEY)
    assert load_key(raw) == KEY
    hexfile = tmp_path / "key.hex"
    hexfile.write_text(KEY.hex() + "\n")
    assert load_key(hexfile) == KEY
    short = tmp_path / "short"
    short.write_bytes(b"x" * 31)
    with pytest.raises(SigningKeyError, match="32 raw bytes"):
        load_key(short)
    with pytest.raises(SigningKeyError, match="cannot read"):
        load_key(tmp_path / "missing")
    assert SigningConfig.from_file(raw).key == KEY
