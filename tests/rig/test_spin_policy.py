"""When a lockstep waiter polls (firmware_iface.link.spin.SpinPolicy): it polls while its
yields come back at once, and sleeps in the kernel once a yield ran another task. Clock
and yield are injected: nothing here depends on how fast the machine is."""

from __future__ import annotations

import pytest

from firmware_iface.frames import SensorFrame
from firmware_iface.link.spin import SpinPolicy
from trms_hil.runtime.pacing import LockstepPacer


class Clock:
    def __init__(self) -> None:
        self.t = 50.0

    def __call__(self) -> float:
        return self.t


def test_quiet_yields_keep_polling_a_contended_one_backs_off():
    clock = Clock()

    def quiet() -> None:
        clock.t += 1e-6

    sp = SpinPolicy(0.002, contended_s=20e-6, backoff_s=0.05, clock=clock, yield_=quiet)
    assert sp.until(clock()) == pytest.approx(clock() + 0.002)
    assert all(sp.pause() for _ in range(100)) and sp.contended == 0

    def busy() -> None:  # somebody else ran for a millisecond
        clock.t += 1e-3

    sp.yield_ = busy
    t_yield = clock()
    assert sp.pause() is False and sp.contended == 1
    # no polling for backoff_s after the contended yield, then polling again
    clock.t = t_yield + 0.049
    assert sp.until(clock()) == clock()
    clock.t = t_yield + 0.051
    assert sp.until(clock()) == pytest.approx(clock() + 0.002)


def test_no_spin_never_polls_and_the_default_never_backs_off():
    clock = Clock()

    def slow() -> None:
        clock.t += 1e-3

    assert SpinPolicy(0.002, clock=clock, yield_=slow).pause() is True
    sp = SpinPolicy(0.0, clock=clock)
    assert sp.until(clock()) == clock()
    with pytest.raises(ValueError, match="spin_s"):
        SpinPolicy(float("nan"))


@pytest.mark.parametrize("contended", [False, True])
def test_the_lockstep_pacer_stops_polling_when_the_core_is_wanted(pair, contended):
    """The rig's sample arrives while the pacer yields. A quiet yield: the next poll takes
    it (no blocking wait). A contended one: the pacer's next read is a blocking wait
    (the transport's), which returns with the sample at once."""
    host, rig = pair
    clock = Clock()
    waits: list[float] = []
    recv = host.recv

    def spy(timeout_s: float = 0.0) -> list:
        waits.append(timeout_s)
        return recv(timeout_s)

    host.recv = spy  # type: ignore[method-assign]  # records, the real link reads
    p = LockstepPacer(0.01, spin_s=0.002, timeout_s=0.5, clock=clock)

    def yield_() -> None:
        rig.send(SensorFrame(0, 0, 0.1, 0.2, 0.0, 0.0, 50.0, -20.0, 1))
        clock.t += 1e-3 if contended else 1e-6

    p.spin.yield_ = yield_
    p.spin.contended_s = 20e-6  # the back-off is off by default (DEFAULT_CONTENDED_S)
    tick = p.next_cycle(host)
    assert tick is not None and [f.seq for f in tick.frames if isinstance(f, SensorFrame)] == [0]
    assert waits[0] == 0.0  # it polled first
    if contended:
        assert waits[1] > 0.0 and p.stats.spin_backoffs == 1
        assert p.spin.until(clock()) == clock()  # and the next wait does not poll either
    else:
        assert waits == [0.0, 0.0] and p.stats.spin_backoffs == 0
