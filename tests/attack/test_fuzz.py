"""Fuzzing a running service: at least 10^5 malformed frames per protocol, from the peer's
own address, while the service controls the virtual rig in lockstep.

- rig link, MAVLink 2 over real UDP loopback sockets (plain and signed): the rig's link
  carries, beside every genuine frame, a datagram of malformed frames (bit flips, cuts,
  foreign and unknown ids, lengths beyond the message, out-of-range values with a valid
  CRC, MAVLink 1 frames; signed: wrong keys, replays, unsigned frames);
- rig link, CAN on python-can's virtual bus: malformed messages (unknown and extended ids,
  remote and error frames, wrong DLCs, enum and flag values out of range);
- ground station, MAVLink over UDP (plain and signed): hostile PARAM_SETs (NaN, ±inf,
  huge, negative), commands from strangers and from the ground station's id, garbage.

Targets: no crash, no hang (the run completes every cycle, no failsafe), every bad frame
counted. The frames are generated before the run (seeded) and sent in batches, so the
suite pays for decoding, not for Python loops in the test."""

from __future__ import annotations

import collections
import dataclasses
import math
import os
import random
import socket
import struct
import threading
import time
from pathlib import Path
from typing import Any

import can
import pytest

from firmware_iface.can.codec import ID_ARM, ID_HEARTBEAT_HOST, ID_HEARTBEAT_RIG, ID_SENSOR_A
from firmware_iface.frames import (
    CommandAck,
    Heartbeat,
    NodeRole,
    NodeState,
    SensorFrame,
    StatusFlags,
)
from firmware_iface.mavlink.codec import MAV, MavlinkCodec, _crc
from firmware_iface.mavlink.signing import SigningConfig, write_key
from sim.rig import RigConfig, RigCore, RigRunner, open_rig_link
from sim.scenario import load_scenario
from trms_hil.links import open_link
from trms_hil.runtime.gcs import GroundStation, standard_params
from trms_hil.runtime.loop import LoopConfig, ServiceLoop
from trms_hil.runtime.service import LoopSection, ServiceConfig, run_service
from trms_hil.runtime.session import build_controller
from trms_hil.runtime.state import Tunables

N_FUZZ = 100_000
SCENARIO = "default"


# ------------------------------------------------------------------ MAVLink fuzz frames
def _valid_rig_frames(codec: MavlinkCodec, rng: random.Random) -> list[bytes]:
    out = []
    for k in range(64):
        f = SensorFrame(k, k * 10_000, rng.uniform(-1, 1), rng.uniform(-2, 2), 0.1, -0.1,
                        50.0, -20.0, StatusFlags.ARMED)  # fmt: skip
        out.append(codec.encode_sensor(f))
        out.append(codec.encode_heartbeat(Heartbeat(1, 1, NodeRole.RIG, NodeState.ACTIVE, True)))
        out.append(codec.encode_ack(CommandAck(400, 0)))
    return out


def _raw_frame(sysid: int, msgid: int, payload: bytes, extra: int, seq: int = 0) -> bytes:
    hdr = struct.pack("<BBBBBBBHB", 0xFD, len(payload), 0, 0, seq, sysid, 1, msgid & 0xFFFF,
                      msgid >> 16)  # fmt: skip
    body = hdr + payload
    crc = _crc(bytes((extra,)), _crc(body[1:]))
    return body + crc.to_bytes(2, "little")


#: The fuzz kinds whose frames are well framed (a valid CRC) and fail exactly one check:
#: the decoder skips each whole, so each lands in exactly one counter.
WELL_FRAMED = (-1, 4, 5, 6, 9, 10, 11)


