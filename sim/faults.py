"""Actuator model and injected faults of the virtual rig.

Sensor effects (quantization, noise, delay, rotor speeds) live in :mod:`sim.sensors`; this
module holds what happens on the actuator side and on the wire:

- :func:`saturate`: the ±2.5 V drive limit (reported as the SATURATED status bit);
- :class:`ActuatorModel`: saturation plus the scenario's input-voltage and torque
  disturbances at a given time;
- :class:`WireFaults`: seeded frame loss and bit flips on outgoing bytes, to exercise the
  other end's counters (off unless configured; the rig config's ``[faults]``);
- ``--fault SPEC`` (:func:`parse_fault`): loss, duplication, reordering, delay and jitter,
  corruption on the rig's link in either direction (:class:`FaultyWire`), and rig faults
  (a stuck sensor, a rotor failure, a firmware reboot) that :class:`sim.rig.RigCore`
  applies; see ``docs/reliability.md`` for the expected behaviour of each.
"""

from __future__ import annotations

import math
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


# ---------------------------------------------------------------------- --fault SPEC
#: Fault kinds of ``--fault KIND[:key=value,...]`` and their keys (with defaults).
FAULT_KINDS: dict[str, dict[str, Any]] = {
    "loss": {"p": 0.1, "dir": "both"},
    "dup": {"p": 0.1, "dir": "both"},
    "reorder": {"p": 0.1, "depth": 2, "dir": "both"},
    "delay": {"ms": 20.0, "jitter_ms": 0.0, "dir": "both"},
    "corrupt": {"p": 0.01, "dir": "both"},
    "stuck": {"sensor": "pitch", "at": 10.0, "for": 2.0},
    "rotor": {"which": "main", "at": 10.0, "report": True},
    "reboot": {"at": 20.0},
    "restart": {"at": 20.0, "down_s": 0.3},
}
WIRE_KINDS = ("loss", "dup", "reorder", "delay", "corrupt")
#: A frame held back by ``reorder`` is released after this long if no frames follow.
REORDER_HOLD_S = 0.01
RIG_KINDS = ("stuck", "rotor", "reboot")
SENSORS = ("pitch", "yaw", "pitch_rate", "yaw_rate", "main_rotor", "tail_rotor")


@dataclass(frozen=True)
class Fault:
    """One injected fault (``--fault KIND[:key=value,...]``, see :func:`parse_fault`)."""

    kind: str
    params: tuple[tuple[str, Any], ...]

    def get(self, key: str) -> Any:
        """The value of ``key`` (the kind's default when the spec did not give it)."""
        return dict(self.params).get(key, FAULT_KINDS[self.kind][key])

    @property
    def spec(self) -> str:
        """The spec text this fault is written as."""
        args = ",".join(f"{k}={_fmt(v)}" for k, v in self.params)
        return self.kind + (f":{args}" if args else "")


def _fmt(v: Any) -> str:
    """A value as spec text that parses back to the same value (floats: the shortest
    exact repr, ``10`` rather than ``10.0``; ``:g`` kept 6 digits: 12.3456789 -> 12.3457)."""
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        text = repr(v)
        return text[:-2] if text.endswith(".0") else text
    return str(v)


def parse_fault(spec: str) -> Fault:
    """Parse ``KIND[:key=value,...]``, e.g. ``loss:p=0.3``, ``stuck:sensor=pitch,at=10,for=2``.

    Kinds (keys and defaults in :data:`FAULT_KINDS`): wire faults on the rig's frames
    ``loss``, ``dup``, ``reorder``, ``delay``, ``corrupt`` (``dir`` = tx | rx | both, seen
    from the rig); rig faults ``stuck`` (a sensor holds its value), ``rotor`` (a motor
    stops; ``report=yes``: the motor driver reports FAULT), ``reboot`` (the rig's firmware
    restarts); and ``restart`` (the demo restarts its service while the rig runs).

    Raises
    ------
    ConfigError
        One line naming the bad part of the spec.
    """
    from sim.errors import ConfigError

    if not isinstance(spec, str) or len(spec) > 200:
        raise ConfigError(f"--fault {spec!r}: expected KIND[:key=value,...]")
    kind, _, rest = spec.strip().partition(":")
    if kind not in FAULT_KINDS:
        raise ConfigError(f"--fault {spec!r}: unknown kind {kind!r} (one of {', '.join(FAULT_KINDS)})")
    defaults = FAULT_KINDS[kind]
    params: list[tuple[str, Any]] = []
    for part in filter(None, rest.split(",")):
        key, eq, text = part.partition("=")
        key = key.strip()
        if not eq or key not in defaults:
            raise ConfigError(f"--fault {spec!r}: {key!r} is not a key of {kind} "
                              f"({', '.join(defaults)})")  # fmt: skip
        default = defaults[key]
        text = text.strip()
        value: Any
        if isinstance(default, bool):
            if text not in ("yes", "no"):
                raise ConfigError(f"--fault {spec!r}: {key} must be yes or no")
            value = text == "yes"
        elif isinstance(default, str):
            value = text
        else:
            try:
                value = float(text) if isinstance(default, float) else int(text)
            except ValueError:
                raise ConfigError(f"--fault {spec!r}: {key}={text!r} is not a number") from None
            if not math.isfinite(value) or value < 0:
                raise ConfigError(f"--fault {spec!r}: {key} must be a finite number >= 0")
        params.append((key, value))
    f = Fault(kind, tuple(params))
    for key in ("p",):
        if key in defaults and not 0.0 <= float(f.get(key)) <= 1.0:
            raise ConfigError(f"--fault {spec!r}: p must be in [0, 1]")
    if "dir" in defaults and f.get("dir") not in ("tx", "rx", "both"):
        raise ConfigError(f"--fault {spec!r}: dir must be tx, rx or both")
    if kind == "stuck" and f.get("sensor") not in SENSORS:
        raise ConfigError(f"--fault {spec!r}: sensor must be one of {', '.join(SENSORS)}")
    if kind == "rotor" and f.get("which") not in ("main", "tail"):
        raise ConfigError(f"--fault {spec!r}: which must be main or tail")
    if kind == "reorder" and not 1 <= int(f.get("depth")) <= 64:
        raise ConfigError(f"--fault {spec!r}: depth must be in 1..64")
    if kind == "delay" and (f.get("ms") > 5000 or f.get("jitter_ms") > f.get("ms")):
        raise ConfigError(f"--fault {spec!r}: ms at most 5000, jitter_ms at most ms")
    return f


