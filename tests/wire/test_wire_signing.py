"""MAVLink 2 signing: signed traffic accepted; unsigned, wrong-key, replayed refused."""

from __future__ import annotations

from pathlib import Path

import pytest

from firmware_iface.errors import SigningKeyError
from firmware_iface.frames import ArmCommand, SensorFrame, StatusFlags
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
    """A stream first heard with a timestamp more than 5 s off our clock is a replay."""
    old, now = Clock(T0 - 6.0), Clock(T0)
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
    hexfile.chmod(0o600)
    assert load_key(hexfile) == KEY
    short = tmp_path / "short"
    short.write_bytes(b"x" * 31)
    short.chmod(0o600)
    with pytest.raises(SigningKeyError, match="32 raw bytes"):
        load_key(short)
    with pytest.raises(SigningKeyError, match="cannot read"):
        load_key(tmp_path / "missing")
    assert SigningConfig.from_file(raw, persist=False).key == KEY


def test_key_files_are_read_with_a_bound_and_must_be_private(tmp_path: Path) -> None:
    """Finding: ``signing_key = "/dev/zero"`` was read without bound. A key file must be a
    regular file (no device, no symlink), at most a few KiB are read, and a key that group
    or others can read is refused."""
    with pytest.raises(SigningKeyError, match="not a regular file"):
        load_key("/dev/zero")
    big = tmp_path / "big"
    big.write_bytes(b"\0" * (1 << 20))
    big.chmod(0o600)
    with pytest.raises(SigningKeyError, match="more than 4096"):
        load_key(big)
    open_key = tmp_path / "open.key"
    open_key.write_bytes(KEY)
    open_key.chmod(0o644)
    with pytest.raises(SigningKeyError, match="chmod 600"):
        load_key(open_key)
    link = tmp_path / "link.key"
    good = tmp_path / "good.key"
    write_key(good, KEY)
    link.symlink_to(good)
    with pytest.raises(SigningKeyError, match="cannot read"):
        load_key(link)


def test_a_frame_captured_before_a_restart_is_refused_after_it(tmp_path: Path) -> None:
    """Finding: a signed ARM captured once and replayed 13 s later into a restarted service
    armed it (the timestamps lived in memory; a new stream up to 60 s old was accepted).
    The receiver's timestamps persist, and a new stream must be within 5 s of its clock."""
    key_file = tmp_path / "trms.key"
    write_key(key_file, KEY)
    clock = Clock()
    gcs = codec(KEY, clock, sysid=255)
    captured = gcs.encode_arm(ArmCommand(True, 1, 1))
    first = MavlinkCodec(1, 1, signing=SigningConfig.from_file(key_file), clock_unix_s=clock)
    assert first.decode(captured) == [ArmCommand(True, 1, 1)]
    first.close()  # the service stops (its state is written)
    assert (tmp_path / "trms.key.state").exists()
    # restarted at once: the stored stream refuses the replay
    again = MavlinkCodec(1, 1, signing=SigningConfig.from_file(key_file), clock_unix_s=clock)
    assert again.decode(captured) == []
    assert again.counters.replayed == 1
    # the genuine ground station goes on (its next frames are newer than anything stored)
    clock.t += 1.5
    assert again.decode(gcs.encode_arm(ArmCommand(False, 1, 1))) == [ArmCommand(False, 1, 1)]
    again.close()
    # 13 s later, even with the stored state gone: outside the new-stream window
    (tmp_path / "trms.key.state").unlink()
    clock.t += 13.0
    fresh = MavlinkCodec(1, 1, signing=SigningConfig.from_file(key_file), clock_unix_s=clock)
    assert fresh.decode(captured) == []
    assert fresh.counters.replayed == 1
    fresh.close()


def test_our_own_timestamps_never_go_back_across_a_restart(tmp_path: Path) -> None:
    key_file = tmp_path / "trms.key"
    write_key(key_file, KEY)
    late, early = Clock(T0 + 100.0), Clock(T0)
    a = MavlinkCodec(1, 1, signing=SigningConfig.from_file(key_file), clock_unix_s=late)
    ts_a = int.from_bytes(a.encode_sensor(frame(1))[-12:-6], "little")
    a.close()
    b = MavlinkCodec(1, 1, signing=SigningConfig.from_file(key_file), clock_unix_s=early)
    ts_b = int.from_bytes(b.encode_sensor(frame(2))[-12:-6], "little")
    b.close()
    assert ts_b > ts_a  # the wall clock stepped back 100 s; the stored timestamp did not