def mavlink_fuzz(n: int, seed: int, signing: SigningConfig | None = None
                 ) -> tuple[list[bytes], list[int]]:  # fmt: skip
    """``n`` malformed MAVLink frames from the rig's system id, each one bad (it can only be
    dropped) and each counted at least once by the decoder; returns them and the kind of
    each (-1: a signed frame with only signature bytes changed, its CRC still valid).
    Seeded: the same frames for the same seed."""
    rng = random.Random(seed)
    rand = rng.randbytes
    # the genuine frames to mutate and replay were signed 30 s ago (a capture)
    past = time.time() - 30.0
    rig = MavlinkCodec(1, 1, signing=signing, clock_unix_s=lambda: past)
    valid = _valid_rig_frames(rig, rng)
    sensor_extra = MAV.MAVLink_trms_sensor_message.crc_extra
    other_key = SigningConfig(rand(32)) if signing is not None else None
    stranger = MavlinkCodec(1, 1, signing=other_key)
    unsigned = MavlinkCodec(1, 1)
    out: list[bytes] = []
    kinds: list[int] = []

    def signature_only(base: bytes, b: bytearray) -> bool:
        covered = 10 + base[1] + 2  # header, payload, CRC: what the CRC protects
        return signing is not None and b[:covered] == base[:covered] and b != base

    while len(out) < n:
        kind = rng.randrange(9 if signing is None else 12)
        base = rng.choice(valid)
        if kind == 0:  # one bit flipped anywhere but the start marker
            b = bytearray(base)
            bit = rng.randrange(8, len(b) * 8)
            b[bit >> 3] ^= 1 << (bit & 7)
            out.append(bytes(b))
            kind = -1 if signature_only(base, b) else kind
        elif kind == 1:  # several bytes changed
            b = bytearray(base)
            for _ in range(rng.randint(2, 6)):
                k = rng.randrange(1, len(b))
                b[k] = (b[k] + rng.randrange(1, 256)) & 0xFF
            out.append(bytes(b))
            kind = -1 if signature_only(base, b) else kind
        elif kind == 2:  # a length that runs past the frame
            b = bytearray(base)
            b[1] = min(255, b[1] + rng.randint(1, 40))
            out.append(bytes(b))
        elif kind == 3:  # unknown message id, valid CRC
            out.append(_raw_frame(1, rng.randrange(50_000, 1 << 24), rand(rng.randint(1, 40)), 0))
        elif kind == 4:  # a sensor frame of another system, valid CRC
            b = bytearray(_raw_frame(rng.randrange(2, 200), 42100, base[10:10 + base[1]], sensor_extra))
            out.append(bytes(b))
        elif kind == 5:  # a sensor frame whose values are beyond the wire's range
            payload = struct.pack("<QIiiiiiiH", 10, 5, 2**31 - 1, -(2**31), 0, 0, 0, 0, 1)
            out.append(_raw_frame(1, 42100, payload, sensor_extra))
        elif kind == 6:  # a payload longer than the message allows
            out.append(_raw_frame(1, 42100, rand(60), sensor_extra))
        elif kind == 7:  # unsupported incompatibility flags
            b = bytearray(base)
            b[2] = rng.choice((0x02, 0x04, 0x80))
            out.append(bytes(b))
        elif kind == 8:  # a header cut short at the end of the datagram: see the batching
            out.append(base[: rng.randint(1, 9)] + b"\xfd" + rand(3))
        elif kind == 9:  # signed with another key
            out.append(stranger.encode_sensor(SensorFrame(1, 1, 0.0, 0.0, 0, 0, 0, 0, 1)))
        elif kind == 10:  # unsigned on a signed link
            out.append(unsigned.encode_sensor(SensorFrame(1, 1, 0.0, 0.0, 0, 0, 0, 0, 1)))
        else:  # a replay of a captured genuine signed frame
            out.append(base)
        kinds.append(kind)
    return out, kinds


def batches(frames: list[bytes], size: int) -> list[bytes]:
    return [b"".join(frames[i : i + size]) for i in range(0, len(frames), size)]


class FuzzTap:
    """A tx filter of the rig's link: after every genuine frame, the next fuzz batch goes
    out on the same socket (or bus), so it comes from the peer's own address."""

    def __init__(self, batches: list[Any], start_after: int = 0) -> None:
        self.batches = list(batches)
        self.sent = 0
        self.wait = start_after

    def apply(self, item: Any, now: float) -> list[Any]:
        if self.wait > 0:
            self.wait -= 1
            return [item]
        if not self.batches:
            return [item]
        b = self.batches.pop()
        self.sent += 1
        return [b, item] if self.sent % 2 else [item, b]

    def due(self, now: float) -> list[Any]:
        return []


