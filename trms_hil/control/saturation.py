"""Symmetric actuator saturation with the bookkeeping anti-windup needs."""

from __future__ import annotations

import math
from dataclasses import dataclass

__all__ = ["Saturated", "saturate", "saturate_pair"]


@dataclass(frozen=True, slots=True)
class Saturated:
    """A saturated value.

    Attributes
    ----------
    value : float
        ``clip(u, -limit, +limit)``.
    saturated : bool
        True if ``u`` was outside the limits (the anti-windup must act).
    excess : float
        ``u - value`` (0 when inside): the back-calculation signal.
    """

    value: float
    saturated: bool
    excess: float


def saturate(u: float, limit: float) -> Saturated:
    """Clip ``u`` to ``[-limit, +limit]``.

    Parameters
    ----------
    u : float
        Commanded value. NaN saturates to 0 and is flagged (never passed to an actuator).
    limit : float
        Positive limit (e.g. 2.5 V).
    """
    if u > limit:
        return Saturated(limit, True, u - limit)
    if u < -limit:
        return Saturated(-limit, True, u + limit)
    if u != u:  # NaN
        return Saturated(0.0, True, math.nan)
    return Saturated(u, False, 0.0)


def saturate_pair(u1: float, u2: float, limit: float) -> tuple[float, float, bool, bool]:
    """Clip both motor voltages; returns ``(u1_sat, u2_sat, saturated1, saturated2)``.

    The hot-path form of :func:`saturate` (no objects); NaN maps to 0 and is flagged.
    """
    s1 = not (-limit <= u1 <= limit)
    s2 = not (-limit <= u2 <= limit)
    if s1:
        u1 = 0.0 if u1 != u1 else (limit if u1 > 0 else -limit)
    if s2:
        u2 = 0.0 if u2 != u2 else (limit if u2 > 0 else -limit)
    return u1, u2, s1, s2
