"""The pacers (trms_hil.runtime.pacing): "pacing returns frames and time". Clocks and
sleeps are injected; the link is a real one (python-can's virtual bus, the rig's end
sending), so a Tick carries what the link really delivered."""

from __future__ import annotations

import itertools

import pytest

from firmware_iface.frames import SensorFrame
from trms_hil.runtime.pacing import LockstepPacer, RealTimePacer, Tick

T = 0.01


class Clock:
    """A test clock: ``sleep`` advances it; ``step`` is added at every reading."""

    def __init__(self, t: float = 100.0, step: float = 0.0) -> None:
        self.t = t
        self.step = step
        self.slept: list[float] = []

    def __call__(self) -> float:
        self.t += self.step
        return self.t

    def sleep(self, dt: float) -> None:
        self.slept.append(dt)
        self.t += dt


def sample(seq: int, t_s: float) -> SensorFrame:
    return SensorFrame(seq, round(t_s * 1e6), 0.1, 0.2, 0.0, 0.0, 50.0, -20.0, 1)


# ------------------------------------------------------------------ real time
def test_realtime_ticks_on_absolute_deadlines_with_the_frames_that_came(pair):
    host, rig = pair
    clock = Clock()
    p = RealTimePacer(T, clock=clock, sleep=clock.sleep, spin_s=0.0)
    assert p.start() == 100.0
    tick = p.next_cycle(host)  # deadline t0: at once, nothing sent yet
    assert isinstance(tick, Tick) and tick.now_s == 0.0 and tick.frames == []
    rig.send(sample(0, 0.0))
    rig.send(sample(1, 0.01))
    clock.t += 0.004  # 4 ms of work in the cycle
    tick = p.next_cycle(host)
    assert tick.now_s == pytest.approx(T) and clock.slept[-1] == pytest.approx(0.006)
    assert [f.seq for f in tick.frames] == [0, 1] and tick.t_read > 0
    assert p.stats.cycles == 2 and p.stats.overruns == 0 and p.stats.max_lateness_s == 0.0


def test_realtime_counts_overruns_and_skips_missed_deadlines_never_bunching(pair):
    host, _rig = pair
    clock = Clock()
    p = RealTimePacer(T, clock=clock, sleep=clock.sleep, spin_s=0.0)
    p.start()
    p.next_cycle(host)  # k = 0
    clock.t += T + 0.0005  # 0.5 ms late: within 10 % of a period, no overrun
    assert p.next_cycle(host).now_s == pytest.approx(T + 0.0005)
    assert p.stats.overruns == 0
    clock.t = 100.0 + 2 * T + 0.0015  # 1.5 ms late: an overrun
    p.next_cycle(host)
    assert p.stats.overruns == 1 and p.stats.skipped_deadlines == 0
    clock.t = 100.0 + 3 * T + 2.5 * T  # 2.5 periods late: deadlines 4 and 5 are skipped
    tick = p.next_cycle(host)
    assert tick.now_s == pytest.approx(5.5 * T)
    assert p.stats.skipped_deadlines == 2 and p.stats.overruns == 2
    assert p.stats.max_lateness_s == pytest.approx(2.5 * T)
    # the next cycle is at deadline 6, not at 4 and 5 in a burst
    tick = p.next_cycle(host)
    assert tick.now_s == pytest.approx(6 * T) and clock.slept[-1] == pytest.approx(0.5 * T)
    assert p.stats.cycles == 5


def test_realtime_idle_s_is_the_time_to_the_loops_next_wake_up(pair):
    # what the recorder's writer reads (from its thread) to keep its steps out of the way
    host, _rig = pair
    clock = Clock()
    p = RealTimePacer(T, clock=clock, sleep=clock.sleep, spin_s=0.002)
    assert p.idle_s() == float("inf")  # not started: no wake-up to keep clear of
    p.start()
    p.next_cycle(host)  # the cycle of deadline t0
    clock.t += 0.003  # 3 ms of work: the loop wakes at t0 + T - spin, 5 ms from now
    assert p.idle_s() == pytest.approx(T - 0.002 - 0.003)
    clock.t += 0.006  # in its spin: the loop runs now
    assert p.idle_s() == pytest.approx(-0.001)


