"""Wire benchmarks (``tools/bench.py wire --json``).

Keys (medians per frame unless stated):

- ``mavlink_encode_us`` / ``mavlink_decode_us``: :class:`MavlinkCodec` on a TRMS_SENSOR.
- ``pymavlink_parse_buffer_us``: the generated module's own ``parse_buffer`` on the same
  bytes, for comparison (the codec's direct struct path replaced it).
- ``can_encode_us`` / ``can_decode_us``: :class:`CanCodec`, one whole sensor sample
  (three CAN frames) per operation.
- ``udp_lockstep_roundtrips_per_s``: two processes over UDP loopback, the "rig" sends a
  sensor frame and waits for the actuator frame the "host" sends back (codecs on both
  sides, :mod:`firmware_iface.transport` endpoints); median of 5 batches.
- ``udp_lockstep_roundtrips_per_s_polling``: the same with both ends polling without
  blocking for 2 ms before sleeping, yielding the core between polls: on an idle machine
  a sleeping core's wake-up dominates the round trip; on a loaded one each yield hands
  the core to another process.
- ``udp_lockstep_roundtrips_per_s_adaptive``: polling as above, but a waiter sleeps in
  the kernel once a yield ran another task (:class:`firmware_iface.link.spin.SpinPolicy`,
  with ``contended_s`` 20 µs; off by default in the service and ``trms-hil sim``).
- ``rig_lockstep_steps_per_s``: the same against the real virtual rig process
  (``trms-hil sim --lockstep``: plant RK4, sensor model, codec), the host answering.
- ``link_recv_us_host`` / ``link_recv_us_rig`` / ``link_send_us_host`` /
  ``link_send_us_rig``: one lockstep step's link calls, in one process on real UDP
  loopback sockets (``firmware_iface.link`` MAVLink links, host udpin locked to the rig
  udpout): the rig sends a TRMS_SENSOR, the host reads it once ``input_waiting()`` says
  so and answers a TRMS_ACTUATOR, which the rig reads; median µs per call of ``recv(0.0)``
  (peer lock, read budget, sequence tracking, decode) and ``send`` (encode and the
  ``sendto``, which delivers on loopback). Nothing waits inside the timed calls, so these
  vary far less than the round trips (±0.3 µs between runs here) and say where a
  lockstep step's own cost goes.
- ``load_average_1m``: the machine's load while measuring (2 cores, shared).
"""

from __future__ import annotations

import os
import statistics
import subprocess
import sys
import time
from collections.abc import Callable
from typing import Any

HOST_SCRIPT = r"""
import os, sys, time
from firmware_iface.frames import ActuatorFrame, ModeFlags, SensorFrame
from firmware_iface.link.spin import SpinPolicy
from firmware_iface.mavlink.codec import MavlinkCodec
from firmware_iface.transport import UdpInEndpoint
ep = UdpInEndpoint("127.0.0.1", 0)
print(ep.local_address[1], flush=True)
codec = MavlinkCodec(255, 190, peer_system=1, target_system=1)
seq = 0
spin_s = float(sys.argv[1])
adaptive = sys.argv[2] == "1"
policy = SpinPolicy(spin_s if adaptive else 0.0, contended_s=20e-6)
until = time.perf_counter() + spin_s
while True:
    spinning = time.perf_counter() < until
    data = ep.recv(0.0 if spinning else 2.0)
    if not data:
        if spinning:
            if adaptive:
                if not policy.pause():
                    until = 0.0
            else:
                os.sched_yield()
            continue
        break
    until = policy.until(time.perf_counter()) if adaptive else time.perf_counter() + spin_s
    for f in codec.decode(data):
        if type(f) is SensorFrame:
            ep.send(codec.encode_actuator(ActuatorFrame(seq, f.seq, 1.0, -1.0, ModeFlags.ARMED)))
            seq += 1
"""


def _median_us(fn: Callable[[], Any], n: int = 20_000, repeats: int = 7) -> float:
    """Median over ``repeats`` batches of the per-call time of ``fn`` in µs."""
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(n):
            fn()
        times.append((time.perf_counter() - t0) / n * 1e6)
    return round(statistics.median(times), 3)


