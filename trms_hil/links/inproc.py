"""In-process link: the virtual rig's firmware core (sim.rig.RigCore) called directly.

Lockstep only: every actuator frame answering the current sensor frame advances the rig by
one period and queues the next sensor frame, exactly as the rig process does over a wire
(drop-outs advance the rig by itself, so the next frame's ``rig_time_us`` jumps). No bytes
are encoded: this link is the fastest way to run a scenario through the service loop. What
it does not model: the wire (quantization to wire units, bad frames, latency).
"""

from __future__ import annotations

from collections import deque
from typing import Any

from firmware_iface.frames import ActuatorFrame, ArmCommand, Frame, Heartbeat
from sim.rig import RigConfig, RigCore
from sim.scenario import Scenario, load_scenario
from trms_hil.core.errors import ConfigError
from trms_hil.links.base import Link, check_options


class InprocLink(Link):
    """Lockstep link to a :class:`sim.rig.RigCore` living in this process.

    Parameters
    ----------
    scenario : Scenario or str
        The rig's scenario (plant variant, sensors, disturbances, drop-outs ...).
    rig_config : RigConfig, optional
    """

    lockstep_capable = True

    def __init__(self, scenario: Scenario | str = "default", rig_config: RigConfig | None = None):
        super().__init__("inproc")
        sc = load_scenario(scenario) if isinstance(scenario, str) else scenario
        self.core = RigCore(sc, rig_config or RigConfig(pacing="lockstep"), lockstep=True)
        self.period_s = self.core.period_s
        self.t_s = 0.0
        self._queue: deque[Any] = deque()
        self._current = self.core.sample(0.0)
        if self._current is not None:
            self._queue.append(self._current)

    def _send_frame(self, frame: Frame) -> None:
        core = self.core
        if isinstance(frame, ActuatorFrame):
            cur = self._current
            if cur is None or frame.sensor_seq_echo != cur.seq:
                # the host missed the current sample: send it again (the rig process
                # does the same after its resend timeout)
                core.stats.stale_actuator_frames += 1
                if cur is not None:
                    core.stats.resent_frames += 1
                    self._queue.append(cur)
                return
            core.on_actuator(frame, self.t_s)
            nxt = None
            while nxt is None:
                self.t_s = (round(self.t_s / self.period_s) + 1) * self.period_s
                nxt = core.sample(self.t_s)
            self._current = nxt
            self._queue.append(nxt)
        elif isinstance(frame, ArmCommand):
            self._queue.append(core.on_arm(frame, self.t_s))
        elif isinstance(frame, Heartbeat):
            core.stats.host_heartbeats += 1

    def _recv(self, timeout_s: float) -> list[Any]:
        out = list(self._queue)
        self._queue.clear()
        return out


def open(url: str, **options: Any) -> InprocLink:
    if url != "inproc":
        raise ConfigError(f"inproc link takes no address, got {url!r}")
    check_options("inproc", options, {"scenario", "rig_config"})
    return InprocLink(**options)
