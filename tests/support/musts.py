"""Issue 10's margin musts, asserted the same way for every shipped controller."""

from __future__ import annotations

from typing import Any


def assert_margin_musts(artifact: Any, rob: Any) -> None:
    """``rob`` (``trms_hil.design.margins.robustness(artifact)``): a stable runtime loop,
    γ < 1, simultaneous disk margin >= 0.5 at the input and the sensors, >= 0.6 per
    loop, delay margin >= 60 ms per motor and for both together."""
    assert rob.stable
    assert artifact.gamma is not None and artifact.gamma < 1.0
    for point in ("input", "sensor"):
        assert rob.simultaneous_at(point).alpha >= 0.5, point
    for c in rob.channels:
        if c.point in ("input", "sensor"):
            assert c.disk_alpha >= 0.6, (c.point, c.channel)
        if c.point == "input":
            assert c.delay_margin_s >= 0.06, c.channel
    assert rob.common_delay_margin_s >= 0.06
