"""Actuator model and injected faults of the virtual rig.

Sensor effects (quantization, noise, delay, rotor speeds) live in :mod:`sim.sensors`; this
module holds what happens on the actuator side and on the wire:

- :func:`saturate`: the ±2.5 V drive limit (reported as the SATURATED status bit);
- :class:`ActuatorModel`: saturation plus the scenario's input-voltage and torque
  disturbances at a given time;
- :class:`WireFaults`: seeded frame loss and bit flips on outgoing bytes, to exercise the
  other end's counters (off unless configured).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from sim.scenario import Scenario
from sim.validate import check_fields, integer, number


@dataclass(frozen=True, slots=True)
class Saturated:
    """Result of :func:`saturate`: the limited voltages and whether any was clipped."""

    u1_v: float
    u2_v: float
    clipped: bool


def saturate(u1_v: float, u2_v: float, limit_v: float) -> Saturated:
    """Clip both voltages to ``±limit_v``; a NaN command becomes 0 and counts as clipped."""
    clipped = False
    out = []
    for u in (u1_v, u2_v):
        if u != u:  # NaN
            out.append(0.0)
            clipped = True
        elif u > limit_v:
            out.append(limit_v)
            clipped = True
        elif u < -limit_v:
            out.append(-limit_v)
            clipped = True
        else:
            out.append(u)
    return Saturated(out[0], out[1], clipped)


@dataclass(frozen=True, slots=True)
class PlantInput:
    """What the plant receives over one interval.

    Attributes
    ----------
    u_v : (float, float)
        Motor voltages after saturation plus the input-voltage disturbance.
    torque_nm : (float, float)
        Pitch and yaw disturbance torques.
    saturated : bool
        Whether the command was clipped.
    """

    u_v: tuple[float, float]
    torque_nm: tuple[float, float]
    saturated: bool


class ActuatorModel:
    """Saturation and scheduled disturbances of a scenario.

    Parameters
    ----------
    scenario : Scenario
        Supplies ``actuators.saturation_v`` and the disturbance windows.
    """

    def __init__(self, scenario: Scenario) -> None:
        self.scenario = scenario
        self.limit_v = scenario.actuators.saturation_v

    def plant_input(self, u1_v: float, u2_v: float, t_s: float) -> PlantInput:
        """Plant input for a command ``(u1_v, u2_v)`` held from time ``t_s``."""
        s = saturate(u1_v, u2_v, self.limit_v)
        d = self.scenario.disturbance_at(t_s)
        return PlantInput(
            (s.u1_v + d.voltage_v[0], s.u2_v + d.voltage_v[1]), d.torque_nm, s.clipped
        )


@dataclass(frozen=True)
class WireFaultSpec:
    """Probabilities of wire faults on outgoing frames (0 = off).

    Attributes
    ----------
    drop_probability : float
        A frame is not sent.
    corrupt_probability : float
        One random bit of the frame is flipped.
    seed : int
        Seed of the generator that draws the faults.
    """

    drop_probability: float = number(0.0, unit="1", lo=0.0, hi=1.0, doc="a frame is not sent")
    corrupt_probability: float = number(0.0, unit="1", lo=0.0, hi=1.0,
                                        doc="one random bit of a frame is flipped")  # fmt: skip
    seed: int = integer(0, lo=0, hi=2**63 - 1, doc="seed of the faults' generator")

    def __post_init__(self) -> None:
        check_fields(self, "faults")

    @property
    def active(self) -> bool:
        """Whether any fault is enabled."""
        return self.drop_probability > 0.0 or self.corrupt_probability > 0.0


class WireFaults:
    """Applies a :class:`WireFaultSpec` to outgoing byte frames with its own generator.

    Attributes
    ----------
    dropped, corrupted : int
        How many frames were dropped / corrupted so far.
    """

    def __init__(self, spec: WireFaultSpec) -> None:
        self.spec = spec
        self.rng = np.random.default_rng(spec.seed)
        self.dropped = 0
        self.corrupted = 0

    def apply(self, item: Any, now: float = 0.0) -> list[Any]:
        """What to send for one outgoing item: ``[item]``, ``[item with one bit flipped]``
        or ``[]`` (dropped). Items are encoded bytes (MAVLink) or ``can.Message`` objects
        (their data is flipped in a copy)."""
        s = self.spec
        if not s.active:
            return [item]
        data = item if isinstance(item, bytes | bytearray) else bytes(item.data)
        if not data:
            return [item]
        if s.drop_probability and self.rng.random() < s.drop_probability:
            self.dropped += 1
            return []
        if s.corrupt_probability and self.rng.random() < s.corrupt_probability:
            bit = int(self.rng.integers(0, len(data) * 8))
            b = bytearray(data)
            b[bit >> 3] ^= 1 << (bit & 7)
            self.corrupted += 1
            if isinstance(item, bytes | bytearray):
                return [bytes(b)]
            import copy

            m = copy.copy(item)
            m.data = b
            return [m]
        return [item]

    def due(self, now: float) -> list[Any]:
        """Items held back for later (none: this filter never delays)."""
        return []
