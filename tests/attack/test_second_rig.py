"""The issue's 'second sender' finding end to end: a stranger on 127.0.0.1 sends sensor
frames with the rig's ids, a higher sequence number and a fake pitch of 0.6 rad while the
service runs the real virtual rig in lockstep over UDP. It never becomes the rig: none of
its frames reaches the loop, and the service fails safe with the reason PEER_CONFLICT."""

from __future__ import annotations

import socket
import threading
import time

import numpy as np

from firmware_iface.frames import SensorFrame, StatusFlags
from firmware_iface.mavlink.codec import MavlinkCodec
from sim.rig import RigConfig, RigCore, RigRunner, open_rig_link
from sim.scenario import load_scenario
from trms_hil.links import open_link
from trms_hil.runtime.loop import LoopConfig, ServiceLoop
from trms_hil.runtime.service import LoopSection, ServiceConfig, run_service
from trms_hil.runtime.session import build_controller
from trms_hil.runtime.state import State


class Rows:
    def __init__(self) -> None:
        self.rows: list = []

    def record(self, row) -> bool:
        self.rows.append(row)
        return True

    def record_event(self, t_s, kind, text="") -> bool:
        return True

    def close(self):
        return None


def test_a_second_sender_never_becomes_the_rig(servo_artifact, tmp_path):
    sc = load_scenario("default")
    link = open_link("mavlink:udpin:127.0.0.1:0")
    port = link.endpoint.local_address[1]
    cfg = RigConfig(pacing="lockstep", idle_timeout_s=5.0)
    rig_link = open_rig_link(f"mavlink:udpout:127.0.0.1:{port}", cfg)
    runner = RigRunner(RigCore(sc, cfg), rig_link)
    rig_thread = threading.Thread(target=runner.run, daemon=True)
    rig_thread.start()
    svc = ServiceConfig(loop=LoopSection(pacing="lockstep", lockstep_spin_s=0.0))
    ctrl, _ = build_controller(servo_artifact, svc)
    rows = Rows()
    loop = ServiceLoop(link, ctrl, sc.reference_at, LoopConfig(), rows)
    fake = MavlinkCodec(1, 1)  # the rig's system and component id
    sent = []

    def stranger() -> None:
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        deadline = time.monotonic() + 20
        while loop.state != State.RUNNING and time.monotonic() < deadline:
            time.sleep(0.001)
        for k in range(50):
            last = loop.last_sensor.seq if loop.last_sensor else 0
            f = SensorFrame(last + 1000 + k, 10**7 + k, 0.6, 0.0, 0.0, 0.0, 60.0, 0.0,
                            StatusFlags.ARMED | StatusFlags.LOCKSTEP)  # fmt: skip
            s.sendto(fake.encode_sensor(f), ("127.0.0.1", port))
            sent.append(f.seq)
            time.sleep(0.002)
        s.close()

    t = threading.Thread(target=stranger, daemon=True)
    t.start()
    try:
        summary = run_service(link, loop, svc, run_dir=tmp_path, recorder=rows, duration_s=4.0,
                              install_signals=False)  # fmt: skip
    finally:
        link.close()
        runner.stop()
        rig_thread.join(timeout=10)
        rig_link.close()
        t.join(timeout=10)
    assert sent
    pitch = np.array([r.pitch_rad for r in rows.rows])
    seqs = {r.sensor_seq for r in rows.rows}
    assert not seqs & set(sent)  # none of its frames was ever used
    assert np.nanmax(np.abs(pitch)) < 0.3  # the fake 0.6 rad never reached the controller
    assert summary.failsafe_reason == "PEER_CONFLICT"
    assert summary.counters["link"]["peer_conflicts"] >= 1
