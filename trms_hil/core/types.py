"""Types shared by the runtime and telemetry: the service state and failsafe reasons.

Their integer values are what the archive records (columns ``state`` and
``failsafe_reason``), so they never change meaning.
"""

from __future__ import annotations

from enum import IntEnum


class State(IntEnum):
    """Service state (see ``docs/service.md``)."""

    DISARMED = 0
    ARMED = 1
    RUNNING = 2
    FAILSAFE = 3


class FailsafeReason(IntEnum):
    """Why the service went to FAILSAFE."""

    NONE = 0
    SENSOR_TIMEOUT = 1
    NON_FINITE = 2
    OUT_OF_RANGE = 3
    ANGLE_LIMIT = 4
    RIG_FAULT = 5
    LINK_ERROR = 6
    MOTOR_CUT = 7
    OPERATOR = 8
    PEER_CONFLICT = 9
    RIG_RESYNC = 10