def run_against_rig(link_url_host: str, rig_url_of, tap: FuzzTap, servo_artifact: Path,
                    tmp_path: Path, duration_s: float, rig_cfg: RigConfig | None = None,
                    host_opts: dict | None = None):  # fmt: skip
    """The service loop (lockstep) against a RigRunner in a thread whose link sends the fuzz."""
    sc = load_scenario(SCENARIO)
    link = open_link(link_url_host, **(host_opts or {}))
    cfg = rig_cfg or RigConfig(pacing="lockstep", idle_timeout_s=5.0)
    rig_link = open_rig_link(rig_url_of(link), cfg, tx_filter=tap)
    runner = RigRunner(RigCore(sc, cfg), rig_link)
    thread = threading.Thread(target=runner.run, daemon=True)
    thread.start()
    svc = ServiceConfig(loop=LoopSection(pacing="lockstep", lockstep_spin_s=0.0))
    ctrl, _ = build_controller(servo_artifact, svc)
    loop = ServiceLoop(link, ctrl, sc.reference_at, LoopConfig(), None)
    try:
        summary = run_service(link, loop, svc, run_dir=tmp_path, recorder=None,
                              duration_s=duration_s, install_signals=False)  # fmt: skip
    finally:
        link.close()
        runner.stop()
        thread.join(timeout=10)
        rig_link.close()
    assert not thread.is_alive()
    return summary, link


@pytest.mark.parametrize("signed", [False, True], ids=["plain", "signed"])
def test_mavlink_rig_link_fuzz(servo_artifact, tmp_path, signed):
    signing = None
    host_opts: dict = {}
    rig_cfg = None
    if signed:
        key = tmp_path / "k.key"
        write_key(key)
        signing = SigningConfig.from_file(key, persist=False)
        host_opts = {"signing": signing}
        rig_cfg = RigConfig(pacing="lockstep", idle_timeout_s=5.0, signing_key_file=str(key))
    frames, kind_of = mavlink_fuzz(N_FUZZ, seed=1 + signed, signing=signing)
    # the well-framed ones in datagrams of their own: a corrupted neighbour's bytes, read
    # again one byte on, could otherwise (a CRC matches 1 in 65536) run into them
    framed = [f for f, kd in zip(frames, kind_of) if kd in WELL_FRAMED]
    broken_frames = [f for f, kd in zip(frames, kind_of) if kd not in WELL_FRAMED]
    broken_batches = batches(broken_frames, 250)
    tap = FuzzTap(batches(framed, 250) + broken_batches)
    kinds = collections.Counter(kind_of)
    summary, link = run_against_rig(
        "mavlink:udpin:127.0.0.1:0",
        lambda lk: f"mavlink:udpout:127.0.0.1:{lk.endpoint.local_address[1]}",
        tap, servo_artifact, tmp_path, duration_s=5.0, rig_cfg=rig_cfg, host_opts=host_opts,
    )  # fmt: skip
    c = summary.counters
    assert not tap.batches  # every fuzz batch went out
    assert summary.cycles == 501 and summary.final_state == "RUNNING"
    assert summary.failsafe_reason == "NONE"
    codec = c["codec"]
    lk = c["link"]
    assert lk["budget_dropped"] == 0  # every fuzz datagram was decoded
    # Chance frames: the resynchronising scan of a corrupted frame (one byte on, at every
    # 0xFD) meets a header whose CRC matches by chance (1 in 65536): a frame as well framed
    # as the hostile ones, counted in their counters. Which ones is fixed by the bytes, and
    # in the signed case the bytes change from run to run (the signatures' timestamps): the
    # same broken datagrams through a decoder of the host's identity, apart, count them.
    hc = link.codec
    apart = MavlinkCodec(hc.system_id, hc.component_id, peer_system=hc.peer_system,
                         signing=signing)  # fmt: skip
    for b in broken_batches:
        apart.decode(b)
    chance = {f: getattr(apart.counters, f) for f in
              ("bad_length", "wrong_system", "out_of_range", "unsigned_refused",
               "bad_signature", "replayed")}  # fmt: skip
    assert sum(chance.values()) <= 20, chance  # rare: ~10^5 candidates, 1 in 65536 each
    k = kinds.get
    # exact: each well-framed hostile frame is skipped whole, counted once, in its counter
    # (signed: the unsigned ones are refused before their other fault is seen)
    assert codec["bad_length"] == k(6, 0) + chance["bad_length"]
    if not signed:
        assert codec["wrong_system"] == k(4, 0) + chance["wrong_system"]
        assert codec["out_of_range"] == k(5, 0) + chance["out_of_range"]
        assert codec["unsigned_refused"] == codec["bad_signature"] == codec["replayed"] == 0
    else:
        assert codec["unsigned_refused"] == k(4, 0) + k(5, 0) + k(10, 0) + chance["unsigned_refused"]
        assert codec["wrong_system"] == codec["out_of_range"] == 0
        # a wrong key, a changed signature, a capture from 30 s ago: refused by the signature
        assert codec["bad_signature"] + codec["replayed"] == (
            k(9, 0) + k(-1, 0) + k(11, 0) + chance["bad_signature"] + chance["replayed"])
        assert codec["bad_signature"] > 0 and codec["replayed"] > 0
    # the corrupted ones: at least once each, in the counters of a broken frame (the scan
    # resynchronises one byte on, so one corrupted frame may count more than once)
    broken = codec["bad_header"] + codec["truncated"] + codec["unknown_id"] + codec["bad_crc"]
    assert broken >= sum(k(i, 0) for i in (0, 1, 2, 3, 7, 8)), (codec, kinds)
    assert sum(kinds.values()) == N_FUZZ
    # nothing of it reached the loop: the genuine stream only
    assert lk["not_peer"] == lk["peer_conflicts"] == lk["seq_jumps"] == lk["resyncs"] == 0, lk


