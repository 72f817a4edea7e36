"""The shipped ``moi.json`` meets issue 10's musts on a reduced but corner-including set.

The full verification (>= 1000 interior plants and >= 256 corners of the ±10 % box, 7- and
6-state, the whole default scenario) is ``trms-hil campaign`` (docs/design.md, "Robust
MOI"); here the same engine campaign on the slow and fast corners plus seeded corners and
interior plants over the first 30 s of the default scenario (the +0.2 rad pitch and the
+0.4 rad yaw steps), and the margins of the runtime loop (trms_hil.design.margins, itself
checked against python-control and injected-delay simulations in test_margins.py).
"""

from __future__ import annotations

import dataclasses

import pytest

from sim.scenario import load_scenario
from support.musts import assert_margin_musts
from trms_hil.control.artifact import load_artifact
from trms_hil.design import margins as M
from trms_hil.engine.campaign import CampaignSpec, run_campaign
from trms_hil.runtime.session import DEFAULT_CONTROLLER


@pytest.fixture(scope="module")
def moi():  # type: ignore[no-untyped-def]
    return load_artifact(DEFAULT_CONTROLLER, expected_Ts=0.01)


@pytest.fixture(scope="module")
def rob(moi):  # type: ignore[no-untyped-def]
    return M.robustness(moi)


@pytest.mark.parametrize("variant", [7, 6])
def test_no_unstable_plant_in_a_corner_including_campaign(moi, variant: int) -> None:  # type: ignore[no-untyped-def]
    """0 diverged or limit-cycling loops over 16 corners (slow and fast first) and 16
    interior plants; the nominal 6-state plant (the demo's) meets the spec (2.0/2.5 s,
    2 %). (The nominal 7-state truth plant is not asserted: its Coulomb friction, absent
    from the design model, holds the yaw near the band's edge; the session-5 yaw weights
    settle it within 2.15 s on the full campaign's nominal, 202f14e's took 4.8 s;
    docs/design.md, "What moves the box".)"""
    sc = dataclasses.replace(load_scenario("default"), duration_s=30.0, plant_variant=variant)
    spec = CampaignSpec(sc, plants=16, corners=16, seed=21)
    res = run_campaign([moi], ["moi"], spec)
    s = res.summary["moi"]
    assert s["plants"] == 33
    assert sum(r["kind"] == "corner" for r in res.rows) == 16
    assert s["fraction_stable"] == 1.0 and s["diverged"] == 0 and s["limit_cycles"] == 0
    if variant == 6:
        nominal = next(r for r in res.rows if r["kind"] == "nominal")
        assert nominal["meets_spec"] == 1.0


def test_margins_and_noise_musts(moi, rob) -> None:  # type: ignore[no-untyped-def]
    """Simultaneous disk margin >= 0.5 at the input and the sensors, >= 0.6 per loop,
    delay margin >= 60 ms per motor, u rms at 0.1° noise <= 0.25/0.15 V, γ < 1."""
    assert_margin_musts(moi, rob)
    assert rob.noise is not None
    assert rob.noise.u_rms_v[0] <= 0.25 and rob.noise.u_rms_v[1] <= 0.15


def test_linear_box_corners_all_stable(moi) -> None:  # type: ignore[no-untyped-def]
    """The linearized loop over 1024 seeded corners and 200 interior plants of the box,
    6-state and 7-state, without and with the experimental scenario's 20 ms loop delay."""
    for variant in (6, 7):
        for delay in (0.0, 0.02):
            b = M.box_stability(moi, n_interior=200, max_corners=1024, seed=5, variant=variant,
                                delay_s=delay)  # fmt: skip
            assert b.n_corners_unstable == 0 and b.n_interior_unstable == 0, (variant, delay)
