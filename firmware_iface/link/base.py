"""The Link protocol (in the spirit of python-can's BusABC), shared by both ends of the wire.

A backend implements :meth:`Link._send_frame` and :meth:`Link._recv` (plus optionally
:meth:`Link._close`); the base class gives idempotent :meth:`Link.close`, the context
manager, the counters and three protections every link has, whatever its wire:

- **Peer locking** (:class:`PeerLock`): a link binds to one peer, by address, system id
  and component id, on the peer's first valid heartbeat (or, with MAVLink signing on, its
  first authenticated frame). Everything else is counted (``not_peer``) and dropped; a
  frame that claims the locked peer's ids from another address is a conflict
  (``peer_conflicts``: a second rig, or a spoofer). A lock is released after ``timeout_s``
  of silence from the peer (``peer_lost``), so that a restarted peer can be found again.
- **Read budget** (:class:`ReadBudget`): one cycle decodes at most ``frames`` frames and
  ``bytes`` bytes of input; what is still queued after that is read and dropped without
  decoding, up to ``drain`` datagrams (``budget_dropped``), so a flood costs a bounded
  time per cycle and never piles up.
- **Sequence tracking** (:class:`~firmware_iface.link.sequence.SequenceTracker`): the
  peer's sensor stream (host role) or actuator stream (rig role) is delivered strictly in
  order; duplicates, stale frames and out-of-sequence jumps are counted and dropped, and a
  restarted peer (reboot, wrap, clock jump) is resynchronised without letting one bad frame
  poison the stream.

Roles: a ``host`` link (the HIL service) sends actuator frames, arm commands and host
heartbeats and receives sensor frames, acks and rig heartbeats; a ``rig`` link (the virtual
rig, or firmware) the other way round.
"""

from __future__ import annotations

import enum
import time
from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import asdict, dataclass
from typing import Any

from firmware_iface.errors import LinkError, TransportError
from firmware_iface.frames import (
    ActuatorFrame,
    Frame,
    Heartbeat,
    NodeRole,
    NodeState,
    SensorFrame,
)
from firmware_iface.link.sequence import SequenceCounters, SequenceTracker


class Role(enum.Enum):
    """Which end of the link this is."""

    HOST = "host"
    RIG = "rig"

    @classmethod
    def parse(cls, value: Role | str) -> Role:
        """``Role`` from a role or its name ("host", "rig")."""
        if isinstance(value, Role):
            return value
        try:
            return cls(value)
        except ValueError:
            raise LinkError(f"link role {value!r}: expected 'host' or 'rig'") from None


#: A peer lock is released after this much silence from the peer (the rig's host timeout).
DEFAULT_PEER_TIMEOUT_S = 3.0

#: The heartbeat role a link of each role locks to.
PEER_NODE_ROLE = {Role.HOST: NodeRole.RIG, Role.RIG: NodeRole.HOST}


@dataclass
class LinkCounters:
    """Frames through a link (cumulative).

    Attributes
    ----------
    tx_frames, rx_frames : int
        Frames sent, and frames delivered to the caller.
    send_errors, recv_errors : int
        The transport refused a send or a receive.
    tx_no_peer : int
        Sends dropped because no peer is known yet (a ``udpin`` link before its lock).
    peer_locks, peer_lost : int
        Times a peer was locked, and locks released after the peer went silent.
    not_peer : int
        Frames dropped because they came from another than the locked peer (or before
        any lock).
    peer_conflicts : int
        Frames dropped that claimed the locked peer's ids from another address.
    budget_dropped : int
        Datagrams/messages dropped unread beyond the read budget of a cycle.
    duplicates, stale, seq_gaps, seq_jumps, resyncs, stream_conflicts : int
        The sequence tracker's counts (:class:`~firmware_iface.link.sequence.SequenceCounters`).
    """

    tx_frames: int = 0
    rx_frames: int = 0
    send_errors: int = 0
    recv_errors: int = 0
    tx_no_peer: int = 0
    peer_locks: int = 0
    peer_lost: int = 0
    not_peer: int = 0
    peer_conflicts: int = 0
    budget_dropped: int = 0

    def to_json(self) -> dict[str, int]:
        """The counters as a dict."""
        return asdict(self)