def can_fuzz(n: int, seed: int) -> list[can.Message]:
    """``n`` malformed CAN messages, each dropped and counted exactly once by the decoder."""
    rng = random.Random(seed)
    known = (0x100, 0x101, 0x108, 0x110, 0x111, 0x112, 0x130, 0x131)
    dlc = {0x100: 3, 0x101: 5, 0x108: 8, 0x110: 8, 0x111: 8, 0x112: 8, 0x130: 6, 0x131: 6}
    out = []
    while len(out) < n:
        kind = rng.randrange(6)
        if kind == 0:  # unknown id
            fid = rng.choice([i for i in range(0x0F0, 0x200) if i not in known])
            out.append(can.Message(arbitration_id=fid, data=os.urandom(8), is_extended_id=False))
        elif kind == 1:  # wrong DLC on a known id
            fid = rng.choice(known)
            n_bytes = rng.choice([d for d in range(9) if d != dlc[fid]])
            out.append(can.Message(arbitration_id=fid, data=os.urandom(n_bytes), is_extended_id=False))
        elif kind == 2:  # extended id
            out.append(can.Message(arbitration_id=rng.randrange(1 << 29), data=os.urandom(8),
                                   is_extended_id=True))  # fmt: skip
        elif kind == 3:  # remote frame
            out.append(can.Message(arbitration_id=ID_SENSOR_A, is_remote_frame=True, dlc=8,
                                   is_extended_id=False))  # fmt: skip
        elif kind == 4:  # error frame
            out.append(can.Message(arbitration_id=0, is_error_frame=True, is_extended_id=False))
        else:  # out-of-range enum/flag values (armed > 1, state > 3) in heartbeats and ARMs
            fid = rng.choice((ID_HEARTBEAT_RIG, ID_HEARTBEAT_HOST, ID_ARM))
            if fid == ID_ARM:
                data = bytes((0, 0, rng.randint(2, 255)))
            else:
                data = bytes((1, 1, rng.randint(4, 255), rng.randint(2, 255), 0, 0))
            out.append(can.Message(arbitration_id=fid, data=data, is_extended_id=False))
    return out


