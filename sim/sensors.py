"""Sensor model of the rig: encoder quantization, Gaussian noise, delay, rotor speeds.

Used by the virtual rig and by the in-process closed loop, so both see the same
measurements for the same seed.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from sim.model import TRMSParams
from sim.scenario import SensorSpec

__all__ = ["Measurement", "SensorModel", "quantize"]


@dataclass(frozen=True, slots=True)
class Measurement:
    """What the rig's sensors report (SI units)."""

    pitch_rad: float
    yaw_rad: float
    pitch_rate_rad_s: float
    yaw_rate_rad_s: float
    main_rotor_rad_s: float
    tail_rotor_rad_s: float


def quantize(value: float, resolution: float) -> float:
    """Round ``value`` to the nearest multiple of ``resolution`` (0 = no quantization)."""
    if resolution <= 0.0:
        return value
    return round(value / resolution) * resolution


class SensorModel:
    """Turns plant states into :class:`Measurement` objects.

    Parameters
    ----------
    spec : SensorSpec
        Quantization, noise and delay.
    rng : numpy.random.Generator
        Explicit, seeded generator for the noise.
    period_s : float
        Sampling period; the delay is rounded to whole periods.
    params : TRMSParams
        For the rotor-speed scale (``omega*_per_tau``).

    Notes
    -----
    Angles are quantized after the noise is added (the encoder sees the true angle; the
    noise stands for vibration and electrical noise before the counter). Rates are the
    plant's true rates plus noise (a real rig differentiates and filters its encoders;
    that filter is not modelled). The rotor speed is proportional to the rotor state.
    """

    def __init__(
        self,
        spec: SensorSpec,
        rng: np.random.Generator,
        period_s: float,
        params: TRMSParams | None = None,
    ) -> None:
        self.spec = spec
        self.rng = rng
        self.params = params if params is not None else TRMSParams()
        self.delay_periods = round(spec.delay_s / period_s) if period_s > 0 else 0
        self._history: deque[Measurement] = deque(maxlen=self.delay_periods + 1)

    def measure(self, x: Sequence[float]) -> Measurement:
        """Sample the state ``x``; returns the measurement as delayed by the spec."""
        s = self.spec
        n = self.rng.standard_normal(6).tolist()  # plain floats: the same IEEE operations, cheaper
        res = s.encoder_resolution_rad
        m = Measurement(
            pitch_rad=quantize(x[0] + s.noise_std_rad[0] * n[0], res),
            yaw_rad=quantize(x[2] + s.noise_std_rad[1] * n[1], res),
            pitch_rate_rad_s=x[1] + s.rate_noise_std_rad_s[0] * n[2],
            yaw_rate_rad_s=x[3] + s.rate_noise_std_rad_s[1] * n[3],
            main_rotor_rad_s=x[4] * self.params.omega1_per_tau
            + s.rotor_speed_noise_std_rad_s * n[4],
            tail_rotor_rad_s=x[5] * self.params.omega2_per_tau
            + s.rotor_speed_noise_std_rad_s * n[5],
        )
        self._history.append(m)
        return self._history[0]

    @staticmethod
    def is_finite(m: Measurement) -> bool:
        """True if every field of ``m`` is a finite number."""
        return all(
            math.isfinite(v)
            for v in (
                m.pitch_rad,
                m.yaw_rad,
                m.pitch_rate_rad_s,
                m.yaw_rate_rad_s,
                m.main_rotor_rad_s,
                m.tail_rotor_rad_s,
            )
        )
