"""The Link contract, run in both directions: the same test class drives a host-role and a
rig-role link of every wire backend (MAVLink 2 over real UDP loopback sockets, CAN over
python-can's virtual bus), each against a real link of the opposite role. Then the
in-process link, and the service's option handling."""

from __future__ import annotations

import socket
import time

import pytest

from firmware_iface.frames import (
    AckResult,
    ActuatorFrame,
    ArmCommand,
    CommandAck,
    ModeFlags,
    NodeState,
    SensorFrame,
    StatusFlags,
)
from firmware_iface.link import ReadBudget, Role, open_link
from firmware_iface.mavlink.codec import MavlinkCodec
from trms_hil.core.errors import ConfigError, LinkError
from trms_hil.links import open_link as open_service_link


def stream_frame(sender: Role, seq: int, t_us: int | None = None):
    """A frame of the stream ``sender`` produces (what the other end tracks)."""
    if sender is Role.RIG:
        t = seq * 10_000 if t_us is None else t_us
        return SensorFrame(seq, t, 0.1, 0.2, 0.0, 0.0, 1.0, 2.0, StatusFlags.LOCKSTEP)
    return ActuatorFrame(seq, seq, 0.5, -0.5, ModeFlags.ARMED)


def other(role: Role) -> Role:
    return Role.RIG if role is Role.HOST else Role.HOST


def recv_until(link, pred, timeout_s=3.0):
    """Everything received until ``pred(frames_so_far)`` holds (bounded by timeout_s)."""
    got = []
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        got += link.recv(0.02)
        if pred(got):
            return got
    return got


def drain(link, quiet_s=0.1):
    got = []
    while frames := link.recv(quiet_s):
        got += frames
    return got


class Pair:
    """The link under test (``a``, role ``role``) and its peer (``b``, the other role)."""

    def __init__(self, backend: str, role: Role, name: str) -> None:
        self.backend = backend
        self.role = role
        if backend == "mavlink":
            self.a = open_link("mavlink:udpin:127.0.0.1:0", role)
            port = self.a.endpoint.local_address[1]
            self.b = open_link(f"mavlink:udpout:127.0.0.1:{port}", other(role))
        else:
            ch = f"contract-{name}"
            self.a = open_link(f"can:virtual:{ch}", role)
            self.b = open_link(f"can:virtual:{ch}", other(role))

    def lock(self) -> None:
        """The peer announces itself; ``a`` locks to it (and answers, so ``b`` locks)."""
        self.b.send(self.b.heartbeat(NodeState.STANDBY, False))
        got = recv_until(self.a, lambda g: self.a.peer is not None)
        assert self.a.peer is not None, got
        self.a.send(self.a.heartbeat(NodeState.STANDBY, False))
        recv_until(self.b, lambda g: self.b.peer is not None)
        assert self.b.peer is not None

    def close(self) -> None:
        self.a.close()
        self.b.close()


@pytest.fixture(params=[("mavlink", Role.HOST), ("mavlink", Role.RIG), ("can", Role.HOST),
                        ("can", Role.RIG)], ids=lambda p: f"{p[0]}-{p[1].value}")  # fmt: skip
def pair(request):
    p = Pair(*request.param, name=f"{request.node.name}-{id(request)}")
    yield p
    p.close()