def _codec_figures() -> dict[str, float]:
    from firmware_iface.can.codec import CanCodec
    from firmware_iface.frames import SensorFrame, StatusFlags
    from firmware_iface.mavlink.codec import MAV, MavlinkCodec

    f = SensorFrame(
        123, 1_230_000, 0.123, -0.456, 0.789, -1.234, 210.5, -80.0,
        StatusFlags.ARMED | StatusFlags.LOCKSTEP,
    )  # fmt: skip
    rig, host = MavlinkCodec(1, 1), MavlinkCodec(255, 190, peer_system=1)
    data = rig.encode_sensor(f)
    mav = MAV.MAVLink(None, 255, 190)
    can_tx, can_rx = CanCodec(1), CanCodec(2)
    msgs = can_tx.encode_sensor(f)

    def can_decode() -> None:
        for m in msgs:
            can_rx.decode(m)

    return {
        "mavlink_encode_us": _median_us(lambda: rig.encode_sensor(f)),
        "mavlink_decode_us": _median_us(lambda: host.decode(data)),
        "pymavlink_parse_buffer_us": _median_us(lambda: mav.parse_buffer(data), n=5_000),
        "can_encode_us": _median_us(lambda: can_tx.encode_sensor(f), n=5_000),
        "can_decode_us": _median_us(can_decode, n=5_000),
    }


