"""The rig never keeps an armed state for a new host: a new host process on the same
address (its actuator stream restarts; the CAN demo's service restart, a service restarted
on its fixed udpin port) finds the rig disarmed and is obeyed only after its own ARM.

Real UDP loopback, the rig's lockstep runner in a thread, the hosts driven by hand: host
A locks, arms and drives the rig at 1 V; A's process ends; B opens the same port, sends
its heartbeat and 2 V commands echoing the rig's samples, without an ARM. No sample the
rig takes after B's stream replaced A's may be ARMED, the plant never gets B's voltage,
and after B's ARM it does. (The issue's finding: a new host that sent actuator frames,
no ARM, spun the main rotor from 4 to 138 rad/s.)"""

from __future__ import annotations

import threading
import time

from firmware_iface.frames import (
    ActuatorFrame,
    ArmCommand,
    CommandAck,
    NodeState,
    SensorFrame,
    StatusFlags,
)
from firmware_iface.link import open_link
from sim.rig import RigConfig, RigCore, RigRunner, open_rig_link
from sim.scenario import load_scenario

ARMED = int(StatusFlags.ARMED)
REFUSED = int(StatusFlags.COMMAND_REFUSED)


class Host:
    """A service's end, by hand, as the lockstep pacer does it: every new sample of the
    rig answered once, the last answer sent again when no new sample comes."""

    def __init__(self, url: str) -> None:
        self.link = open_link(url, "host")
        self.seq = 0
        self.samples: list[SensorFrame] = []
        self.acks: list[CommandAck] = []
        self.last: ActuatorFrame | None = None

    def pump(self, timeout_s: float = 0.05) -> list[SensorFrame]:
        new = []
        for f in self.link.recv(timeout_s):
            if isinstance(f, SensorFrame):
                new.append(f)
            elif isinstance(f, CommandAck):
                self.acks.append(f)
        self.samples.extend(new)
        return new

    def heartbeat(self) -> None:
        self.link.send(self.link.heartbeat(NodeState.ACTIVE, False))

    def answer(self, sample: SensorFrame, u_v: float) -> None:
        self.last = ActuatorFrame(self.seq, sample.seq, u_v, u_v, 0)
        self.link.send(self.last)
        self.seq += 1

    def step(self, u_v: float) -> int:
        """Answer what came within 20 ms; resend the last answer if nothing did."""
        new = self.pump(0.02)
        for s in new:
            self.answer(s, u_v)
        if not new and self.last is not None:
            self.link.send(self.last)
        return len(new)

    def drive(self, u_v: float, n: int, deadline_s: float = 10.0) -> None:
        """Answer ``n`` new samples with ``u_v`` (resends of an answered one: again)."""
        done = 0
        end = time.monotonic() + deadline_s
        while done < n:
            assert time.monotonic() < end, f"the rig stopped answering after {done} samples"
            done += self.step(u_v)

    def arm(self, deadline_s: float = 5.0) -> None:
        n = len(self.acks)
        self.link.send(ArmCommand(arm=True, target_system=1))
        end = time.monotonic() + deadline_s
        while len(self.acks) == n:
            assert time.monotonic() < end, "no ACK"
            self.step(0.0)

    def close(self) -> None:
        self.link.close()


def test_a_new_host_process_finds_the_rig_disarmed_and_must_arm_itself():
    a = Host("mavlink:udpin:127.0.0.1:0")
    port = a.link.endpoint.local_address[1]
    cfg = RigConfig(pacing="lockstep", idle_timeout_s=10.0, resend_s=0.01)
    core = RigCore(load_scenario("default"), cfg)
    rig_link = open_rig_link(f"mavlink:udpout:127.0.0.1:{port}", cfg)
    runner = RigRunner(core, rig_link)
    thread = threading.Thread(target=runner.run, daemon=True)
    thread.start()
    b = None
    try:
        end = time.monotonic() + 10
        while not a.samples:  # the rig's heartbeat locks A, its first sample follows
            assert time.monotonic() < end
            a.pump()
        a.heartbeat()  # at once to the newly locked rig: the rig locks A
        a.answer(a.samples[-1], 0.0)
        a.arm()
        a.drive(1.0, 20)
        assert core.armed and core.u_cmd == (1.0, 1.0)
        last_a = a.samples[-1].seq  # the sample A answered last
        a.close()  # A's process ends (no disarm, no safe command)

        b = Host(f"mavlink:udpin:127.0.0.1:{port}")  # a new process on the same port
        end = time.monotonic() + 10
        while not b.samples:  # the rig's next heartbeat locks B; its resends follow
            assert time.monotonic() < end
            b.pump()
        b.heartbeat()
        b.answer(b.samples[-1], 2.0)
        b.drive(2.0, 20)  # B's stream replaces A's after 3 frames; no ARM yet
        taken = [s for s in b.samples if s.seq > last_a + 1]  # sampled after B took over
        assert len(taken) >= 10
        assert all(not s.status & ARMED for s in taken), [(s.seq, s.status) for s in taken]
        assert all(s.status & REFUSED for s in taken)  # B's 2 V refused
        assert not core.armed and core.u_cmd == (0.0, 0.0)
        assert core.stats.host_changes == 1 and rig_link.seq_counters.resyncs == 1
        assert any(w == "disarm:host_changed" for _, w, _ in core.events)

        b.arm()  # a fresh ARM from the new host: now it is obeyed
        b.drive(2.0, 5)
        assert core.armed and core.u_cmd == (2.0, 2.0)
        assert b.samples[-1].status & ARMED and not b.samples[-1].status & REFUSED
    finally:
        runner.stop()
        thread.join(timeout=10)
        rig_link.close()
        a.close()
        if b is not None:
            b.close()
    assert not thread.is_alive()