class TestLinkContract:
    def test_nothing_is_taken_before_the_peer_announces_itself(self, pair):
        pair.b.send(stream_frame(pair.b.role, 0))
        assert drain(pair.a) == []
        assert pair.a.counters.not_peer >= 1 and pair.a.peer is None

    def test_locks_on_the_heartbeat_and_delivers_the_stream_in_order(self, pair):
        pair.lock()
        for seq in (1, 2, 2, 1, 3, 5):  # a duplicate, a stale one, a gap
            pair.b.send(stream_frame(pair.b.role, seq))
        got = [f.seq for f in recv_until(pair.a, lambda g: len(g) >= 4) if hasattr(f, "seq")]
        assert got == [1, 2, 3, 5]
        sc = pair.a.seq_counters
        assert (sc.duplicates, sc.stale, sc.seq_gaps) == (1, 1, 1)

    def test_one_far_frame_does_not_poison_the_stream(self, pair):
        """A frame 10^6 ahead is dropped, and the genuine frames after it still count."""
        pair.lock()
        for seq in (1, 2, 1_000_002, 3, 4, 5):
            pair.b.send(stream_frame(pair.b.role, seq))
        got = [f.seq for f in recv_until(pair.a, lambda g: len(g) >= 5) if hasattr(f, "seq")]
        assert got == [1, 2, 3, 4, 5]
        assert pair.a.seq_counters.seq_jumps == 1 and pair.a.seq_counters.resyncs == 0

    def test_a_32_bit_wrap_is_the_next_frame(self, pair):
        pair.lock()
        top = 2**32 - 2
        for seq in (top, top + 1, top + 2, top + 3):  # the last two wrap to 0, 1
            pair.b.send(stream_frame(pair.b.role, seq & 0xFFFFFFFF, t_us=(seq + 1) * 10_000))
        got = [f.seq for f in recv_until(pair.a, lambda g: len(g) >= 4) if hasattr(f, "seq")]
        if pair.backend == "can":  # 16 bits on the wire, unwrapped into a running counter
            assert got == [65534, 65535, 65536, 65537]
        else:
            assert got == [top, top + 1, 0, 1]

    def test_a_restarted_peer_is_resynchronised_after_three_frames(self, pair):
        pair.lock()
        for seq in (5000, 5001):
            pair.b.send(stream_frame(pair.b.role, seq))
        recv_until(pair.a, lambda g: len(g) >= 2)
        for seq in (0, 1, 2, 3):  # the peer rebooted: sequence and clock start again
            pair.b.send(stream_frame(pair.b.role, seq))
        got = [f.seq for f in recv_until(pair.a, lambda g: len(g) >= 2) if hasattr(f, "seq")]
        assert got == [2, 3]
        assert pair.a.seq_counters.resyncs == 1

    def test_the_peer_talks_and_is_answered(self, pair):
        pair.lock()
        if pair.role is Role.HOST:  # the host arms, the rig acks
            assert pair.a.send(ArmCommand(arm=True))
            cmds = recv_until(pair.b, lambda g: any(isinstance(f, ArmCommand) for f in g))
            assert any(isinstance(f, ArmCommand) and f.arm for f in cmds)
            pair.b.send(CommandAck(400, AckResult.ACCEPTED))
            acks = recv_until(pair.a, lambda g: any(isinstance(f, CommandAck) for f in g))
            assert any(isinstance(f, CommandAck) for f in acks)
        else:
            pair.b.send(ArmCommand(arm=True))
            cmds = recv_until(pair.a, lambda g: any(isinstance(f, ArmCommand) for f in g))
            assert any(isinstance(f, ArmCommand) and f.arm for f in cmds)
            assert pair.a.send(CommandAck(400, AckResult.ACCEPTED))

    def test_read_budget_bounds_one_cycle(self, pair):
        pair.lock()
        pair.a.budget = ReadBudget(frames=8, bytes=65536, drain=4096)
        n = 150  # fewer than a loopback socket buffer holds: the kernel drops none
        for seq in range(1, n + 1):
            pair.b.send(stream_frame(pair.b.role, seq))
        time.sleep(0.05)  # let the queued frames arrive (real sockets and bus threads)
        pair.a.begin_cycle()
        first = pair.a.recv(0.0)
        per_frame = 3 if pair.backend == "can" and pair.b.role is Role.RIG else 1
        assert len(first) <= 8
        assert pair.a.counters.budget_dropped > 0
        assert len(first) * per_frame + pair.a.counters.budget_dropped >= n * per_frame - 8
        pair.a.begin_cycle()
        assert pair.a.recv(0.0) == []  # the rest was dropped, not left to pile up

    def test_counters_and_idempotent_close(self, pair):
        pair.lock()
        pair.b.send(stream_frame(pair.b.role, 1))
        recv_until(pair.a, lambda g: len(g) >= 1)
        assert pair.a.counters.tx_frames >= 1 and pair.a.counters.rx_frames >= 2
        assert pair.a.bad_frames() == 0
        pair.a.close()
        pair.a.close()
        assert pair.a.closed
        with pytest.raises(LinkError):
            pair.a.send(ArmCommand(arm=False))
        with pytest.raises(LinkError):
            pair.a.recv(0.0)


