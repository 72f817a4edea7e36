"""The virtual rig across processes and buses: real UDP sockets on loopback, python-can's
slcan over pseudo-terminals, python-can's virtual bus in-process.

Every port comes from the OS (bind to 127.0.0.1:0). Waits are bounded by receive timeouts
(the rig answers as fast as it can); no test asserts a duration.
"""

from __future__ import annotations

import json
import os
import select
import subprocess
import sys
import threading
import tty
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from firmware_iface.can.codec import CanCodec
from firmware_iface.frames import (
    AckResult,
    ActuatorFrame,
    ArmCommand,
    CommandAck,
    Heartbeat,
    ModeFlags,
    NodeRole,
    NodeState,
    SensorFrame,
    StatusFlags,
)
from firmware_iface.mavlink.codec import MavlinkCodec
from firmware_iface.mavlink.signing import SigningConfig, write_key
from firmware_iface.transport import UdpInEndpoint, open_can_bus
from sim.rig import RigConfig, RigCore, RigRunner, open_rig_link
from sim.scenario import load_scenario

HOST_SYS = 255


def host_heartbeat(system_id: int = HOST_SYS) -> Heartbeat:
    return Heartbeat(system_id, 190, NodeRole.HOST, NodeState.STANDBY, False)


def rig_cmd(link: str, *extra: str) -> list[str]:
    return [sys.executable, "-m", "trms_hil", "sim", "--link", link, "--json", *extra]


class UdpHost:
    """The host side in the test: a udpin endpoint and a MAVLink codec."""

    def __init__(self, signing: SigningConfig | None = None) -> None:
        self.ep = UdpInEndpoint("127.0.0.1", 0)
        self.port = self.ep.local_address[1]
        self.codec = MavlinkCodec(HOST_SYS, 190, peer_system=1, target_system=1, signing=signing)
        self.seq = 0
        self.last_seq = -1
        self.greeted = False

    def recv_frames(self, timeout_s: float = 10.0) -> list[Any]:
        data = self.ep.recv(timeout_s)
        assert data, "the rig went silent"
        if not self.greeted:  # a rig listens only to a host that announced itself
            self.ep.send(self.codec.encode_heartbeat(host_heartbeat(self.codec.system_id)))
            self.greeted = True
        return self.codec.decode(data)

    def next_sensor(self, timeout_s: float = 10.0) -> tuple[SensorFrame, list[Any]]:
        """The next new sensor frame (a resend of one already seen is skipped)."""
        others: list[Any] = []
        while True:
            for f in self.recv_frames(timeout_s):
                if isinstance(f, SensorFrame):
                    if f.seq > self.last_seq:
                        self.last_seq = f.seq
                        return f, others
                else:
                    others.append(f)

    def send_actuator(self, echo: int, u1: float, u2: float) -> None:
        self.ep.send(
            self.codec.encode_actuator(ActuatorFrame(self.seq, echo, u1, u2, ModeFlags.ARMED))
        )
        self.seq += 1

    def close(self) -> None:
        self.ep.close()


def finish(proc: subprocess.Popen[str]) -> dict[str, Any]:
    out, err = proc.communicate(timeout=30)
    assert proc.returncode == 0, err
    return json.loads(out.strip().splitlines()[-1])


