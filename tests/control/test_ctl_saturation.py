"""Saturation bookkeeping: value, flag and excess (the back-calculation signal)."""

from __future__ import annotations

import math

from trms_hil.control.saturation import saturate, saturate_pair


def test_saturate_inside_and_outside() -> None:
    s = saturate(1.0, 2.5)
    assert (s.value, s.saturated, s.excess) == (1.0, False, 0.0)
    s = saturate(3.0, 2.5)
    assert (s.value, s.saturated, s.excess) == (2.5, True, 0.5)
    s = saturate(-4.0, 2.5)
    assert (s.value, s.saturated, s.excess) == (-2.5, True, -1.5)
    assert saturate(2.5, 2.5).saturated is False


def test_nan_is_never_passed_on() -> None:
    s = saturate(math.nan, 2.5)
    assert s.value == 0.0 and s.saturated
    assert saturate_pair(math.nan, 1.0, 2.5) == (0.0, 1.0, True, False)


def test_saturate_pair() -> None:
    assert saturate_pair(3.0, -3.0, 2.5) == (2.5, -2.5, True, True)
    assert saturate_pair(0.5, -0.5, 2.5) == (0.5, -0.5, False, False)