@pytest.mark.parametrize("role", [Role.HOST, Role.RIG])
def test_a_stranger_claiming_the_peer_s_ids_is_a_conflict_and_never_answered(role):
    """MAVLink over UDP: a second sender with the peer's ids from another port is counted
    as a conflict, before the lock and after it (the peer's datagrams then come on a
    socket connected to it, everybody else's on a sentinel socket read with a budget), and
    never delivered; replies keep going to the peer, whatever the stranger sends."""
    a = open_link("mavlink:udpin:127.0.0.1:0", role)
    port = a.endpoint.local_address[1]
    b = open_link(f"mavlink:udpout:127.0.0.1:{port}", other(role))
    try:
        stranger = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        codec = MavlinkCodec(b.system_id, b.component_id, target_system=a.system_id)
        # queued before the lock: the stranger's frames and the peer's heartbeat
        stranger.sendto(codec.encode(stream_frame(b.role, 7)), ("127.0.0.1", port))
        b.send(b.heartbeat(NodeState.STANDBY, False))
        stranger.sendto(codec.encode(stream_frame(b.role, 8)), ("127.0.0.1", port))
        recv_until(a, lambda g: a.peer is not None)
        assert a.peer is not None and a.peer.address == b.endpoint.local_address
        got = drain(a)
        assert all(getattr(f, "seq", None) not in (7, 8) for f in got)
        assert a.counters.peer_conflicts == 1 and a.counters.not_peer == 1
        # after the lock: garbage at a high rate and the peer's ids from another port
        stranger.sendto(codec.encode(stream_frame(b.role, 9)), ("127.0.0.1", port))
        for _ in range(200):  # beyond 16 a read: dropped unread, counted
            stranger.sendto(b"\x00", ("127.0.0.1", port))
        a.send(a.heartbeat(NodeState.STANDBY, False))
        assert recv_until(b, lambda g: len(g) >= 1)  # the reply went to the peer
        assert all(getattr(f, "seq", None) != 9 for f in drain(a))
        assert a.counters.not_peer >= 201 and a.counters.peer_conflicts == 2
        stranger.close()
    finally:
        a.close()
        b.close()


def test_the_lock_is_released_after_the_peer_s_silence():
    now = [0.0]
    a = open_link("mavlink:udpin:127.0.0.1:0", Role.HOST, clock=lambda: now[0])
    port = a.endpoint.local_address[1]
    b = open_link(f"mavlink:udpout:127.0.0.1:{port}", Role.RIG)
    c = None
    try:
        b.send(b.heartbeat(NodeState.STANDBY, False))
        recv_until(a, lambda g: a.peer is not None)
        first = a.peer
        now[0] = 3.5  # the rig went silent for longer than the 3 s peer timeout
        b.close()
        assert a.recv(0.0) == [] and a.peer is None  # released: listening to all again
        c = open_link(f"mavlink:udpout:127.0.0.1:{port}", Role.RIG)  # a new rig process
        c.send(c.heartbeat(NodeState.STANDBY, False))
        recv_until(a, lambda g: a.peer is not None and a.peer != first)
        assert a.peer is not None and a.peer.address == c.endpoint.local_address
        assert a.counters.peer_lost == 1 and a.counters.peer_locks == 2
    finally:
        a.close()
        b.close()
        if c is not None:
            c.close()


def test_unknown_scheme_is_a_config_error():
    with pytest.raises(ConfigError, match="unknown link"):
        open_service_link("carrier-pigeon:coo")


def test_unknown_option_is_a_config_error():
    with pytest.raises(ConfigError, match="unknown option"):
        open_service_link("mavlink:udpin:127.0.0.1:0", tlog_path="x")


def test_backends_are_imported_lazily():
    import subprocess
    import sys

    code = ("import sys; from trms_hil.links import open_link; l = open_link('inproc'); "
            "print('can' in sys.modules, 'firmware_iface.link.mavlink' in sys.modules)")  # fmt: skip
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["False", "False"]


def test_inproc_link_answers_in_lockstep_and_drops_resends():
    with open_service_link("inproc") as lk:
        (f0,) = lk.recv(0.0)
        assert f0.rig_time_us == 0 and f0.status & StatusFlags.LOCKSTEP
        assert lk.send(ActuatorFrame(1, f0.seq, 0.0, 0.0, ModeFlags.NONE))
        (f1,) = lk.recv(0.0)
        assert (f1.seq, f1.rig_time_us) == (f0.seq + 1, 10_000)
        lk.send(ActuatorFrame(2, f0.seq, 0.0, 0.0, ModeFlags.NONE))  # stale echo
        assert lk.recv(0.0) == []  # the rig resent its current sample: a duplicate
        assert lk.seq_counters.duplicates == 1
        lk.send(ArmCommand(arm=True))
        (ack,) = lk.recv(0.0)
        assert isinstance(ack, CommandAck) and ack.result == AckResult.ACCEPTED
    assert lk.closed


def test_tlog_frame_splitter_cuts_streams_into_frames():
    """The .tlog gets one record per frame whatever the transport delivered at once."""
    from firmware_iface.link.mavlink import FrameSplitter

    codec = MavlinkCodec(1, 1)
    frames = [codec.encode_sensor(stream_frame(Role.RIG, k)) for k in range(3)]
    stream = b"\x00junk" + b"".join(frames)
    sp = FrameSplitter()
    got = sp.feed(stream[:20]) + sp.feed(stream[20:50]) + sp.feed(stream[50:])
    assert got == frames