def lockstep_session(
    steps: int, *extra: str
) -> tuple[list[SensorFrame], list[Any], dict[str, Any]]:
    """Arm a lockstep rig over UDP, answer ``steps`` sensor frames, let it go idle."""
    host = UdpHost()
    proc = subprocess.Popen(
        rig_cmd(f"mavlink:udpout:127.0.0.1:{host.port}", "--lockstep", "--idle-timeout", "0.3",
                *extra),
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        first, others = host.next_sensor()
        host.ep.send(host.codec.encode_arm(ArmCommand(True, 1, 1)))
        frames = [first]
        cur = first
        for k in range(steps):
            u1 = 1.0 + 0.5 * ((k // 50) % 2)
            host.send_actuator(cur.seq, u1, -0.5)
            cur, more = host.next_sensor()
            others += more
            frames.append(cur)
        return frames, others, finish(proc)
    finally:
        host.close()
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_udp_lockstep_across_processes_is_deterministic() -> None:
    a, others, summary = lockstep_session(300)
    b, _, _ = lockstep_session(300)
    assert a == b  # same seed, same commands: identical frames, whatever the timing
    assert [f.seq for f in a] == list(range(301))
    assert a[-1].rig_time_us == 300 * 10_000  # exactly one period per actuator frame
    assert all(f.status & StatusFlags.LOCKSTEP for f in a)
    assert a[-1].status & StatusFlags.ARMED
    assert any(isinstance(f, CommandAck) and f.result is AckResult.ACCEPTED for f in others)
    assert any(isinstance(f, Heartbeat) for f in others)
    assert a[-1].main_rotor_rad_s > 0.0 and a[-1].pitch_rad != 0.0
    assert summary["exit_reason"] == "idle"
    assert summary["stats"]["actuator_frames"] == 300
    assert summary["wire"]["bad_crc"] == 0


def test_realtime_rig_cuts_motors_when_commands_stop() -> None:
    host = UdpHost()
    proc = subprocess.Popen(
        rig_cmd(f"mavlink:udpout:127.0.0.1:{host.port}", "--realtime", "--armed",
                "--duration", "1.0"),
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        f, _ = host.next_sensor()
        for _ in range(5):  # a few commands, then silence
            host.send_actuator(f.seq, 2.0, 0.0)
            f, _ = host.next_sensor()
        statuses = []
        while True:
            data = host.ep.recv(0.5)
            if not data:
                if proc.poll() is not None:
                    break
                continue
            statuses += [g.status for g in host.codec.decode(data) if isinstance(g, SensorFrame)]
        summary = finish(proc)
    finally:
        host.close()
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert any(s & StatusFlags.MOTOR_CUT_TIMEOUT for s in statuses)
    assert not statuses[-1] & StatusFlags.LOCKSTEP
    assert summary["exit_reason"] == "duration"
    assert summary["stats"]["motor_cuts"] >= 1
    # once cut and never commanded again, the cut bit stays set to the end
    assert statuses[-1] & StatusFlags.MOTOR_CUT_TIMEOUT


def test_signing_refuses_unsigned_host(tmp_path: Path) -> None:
    key_file = tmp_path / "trms.key"
    key = write_key(key_file)
    signed = UdpHost(SigningConfig(key))
    proc = subprocess.Popen(
        rig_cmd(f"mavlink:udpout:127.0.0.1:{signed.port}", "--lockstep", "--armed",
                "--idle-timeout", "0.3", "--signing-key", str(key_file)),
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        f, _ = signed.next_sensor()
        for _ in range(10):
            signed.send_actuator(f.seq, 1.0, 0.0)
            f, _ = signed.next_sensor()
        assert f.seq == 10
        # an unsigned host on the same socket: its frames are refused, the rig stalls
        plain = MavlinkCodec(HOST_SYS, 190, target_system=1)
        for k in range(5):
            signed.ep.send(
                plain.encode_actuator(ActuatorFrame(100 + k, f.seq, 1.0, 0.0, ModeFlags.ARMED))
            )
        summary = finish(proc)
    finally:
        signed.close()
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert summary["stats"]["actuator_frames"] == 10
    assert summary["wire"]["unsigned_refused"] == 5
    assert signed.codec.counters.unsigned_refused == 0  # everything the rig sent was signed


def test_exit_with_parent_stops_an_orphaned_rig() -> None:
    host = UdpHost()
    parent_code = (
        "import subprocess, sys\n"
        f"p = subprocess.Popen({rig_cmd(f'mavlink:udpout:127.0.0.1:{host.port}', '--realtime', '--exit-with-parent')!r})\n"
        "print(p.pid, flush=True)\n"
        "sys.stdin.read()\n"
    )
    parent = subprocess.Popen([sys.executable, "-c", parent_code], stdin=subprocess.PIPE,
                              stdout=subprocess.PIPE, text=True)  # fmt: skip
    try:
        assert parent.stdout is not None
        rig_pid = int(parent.stdout.readline())
        host.next_sensor()  # the rig runs
        parent.kill()
        parent.wait()
        # the rig notices (PDEATHSIG or its parent check) and stops sending
        while host.ep.recv(0.5):
            pass
        for _ in range(100):
            try:
                os.kill(rig_pid, 0)
            except ProcessLookupError:
                break
            # a zombie is reaped by init; being unable to signal it is what matters
            if _is_zombie(rig_pid):
                break
            host.ep.recv(0.1)
        else:
            os.kill(rig_pid, 9)
            pytest.fail("orphaned rig still running")
    finally:
        host.close()


def _is_zombie(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().split()[2] == "Z"
    except OSError:
        return True


# ------------------------------------------------------------------ CAN
class PtyNullModem:
    """Two pseudo-terminals joined back to back by a thread: a serial cable in software.

    Each side gets a /dev/pts path; python-can's slcan interface opens one on each end.
    This stands in for the USB-CAN adapters and the bus between them, which cannot run
    here; the processes, pyserial and python-can's slcan code are real.
    """

    def __init__(self) -> None:
        self.m1, self.s1 = os.openpty()
        self.m2, self.s2 = os.openpty()
        for fd in (self.m1, self.m2, self.s1, self.s2):
            tty.setraw(fd)
        self.paths = (os.ttyname(self.s1), os.ttyname(self.s2))
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._pump, daemon=True)
        self._thread.start()

    def _pump(self) -> None:
        peer = {self.m1: self.m2, self.m2: self.m1}
        while not self._stop.is_set():
            r, _, _ = select.select(list(peer), [], [], 0.05)
            for fd in r:
                try:
                    data = os.read(fd, 4096)
                except OSError:
                    continue
                if data:
                    os.write(peer[fd], data)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2)
        for fd in (self.m1, self.m2, self.s1, self.s2):
            os.close(fd)


@pytest.fixture
def null_modem() -> Iterator[PtyNullModem]:
    nm = PtyNullModem()
    yield nm
    nm.close()


def can_host_loop(bus: Any, codec: CanCodec, steps: int) -> list[SensorFrame]:
    frames: list[SensorFrame] = []
    seq = 0
    while len(frames) <= steps:
        m = bus.recv(10.0)
        assert m is not None, "the rig went silent"
        f = codec.decode(m)
        if isinstance(f, SensorFrame) and not (frames and f.seq <= frames[-1].seq):
            if not frames:  # the rig is up: announce ourselves and arm it
                bus.send(codec.encode_heartbeat(host_heartbeat()))
                bus.send(codec.encode_arm(ArmCommand(True, 1, 1)))
            frames.append(f)
            if len(frames) <= steps:
                bus.send(
                    codec.encode_actuator(ActuatorFrame(seq, f.seq, 1.5, 0.5, ModeFlags.ARMED))
                )
                seq += 1
    return frames


def test_can_slcan_across_processes(null_modem: PtyNullModem) -> None:
    rig_path, host_path = null_modem.paths
    proc = subprocess.Popen(
        rig_cmd(f"can:slcan:{rig_path}", "--lockstep", "--idle-timeout", "0.3"),
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    bus = open_can_bus(f"can:slcan:{host_path}")
    try:
        frames = can_host_loop(bus, CanCodec(HOST_SYS, peer_node=1), 60)
        summary = finish(proc)
    finally:
        bus.shutdown()
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert [f.seq for f in frames] == list(range(61))
    assert frames[-1].rig_time_us == 600_000
    assert frames[-1].status & StatusFlags.ARMED and frames[-1].main_rotor_rad_s > 0
    assert summary["exit_reason"] == "idle" and summary["stats"]["actuator_frames"] == 60


def test_can_virtual_bus_in_process_matches_pure_core() -> None:
    """RigRunner on python-can's virtual bus (rig in a thread) gives the frames a bare
    RigCore gives for the same commands, quantized by the CAN wire."""
    channel = f"trms-test-{os.getpid()}"
    scenario = load_scenario("default")
    cfg = RigConfig(pacing="lockstep", idle_timeout_s=0.3)
    runner = RigRunner(
        RigCore(scenario, cfg, lockstep=True),
        open_rig_link(f"can:virtual:{channel}", cfg),
    )
    result: dict[str, Any] = {}
    thread = threading.Thread(target=lambda: result.update(s=runner.run()), daemon=True)
    bus = open_can_bus("virtual", channel)
    thread.start()
    try:
        frames = can_host_loop(bus, CanCodec(HOST_SYS), 40)
    finally:
        thread.join(timeout=10)
        bus.shutdown()
        runner.link.close()
    assert result["s"].exit_reason == "idle"
    # the same run without any wire
    core = RigCore(scenario, cfg, lockstep=True)
    ref = [core.sample(0.0)]
    core.on_arm(ArmCommand(True), 0.0)
    for k in range(40):
        core.on_actuator(ActuatorFrame(k, k, 1.5, 0.5, ModeFlags.ARMED), k * 0.01)
        ref.append(core.sample((k + 1) * 0.01))
    wire = CanCodec(2)
    expected = [wire.decode_all(CanCodec(1).encode_sensor(f))[0] for f in ref if f is not None]
    assert frames == expected


def test_lockstep_runner_exits_idle_with_injected_clock() -> None:
    """The idle exit is on the wall clock: with an injected clock no real waiting is needed
    beyond the bus's short receive timeouts."""
    channel = f"trms-idle-{os.getpid()}"
    now = [0.0]

    def clock() -> float:
        now[0] += 0.5
        return now[0]

    cfg = RigConfig(pacing="lockstep", startup_timeout_s=2.0, resend_s=0.01)
    runner = RigRunner(
        RigCore(load_scenario("default"), cfg, lockstep=True),
        open_rig_link(f"can:virtual:{channel}", cfg),
        clock=clock,
    )
    try:
        summary = runner.run()
    finally:
        runner.link.close()
    assert summary.exit_reason == "startup_timeout"
    assert summary.stats["resent_frames"] >= 1
    assert summary.rig_time_s == 0.0


def test_bad_link_url_is_a_one_line_cli_error() -> None:
    out = subprocess.run(rig_cmd("mavlink:udp:127.0.0.1:1"), capture_output=True, text=True,
                         timeout=30)  # fmt: skip
    assert out.returncode == 2
    assert out.stderr.startswith("trms-hil: error: link URL") and out.stderr.count("\n") == 1


def test_time_is_not_needed_by_the_core() -> None:
    # guard: the pure core does not read the wall clock (the runner owns time)
    import inspect

    import sim.rig as rig

    src = inspect.getsource(rig.RigCore)
    assert "time." not in src and "monotonic" not in src


def test_realtime_runner_disarms_when_host_heartbeat_stops() -> None:
    """Realtime pacing with an injected clock on the virtual bus: one host heartbeat, then
    silence; after heartbeat_timeout_s the rig disarms and reports HEARTBEAT_LOST."""
    from firmware_iface.frames import NodeRole, NodeState

    channel = f"trms-hb-{os.getpid()}"
    now = [0.0]

    def clock() -> float:
        now[0] += 0.02
        return now[0]

    cfg = RigConfig(pacing="realtime", start_armed=True, heartbeat_timeout_s=1.0, duration_s=2.0)
    host_bus = open_can_bus("virtual", channel)
    runner = RigRunner(
        RigCore(load_scenario("default"), cfg, lockstep=False),
        open_rig_link(f"can:virtual:{channel}", cfg),
        clock=clock,
    )
    host = CanCodec(HOST_SYS)
    host_bus.send(
        host.encode_heartbeat(Heartbeat(HOST_SYS, 190, NodeRole.HOST, NodeState.ACTIVE, True))
    )
    try:
        summary = runner.run()
        frames = []
        while (m := host_bus.recv(0.0)) is not None:
            f = host.decode(m)
            if f is not None:
                frames.append(f)
    finally:
        host_bus.shutdown()
        runner.link.close()
    assert summary.exit_reason == "duration"
    assert summary.stats["host_heartbeats"] == 1
    sensors = [f for f in frames if isinstance(f, SensorFrame)]
    assert sensors[0].status & StatusFlags.ARMED
    lost = [f for f in sensors if f.status & StatusFlags.HEARTBEAT_LOST]
    assert lost and all(not f.status & StatusFlags.ARMED for f in lost)
    assert lost[0].rig_time_us >= 1_000_000  # not before the timeout (rig time)
    beats = [f for f in frames if isinstance(f, Heartbeat)]
    assert beats[-1].state is NodeState.CRITICAL and not beats[-1].armed


def _stream_lockstep(send: Any, recv: Any, steps: int) -> list[SensorFrame]:
    """Host side over a byte stream: arm on the first sensor frame, answer ``steps``."""
    codec = MavlinkCodec(HOST_SYS, 190, peer_system=1, target_system=1)
    frames: list[SensorFrame] = []
    seq = 0
    while len(frames) <= steps:
        chunk = recv()
        assert chunk, "the rig went silent"
        for f in codec.feed(chunk):
            if isinstance(f, SensorFrame) and not (frames and f.seq <= frames[-1].seq):
                if not frames:
                    send(codec.encode_heartbeat(host_heartbeat()))
                    send(codec.encode_arm(ArmCommand(True, 1, 1)))
                frames.append(f)
                if len(frames) <= steps:
                    send(
                        codec.encode_actuator(ActuatorFrame(seq, f.seq, 1.0, 0.0, ModeFlags.ARMED))
                    )
                    seq += 1
    return frames


def test_mavlink_over_tcp_across_processes() -> None:
    from firmware_iface.transport import TcpServerEndpoint

    with TcpServerEndpoint("127.0.0.1", 0) as server:
        port = server.local_address[1]
        proc = subprocess.Popen(
            rig_cmd(f"mavlink:tcp:127.0.0.1:{port}", "--lockstep", "--idle-timeout", "0.3"),
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        )  # fmt: skip
        try:
            assert server.accept(10.0)
            frames = _stream_lockstep(server.send, lambda: server.recv(10.0), 50)
            summary = finish(proc)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    assert [f.seq for f in frames] == list(range(51))
    assert frames[-1].status & StatusFlags.ARMED
    assert summary["stats"]["actuator_frames"] == 50


def test_mavlink_over_serial_pty_across_processes() -> None:
    master, slave = os.openpty()
    tty.setraw(master)
    tty.setraw(slave)
    path = os.ttyname(slave)

    def recv() -> bytes:
        r, _, _ = select.select([master], [], [], 10.0)
        return os.read(master, 4096) if r else b""

    proc = subprocess.Popen(
        # a serial line is not loopback: signing is required unless switched off
        rig_cmd(f"mavlink:serial:{path}:921600", "--lockstep", "--idle-timeout", "0.3",
                "--signing", "off"),
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        frames = _stream_lockstep(lambda b: os.write(master, b), recv, 30)
        summary = finish(proc)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        os.close(master)
        os.close(slave)
    assert [f.seq for f in frames] == list(range(31))
    assert summary["stats"]["actuator_frames"] == 30


def test_cli_config_file_ids_and_wire_faults(tmp_path: Path) -> None:
    """A rig config TOML sets the system id, the host it listens to and wire faults; the
    lockstep run survives dropped and corrupted frames (the rig resends) and both ends count
    them."""
    cfg = tmp_path / "rig.toml"
    cfg.write_text(
        "[rig]\nsystem_id = 7\nhost_system = 255\nresend_s = 0.02\nidle_timeout_s = 0.3\n"
        "[faults]\ndrop_probability = 0.1\ncorrupt_probability = 0.1\nseed = 11\n"
    )
    host = UdpHost()
    host.codec = MavlinkCodec(HOST_SYS, 190, peer_system=7, target_system=7)
    stranger = MavlinkCodec(9, 1, target_system=7)
    proc = subprocess.Popen(
        rig_cmd(f"mavlink:udpout:127.0.0.1:{host.port}", "--config", str(cfg), "--armed"),
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        seen: list[int] = []
        f, _ = host.next_sensor()
        while len(seen) < 40:
            if not seen or f.seq != seen[-1]:
                seen.append(f.seq)
            host.send_actuator(f.seq, 0.5, 0.0)
            # a frame from another system is dropped by the rig
            host.ep.send(
                stranger.encode_actuator(ActuatorFrame(0, f.seq, 2.0, 2.0, ModeFlags.ARMED))
            )
            f, _ = host.next_sensor()
        summary = finish(proc)
    finally:
        host.close()
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert seen == list(range(40))  # no sample skipped despite the faults
    c = host.codec.counters
    assert c.bad_crc + c.truncated + c.bad_header + c.unknown_id > 0  # corrupted frames seen
    assert summary["stats"]["resent_frames"] > 0  # dropped ones were resent
    assert summary["wire"]["wrong_system"] >= 40