@pytest.mark.parametrize("period", [0.0, -1.0, float("nan"), float("inf")])
def test_a_bad_period_is_refused(period):
    with pytest.raises(ValueError, match="period_s"):
        RealTimePacer(period)
    with pytest.raises(ValueError, match="period_s"):
        LockstepPacer(period)


# ------------------------------------------------------------------ lockstep
def test_lockstep_ticks_on_each_new_sample_with_the_rig_clock(pair):
    host, rig = pair
    p = LockstepPacer(T, spin_s=0.0, timeout_s=0.5)
    for k in (0, 1, 2):
        rig.send(sample(k, k * T))
        tick = p.next_cycle(host)
        assert tick is not None and tick.now_s == pytest.approx(k * T)
        assert [f.seq for f in tick.frames if isinstance(f, SensorFrame)] == [k]
    rig.send(sample(3, 7 * T))  # a drop-out: the rig clock jumped, and so does the loop's
    assert p.next_cycle(host).now_s == pytest.approx(7 * T)
    assert p.stats.cycles == 4 and p.stats.clock_restarts == 0 and p.stats.lockstep_resends == 0


def test_lockstep_keeps_time_monotone_when_the_rig_clock_restarts(pair):
    """A rebooted rig (numbering and clock from 0, resynchronised by the link after 3
    frames): the loop's time goes on one period past the last, then follows the rig."""
    host, rig = pair
    p = LockstepPacer(T, spin_s=0.0, timeout_s=0.5)
    for k in range(3):
        rig.send(sample(5000 + k, (5000 + k) * T))
        p.next_cycle(host)
    for k in range(3):  # the restarted stream: two candidates, the third confirms
        rig.send(sample(k, k * T))
    tick = p.next_cycle(host)
    assert host.seq_counters.resyncs == 1
    assert tick.now_s == pytest.approx(5002 * T + T) and p.stats.clock_restarts == 1
    rig.send(sample(3, 3 * T))
    assert p.next_cycle(host).now_s == pytest.approx(5002 * T + T + T)


def test_lockstep_resends_on_silence_and_ends_when_the_rig_is_gone(pair):
    host, rig = pair
    clock = Clock(step=0.001)  # each reading is 1 ms on
    sent: list[float] = []
    p = LockstepPacer(T, resend=lambda: sent.append(clock.t), spin_s=0.0, timeout_s=0.02,
                      silent_s=0.1, clock=clock)  # fmt: skip
    rig.send(sample(0, 0.0))
    assert p.next_cycle(host).now_s == 0.0
    rig.send(sample(0, 0.0))  # the rig repeats the answered sample: our answer was lost
    assert p.next_cycle(host) is None  # then silence: gone after silent_s of its clock
    assert p.stats.lockstep_resends == len(sent) >= 4  # once on the repeat, then per timeout
    assert host.seq_counters.duplicates == 1
    gaps = [b - a for a, b in itertools.pairwise(sent[1:])]
    assert all(g >= 0.02 - 1e-9 for g in gaps)  # never faster than timeout_s


def test_lockstep_waits_startup_s_for_the_first_sample(pair):
    host, _rig = pair
    clock = Clock(step=0.01)
    p = LockstepPacer(T, spin_s=0.0, timeout_s=0.005, silent_s=0.1, startup_s=1.0, clock=clock)
    assert p.next_cycle(host) is None
    assert clock.t - 100.0 >= 1.0  # silent_s does not apply before the first sample


def test_lockstep_counts_the_wait_for_the_first_sample_once(pair):
    """The wall time the first cycle waited for the rig's first sample (a rig process
    starting up) is in the stats, apart from the stepping (bench loop's figures)."""
    host, rig = pair
    clock = Clock(step=0.001)  # each reading is 1 ms on
    resends: list[float] = []

    def resend() -> None:  # the rig comes up after the host's third resend
        resends.append(clock.t)
        if len(resends) == 3:
            rig.send(sample(0, 0.0))

    p = LockstepPacer(T, resend, spin_s=0.0, timeout_s=0.003, startup_s=10.0, clock=clock)
    t0 = clock.t
    assert p.next_cycle(host) is not None
    first = p.stats.first_sample_wait_s
    assert resends[2] - t0 <= first <= clock.t - t0
    rig.send(sample(1, T))
    assert p.next_cycle(host) is not None and p.stats.first_sample_wait_s == first