def test_can_rig_link_fuzz(servo_artifact, tmp_path):
    msgs = can_fuzz(N_FUZZ, seed=3)
    per = 50  # with a sample's 3 frames, within one read's budget (64 messages)
    chunks = [msgs[i : i + per] for i in range(0, len(msgs), per)]

    class CanTap(FuzzTap):
        def apply(self, item, now):
            if not self.batches or item.arbitration_id != ID_SENSOR_A:
                return [item]
            self.sent += 1
            return [*self.batches.pop(), item]  # before the sample: read before it

    tap = CanTap(chunks)
    channel = f"fuzz-{os.getpid()}"
    summary, _link = run_against_rig(f"can:virtual:{channel}", lambda lk: f"can:virtual:{channel}",
                                    tap, servo_artifact, tmp_path, duration_s=20.5)  # fmt: skip
    assert not tap.batches
    assert summary.final_state == "RUNNING" and summary.failsafe_reason == "NONE"
    codec = summary.counters["codec"]
    bad = sum(v for k, v in codec.items() if k not in ("frames_ok", "garbage_bytes", "incomplete"))
    # each malformed message counted once: by the decoder, or, beyond a read's budget,
    # dropped unread and counted (budget_dropped, which counts genuine ones too)
    budget = summary.counters["link"]["budget_dropped"]
    assert bad <= N_FUZZ <= bad + budget, (codec, budget)
    assert budget < 0.01 * N_FUZZ


# ------------------------------------------------------------------ ground station
def gcs_fuzz(n: int, seed: int, signing: SigningConfig | None
             ) -> tuple[list[bytes], list[str], collections.Counter]:  # fmt: skip
    """Hostile ground-station traffic, seeded; returns the frames, the kind of each and how
    many of each kind there are: ``set``/``set_stranger`` (PARAM_SET from the ground station's id /
    another), ``cmd``/``cmd_stranger`` (a COMMAND_LONG that decodes: any command, or an
    ARM/DISARM with param1 0 or 1), ``arm_bad`` (ARM/DISARM with another param1: refused
    by the decoder), ``read``, ``garbage``, ``corrupt``."""
    rng = random.Random(seed)
    gcs = MavlinkCodec(255, 190, signing=signing)
    stranger = MavlinkCodec(42, 1, signing=signing)
    names = [b"REF_PITCH_GAIN", b"REF_YAW_GAIN", b"LIM_PITCH_RAD", b"LIM_YAW_RAD", b"FS_TIMEOUT_PER",
             b"NO_SUCH_PARAM", b"\xff\xfe\x00"]  # fmt: skip
    values = [math.nan, math.inf, -math.inf, 1e38, -1e38, 0.0, -1.0, 3.0, 1e-30, 0.5, 1000.0]
    out = []
    kind_of: list[str] = []
    kinds: collections.Counter = collections.Counter()
    while len(out) < n:
        kind = rng.randrange(6)
        src = gcs if rng.random() < 0.7 else stranger
        who = "" if src is gcs else "_stranger"
        if kind == 0:
            v = rng.choice(values) if rng.random() < 0.7 else rng.uniform(-1e6, 1e6)
            out.append(src.encode_message(MAV.MAVLink_param_set_message(1, 1, rng.choice(names),
                                                                        v, 9)))  # fmt: skip
            kd = "set" + who
        elif kind == 1:
            cmd = rng.randrange(65535)
            cmd += cmd >= 400  # any command but ARM/DISARM
            out.append(src.encode_message(MAV.MAVLink_command_long_message(
                1, 1, cmd, 0, *(rng.choice(values) for _ in range(7)))))  # fmt: skip
            kd = "cmd" + who
        elif kind == 2:
            p1 = rng.choice((0.0, 1.0, 2.0, math.nan))
            out.append(src.encode_message(MAV.MAVLink_command_long_message(
                1, 1, 400, 0, p1, 0, 0, 0, 0, 0, 0)))  # fmt: skip
            kd = ("cmd" + who) if p1 in (0.0, 1.0) else "arm_bad"
        elif kind == 3:
            out.append(src.encode_message(MAV.MAVLink_param_request_read_message(
                1, 1, rng.choice(names), rng.randrange(-32768, 32768))))  # fmt: skip
            kd = "read"
        elif kind == 4:
            out.append(b"\x01" + rng.randbytes(rng.randint(0, 59)).replace(b"\xfd", b"\x00"))
            kd = "garbage"
        else:
            b = bytearray(src.encode_message(MAV.MAVLink_param_request_list_message(1, 1)))
            b[rng.randrange(1, 10 + b[1] + 2)] ^= 0xFF  # under the CRC: it fails
            out.append(bytes(b))
            kd = "corrupt"
        kind_of.append(kd)
        kinds[kd] += 1
    return out, kind_of, kinds


