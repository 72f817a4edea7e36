"""In-process link: the virtual rig's firmware core (sim.rig.RigCore) called directly.

Lockstep only. The link drives the same plant harness as the rig process over a wire,
:meth:`sim.rig.RigCore.first_sample` then :meth:`sim.rig.RigCore.answer` per actuator
frame: every actuator frame answering the current sensor frame advances the rig by one
period and queues the next sensor frame (drop-outs advance the rig by itself, so the next
frame's ``rig_time_us`` jumps). No bytes are encoded: this link is the fastest way to run
a scenario through the service loop, and the single-run path of the offline evaluation.
What it does not model: the wire (quantization to wire units, bad frames, latency).
"""

from __future__ import annotations

from collections import deque
from collections.abc import Sequence
from typing import Any

from firmware_iface.frames import ActuatorFrame, ArmCommand, Frame, Heartbeat, NodeRole
from firmware_iface.link import Link, Peer, Role
from sim.faults import Fault
from sim.model import TRMSParams
from sim.rig import RigConfig, RigCore
from sim.scenario import Scenario, load_scenario
from trms_hil.core.errors import ConfigError
from trms_hil.links.base import check_options


class InprocLink(Link):
    """Lockstep link to a :class:`sim.rig.RigCore` living in this process.

    Parameters
    ----------
    scenario : Scenario or str
        The rig's scenario (plant variant, sensors, disturbances, drop-outs ...).
    rig_config : RigConfig, optional
    params : TRMSParams, optional
        The rig's base plant parameters (default nominal; the scenario's perturbation
        and plant section apply on top, as in the rig process).
    faults : sequence of sim.faults.Fault
        Rig faults (stuck sensor, rotor failure, reboot); there is no wire to fault.
    """

    lockstep_capable = True

    def __init__(
        self,
        scenario: Scenario | str = "default",
        rig_config: RigConfig | None = None,
        params: TRMSParams | None = None,
        faults: Sequence[Fault] = (),
    ) -> None:
        super().__init__("inproc", Role.HOST)
        self.system_id, self.component_id = 200, 1
        sc = load_scenario(scenario) if isinstance(scenario, str) else scenario
        self.core = RigCore(sc, rig_config or RigConfig(pacing="lockstep"), params=params,
                            lockstep=True, faults=faults)  # fmt: skip
        # the rig is this object: locked from the start
        self.peer_lock.lock(Peer(None, self.core.config.system_id, self.core.config.component_id))
        self.period_s = self.core.period_s
        self._queue: deque[Any] = deque()
        first = self.core.first_sample()
        if first is not None:
            self._queue.append(first)

    @property
    def t_s(self) -> float:
        """The rig time of the current sample."""
        return self.core.t_s

    def _send_frame(self, frame: Frame) -> None:
        core = self.core
        if isinstance(frame, ActuatorFrame):
            nxt = core.answer(frame)
            if nxt is not None:
                self._queue.append(nxt)
            elif not core.finished and core.current is not None:
                # the host missed the current sample: send it again (the rig process
                # does the same after its resend timeout)
                core.stats.resent_frames += 1
                self._queue.append(core.current)
        elif isinstance(frame, ArmCommand):
            self._queue.append(core.on_arm(frame, core.t_s))
        elif isinstance(frame, Heartbeat) and frame.role is NodeRole.HOST:
            core.stats.host_heartbeats += 1

    def _recv(self, timeout_s: float) -> list[Any]:
        out = list(self._queue)
        self._queue.clear()
        return out


def open(url: str, **options: Any) -> InprocLink:
    if url != "inproc":
        raise ConfigError(f"inproc link takes no address, got {url!r}")
    check_options("inproc", options, {"scenario", "rig_config", "params", "faults"})
    return InprocLink(**options)
