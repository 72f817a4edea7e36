"""The sequence tracker: one bad frame never poisons a stream; restarts, wraps and second
senders are counted and handled as documented (firmware_iface.link.sequence). Time is
injected; no sockets."""

from __future__ import annotations

from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_iface.link.sequence import SequenceTracker

T = 10_000  # µs per period


class Clock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


def feed(tr: SequenceTracker, frames, clock=None, dt=0.01):
    out = []
    for seq, t in frames:
        if clock is not None:
            clock.t += dt
        if tr.admit(seq, t):
            out.append(seq)
    return out


@settings(max_examples=300, deadline=None)
@given(
    n=st.integers(5, 60),
    at=st.integers(0, 59),
    bad_seq=st.integers(0, 2**32 - 1),
    bad_t=st.integers(0, 2**64 - 1),
)
def test_one_bad_frame_anywhere_never_hides_a_genuine_frame(n, at, bad_seq, bad_t):
    """Finding: one frame with sequence +1e6 made every genuine frame stale until restart,
    and one with time_us = 1e12 ended a lockstep run. Whatever its numbers, one frame
    inserted anywhere into a genuine stream is dropped and costs no genuine frame, unless
    it happens to continue the stream (then it only shadows the frames it overtook)."""
    at = min(at, n)
    genuine = [(1000 + k, (1000 + k) * T) for k in range(n)]
    stream = [*genuine[:at], (bad_seq, bad_t), *genuine[at:]]
    clock = Clock()
    tr = SequenceTracker(clock=clock)
    taken = []
    for i, (seq, t) in enumerate(stream):
        clock.t += 0.01
        if tr.admit(seq, t):
            taken.append(i)
    bad_taken = at in taken
    got = {stream[i] for i in taken if i != at}
    lost = [g for g in genuine if g not in got]
    if not bad_taken:
        assert lost == []
    else:
        assert _fits(bad_seq, bad_t, genuine, at)
        if at:
            shadowed = (bad_seq - genuine[at - 1][0]) & 0xFFFFFFFF
        else:  # it was the stream's first frame: the genuine ones resync after quiet_s
            shadowed = round(tr.quiet_s / 0.01)
        assert len(lost) <= shadowed + tr.confirm + 1


def _fits(seq, t, genuine, at):
    """The bad frame continues the stream where it was inserted (or is its first frame)."""
    if at == 0:
        return True
    prev_s, prev_t = genuine[at - 1]
    return 0 < ((seq - prev_s) & 0xFFFFFFFF) <= 1000 and 0 < t - prev_t <= 10_000_000


def test_genuine_frames_after_a_far_jump_all_arrive():
    clock = Clock()
    tr = SequenceTracker(clock=clock)
    frames = [(1, T), (2, 2 * T), (1_000_002, 3 * T), (3, 3 * T), (4, 4 * T)]
    assert feed(tr, frames, clock) == [1, 2, 3, 4]
    assert tr.counters.seq_jumps == 1
    clock2 = Clock()
    tr2 = SequenceTracker(clock=clock2)
    frames = [(1, T), (2, 2 * T), (3, 10**12), (3, 3 * T), (4, 4 * T)]  # a clock leap
    assert feed(tr2, frames, clock2) == [1, 2, 3, 4]
    c = tr2.counters  # the leap is one jump (a candidate that never confirms), no resync
    assert (c.seq_jumps, c.resyncs, c.duplicates, c.stale, c.stream_conflicts) == (1, 0, 0, 0, 0)