@pytest.mark.parametrize("signed", [False, True], ids=["plain", "signed"])
def test_ground_station_fuzz(servo_artifact, tmp_path, signed):
    """10^5 hostile frames into the ground station of a running service (run_service, the
    loop cycling in lockstep on the in-process rig, armed): each datagram is sent once
    the service has read the one before, so none is dropped and every one is accounted
    for; each PARAM_SET from the ground station's id is taken or refused, each command or
    PARAM_SET from a stranger refused as not allowed, each bad ARM refused by the decoder;
    the loop never sees a non-finite or out-of-bounds tunable."""
    signing = None
    if signed:
        key = tmp_path / "g.key"
        write_key(key)
        # the frames are signed before the service starts: a stream heard for the first
        # time must be within window_s of its clock; generating 10^5 signed frames takes
        # ~1 s at load 4, more on a loaded CI machine, past the default 5 s. The widest
        # window (60 s) keeps this test about counting; the window has its own tests.
        signing = dataclasses.replace(SigningConfig.from_file(key, persist=False), window_s=60.0)
    frames, kind_of, kinds = gcs_fuzz(N_FUZZ, seed=4 + signed,
                                      signing=SigningConfig(signing.key) if signing else None)  # fmt: skip
    pairs = list(zip(frames, kind_of))
    unsigned = 0
    if signed:  # every other frame from someone without the key
        plain = MavlinkCodec(255, 190).encode_message(MAV.MAVLink_param_set_message(
            1, 1, b"LIM_PITCH_RAD", 9.0, 9))  # fmt: skip
        pairs = [p for i, fk in enumerate(pairs)
                 for p in ((fk, (plain, "unsigned")) if i % 4 == 0 else (fk,))]  # fmt: skip
        unsigned = (N_FUZZ + 3) // 4  # in order: the signed ones' timestamps go forward
    # The broken frames (garbage, corrupted) in datagrams of their own, after the others:
    # a corrupted frame whose flipped byte is its length (1 in 13 of them: ~1300 a run)
    # claims 253 bytes of payload, i.e. the frames behind it in its datagram, and when the
    # CRC over those bytes matches by chance (1 in 65536; with signing the bytes, and so
    # the chance, change from run to run: ~2 % of signed runs) the decoder skips the whole
    # span as one frame (its signature then fails), and the genuine frames in it are never
    # seen (seen in CI: one PARAM_SET of 11695 missing). As in test_mavlink_rig_link_fuzz:
    # every frame is still sent and counted where it belongs.
    framed = [f for f, kd in pairs if kd not in ("garbage", "corrupt")]
    broken = [f for f, kd in pairs if kd in ("garbage", "corrupt")]
    long_run = tmp_path / "long.toml"  # the loop outlasts the attack; it is stopped then
    long_run.write_text('[scenario]\nname = "long"\nduration_s = 3600.0\nrate_hz = 100.0\n')
    sc = load_scenario(str(long_run))
    link = open_link("inproc", scenario=sc)
    svc = ServiceConfig(loop=LoopSection(pacing="lockstep", lockstep_spin_s=0.0))
    ctrl, _ = build_controller(servo_artifact, svc)
    loop = ServiceLoop(link, ctrl, sc.reference_at, LoopConfig(), None)
    gcs = GroundStation("mavlink:udpin:127.0.0.1:0", loop, standard_params(loop),
                        signing=signing)  # fmt: skip
    port = gcs.endpoint.local_address[1]
    blobs = batches(framed, 50) + batches(broken, 50)
    stop = threading.Event()
    sent = [0]
    seen: list[Any] = []

    def attacker() -> None:
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            cycle_sent = -1
            for k, blob in enumerate(blobs):
                deadline = time.monotonic() + 10
                # the service has read the one before, in a cycle before this one (one
                # poll per cycle: within a poll, it would go on reading, up to the budget)
                while gcs.counters.datagrams < k or loop.counters.cycles <= cycle_sent:
                    if stop.is_set() or time.monotonic() > deadline:
                        return  # the service ended or hangs: the asserts say which
                    time.sleep(0.0002)  # a real socket: the service's turn
                cycle_sent = loop.counters.cycles
                sock.sendto(blob, ("127.0.0.1", port))
                sent[0] += 1
                if k % 100 == 0:
                    seen.append(loop.next_tunables)
            deadline = time.monotonic() + 10
            while gcs.counters.datagrams < len(blobs) and time.monotonic() < deadline:
                time.sleep(0.001)
        finally:
            sock.close()
            stop.set()

    thread = threading.Thread(target=attacker, daemon=True)
    thread.start()
    try:
        summary = run_service(link, loop, svc, run_dir=tmp_path, recorder=None, duration_s=None,
                              gcs=gcs, stop=stop, install_signals=False)  # fmt: skip
    finally:
        stop.set()
        thread.join(timeout=30)
        gcs.close()
        link.close()
    c = gcs.counters
    codec = gcs.codec.counters
    assert summary.exit_reason == "stopped" and summary.cycles >= len(blobs)
    assert sent[0] == len(blobs) == c.datagrams and c.budget_dropped == 0  # every datagram read
    # each frame where it belongs, exactly
    assert c.params_set + c.params_refused == kinds["set"], (c, kinds)
    assert c.not_allowed == kinds["set_stranger"] + kinds["cmd_stranger"], (c, kinds)
    assert c.commands == kinds["cmd"] + kinds["cmd_stranger"], (c, kinds)
    assert codec.out_of_range == kinds["arm_bad"]
    # a corrupted byte under the CRC: counted at least once as a broken frame (the scan
    # resynchronises one byte on, so it may count more than once)
    assert codec.bad_crc + codec.truncated + codec.bad_header + codec.unknown_id >= kinds["corrupt"]
    assert codec.garbage_bytes > 0 and codec.unsigned_refused == unsigned
    for tun in [*seen, loop.tunables]:  # what the loop could have taken: always valid
        Tunables(**{f.name: getattr(tun, f.name) for f in dataclasses.fields(tun)})
        assert all(math.isfinite(getattr(tun, f.name)) for f in dataclasses.fields(tun))


