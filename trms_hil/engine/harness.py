"""The single-run plant harness: the service loop on the inproc link, in lockstep.

One run is exactly what ``trms-hil demo --link inproc`` runs, without telemetry files:
:class:`trms_hil.runtime.loop.ServiceLoop` (DISARMED, the arming handshake, RUNNING with
the controller's bumpless start, the safety checks and the latched FAILSAFE) on
:class:`trms_hil.links.inproc.InprocLink`, i.e. :class:`sim.rig.RigCore` driven by
``first_sample()`` / ``answer(actuator)``: the plant starts at rest, the rig's sensor
model, saturation, disturbances, drop-outs and command timeout apply. The driver below is
the lockstep branch of :func:`trms_hil.runtime.service.run_service` (the next cycle's time
is the rig time of the newest sensor frame; the run ends with the cycle at
``duration_s``); ``tests/engine/test_harness.py`` checks that its rows equal the archive
of a ``run_session`` on the inproc link.

This is the reference every offline figure is checked against: the batched engine
(:mod:`trms_hil.engine.batch`) must reproduce it.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from firmware_iface.frames import ArmCommand, SensorFrame
from sim.model import TRMSParams
from sim.rig import RigConfig
from sim.scenario import Scenario
from trms_hil.control.artifact import ControllerArtifact
from trms_hil.control.controller import Controller
from trms_hil.core.errors import ConfigError
from trms_hil.core.types import FailsafeReason, State
from trms_hil.links.inproc import InprocLink
from trms_hil.runtime.loop import LoopConfig, ServiceLoop
from trms_hil.telemetry.schema import LOOP_COLUMNS

__all__ = ["HarnessRun", "MemoryRecorder", "run_harness"]

FloatArray = NDArray[np.float64]


class MemoryRecorder:
    """A recorder that keeps the loop's rows and events in lists (no thread, no file)."""

    def __init__(self) -> None:
        self.rows: list[tuple[Any, ...]] = []
        self.events: list[tuple[float, str, str]] = []

    def record(self, row: tuple[Any, ...]) -> bool:
        self.rows.append(row)
        return True

    def record_event(self, t_s: float, kind: str, text: str = "") -> bool:
        self.events.append((t_s, kind, text))
        return True

    def column(self, name: str) -> NDArray[Any]:
        """One column of the rows (schema ``trms_hil.telemetry.schema.LOOP_SCHEMA``)."""
        i = LOOP_COLUMNS.index(name)
        return np.array([r[i] for r in self.rows])


@dataclass(frozen=True, eq=False)
class HarnessRun:
    """One harness run; one entry per loop cycle (N cycles).

    Attributes
    ----------
    t_s : (N,) loop time of the cycle (the rig time of its sensor frame) [s].
    ref : (N, 2) reference [rad].
    y : (N, 2) measured pitch and yaw the loop used [rad].
    y_true : (N, 2) the plant's true pitch and yaw at the cycle's sample [rad].
    x : (N, n) the plant's true state at the cycle's sample.
    u_cmd, u, v : (N, 2) command before saturation, sent voltage, controller output [V].
    state : (N,) loop state (``trms_hil.core.types.State`` values).
    failsafe_reason : str
        ``FailsafeReason`` name latched at the end (``"NONE"``).
    transitions : list of (t_s, from, to, why)
    params : TRMSParams
        The plant's parameters.
    rig_stats : dict
        The rig's counters (``sim.rig.RigStats``).
    """

    t_s: FloatArray
    ref: FloatArray
    y: FloatArray
    y_true: FloatArray
    x: FloatArray
    u_cmd: FloatArray
    u: FloatArray
    v: FloatArray
    state: NDArray[np.int64]
    failsafe_reason: str
    transitions: list[tuple[float, str, str, str]]
    params: TRMSParams
    rig_stats: dict[str, Any]

    @property
    def saturated(self) -> NDArray[np.bool_]:
        """(N, 2): the command was clipped (sent voltage differs from the command)."""
        return self.u_cmd != self.u

    @property
    def k_running(self) -> int:
        """Index of the first RUNNING cycle (-1 if the loop never ran the controller)."""
        idx = np.flatnonzero(self.state == int(State.RUNNING))
        return int(idx[0]) if idx.size else -1