def test_a_backward_clock_jump_with_the_sequence_going_on_is_a_resync():
    """The rig's clock steps back (its time base restarted) while its numbering goes on:
    the frames are in sequence by number but not by time, so they are jumps; three of
    them in sequence with each other while the old stream is silent replace it (the
    service fails safe on the resync: RIG_RESYNC), and the stream goes on from there."""
    clock = Clock()
    tr = SequenceTracker(clock=clock)
    before = [(k, (100 + k) * T) for k in range(1, 4)]
    after = [(k, (k - 4) * T) for k in range(4, 9)]  # seq 4.. at rig time 0, T, ...
    assert feed(tr, before + after, clock) == [1, 2, 3, 6, 7, 8]
    c = tr.counters
    assert (c.seq_jumps, c.resyncs, c.stale, c.duplicates) == (2, 1, 0, 0)
    assert c.seq_gaps == 0 and c.accepted == 6
    # one frame back in time alone (the sequence going on) never resynchronises
    tr2 = SequenceTracker(clock=Clock())
    got = feed(tr2, [(1, 5 * T), (2, 6 * T), (3, 2 * T), (4, 7 * T), (5, 8 * T)])
    assert got == [1, 2, 4, 5] and tr2.counters.resyncs == 0 and tr2.counters.seq_jumps == 1


def test_wrap_is_continuity():
    tr = SequenceTracker(clock=Clock())
    top = 2**32 - 2
    assert feed(tr, [(top, T), (top + 1, 2 * T), (0, 3 * T), (1, 4 * T)]) == [top, top + 1, 0, 1]
    assert tr.counters.seq_gaps == 0


def test_reboot_far_from_the_old_numbers_resyncs_after_three_frames():
    clock = Clock()
    tr = SequenceTracker(clock=clock)
    old = [(5000 + k, (5000 + k) * T) for k in range(3)]
    new = [(k, k * T) for k in range(5)]
    assert feed(tr, old + new, clock) == [5000, 5001, 5002, 2, 3, 4]
    assert tr.counters.resyncs == 1


def test_reboot_near_the_old_numbers_waits_for_the_old_stream_to_fall_quiet():
    """Restarted frames that look like old ones are stale while the stream is alive; once
    it has been silent for quiet_s, the restarted stream takes over."""
    clock = Clock()
    tr = SequenceTracker(clock=clock, quiet_s=0.5)
    assert feed(tr, [(50, 50 * T), (51, 51 * T)], clock) == [50, 51]
    assert feed(tr, [(0, 0), (1, T)], clock) == []  # 10 ms after the old stream: stale
    assert tr.counters.stale == 2
    clock.t += 0.6
    assert feed(tr, [(2, 2 * T), (3, 3 * T)], clock) == [3]
    assert tr.counters.resyncs == 1


def test_a_lockstep_rig_that_restarted_resends_its_first_sample():
    """A lockstep rig after a reboot repeats sample 0 until answered: heard again after the
    quiet time, it becomes the stream."""
    clock = Clock()
    tr = SequenceTracker(clock=clock, quiet_s=0.5)
    assert feed(tr, [(7000, 7000 * T)], clock) == [7000]
    clock.t += 0.25
    assert not tr.admit(0, 0)
    clock.t += 0.5
    assert tr.admit(0, 0)
    assert tr.counters.resyncs == 1


def test_two_live_streams_are_a_conflict_never_a_resync():
    """A second sender of the stream (CAN has no addresses) interleaved with the genuine
    one: its frames confirm among themselves while the old stream is alive."""
    clock = Clock()
    tr = SequenceTracker(clock=clock)
    frames = []
    for k in range(10):
        frames.append((100 + k, (100 + k) * T))
        frames.append((90_000 + k, (90_000 + k) * T))
    got = feed(tr, frames, clock)
    assert got == [100 + k for k in range(10)]
    assert tr.counters.stream_conflicts >= 1 and tr.counters.resyncs == 0


def test_reordered_frames_are_stale_not_a_conflict():
    clock = Clock()
    tr = SequenceTracker(clock=clock)
    order = [1, 2, 4, 3, 6, 5, 8, 7, 10, 9, 12, 11]
    got = feed(tr, [(s, s * T) for s in order], clock)
    assert got == [1, 2, 4, 6, 8, 10, 12]
    assert tr.counters.stale == 5 and tr.counters.stream_conflicts == 0
