"""Frames in SI units, shared by the MAVLink and the CAN wire.

Both codecs turn these frozen dataclasses into bytes and back; wire units and ranges are in
:mod:`firmware_iface.units` and in ``firmware_iface/README.md``.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum, IntFlag

#: MAVLink's MAV_CMD_COMPONENT_ARM_DISARM; also the command number in the CAN ack frame.
ARM_DISARM_COMMAND = 400


class StatusFlags(IntFlag):
    """Rig status bits (TRMS_SENSOR.status, HEARTBEAT.custom_mode, CAN TRMS_SENSOR_C.status)."""

    NONE = 0
    ARMED = 1
    MOTOR_CUT_TIMEOUT = 2
    FAULT = 4
    SATURATED = 8
    LOCKSTEP = 16
    SENSOR_DROPOUT = 32
    HEARTBEAT_LOST = 64
    COMMAND_REFUSED = 128


class ModeFlags(IntFlag):
    """Host mode bits carried in the actuator frame."""

    NONE = 0
    ARMED = 1
    RUNNING = 2
    FAILSAFE = 4


class NodeRole(IntEnum):
    """Who sends a heartbeat: the rig (or virtual rig) or the host (the HIL service)."""

    RIG = 0
    HOST = 1


class NodeState(IntEnum):
    """Coarse node state carried in heartbeats (MAVLink MAV_STATE subset)."""

    BOOT = 0
    STANDBY = 1
    ACTIVE = 2
    CRITICAL = 3


class AckResult(IntEnum):
    """Result of a command (values of MAVLink's MAV_RESULT)."""

    ACCEPTED = 0
    TEMPORARILY_REJECTED = 1
    DENIED = 2
    UNSUPPORTED = 3
    FAILED = 4


@dataclass(frozen=True, slots=True)
class SensorFrame:
    """One rig sample.

    Attributes
    ----------
    seq : int
        Sensor sequence number, 0 .. 2**32-1 (CAN carries the low 16 bits; the CAN decoder
        unwraps them into a running counter).
    rig_time_us : int
        Rig time since rig start in µs, 0 .. 2**64-1 (CAN: low 32 bits, unwrapped).
    pitch_rad, yaw_rad : float
        Angles θ and φ in rad, |x| <= 8.388607.
    pitch_rate_rad_s, yaw_rate_rad_s : float
        Rates in rad/s, |x| <= 32.767.
    main_rotor_rad_s, tail_rotor_rad_s : float
        Rotor speeds in rad/s, |x| <= 1023.5.
    status : int
        Rig status bits (:class:`StatusFlags` values; decoded as a plain int, so that
        arbitrary bit patterns cost no memory and no enum construction).
    """

    seq: int
    rig_time_us: int
    pitch_rad: float
    yaw_rad: float
    pitch_rate_rad_s: float
    yaw_rate_rad_s: float
    main_rotor_rad_s: float
    tail_rotor_rad_s: float
    status: int


@dataclass(frozen=True, slots=True)
class ActuatorFrame:
    """One motor command from the host.

    Attributes
    ----------
    seq : int
        Actuator sequence number, 0 .. 2**32-1 (CAN: low 16 bits, unwrapped).
    sensor_seq_echo : int
        ``seq`` of the sensor frame this command answers (latency measurement).
    u1_v, u2_v : float
        Main and tail motor voltages in V, |u| <= 8.191 (the rig saturates at ±2.5 V).
    flags : int
        Host mode bits (:class:`ModeFlags` values, a plain int).
    """

    seq: int
    sensor_seq_echo: int
    u1_v: float
    u2_v: float
    flags: int


@dataclass(frozen=True, slots=True)
class Heartbeat:
    """Liveness of one node, sent at 1 Hz by both ends.

    Attributes
    ----------
    system_id, component_id : int
        Source of the heartbeat (MAVLink header; CAN node id and 1).
    role : NodeRole
        Rig or host.
    state : NodeState
        Coarse state.
    armed : bool
        Whether the sender considers the rig armed.
    status : int
        Rig status bits (:class:`StatusFlags` values, a plain int; the host sends 0).
    """

    system_id: int
    component_id: int
    role: NodeRole
    state: NodeState
    armed: bool
    status: int = 0


@dataclass(frozen=True, slots=True)
class ArmCommand:
    """Arm (``arm=True``) or disarm the rig.

    MAVLink: COMMAND_LONG with MAV_CMD_COMPONENT_ARM_DISARM, param1 = 1 or 0.
    CAN: TRMS_ARM frame. Target 0 means broadcast.
    """

    arm: bool
    target_system: int = 0
    target_component: int = 0


@dataclass(frozen=True, slots=True)
class CommandAck:
    """Answer to a command (MAVLink COMMAND_ACK; CAN TRMS_ACK).

    Attributes
    ----------
    command : int
        Command number answered (:data:`ARM_DISARM_COMMAND` for arm/disarm), 0 .. 65535.
    result : AckResult
        Outcome.
    target_system, target_component : int
        Who asked (0: broadcast).
    """

    command: int
    result: AckResult
    target_system: int = 0
    target_component: int = 0


#: Every frame type both codecs encode and decode.
Frame = SensorFrame | ActuatorFrame | Heartbeat | ArmCommand | CommandAck