def _udp_roundtrips(
    n: int = 20_000, batches: int = 5, spin_s: float = 0.0, adaptive: bool = False
) -> float:
    from firmware_iface.frames import ActuatorFrame, SensorFrame, StatusFlags
    from firmware_iface.link.spin import SpinPolicy
    from firmware_iface.mavlink.codec import MavlinkCodec
    from firmware_iface.transport import UdpOutEndpoint

    proc = subprocess.Popen([sys.executable, "-c", HOST_SCRIPT, str(spin_s), str(int(adaptive))],
                            stdout=subprocess.PIPE, text=True)  # fmt: skip
    policy = SpinPolicy(spin_s, contended_s=20e-6)
    try:
        assert proc.stdout is not None
        port = int(proc.stdout.readline())
        ep = UdpOutEndpoint("127.0.0.1", port)
        codec = MavlinkCodec(1, 1, peer_system=255)
        f = SensorFrame(0, 0, 0.1, 0.2, 0.3, 0.4, 5.0, 6.0, StatusFlags.LOCKSTEP)

        def one(seq: int) -> None:
            ep.send(codec.encode_sensor(SensorFrame(seq, seq * 10_000, *_tail(f))))
            t_sent = time.perf_counter()
            until = policy.until(t_sent) if adaptive else t_sent + spin_s
            while True:
                spinning = time.perf_counter() < until
                data = ep.recv(0.0 if spinning else 2.0)
                if not data and spinning:
                    if not adaptive:
                        os.sched_yield()
                    elif not policy.pause():
                        until = 0.0
                    continue
                if not data:
                    raise RuntimeError("host process went silent")
                for g in codec.decode(data):
                    if type(g) is ActuatorFrame and g.sensor_seq_echo == seq:
                        return

        for k in range(500):  # warm up
            one(k)
        rates = []
        k = 500
        for _ in range(batches):
            t0 = time.perf_counter()
            for _ in range(n // batches):
                one(k)
                k += 1
            rates.append((n // batches) / (time.perf_counter() - t0))
        ep.close()
        return round(statistics.median(rates), 1)
    finally:
        proc.wait(timeout=10)


def _tail(f: Any) -> tuple[Any, ...]:
    return (
        f.pitch_rad,
        f.yaw_rad,
        f.pitch_rate_rad_s,
        f.yaw_rate_rad_s,
        f.main_rotor_rad_s,
        f.tail_rotor_rad_s,
        f.status,
    )


def _rig_steps(n: int = 5_000) -> float:
    from firmware_iface.frames import (
        ActuatorFrame,
        Heartbeat,
        ModeFlags,
        NodeRole,
        NodeState,
        SensorFrame,
    )
    from firmware_iface.mavlink.codec import MavlinkCodec
    from firmware_iface.transport import UdpInEndpoint

    ep = UdpInEndpoint("127.0.0.1", 0)
    port = ep.local_address[1]
    proc = subprocess.Popen(
        [sys.executable, "-m", "trms_hil", "sim", "--link", f"mavlink:udpout:127.0.0.1:{port}",
         "--lockstep", "--armed", "--idle-timeout", "0.5", "--json"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    codec = MavlinkCodec(255, 190, peer_system=1, target_system=1)
    hello = codec.encode_heartbeat(Heartbeat(255, 190, NodeRole.HOST, NodeState.ACTIVE, True))
    try:
        steps = 0
        seq = 0
        t0 = 0.0
        greeted = False
        while steps < n + 200:
            data = ep.recv(10.0)
            if not data:
                raise RuntimeError("rig went silent")
            if not greeted:  # the rig takes frames only from a host that announced itself
                ep.send(hello)
                greeted = True
            for g in codec.decode(data):
                if type(g) is SensorFrame:
                    if steps == 200:
                        t0 = time.perf_counter()
                    ep.send(
                        codec.encode_actuator(ActuatorFrame(seq, g.seq, 1.0, 0.0, ModeFlags.ARMED))
                    )
                    seq += 1
                    steps += 1
        rate = n / (time.perf_counter() - t0)
    finally:
        ep.close()
        proc.communicate(timeout=20)
    return round(rate, 1)


def _link_call_costs(n: int = 20_000) -> dict[str, float]:
    """Median µs of the link calls of one lockstep step (see the module docstring)."""
    from firmware_iface.frames import ActuatorFrame, ModeFlags, NodeState, SensorFrame, StatusFlags
    from firmware_iface.link import open_link

    host = open_link("mavlink:udpin:127.0.0.1:0")
    rig = open_link(f"mavlink:udpout:127.0.0.1:{host.endpoint.local_address[1]}", "rig")

    def wait(link: Any) -> None:
        end = time.perf_counter() + 1.0
        while not link.input_waiting():
            if time.perf_counter() > end:
                raise RuntimeError("link_call_costs: nothing arrived within 1 s")

    t: dict[str, list[float]] = {k: [] for k in ("recv_host", "recv_rig", "send_host", "send_rig")}
    pc = time.perf_counter

    def timed(key: str, call: Callable[..., Any], *args: Any) -> Any:
        t0 = pc()
        out = call(*args)
        t[key].append(pc() - t0)
        return out

    try:
        rig.send(rig.heartbeat(NodeState.STANDBY, False))  # each locks to the other
        wait(host)
        host.recv(0.0)
        host.send(host.heartbeat(NodeState.ACTIVE, True))
        wait(rig)
        rig.recv(0.0)
        status = StatusFlags.ARMED | StatusFlags.LOCKSTEP
        for k in range(1, n + 1):
            timed("send_rig", rig.send,
                  SensorFrame(k, k * 10_000, 0.1, 0.2, 0.01, 0.02, 100.0, 50.0, status))  # fmt: skip
            wait(host)
            got = timed("recv_host", host.recv, 0.0)
            timed("send_host", host.send, ActuatorFrame(k, k, 0.5, -0.5, ModeFlags.ARMED))
            wait(rig)
            back = timed("recv_rig", rig.recv, 0.0)
            if len(got) != 1 or len(back) != 1:
                raise RuntimeError(f"link_call_costs: step {k} lost a frame")
    finally:
        host.close()
        rig.close()
    return {f"link_{k.split('_')[0]}_us_{k.split('_')[1]}": round(statistics.median(v) * 1e6, 2)
            for k, v in t.items()}  # fmt: skip


def run() -> dict[str, float]:
    """Run every wire benchmark; return the figures (see the module docstring)."""
    from threadpoolctl import threadpool_limits

    with threadpool_limits(1):
        out: dict[str, float] = _codec_figures()
        out["udp_lockstep_roundtrips_per_s"] = _udp_roundtrips()
        # both ends poll for 2 ms before sleeping, as the service and `trms-hil sim` do
        out["udp_lockstep_roundtrips_per_s_polling"] = _udp_roundtrips(spin_s=0.002)
        out["udp_lockstep_roundtrips_per_s_adaptive"] = _udp_roundtrips(spin_s=0.002,
                                                                        adaptive=True)  # fmt: skip
        out["rig_lockstep_steps_per_s"] = _rig_steps()
        out.update(_link_call_costs())
    # context: these machines are shared; figures drop when other jobs hold the cores
    out["load_average_1m"] = round(os.getloadavg()[0], 2)
    return out


if __name__ == "__main__":
    import json

    print(json.dumps(run()))
