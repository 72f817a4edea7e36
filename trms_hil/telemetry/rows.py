"""Typed telemetry rows: generated from trms_hil.telemetry.schema.LOOP_SCHEMA.

Do not edit: run ``python tools/gen_telemetry_rows.py`` after changing the schema
(tests/telemetry check that this file is current).
"""

from __future__ import annotations

from typing import NamedTuple

__all__ = ["LoopRow"]


class LoopRow(NamedTuple):
    """One row of ``LOOP_SCHEMA``: build it by keyword, one field per column."""

    t_s: float
    """loop time of the cycle (monotonic clock or stepped simulation clock) [s]"""
    ref_pitch_rad: float
    """pitch reference r_theta [rad]"""
    ref_yaw_rad: float
    """yaw reference r_phi [rad]"""
    pitch_rad: float
    """measured pitch angle theta [rad]"""
    yaw_rad: float
    """measured yaw angle phi [rad]"""
    pitch_rate_rad_s: float
    """measured pitch rate [rad/s]"""
    yaw_rate_rad_s: float
    """measured yaw rate [rad/s]"""
    main_rotor_rad_s: float
    """main rotor speed [rad/s]"""
    tail_rotor_rad_s: float
    """tail rotor speed [rad/s]"""
    u1_cmd_v: float
    """main rotor command before saturation [V]"""
    u2_cmd_v: float
    """tail rotor command before saturation [V]"""
    u1_v: float
    """main rotor command after saturation (what was sent) [V]"""
    u2_v: float
    """tail rotor command after saturation (what was sent) [V]"""
    ndi_v1: float
    """controller output v1: the NDI/decoupling input (u1_cmd_v is its output) [V]"""
    ndi_v2: float
    """controller output v2: the NDI/decoupling input (u2_cmd_v is its output) [V]"""
    period_s: float
    """measured cycle-to-cycle period [s]"""
    compute_s: float
    """decode-to-encode compute time [s]"""
    latency_s: float
    """sensor-to-actuator latency: age of the measurement used when the actuator frame was encoded (NaN if unknown) [s]"""
    state: int
    """state machine: 0 DISARMED, 1 ARMED, 2 RUNNING, 3 FAILSAFE"""
    sensor_seq: int
    """sequence number of the sensor frame used"""
    rx_frames: int
    """frames received (cumulative)"""
    rx_bad: int
    """frames rejected as malformed (cumulative)"""
    rx_dropped_stale: int
    """frames dropped as stale/out of order (cumulative)"""
    tx_frames: int
    """actuator frames sent (cumulative)"""
    overruns: int
    """deadline overruns (cumulative)"""
    failsafe_reason: int
    """failsafe reason code, 0 none (codes: trms_hil.runtime)"""