def test_distinct_flags_cost_no_memory():
    """Finding: each distinct heartbeat custom_mode cost ~510 B in an IntFlag cache (10^5
    of them: +44 MB). Flags are plain ints now: decoding 10^4 distinct ones (5 MB with the
    cache) keeps nothing (tracemalloc makes each decode slow: 10^4 are enough to see it)."""
    import tracemalloc

    tx, rx = MavlinkCodec(1, 1), MavlinkCodec(200, 1, peer_system=1)
    frames = [tx.encode_heartbeat(Heartbeat(1, 1, NodeRole.RIG, NodeState.ACTIVE, True, k * 7919))
              for k in range(6_000)]  # fmt: skip
    frames += [tx.encode_sensor(SensorFrame(k, k, 0, 0, 0, 0, 0, 0, 3 * k)) for k in range(4_000)]
    tracemalloc.start()
    before = tracemalloc.get_traced_memory()[0]
    for f in frames:
        out = rx.decode(f)
        assert type(out[0].status) is int
    grown = tracemalloc.get_traced_memory()[0] - before
    tracemalloc.stop()
    assert grown < 100_000, grown


def test_one_frame_from_the_far_future_does_not_end_a_lockstep_run(servo_artifact, tmp_path):
    """Finding: one frame with time_us = 10^12 ended a lockstep run. It comes from the
    rig's own address here (the worst case); the run still has all its cycles."""
    rig = MavlinkCodec(1, 1)
    bad = rig.encode_sensor(SensorFrame(3_000_000, 10**12, 0.6, 0, 0, 0, 0, 0,
                                        StatusFlags.ARMED | StatusFlags.LOCKSTEP))  # fmt: skip
    tap = FuzzTap([bad], start_after=50)  # into the running stream (RUNNING by then)
    summary, _ = run_against_rig(
        "mavlink:udpin:127.0.0.1:0",
        lambda lk: f"mavlink:udpout:127.0.0.1:{lk.endpoint.local_address[1]}",
        tap, servo_artifact, tmp_path, duration_s=2.0,
    )  # fmt: skip
    assert summary.cycles == 201 and summary.sim_s == 2.0
    assert summary.counters["link"]["seq_jumps"] == 1 and summary.counters["link"]["resyncs"] == 0