def run_harness(
    artifact: ControllerArtifact,
    scenario: Scenario,
    params: TRMSParams | None = None,
    *,
    seed: int | None = None,
    duration_s: float | None = None,
    loop_config: LoopConfig | None = None,
    nominal: TRMSParams | None = None,
) -> HarnessRun:
    """Run ``artifact`` through the service loop against the rig core of ``scenario``.

    Parameters
    ----------
    artifact : ControllerArtifact
        Its ``Ts`` must equal the scenario's period.
    scenario : Scenario
    params : TRMSParams, optional
        The plant's parameters exactly (``scenario.for_plant(params)``); default: the
        scenario's own plant (``scenario.plant_params()``).
    seed : int, optional
        Sensor-noise seed (default ``scenario.seed``).
    duration_s : float, optional
        Shorter run than the scenario's.
    loop_config : LoopConfig, optional
        Default: the service's (``LoopConfig(period_s=scenario.period_s)``).
    nominal : TRMSParams, optional
        The controller's model (NDI, motor model, trim); default nominal, as the service.

    Returns
    -------
    HarnessRun
    """
    period = scenario.period_s
    if abs(artifact.Ts - period) > 1e-9 * period:
        raise ConfigError(
            f"controller period {artifact.Ts} s differs from the scenario's {period} s"
        )
    sc = scenario if params is None else scenario.for_plant(params)
    if seed is not None:
        sc = dataclasses.replace(sc, seed=seed)
    duration = sc.duration_s if duration_s is None else float(duration_s)
    ctl = Controller(
        artifact, nominal or TRMSParams(), saturation_v=sc.actuators.saturation_v
    )
    cfg = loop_config or LoopConfig(period_s=period)
    link = InprocLink(sc, RigConfig(pacing="lockstep"))
    rec = MemoryRecorder()
    loop = ServiceLoop(link, ctl, sc.reference_at, cfg, rec)
    xs: list[list[float]] = []
    loop.request_arm()
    loop.start(0.0)
    t_sim = 0.0
    try:
        while True:
            frames = link.recv(0.0)
            if not frames:  # the rig core stopped sending (its duration): nothing to answer
                break
            sensors = [f for f in frames if isinstance(f, SensorFrame)]
            now_s = sensors[-1].rig_time_us * 1e-6 if sensors else t_sim + period
            loop.ingest(frames)
            xs.append(list(link.core.x))
            loop.cycle(now_s)
            t_sim = now_s
            if now_s >= duration - 1e-9:
                break
    finally:
        link.send(loop.safe_frame())
        link.send(ArmCommand(arm=False))
        link.close()

    def col(name: str) -> FloatArray:
        return np.asarray(rec.column(name), dtype=float)

    def pair(a: str, b: str) -> FloatArray:
        return np.stack([col(a), col(b)], axis=1)

    x = np.array(xs, dtype=float)
    return HarnessRun(
        t_s=col("t_s"),
        ref=pair("ref_pitch_rad", "ref_yaw_rad"),
        y=pair("pitch_rad", "yaw_rad"),
        y_true=x[:, [0, 2]],
        x=x,
        u_cmd=pair("u1_cmd_v", "u2_cmd_v"),
        u=pair("u1_v", "u2_v"),
        v=pair("ndi_v1", "ndi_v2"),
        state=np.asarray(rec.column("state"), dtype=np.int64),
        failsafe_reason=FailsafeReason(loop.sm.reason).name,
        transitions=[(t, a.name, b.name, why) for t, a, b, why in loop.sm.transitions],
        params=link.core.params,
        rig_stats=dict(link.core.stats.__dict__),
    )
