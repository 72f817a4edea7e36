"""Wire units <-> SI units, with range checks.

Every physical value crosses the wire as a signed integer count of a fixed least
significant bit (LSB). The SI range is the same on both wires (the CAN field widths set
it), the LSB differs:

=================  ==============  ===============  ================  =============
quantity           SI range        MAVLink LSB      CAN LSB (bits)    SI name
=================  ==============  ===============  ================  =============
angle θ, φ         ±8.388607 rad   1 µrad (int32)   1 µrad (int24)    ``*_rad``
rate θ̇, φ̇          ±32.767 rad/s   1 µrad/s (int32) 1 mrad/s (int16)  ``*_rad_s``
rotor speed        ±1023.5 rad/s   1 mrad/s (int32) 0.5 rad/s (int12) ``*_rotor_rad_s``
motor voltage      ±8.191 V        1 mV (int16)     1 mV (int14)      ``u*_v``
=================  ==============  ===============  ================  =============

Encoding rounds to the nearest count; a non-finite value or one outside the SI range raises
:class:`~firmware_iface.errors.EncodeRangeError`. Decoding divides by the LSB's inverse and
never raises (a decoder that meets a count outside the SI range counts it as out of range).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from firmware_iface.errors import EncodeRangeError

ANGLE_MAX_RAD = 8.388607
RATE_MAX_RAD_S = 32.767
ROTOR_MAX_RAD_S = 1023.5
VOLTAGE_MAX_V = 8.191
SEQ_MAX = 2**32 - 1
TIME_US_MAX = 2**64 - 1


@dataclass(frozen=True, slots=True)
class WireScale:
    """A physical quantity on one wire: ``si = counts / per_si``.

    Attributes
    ----------
    name : str
        Field name used in error messages.
    per_si : float
        Counts per SI unit (1e6 for µrad), an exact power of ten or 2.
    max_si : float
        Largest magnitude accepted at encode, SI units.
    """

    name: str
    per_si: float
    max_si: float

    @property
    def lsb(self) -> float:
        """SI value of one count (the quantization step)."""
        return 1.0 / self.per_si

    @property
    def max_counts(self) -> int:
        """Largest count magnitude (``round(max_si * per_si)``)."""
        return round(self.max_si * self.per_si)

    def to_counts(self, value: float) -> int:
        """Encode ``value`` (SI) to counts, rejecting non-finite and out-of-range values.

        Raises
        ------
        EncodeRangeError
            If ``value`` is NaN/inf or ``|value| > max_si``.
        """
        return to_counts(value, self.per_si, self.max_si, self.name)

    def from_counts(self, counts: int) -> float:
        """Decode counts to SI (never raises)."""
        return counts / self.per_si

    def counts_in_range(self, counts: int) -> bool:
        """Whether a decoded count lies in the SI range."""
        return -self.max_counts <= counts <= self.max_counts


def to_counts(value: float, per_si: float, max_si: float, name: str) -> int:
    """Round ``value * per_si`` to an int after checking finiteness and range.

    Raises
    ------
    EncodeRangeError
        If ``value`` is not finite or ``|value| > max_si``.
    """
    if not (-max_si <= value <= max_si):  # also false for NaN
        if isinstance(value, float) and math.isnan(value):
            raise EncodeRangeError(f"{name}: not a finite number ({value})")
        raise EncodeRangeError(f"{name}: {value!r} outside ±{max_si}")
    return round(value * per_si)


def check_uint(value: int, bits: int, name: str) -> int:
    """Check that ``value`` is an int in ``0 .. 2**bits - 1`` and return it.

    Raises
    ------
    EncodeRangeError
        If it is not.
    """
    if isinstance(value, bool) or not isinstance(value, int) or not 0 <= value < (1 << bits):
        raise EncodeRangeError(f"{name}: {value!r} not an integer in 0..{(1 << bits) - 1}")
    return value


MAV_ANGLE = WireScale("angle_rad", 1e6, ANGLE_MAX_RAD)
MAV_RATE = WireScale("rate_rad_s", 1e6, RATE_MAX_RAD_S)
MAV_ROTOR = WireScale("rotor_rad_s", 1e3, ROTOR_MAX_RAD_S)
MAV_VOLTAGE = WireScale("voltage_v", 1e3, VOLTAGE_MAX_V)

CAN_ANGLE = WireScale("angle_rad", 1e6, ANGLE_MAX_RAD)
CAN_RATE = WireScale("rate_rad_s", 1e3, RATE_MAX_RAD_S)
CAN_ROTOR = WireScale("rotor_rad_s", 2.0, ROTOR_MAX_RAD_S)
CAN_VOLTAGE = WireScale("voltage_v", 1e3, VOLTAGE_MAX_V)


def unwrap(last: int | None, wire: int, bits: int) -> int:
    """Extend a ``bits``-wide wrapped counter ``wire`` to the running value nearest ``last``.

    ``last`` is the previous unwrapped value (None for the first one, which is returned as
    is). Used by the CAN decoder for 16-bit sequence numbers and 32-bit rig time.
    """
    if last is None:
        return wire
    span = 1 << bits
    half = span >> 1
    base = last - (last % span)
    candidate = base + wire
    if candidate - last > half and candidate >= span:
        candidate -= span
    elif last - candidate >= half:
        candidate += span
    return candidate
