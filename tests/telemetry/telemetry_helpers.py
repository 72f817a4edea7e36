"""Helpers for the telemetry tests: synthetic runs written through the real recorder."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from trms_hil.telemetry.archive import ArchiveSink, run_metadata
from trms_hil.telemetry.recorder import Recorder
from trms_hil.telemetry.schema import LOOP_SCHEMA


def second_order_step(t: np.ndarray, zeta: float, wn: float) -> np.ndarray:
    """Unit step response of wn^2 / (s^2 + 2 zeta wn s + wn^2), closed form."""
    t = np.maximum(t, 0.0)
    if zeta < 1.0:
        wd = wn * np.sqrt(1 - zeta**2)
        return 1 - np.exp(-zeta * wn * t) * (
            np.cos(wd * t) + zeta / np.sqrt(1 - zeta**2) * np.sin(wd * t)
        )
    if zeta == 1.0:
        return 1 - np.exp(-wn * t) * (1 + wn * t)
    s1 = -wn * (zeta - np.sqrt(zeta**2 - 1))
    s2 = -wn * (zeta + np.sqrt(zeta**2 - 1))
    return 1 + (s2 * np.exp(s1 * t) - s1 * np.exp(s2 * t)) / (s1 - s2)


def scenario_run(
    dt: float = 0.01,
    duration: float = 80.0,
    zeta: float = 0.6,
    wn: float = 1.5,
    coupling: float = 0.05,
) -> dict[str, np.ndarray]:
    """The default scenario's references with a linear second-order 'closed loop'.

    Each axis follows its reference through the same second-order response (superposed
    steps); the pitch steps leak into yaw with gain ``coupling`` through a decaying
    pulse (the derivative of the response), so the coupling peak is known.
    """
    t = np.arange(0.0, duration, dt)
    pitch_steps = [(2.0, 0.2), (22.0, 0.0), (42.0, -0.2), (62.0, 0.0)]
    yaw_steps = [(12.0, 0.4), (32.0, 0.0), (52.0, -0.4), (72.0, 0.0)]

    def build(steps: list[tuple[float, float]]) -> tuple[np.ndarray, np.ndarray]:
        r = np.zeros_like(t)
        y = np.zeros_like(t)
        prev = 0.0
        for ts, v in steps:
            r[t >= ts - 1e-9] = v
            y += (v - prev) * second_order_step(t - ts, zeta, wn) * (t >= ts - 1e-9)
            prev = v
        return r, y

    rp, yp = build(pitch_steps)
    ry, yy = build(yaw_steps)
    dyp = np.gradient(yp, t)
    yy = yy + coupling * dyp
    u1 = 0.5 + 2.0 * (rp - yp)
    u2 = 3.0 * (ry - yy)
    return {
        "t_s": t,
        "ref_pitch_rad": rp,
        "pitch_rad": yp,
        "ref_yaw_rad": ry,
        "yaw_rad": yy,
        "u1_cmd_v": u1,
        "u2_cmd_v": u2,
        "u1_v": np.clip(u1, -2.5, 2.5),
        "u2_v": np.clip(u2, -2.5, 2.5),
        "main_rotor_rad_s": 100.0 * u1,
        "tail_rotor_rad_s": 80.0 * u2,
    }


def write_run(
    run_dir: Path, signals: dict[str, np.ndarray], batch: int = 100, sinks: list | None = None
) -> None:
    """Write ``signals`` through the real Recorder + ArchiveSink (no writer thread)."""
    arch = ArchiveSink(run_dir, LOOP_SCHEMA, run_metadata(scenario="default", seed=7))
    rec = Recorder(LOOP_SCHEMA, [arch, *(sinks or [])], start=False)
    n = len(signals["t_s"])
    names = list(signals)
    for i in range(n):
        row = LOOP_SCHEMA.make_row(
            **{k: float(signals[k][i]) for k in names}, state=2, sensor_seq=i, rx_frames=i + 1
        )
        rec.record(row)
        if (i + 1) % batch == 0:
            rec.flush()
    rec.record_event(float(signals["t_s"][0]), "state", "RUNNING")
    stats = rec.close()
    assert stats.rows_written == n and stats.rows_dropped == 0