class FaultyWire:
    """Wire faults on one direction of a link: a ``tx_filter`` / ``rx_filter`` for
    :mod:`firmware_iface.link` (``apply(item, now) -> list``, ``due(now) -> list``).

    Items are encoded bytes, ``can.Message`` objects, or ``(datagram, address)`` pairs;
    corruption flips one bit of the data. Seeded: the same seed gives the same faults.

    Attributes
    ----------
    counts : dict
        How often each kind struck.
    """

    def __init__(self, faults: list[Fault], seed: int = 0) -> None:
        self.faults = [f for f in faults if f.kind in WIRE_KINDS]
        self.rng = np.random.default_rng(seed)
        self.counts = {f.kind: 0 for f in self.faults}
        self._held: list[tuple[float, int, Any]] = []  # (release time, order, item)
        self._reorder: list[tuple[int, float, Any]] = []  # (items to pass, deadline, item)
        self._n = 0

    @property
    def active(self) -> bool:
        return bool(self.faults)

    def _corrupt(self, item: Any) -> Any:
        if isinstance(item, tuple):
            return (self._corrupt(item[0]), item[1])
        data = item if isinstance(item, bytes | bytearray) else bytes(item.data)
        if not data:
            return item
        bit = int(self.rng.integers(0, len(data) * 8))
        b = bytearray(data)
        b[bit >> 3] ^= 1 << (bit & 7)
        if isinstance(item, bytes | bytearray):
            return bytes(b)
        import copy

        m = copy.copy(item)
        m.data = b
        return m

    def apply(self, item: Any, now: float) -> list[Any]:
        out = [item]
        for f in self.faults:
            k = f.kind
            if k == "loss":
                if self.rng.random() < f.get("p"):
                    self.counts[k] += 1
                    out = []
            elif k == "dup":
                if out and self.rng.random() < f.get("p"):
                    self.counts[k] += 1
                    out = out + out[-1:]
            elif k == "corrupt":
                if out and self.rng.random() < f.get("p"):
                    self.counts[k] += 1
                    if _is_can(out[0]):
                        # a CAN controller checks the bus CRC-15 in hardware: a frame with
                        # a flipped bit never reaches the software, it is lost
                        out = out[1:]
                    else:
                        out = [self._corrupt(out[0]), *out[1:]]
            elif k == "reorder":
                # a frame held back comes after the next ``depth`` frames, or after
                # REORDER_HOLD_S when no more come (lockstep has one frame in flight)
                kept = []
                for it in out:
                    if self.rng.random() < f.get("p"):
                        self.counts[k] += 1
                        self._reorder.append((int(f.get("depth")), now + REORDER_HOLD_S, it))
                    else:
                        kept.append(it)
                passed = [(n - len(kept), t, it) for n, t, it in self._reorder]
                out = kept + [it for n, _, it in passed if n <= 0]
                self._reorder = [(n, t, it) for n, t, it in passed if n > 0]
            elif k == "delay":
                delayed = []
                for it in out:
                    d = f.get("ms") * 1e-3
                    j = f.get("jitter_ms") * 1e-3
                    if j:
                        d += float(self.rng.uniform(-j, j))
                    self._n += 1
                    self.counts[k] += 1
                    delayed.append((now + max(0.0, d), self._n, it))
                self._held.extend(delayed)
                self._held.sort(key=lambda h: (h[0], h[1]))
                out = []
        return out + self.due(now)

    def due(self, now: float) -> list[Any]:
        """Delayed (and held-back) items whose time has come."""
        out = []
        if self._reorder and min(t for _, t, _ in self._reorder) <= now:
            out += [it for _, t, it in self._reorder if t <= now]
            self._reorder = [r for r in self._reorder if r[1] > now]
        while self._held and self._held[0][0] <= now:
            out.append(self._held.pop(0)[2])
        return out

    def next_due(self) -> float | None:
        """When the next held item is due (None: none held)."""
        times = [h[0] for h in self._held[:1]] + [t for _, t, _ in self._reorder]
        return min(times) if times else None


def _is_can(item: Any) -> bool:
    return hasattr(item, "arbitration_id")


def wire_filters(faults: list[Fault], seed: int = 0) -> tuple[FaultyWire | None, FaultyWire | None]:
    """(tx, rx) filters for the rig's link from the wire faults in ``faults``."""
    tx = [f for f in faults if f.kind in WIRE_KINDS and f.get("dir") in ("tx", "both")]
    rx = [f for f in faults if f.kind in WIRE_KINDS and f.get("dir") in ("rx", "both")]
    return (FaultyWire(tx, seed) if tx else None, FaultyWire(rx, seed + 1) if rx else None)
