"""The safety state machine: DISARMED -> ARMED -> RUNNING -> FAILSAFE (latched).

- DISARMED: measurements are read, commands are zero.
- ARMED: the rig confirmed arming; the controller is seeded from the current measurement
  (bumpless) and the next cycle starts RUNNING.
- RUNNING: the controller's command goes out.
- FAILSAFE: latched; the safe command goes out every period until the operator disarms
  and re-arms.

:class:`SafetyMonitor` checks every measurement (age, finiteness, range, angle limits, rig
fault bits) and returns the reason for a failsafe, or ``NONE``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from firmware_iface.units import RATE_MAX_RAD_S, ROTOR_MAX_RAD_S
from sim.validate import check_fields, integer, number
from trms_hil.core.types import FailsafeReason, State

__all__ = [
    "FailsafeReason",
    "SafetyLimits",
    "SafetyMonitor",
    "State",
    "StateMachine",
    "TunableChange",
    "Tunables",
]


#: Largest configurable angle limits (rad): the beam's mechanical range, the yaw cable.
PITCH_LIMIT_MAX_RAD = 1.5
YAW_LIMIT_MAX_RAD = 3.2
#: Largest sensor timeout: this many periods, and at most 1 s of loop time.
TIMEOUT_MAX_PERIODS = 1000
TIMEOUT_MAX_S = 1.0


def max_timeout_periods(period_s: float) -> int:
    """Largest sensor timeout in periods at ``period_s``: 1000, and at most 1 s."""
    return max(1, min(TIMEOUT_MAX_PERIODS, int(TIMEOUT_MAX_S / period_s + 1e-9)))


# One spec per limit, shared by the configuration ([safety]) and the ground station
# (Tunables, the PARAM table): the same bounds everywhere (sim.validate).
def _timeout(default: int) -> Any:
    return integer(default, lo=1, hi=TIMEOUT_MAX_PERIODS, unit="periods",
                   doc="FAILSAFE after this many periods without a new sensor frame (at most 1 s)")  # fmt: skip


def _pitch(default: float) -> Any:
    return number(default, unit="rad", lo=0.05, hi=PITCH_LIMIT_MAX_RAD,
                  doc="FAILSAFE beyond this pitch (the beam's range is about ±1 rad)")  # fmt: skip


def _yaw(default: float) -> Any:
    return number(default, unit="rad", lo=0.05, hi=YAW_LIMIT_MAX_RAD,
                  doc="FAILSAFE beyond this yaw (the cable allows about ±2.8 rad)")  # fmt: skip


@dataclass(frozen=True)
class SafetyLimits:
    """Limits checked every cycle (all SI), ``[safety]``.

    Attributes
    ----------
    sensor_timeout_periods : int
        FAILSAFE when no new sensor frame came for this many periods (default 3).
    pitch_limit_rad, yaw_limit_rad : float
        FAILSAFE beyond these angles (the TRMS beam's mechanical range is about ±1 rad in
        pitch; yaw is limited by its cable, about ±2.8 rad).
    rate_limit_rad_s : float
        Rates beyond this are treated as sensor faults (at most what the wire carries).
    rotor_limit_rad_s : float
        Rotor speeds beyond this are treated as sensor faults (at most the wire's range).
    """

    sensor_timeout_periods: int = _timeout(3)
    pitch_limit_rad: float = _pitch(1.0)
    yaw_limit_rad: float = _yaw(2.8)
    rate_limit_rad_s: float = number(20.0, unit="rad/s", lo=0.0, hi=RATE_MAX_RAD_S, lo_open=True,
                                     doc="rates beyond this are a sensor fault")  # fmt: skip
    rotor_limit_rad_s: float = number(1000.0, unit="rad/s", lo=0.0, hi=ROTOR_MAX_RAD_S,
                                      lo_open=True, doc="rotor speeds beyond this are a sensor fault")  # fmt: skip

    def __post_init__(self) -> None:
        check_fields(self, "safety")


@dataclass(frozen=True)
class Tunables:
    """What a ground station may change while the service runs (frozen; the loop swaps a
    new one in at the start of a cycle, see :meth:`ServiceLoop.propose`).

    Attributes
    ----------
    ref_pitch_gain, ref_yaw_gain : float
        Amplitude of the scenario's reference steps, 0 .. 2.
    pitch_limit_rad, yaw_limit_rad : float
        Failsafe angle limits (the bounds of ``[safety]``).
    sensor_timeout_periods : int
        Sensor timeout in periods (the bounds of ``[safety]``).
    """

    ref_pitch_gain: float = number(1.0, unit="1", lo=0.0, hi=2.0,
                                   doc="amplitude of the scenario's pitch steps")  # fmt: skip
    ref_yaw_gain: float = number(1.0, unit="1", lo=0.0, hi=2.0,
                                 doc="amplitude of the scenario's yaw steps")  # fmt: skip
    pitch_limit_rad: float = _pitch(1.0)
    yaw_limit_rad: float = _yaw(2.8)
    sensor_timeout_periods: int = _timeout(3)

    #: Fields whose increase loosens a failsafe (refused while armed).
    SAFETY_FIELDS = ("pitch_limit_rad", "yaw_limit_rad", "sensor_timeout_periods")

    def __post_init__(self) -> None:
        check_fields(self, "tunables")

    @classmethod
    def from_limits(cls, limits: SafetyLimits) -> Tunables:
        """The starting point: gains 1, the configured limits."""
        return cls(pitch_limit_rad=limits.pitch_limit_rad, yaw_limit_rad=limits.yaw_limit_rad,
                   sensor_timeout_periods=limits.sensor_timeout_periods)  # fmt: skip

    def limits(self, base: SafetyLimits) -> SafetyLimits:
        """``base`` with the tunable limits of this object."""
        return SafetyLimits(
            sensor_timeout_periods=self.sensor_timeout_periods,
            pitch_limit_rad=self.pitch_limit_rad,
            yaw_limit_rad=self.yaw_limit_rad,
            rate_limit_rad_s=base.rate_limit_rad_s,
            rotor_limit_rad_s=base.rotor_limit_rad_s,
        )

    def loosens(self, other: Tunables) -> list[str]:
        """The safety fields that ``other`` sets looser (larger) than this object."""
        return [f for f in self.SAFETY_FIELDS if getattr(other, f) > getattr(self, f)]


@dataclass(frozen=True)
class TunableChange:
    """The outcome of a proposed change (for the ground station's answer)."""

    accepted: bool
    reason: str = ""


class StateMachine:
    """Transitions of :class:`State`; every change is returned for telemetry.

    The machine holds only its current state and the latched reason; the loop calls its
    methods with the time passed in.
    """

    def __init__(self) -> None:
        self.state = State.DISARMED
        self.reason = FailsafeReason.NONE
        self.transitions: list[tuple[float, State, State, str]] = []

    def _go(self, t_s: float, new: State, why: str) -> None:
        if new != self.state:
            self.transitions.append((t_s, self.state, new, why))
            self.state = new

    def armed_by_rig(self, t_s: float) -> bool:
        """The rig confirmed arming; returns True if this started an ARMED phase."""
        if self.state == State.DISARMED:
            self._go(t_s, State.ARMED, "rig armed")
            return True
        return False

    def start_running(self, t_s: float) -> None:
        if self.state == State.ARMED:
            self._go(t_s, State.RUNNING, "controller running")

    def disarm(self, t_s: float, why: str = "disarmed") -> None:
        """Operator or rig disarm; clears a latched FAILSAFE."""
        self.reason = FailsafeReason.NONE
        self._go(t_s, State.DISARMED, why)

    def failsafe(self, t_s: float, reason: FailsafeReason, detail: str = "") -> bool:
        """Latch FAILSAFE (from ARMED or RUNNING); returns True on the transition."""
        if self.state in (State.ARMED, State.RUNNING):
            self.reason = reason
            self._go(t_s, State.FAILSAFE, f"{reason.name.lower()}{': ' + detail if detail else ''}")
            return True
        return False


class SafetyMonitor:
    """Checks one measurement against :class:`SafetyLimits`."""

    def __init__(self, limits: SafetyLimits) -> None:
        self.limits = limits

    def check(
        self,
        pitch_rad: float,
        yaw_rad: float,
        pitch_rate_rad_s: float,
        yaw_rate_rad_s: float,
        main_rotor_rad_s: float,
        tail_rotor_rad_s: float,
    ) -> tuple[FailsafeReason, str]:
        values = (pitch_rad, yaw_rad, pitch_rate_rad_s, yaw_rate_rad_s, main_rotor_rad_s,
                  tail_rotor_rad_s)  # fmt: skip
        if not all(math.isfinite(v) for v in values):
            return FailsafeReason.NON_FINITE, "non-finite measurement"
        lim = self.limits
        if abs(pitch_rate_rad_s) > lim.rate_limit_rad_s or abs(yaw_rate_rad_s) > lim.rate_limit_rad_s:
            return FailsafeReason.OUT_OF_RANGE, "rate out of range"
        if abs(main_rotor_rad_s) > lim.rotor_limit_rad_s or abs(tail_rotor_rad_s) > lim.rotor_limit_rad_s:
            return FailsafeReason.OUT_OF_RANGE, "rotor speed out of range"
        if abs(pitch_rad) > lim.pitch_limit_rad:
            return FailsafeReason.ANGLE_LIMIT, f"pitch {pitch_rad:.3f} rad beyond ±{lim.pitch_limit_rad}"
        if abs(yaw_rad) > lim.yaw_limit_rad:
            return FailsafeReason.ANGLE_LIMIT, f"yaw {yaw_rad:.3f} rad beyond ±{lim.yaw_limit_rad}"
        return FailsafeReason.NONE, ""
