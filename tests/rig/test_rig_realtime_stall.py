"""The real-time virtual rig keeps rig time through a stall of its own process.

The runner's steps are driven with the wall time passed in (``start_realtime`` /
``realtime_step``), on python-can's virtual bus, so a stall is a jump of the clock handed
to the step: no sleeps. A run stalled for 8.5 periods must send what an unstalled run
sends, the same samples bit for bit, only late.
"""

from __future__ import annotations

import uuid
from typing import Any

import pytest

from firmware_iface.can.codec import CanCodec
from firmware_iface.frames import (
    ActuatorFrame,
    Heartbeat,
    NodeRole,
    NodeState,
    SensorFrame,
    StatusFlags,
)
from firmware_iface.transport import open_can_bus
from sim.rig import RigConfig, RigCore, RigRunner, open_rig_link
from sim.scenario import load_scenario

HOST = 200
T = 0.01  # the default scenario's period


class Bench:
    """One real-time rig runner and the host's end of its virtual CAN bus."""

    def __init__(self, **cfg: Any) -> None:
        self.channel = f"trms-stall-{uuid.uuid4().hex[:8]}"
        self.host_bus = open_can_bus("virtual", self.channel)
        self.cfg = RigConfig(pacing="realtime", start_armed=True, **cfg)
        self.runner = RigRunner(RigCore(load_scenario("default"), self.cfg, lockstep=False),
                                open_rig_link(f"can:virtual:{self.channel}", self.cfg))  # fmt: skip
        self.codec = CanCodec(HOST)
        self.seq = 0
        self.send(Heartbeat(HOST, 190, NodeRole.HOST, NodeState.ACTIVE, True))

    def send(self, frame: Any) -> None:
        for m in self.codec.encode(frame):
            self.host_bus.send(m)

    def command(self, u1: float, u2: float) -> None:
        self.seq += 1
        self.send(ActuatorFrame(self.seq, 0, u1, u2, 0))

    def sensors(self) -> list[SensorFrame]:
        out = []
        while (m := self.host_bus.recv(0.0)) is not None:
            f = self.codec.decode(m)
            if isinstance(f, SensorFrame):
                out.append(f)
        return out

    def close(self) -> None:
        self.runner.link.close()
        self.host_bus.shutdown()


def _run(bench: Bench, walls: list[float], during: dict[float, Any] | None = None) -> list:
    bench.runner.start_realtime(0.0)
    bench.command(1.5, 1.0)  # applied at rig time 0, after the first sample
    frames = []
    for w in walls:
        if during and w in during:
            during[w](bench)  # what the host sends while the rig is stalled
        reason, _ = bench.runner.realtime_step(w)
        assert reason is None
        frames += bench.sensors()
    return frames


def test_a_stalled_rig_sends_every_sample_it_owed_stamped_with_its_rig_time() -> None:
    steady, stalled = Bench(), Bench()
    try:
        ref = _run(steady, [k * T for k in range(9)])
        late = _run(stalled, [0.0, 0.085])  # 8.5 periods without a look at the clock
    finally:
        steady.close()
        stalled.close()
    assert [f.rig_time_us for f in ref] == [k * 10_000 for k in range(9)]
    # the same samples, bit for bit: the plant integrated through the stall with the
    # command it held, and the sensor model drew the same noise
    assert late == ref
    st = stalled.runner.core.stats
    assert (st.stalls, st.late_samples, st.overruns, st.backlog_dropped) == (1, 7, 7, 0)
    # it woke 75 ms after the deadline of the sample at rig time 10 ms
    assert (st.max_stall_s, st.max_stall_at_s) == (pytest.approx(0.075), pytest.approx(0.01))
    assert st.long_stalls == [[0.01, 0.075]]  # the log the bench matches failsafes against
    assert steady.runner.core.stats.stalls == 0 and steady.runner.core.stats.max_stall_s == 0.0


def test_the_backlog_is_bounded_the_oldest_owed_samples_are_not_sent() -> None:
    steady, stalled = Bench(), Bench(backlog_samples=3)
    try:
        ref = _run(steady, [k * T for k in range(9)])
        late = _run(stalled, [0.0, 0.085])
    finally:
        steady.close()
        stalled.close()
    # samples 1..5 were integrated and measured (the same noise draws) but not sent
    assert late == [ref[0], *ref[6:]]
    assert stalled.runner.core.stats.backlog_dropped == 5


def test_host_frames_queued_during_the_stall_are_not_a_command_timeout() -> None:
    """The rig stalls 150 ms (> its 100 ms command timeout) while the host keeps sending:
    its frames wait in the queue, so the motors are not cut; with the host silent too
    they are, at the owed sample past the timeout (rig time)."""
    alive, silent = Bench(), Bench()
    try:
        got = _run(alive, [0.0, 0.15], {0.15: lambda b: b.command(0.5, 0.5)})
        cut = _run(silent, [0.0, 0.15])
    finally:
        alive.close()
        silent.close()
    assert len(got) == len(cut) == 16
    assert not any(f.status & StatusFlags.MOTOR_CUT_TIMEOUT for f in got)
    assert alive.runner.core.u_cmd == (0.5, 0.5)  # applied at the end of the stall
    flagged = [f.rig_time_us for f in cut if f.status & StatusFlags.MOTOR_CUT_TIMEOUT]
    assert flagged == [k * 10_000 for k in range(11, 16)]  # 0.11 s: first sample > 0.1 s
    assert silent.runner.core.stats.motor_cuts == 1
