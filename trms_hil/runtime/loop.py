"""The service loop: read -> safety -> reference -> controller -> write -> telemetry.

One :meth:`ServiceLoop.cycle` is one control period. Time is passed in (the pacer's
monotonic clock in real time, the rig's sample time in lockstep), so the same code runs
both. The loop never blocks on disk, Rerun or logging: it hands one row per cycle to the
recorder (O(1)).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol

from firmware_iface.frames import (
    ActuatorFrame,
    ArmCommand,
    CommandAck,
    Heartbeat,
    ModeFlags,
    SensorFrame,
    StatusFlags,
)
from trms_hil.links.base import Link
from trms_hil.runtime.state import (
    FailsafeReason,
    SafetyLimits,
    SafetyMonitor,
    State,
    StateMachine,
    TunableChange,
    Tunables,
)
from trms_hil.telemetry.rows import LoopRow

NAN = math.nan
#: the measurement columns of a cycle without any sensor frame yet
_NO_MEASUREMENT = SensorFrame(0, 0, NAN, NAN, NAN, NAN, NAN, NAN, 0)
# plain ints for the per-cycle flag tests (IntFlag arithmetic costs ~1 µs per operation)
_FAULT = int(StatusFlags.FAULT)
_MOTOR_CUT = int(StatusFlags.MOTOR_CUT_TIMEOUT)
_ARMED = int(StatusFlags.ARMED)
_MODE_RUNNING = ModeFlags.ARMED | ModeFlags.RUNNING
_MODE_FAILSAFE = ModeFlags.FAILSAFE | ModeFlags.ARMED


class ControllerLike(Protocol):
    """What the loop needs of a controller (trms_hil.control.controller.Controller)."""

    def initial_state(self, meas: Any, ref: tuple[float, float]) -> Any: ...

    def step(self, state: Any, meas: Any, ref: tuple[float, float]) -> tuple[Any, Any]: ...


class RecorderLike(Protocol):
    def record(self, row: LoopRow) -> bool: ...

    def record_event(self, t_s: float, kind: str, text: str = "") -> bool: ...


@dataclass(frozen=True)
class LoopConfig:
    """Loop parameters (SI).

    Attributes
    ----------
    period_s : float
        Control period (default 0.01 s = 100 Hz; up to 1 kHz).
    limits : SafetyLimits
        Failsafe thresholds.
    safe_command_v : (float, float)
        What goes out in DISARMED and FAILSAFE (default 0 V on both motors).
    arm_retry_s : float
        Re-send the arm command at this interval until the rig confirms.
    arm_after_fresh_periods : int
        An arm request is sent only once the rig's sensor stream has been steady for this
        many consecutive periods (a rig still starting up is not armed).
    arm_timeout_s : float
        An arm request the rig has not confirmed within this much loop time expires
        (denied; it never fires later, when a rig appears).
    """

    period_s: float = 0.01
    limits: SafetyLimits = field(default_factory=SafetyLimits)
    safe_command_v: tuple[float, float] = (0.0, 0.0)
    arm_retry_s: float = 0.2
    arm_after_fresh_periods: int = 10
    arm_timeout_s: float = 3.0


@dataclass
class LoopCounters:
    """What the loop counted (all cumulative)."""

    cycles: int = 0
    sensor_frames: int = 0
    missed_periods: int = 0
    failsafes: int = 0
    rig_heartbeats: int = 0
    acks: int = 0
    other_frames: int = 0

    def to_json(self) -> dict[str, int]:
        return dict(self.__dict__)


class ServiceLoop:
    """The control loop of the HIL service.

    Parameters
    ----------
    link : Link
        To the rig (or virtual rig).
    controller : ControllerLike
        Runs in RUNNING; seeded bumplessly when the rig confirms arming.
    reference : callable
        ``reference(t_s) -> (pitch_rad, yaw_rad)`` with ``t_s`` measured from :meth:`start`.
    config : LoopConfig
    recorder : RecorderLike or None
        Receives one row per cycle (schema ``trms_hil.telemetry.schema.LOOP_SCHEMA``).
    """

    def __init__(
        self,
        link: Link,
        controller: ControllerLike,
        reference: Callable[[float], tuple[float, float]],
        config: LoopConfig,
        recorder: RecorderLike | None = None,
    ) -> None:
        self.link = link
        self.controller = controller
        self.reference = reference
        self.config = config
        self.recorder = recorder
        self.sm = StateMachine()
        self.safety = SafetyMonitor(config.limits)
        #: what the ground station may change; swapped in at the start of a cycle
        self.tunables = Tunables.from_limits(config.limits)
        self._pending: Tunables | None = None
        self.started = False
        self.counters = LoopCounters()
        self.ctrl_state: Any = None
        self.last_sensor: SensorFrame | None = None
        self._new_sensor = False
        self._gap_periods = 0
        self._periods_without_sensor = 0
        self._cycles_since_fresh = 0
        self._fresh_streak = 0
        self._link_errors = 0
        self._conflicts = 0
        self._resyncs = 0
        self._peer_lost = 0
        self._seq = 0
        self._t0: float | None = None
        self._t_prev: float | None = None
        self._arm_requested = False
        self._arm_stamp: float | None = None
        self._arm_sent_at = -math.inf
        self._arm_sent = False
        self._disarm_requested = False
        self._overruns: Callable[[], int] = lambda: 0
        self._n_transitions = 0
        self.last_u = config.safe_command_v
        self.last_ref: tuple[float, float] = (0.0, 0.0)  # the reference of the last cycle, rad
        self.last_frame: ActuatorFrame | None = None
        self.listeners: list[Callable[[float, State, State, str], None]] = []
        #: called with (t_s, accepted, why) when an arm request is confirmed or expires
        self.arm_listeners: list[Callable[[float, bool, str], None]] = []

    # ------------------------------------------------------------------ operator API
    def request_arm(self) -> None:
        """Ask the rig to arm; the loop re-sends until the rig confirms, or until the
        request expires after ``arm_timeout_s`` of loop time (counted from the next cycle;
        the arm listeners hear either outcome)."""
        self._arm_requested = True
        self._arm_stamp = None
        self._arm_sent_at = -math.inf
        self._arm_sent = False
        self._disarm_requested = False

    def propose(self, new: Tunables) -> TunableChange:
        """Ground station: change the tunables from the start of the next cycle.

        While armed (ARMED, RUNNING, FAILSAFE) the safety limits may only be tightened.
        """
        base = self._pending if self._pending is not None else self.tunables
        if self.sm.state != State.DISARMED:
            loose = base.loosens(new)
            if loose:
                return TunableChange(False, "no loosening while armed")
        self._pending = new
        return TunableChange(True)

    @property
    def next_tunables(self) -> Tunables:
        """The tunables the next cycle will use."""
        return self._pending if self._pending is not None else self.tunables

    def request_disarm(self) -> None:
        """Disarm the rig (also clears a latched FAILSAFE)."""
        self._disarm_requested = True
        self._arm_requested = False

    def set_overrun_source(self, fn: Callable[[], int]) -> None:
        self._overruns = fn

    @property
    def state(self) -> State:
        return self.sm.state

    def start(self, t_s: float) -> None:
        """Fix the time origin of the reference."""
        self._t0 = t_s

    # ------------------------------------------------------------------ one cycle
    def ingest(self, frames: list[Any]) -> None:
        """Take in what the link delivered since the last cycle.

        The link delivers the rig's sensor stream in order (duplicates, stale and
        out-of-sequence frames are its to count and drop), so the newest frame wins.
        """
        for f in frames:
            if isinstance(f, SensorFrame):
                last = self.last_sensor
                if last is not None:
                    # samples the rig did not send (a drop-out), from its own clock; the
                    # largest gap of what came since the last cycle (a burst the rig owed
                    # after a stall has none between its frames)
                    gap = (f.rig_time_us - last.rig_time_us) * 1e-6 / self.config.period_s
                    gap_periods = round(gap) - 1
                    if gap_periods > self._gap_periods:
                        self._gap_periods = gap_periods
                self.last_sensor = f
                self._new_sensor = True
                self.counters.sensor_frames += 1
            elif isinstance(f, Heartbeat):
                self.counters.rig_heartbeats += 1
            elif isinstance(f, CommandAck):
                self.counters.acks += 1
            else:
                self.counters.other_frames += 1

    def cycle(self, now_s: float, t_read_s: float | None = None) -> ActuatorFrame:
        """Run one control period at time ``now_s`` on what :meth:`ingest` took in.

        ``t_read_s`` is the perf-counter time when the frames were decoded (for the
        compute-time column); default: now.
        """
        t_c0 = time.perf_counter() if t_read_s is None else t_read_s
        cfg = self.config
        sm = self.sm
        if self._pending is not None:  # the ground station's change, from this cycle on
            self.tunables = self._pending
            self._pending = None
            self.safety.limits = self.tunables.limits(cfg.limits)
        tun = self.tunables
        self.started = True
        if self._t0 is None:
            self._t0 = now_s
        t_rel = now_s - self._t0
        self.counters.cycles += 1
        period_meas = NAN if self._t_prev is None else now_s - self._t_prev
        self._t_prev = now_s

        # ---- operator requests
        if self._disarm_requested:
            self._disarm_requested = False
            if sm.state != State.DISARMED:
                sm.disarm(t_rel, "operator disarm")
            self.link.send(ArmCommand(arm=False))

        # ---- read: age of the newest sensor frame
        # The timeout measures the rig's silence, in the rig's time and in the cycles that
        # found nothing, never the service's own lateness: the pacer drained the link
        # before this cycle (what the rig sent while this process stalled is read now), so
        # a late cycle counts one period like any other; its lateness is an overrun,
        # counted by the pacer (the rig's own command timeout guards a stalled service).
        meas = self.last_sensor
        status = 0 if meas is None else int(meas.status)
        if self._new_sensor:
            # In the arrival cycle, a jump of the rig's clock counts as the periods it
            # skipped (lockstep drop-outs, frames lost on the wire); from the next cycle on
            # the sample is fresh and the count starts again.
            self._periods_without_sensor = self._gap_periods
            self._fresh_streak = self._fresh_streak + 1 if self._gap_periods == 0 else 0
            self._gap_periods = 0
            self._cycles_since_fresh = 0
        else:
            self._fresh_streak = 0
            self._cycles_since_fresh += 1
            self._periods_without_sensor = self._cycles_since_fresh
            self.counters.missed_periods += 1
        self._new_sensor = False

        # ---- safety
        lc = self.link.counters
        errors = lc.send_errors + lc.recv_errors
        if errors != self._link_errors:
            self._link_errors = errors
            self._failsafe(t_rel, FailsafeReason.LINK_ERROR, f"{errors} link errors")
        sc = self.link.seq_counters
        conflicts = lc.peer_conflicts + sc.stream_conflicts
        if conflicts != self._conflicts:
            self._conflicts = conflicts
            self._failsafe(t_rel, FailsafeReason.PEER_CONFLICT,
                           f"a second sender claims to be the rig ({conflicts} frames)")  # fmt: skip
        if sc.resyncs != self._resyncs:
            self._resyncs = sc.resyncs
            self._failsafe(t_rel, FailsafeReason.RIG_RESYNC,
                           "the rig's sequence or clock restarted")  # fmt: skip
        if lc.peer_lost != self._peer_lost:
            self._peer_lost = lc.peer_lost
            self._failsafe(t_rel, FailsafeReason.SENSOR_TIMEOUT, "the rig went silent")
        if meas is not None and sm.state in (State.ARMED, State.RUNNING):
            if self._periods_without_sensor >= tun.sensor_timeout_periods:
                self._failsafe(t_rel, FailsafeReason.SENSOR_TIMEOUT,
                               f"no sensor frame for {self._periods_without_sensor} periods")  # fmt: skip
            else:
                reason, detail = self.safety.check(
                    meas.pitch_rad, meas.yaw_rad, meas.pitch_rate_rad_s, meas.yaw_rate_rad_s,
                    meas.main_rotor_rad_s, meas.tail_rotor_rad_s,
                )  # fmt: skip
                if reason != FailsafeReason.NONE:
                    self._failsafe(t_rel, reason, detail)
                elif status & _FAULT:
                    self._failsafe(t_rel, FailsafeReason.RIG_FAULT, "rig reports a fault")
                elif status & _MOTOR_CUT:
                    self._failsafe(t_rel, FailsafeReason.MOTOR_CUT, "rig cut the motors")
                elif not status & _ARMED:
                    self._failsafe(t_rel, FailsafeReason.RIG_FAULT, "rig disarmed itself")
        elif meas is None and sm.state in (State.ARMED, State.RUNNING):
            self._failsafe(t_rel, FailsafeReason.SENSOR_TIMEOUT, "no sensor frame")

        # ---- arming handshake
        if self._arm_requested and self._arm_stamp is None:
            self._arm_stamp = t_rel
        if self._arm_requested and sm.state != State.DISARMED:
            self._arm_requested = False
            if sm.state == State.FAILSAFE:  # a re-arm needs a disarm first
                self._arm_result(t_rel, False, "FAILSAFE is latched: disarm first")
            else:
                self._arm_result(t_rel, True, "already armed")
        if self._arm_requested and sm.state == State.DISARMED:
            assert self._arm_stamp is not None
            # the rig's ARMED counts only after our own ARM: a rig another (crashed)
            # service left armed is armed again by us, never taken over as it is
            if meas is not None and status & _ARMED and self._new_or_fresh() and self._arm_sent:
                self._arm_requested = False
                sm.armed_by_rig(t_rel)
                self._arm_result(t_rel, True, "rig armed")
            elif t_rel - self._arm_stamp > cfg.arm_timeout_s:
                self._arm_requested = False
                self._arm_result(t_rel, False, f"rig not ready within {cfg.arm_timeout_s:g} s")
                self.link.send(ArmCommand(arm=False))  # an ARM still on its way is void
            elif (
                self._fresh_streak >= cfg.arm_after_fresh_periods
                and t_rel - self._arm_sent_at >= cfg.arm_retry_s
            ):
                self.link.send(ArmCommand(arm=True))
                self._arm_sent_at = t_rel
                self._arm_sent = True

        # ---- reference and controller
        r = self.reference(t_rel)
        ref = (r[0] * tun.ref_pitch_gain, r[1] * tun.ref_yaw_gain)
        self.last_ref = ref
        u_cmd = v = cfg.safe_command_v
        u = cfg.safe_command_v
        if sm.state == State.ARMED and meas is not None:
            self.ctrl_state = self.controller.initial_state(meas, ref)
            sm.start_running(t_rel)
        if sm.state == State.RUNNING and meas is not None:
            self.ctrl_state, out = self.controller.step(self.ctrl_state, meas, ref)
            u_cmd, u, v = out.u_cmd, out.u, out.v
            if not (math.isfinite(u[0]) and math.isfinite(u[1])):
                self._failsafe(t_rel, FailsafeReason.NON_FINITE, "controller output not finite")
                u_cmd = u = v = cfg.safe_command_v

        # ---- write
        flags = ModeFlags.NONE
        if sm.state in (State.ARMED, State.RUNNING):
            flags = _MODE_RUNNING
        elif sm.state == State.FAILSAFE:
            flags = _MODE_FAILSAFE
        echo = meas.seq if meas is not None else 0
        self._seq = (self._seq + 1) & 0xFFFFFFFF
        frame = ActuatorFrame(self._seq, echo, float(u[0]), float(u[1]), flags)
        self.link.send(frame)
        self.last_frame = frame
        self.last_u = (float(u[0]), float(u[1]))
        # decode -> encode: up to the encoded frame, the transmit syscall excluded
        compute_s = self.link.t_encoded - t_c0
        # age of the measurement used: this cycle's work, plus the periods it was reused
        latency_s = compute_s + self._periods_without_sensor * cfg.period_s

        # ---- telemetry
        self._emit_transitions()
        if self.recorder is not None:
            m = meas
            lc = self.link.counters
            if m is None:
                m = _NO_MEASUREMENT
            self.recorder.record(LoopRow(
                t_s=t_rel, ref_pitch_rad=ref[0], ref_yaw_rad=ref[1],
                pitch_rad=m.pitch_rad, yaw_rad=m.yaw_rad,
                pitch_rate_rad_s=m.pitch_rate_rad_s, yaw_rate_rad_s=m.yaw_rate_rad_s,
                main_rotor_rad_s=m.main_rotor_rad_s, tail_rotor_rad_s=m.tail_rotor_rad_s,
                u1_cmd_v=float(u_cmd[0]), u2_cmd_v=float(u_cmd[1]),
                u1_v=float(u[0]), u2_v=float(u[1]), ndi_v1=float(v[0]), ndi_v2=float(v[1]),
                period_s=period_meas, compute_s=compute_s, latency_s=latency_s,
                state=int(sm.state), sensor_seq=echo,
                rx_frames=lc.rx_frames, rx_bad=self.link.bad_frames(),
                rx_dropped_stale=sc.duplicates + sc.stale + sc.seq_jumps,
                tx_frames=lc.tx_frames, overruns=self._overruns(),
                failsafe_reason=int(sm.reason),
            ))  # fmt: skip
        return frame

    def resend_last(self) -> None:
        """Send the last actuator frame again (lockstep: the rig's answer is overdue)."""
        if self.last_frame is not None:
            self.link.send(self.last_frame)

    def safe_frame(self) -> ActuatorFrame:
        """The next actuator frame carrying the safe command (used on shutdown)."""
        self._seq = (self._seq + 1) & 0xFFFFFFFF
        echo = self.last_sensor.seq if self.last_sensor is not None else 0
        u = self.config.safe_command_v
        return ActuatorFrame(self._seq, echo, u[0], u[1], ModeFlags.NONE)

    def _new_or_fresh(self) -> bool:
        return self._periods_without_sensor < self.tunables.sensor_timeout_periods

    def _arm_result(self, t_rel: float, accepted: bool, why: str) -> None:
        if self.recorder is not None:
            self.recorder.record_event(t_rel, "operator", f"arm {'accepted' if accepted else 'denied'}: {why}")
        for fn in self.arm_listeners:
            fn(t_rel, accepted, why)

    def _failsafe(self, t_rel: float, reason: FailsafeReason, detail: str) -> None:
        if self.sm.failsafe(t_rel, reason, detail):
            self.counters.failsafes += 1

    def fail_link(self, t_s: float, detail: str) -> None:
        """The link failed (called by the runner): FAILSAFE if armed."""
        t_rel = t_s - (self._t0 or t_s)
        self._failsafe(t_rel, FailsafeReason.LINK_ERROR, detail)
        self._emit_transitions()

    def _emit_transitions(self) -> None:
        tr = self.sm.transitions
        while self._n_transitions < len(tr):
            t, old, new, why = tr[self._n_transitions]
            self._n_transitions += 1
            if self.recorder is not None:
                self.recorder.record_event(t, "state", f"{old.name} -> {new.name}: {why}")
            for fn in self.listeners:
                fn(t, old, new, why)