@dataclass(frozen=True)
class ReadBudget:
    """Input a link takes in one cycle.

    Attributes
    ----------
    frames : int
        Frames decoded per cycle (default 64; a cycle needs one sensor frame).
    bytes : int
        Input bytes decoded per cycle (default 64 KiB).
    drain : int
        Beyond the budget, queued datagrams/messages read and dropped per cycle (default
        4096; the kernel's socket buffer holds a few hundred small datagrams).
    """

    frames: int = 64
    bytes: int = 65536
    drain: int = 4096

    def __post_init__(self) -> None:
        for name in ("frames", "bytes", "drain"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise LinkError(f"read budget {name}: {v!r} must be an integer >= 1")


@dataclass(frozen=True)
class Peer:
    """The peer a link is locked to."""

    address: Any
    system_id: int
    component_id: int


class PeerLock:
    """Which sender a link listens to (see the module docstring).

    Parameters
    ----------
    role : Role
        Our role; we lock to heartbeats of the other role.
    expected_system : int or None
        Only this system id can become the peer (None: any).
    timeout_s : float
        The lock is released after this much silence from the peer.
    lock_on_any : bool
        Any admitted frame may lock (MAVLink with signing on: every frame that passed the
        codec is authenticated).
    clock : callable
        Monotonic clock in s.
    counters : LinkCounters
    """

    def __init__(
        self,
        role: Role,
        expected_system: int | None,
        timeout_s: float,
        counters: LinkCounters,
        *,
        lock_on_any: bool = False,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.node_role = PEER_NODE_ROLE[role]
        self.expected_system = expected_system
        self.timeout_s = timeout_s
        self.lock_on_any = lock_on_any
        self.clock = clock
        self.counters = counters
        self.peer: Peer | None = None
        self.last_heard = 0.0
        self.epoch = 0
        #: called with the new Peer, or None when the lock is released
        self.on_change: Callable[[Peer | None], None] | None = None
        #: the peer's ``system_id << 8 | component_id`` (-1: not locked)
        self.ident = -1

    @property
    def locked(self) -> bool:
        return self.peer is not None

    def lock(self, peer: Peer) -> None:
        """Lock to ``peer`` now (also used for links whose peer is known in advance)."""
        self.peer = peer
        self.ident = peer.system_id << 8 | peer.component_id
        self.last_heard = self.clock()
        self.epoch += 1
        self.counters.peer_locks += 1
        if self.on_change is not None:
            self.on_change(peer)

    def release(self) -> None:
        """Forget the peer."""
        if self.peer is not None:
            self.peer = None
            self.ident = -1
            self.counters.peer_lost += 1
            if self.on_change is not None:
                self.on_change(None)

    def expire(self, now: float) -> None:
        """Release the lock if the peer has been silent for ``timeout_s``."""
        if self.peer is not None and now - self.last_heard > self.timeout_s:
            self.release()

    def admit(self, frame: Any, address: Any, ident: int) -> bool:
        """Whether ``frame`` from ``address`` with ``ident`` (``sysid << 8 | compid``, or
        -1 when the wire carries no ids for this frame) comes from the peer."""
        peer = self.peer
        if peer is None:
            sysid = ident >> 8
            if ident >= 0 and (self.expected_system is None or sysid == self.expected_system):
                if self.lock_on_any or (
                    type(frame) is Heartbeat and frame.role is self.node_role
                ):
                    self.lock(Peer(address, sysid, ident & 0xFF))
                    return True
            self.counters.not_peer += 1
            return False
        if ident >= 0 and ident != self.ident:
            self.counters.not_peer += 1
            return False
        if address != peer.address:
            if ident >= 0:
                self.counters.peer_conflicts += 1
            else:
                self.counters.not_peer += 1
            return False
        self.last_heard = self.clock()
        return True


#: Time stamps of a raw traffic log: ``wall`` (the Unix clock when the frame passed) or
#: ``rig`` (lockstep: the rig's own clock, see :class:`TapClock`).
TAP_TIMES = ("wall", "rig")


class TapClock:
    """Time stamps for a link's raw traffic log.

    ``wall``: ``time.time()`` when a frame is sent or received. ``rig``: the Unix time the
    link was opened plus the rig time of the newest sensor sample that passed (sent by a
    rig link, or received from the locked peer by a host link): a lockstep run's log then
    carries the run's own time line (samples exactly one period apart, however fast the
    run went), not the wall clock of a run 100 times faster than real time. A frame of
    ours is stamped with the sample it answers.

    Raises
    ------
    TransportError
        An unknown mode.
    """

    __slots__ = ("_rig_s", "_t0", "rig")

    def __init__(self, mode: str = "wall") -> None:
        if mode not in TAP_TIMES:
            raise TransportError(f"tap time {mode!r}: expected one of {', '.join(TAP_TIMES)}")
        self.rig = mode == "rig"
        self._t0 = time.time()
        self._rig_s = 0.0

    def saw(self, frame: Any) -> None:
        """Follow the rig's clock (a no-op unless ``rig``)."""
        if self.rig and type(frame) is SensorFrame:
            self._rig_s = frame.rig_time_us * 1e-6

    def now(self, t_unix_s: float | None = None) -> float:
        """The stamp of a frame passing now (``t_unix_s``: its own wall stamp, if any)."""
        if self.rig:
            return self._t0 + self._rig_s
        return time.time() if t_unix_s is None else t_unix_s


class Link(ABC):
    """One end of the service-rig connection, exchanging :mod:`firmware_iface.frames`.

    Parameters
    ----------
    url : str
        What the link is (for messages and summaries).
    role : Role or str
        ``host`` or ``rig``.
    peer_system : int or None
        Only this system id (CAN: node id) can become the peer; None: any.
    peer_timeout_s : float
        Release the peer lock after this much silence (default 3 s).
    budget : ReadBudget, optional
    track_sequence : bool
        Deliver the peer's stream (sensor frames for a host, actuator frames for a rig)
        through a :class:`SequenceTracker` (default True).
    clock : callable
        Monotonic clock in s (peer timeout, resynchronisation; injected in tests).
    """

    #: True if the peer advances only when it receives an actuator frame (lockstep).
    lockstep_capable: bool = False
    #: The backend's decoder, if it has one with ``counters`` (firmware_iface codecs).
    codec: Any = None
    #: Our identity (MAVLink system/component id; CAN node id and 1); backends set it.
    system_id: int = 0
    component_id: int = 1

    def __init__(
        self,
        url: str,
        role: Role | str = Role.HOST,
        *,
        peer_system: int | None = None,
        peer_timeout_s: float = DEFAULT_PEER_TIMEOUT_S,
        lock_on_any: bool = False,
        budget: ReadBudget | None = None,
        track_sequence: bool = True,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.url = url
        self.role = Role.parse(role)
        if not (peer_timeout_s > 0 and peer_timeout_s < float("inf")):
            raise LinkError(f"peer_timeout_s {peer_timeout_s!r} must be a positive number")
        self.counters = LinkCounters()
        self.seq_counters = SequenceCounters()
        self.peer_lock = PeerLock(self.role, peer_system, peer_timeout_s, self.counters,
                                  lock_on_any=lock_on_any, clock=clock)  # fmt: skip
        self.peer_lock.on_change = self._on_peer_change
        self.budget = budget if budget is not None else ReadBudget()
        self.clock = clock
        self.tracker: SequenceTracker | None = (
            SequenceTracker(counters=self.seq_counters, clock=clock) if track_sequence else None
        )
        self._stream_type: type = SensorFrame if self.role is Role.HOST else ActuatorFrame
        self._closed = False
        self._frames_left = self.budget.frames
        self._bytes_left = self.budget.bytes
        self._per_call_budget = True
        #: perf_counter time at which the last frame was encoded, just before the
        #: transmit syscall (backends set it; the loop's compute time ends there)
        self.t_encoded = 0.0

    # ---- primitives a backend implements
    @abstractmethod
    def _send_frame(self, frame: Frame) -> None:
        """Encode and transmit one frame."""

    @abstractmethod
    def _recv(self, timeout_s: float) -> list[Any]:
        """Wait up to ``timeout_s`` for input; return every frame admitted (maybe none).

        Backends take input while :meth:`_take_budget` allows and call
        :meth:`_drain` for the rest.
        """

    def _close(self) -> None:  # noqa: B027 - optional hook
        """Release resources (called once)."""

    def _peer_changed(self, peer: Peer | None) -> None:  # noqa: B027 - optional hook
        """The peer lock changed (a backend connects or un-connects its socket)."""

    def _on_peer_change(self, peer: Peer | None) -> None:
        if self.tracker is not None:
            self.tracker.reset()
        self._peer_changed(peer)

    @property
    def peer(self) -> Peer | None:
        """The peer this link is locked to (None: not locked)."""
        return self.peer_lock.peer

    def _drain(self) -> int:
        """Drop queued input unread, up to the budget's ``drain``; return how many."""
        return 0

    # ---- helpers for backends
    def _wait_for_filters(self, timeout_s: float) -> float:
        """``timeout_s``, shortened to the next item a fault filter holds back (delay)."""
        now = None
        for flt in (getattr(self, "_tx_filter", None), getattr(self, "_rx_filter", None)):
            nxt = getattr(flt, "next_due", None)
            due = nxt() if nxt is not None else None
            if due is not None:
                now = self.clock() if now is None else now
                timeout_s = min(timeout_s, max(0.0, due - now))
        return timeout_s

    def _take_budget(self, nbytes: int, nframes: int) -> bool:
        """Charge ``nbytes`` and ``nframes`` to this cycle; False once the budget is spent."""
        self._bytes_left -= nbytes
        self._frames_left -= nframes
        return self._bytes_left > 0 and self._frames_left > 0

    @property
    def budget_left(self) -> bool:
        """Whether the current cycle may still take input."""
        return self._bytes_left > 0 and self._frames_left > 0

    # ---- public API
    def begin_cycle(self) -> None:
        """Start a new read budget (the service calls this once per control cycle; until
        it is first called, every :meth:`recv` gets a fresh budget)."""
        self._per_call_budget = False
        self._frames_left = self.budget.frames
        self._bytes_left = self.budget.bytes

    def heartbeat(self, state: NodeState, armed: bool, status: int = 0) -> Heartbeat:
        """Our heartbeat frame (our ids, our role)."""
        node = NodeRole.HOST if self.role is Role.HOST else NodeRole.RIG
        return Heartbeat(self.system_id, self.component_id, node, state, armed, status)

    def bad_frames(self) -> int:
        """Input frames counted as bad and dropped by the codec."""
        return 0 if self.codec is None else int(self.codec.counters.dropped)

    def codec_counters(self) -> dict[str, int]:
        """The codec's detailed counters (backend specific)."""
        return {} if self.codec is None else dict(asdict(self.codec.counters))

    def all_counters(self) -> dict[str, int]:
        """Link and sequence counters in one dict (summaries)."""
        d = self.counters.to_json()
        d.update(asdict(self.seq_counters))
        return d

    def send(self, frame: Frame) -> bool:
        """Send ``frame``; returns False (and counts) if the transport refused it."""
        if self._closed:
            raise LinkError(f"link {self.url} is closed")
        self.t_encoded = time.perf_counter()
        try:
            self._send_frame(frame)
        except (OSError, TransportError):
            self.counters.send_errors += 1
            return False
        self.counters.tx_frames += 1
        return True

    def input_waiting(self) -> bool:
        """Whether :meth:`recv` may find something now, cheaper than an empty
        ``recv(0.0)`` (a lockstep waiter polls it). True when the backend cannot tell."""
        return True

    def recv(self, timeout_s: float = 0.0) -> list[Any]:
        """Frames that arrived within ``timeout_s`` (0: only what is already there), from
        the peer only, the peer's stream in order."""
        if self._closed:
            raise LinkError(f"link {self.url} is closed")
        if self._per_call_budget:
            self._frames_left = self.budget.frames
            self._bytes_left = self.budget.bytes
        try:
            frames = self._recv(timeout_s)
        except (OSError, TransportError):
            self.counters.recv_errors += 1
            return []
        if self.tracker is not None and frames:
            frames = self._in_sequence(frames)
        self.counters.rx_frames += len(frames)
        return frames

    def _in_sequence(self, frames: list[Any], now: float | None = None) -> list[Any]:
        """``frames`` without the peer's stream frames the sequence tracker drops (the
        other frames pass); ``now``: the clock's time, if just read."""
        tracker = self.tracker
        assert tracker is not None
        stream = self._stream_type
        sensors = stream is SensorFrame
        kept = []
        for f in frames:
            if type(f) is stream:
                g: Any = f
                if not tracker.admit(g.seq, g.rig_time_us if sensors else None, now):
                    continue
            kept.append(f)
        return kept

    def close(self) -> None:
        """Close the link; safe to call more than once."""
        if not self._closed:
            self._closed = True
            self._close()

    @property
    def closed(self) -> bool:
        return self._closed

    def __enter__(self) -> Link:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
