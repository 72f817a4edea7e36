"""The shipped rate-feedback ``moi_rate.json`` against issue 10's musts on a reduced but
corner-including set, as test_shipped_moi_musts.py holds ``moi.json``.

The full verification (1000 interior plants + 256 corners, seeds 5 and 7, 7- and 6-state,
the whole default scenario: 98.7-99.1 % within spec) is ``trms-hil campaign``
(docs/design.md, "Rate feedback (session 6)"). Here the same engine campaign on 16
corners (slow and fast first) and 16 interior plants, seed 21, over the first 30 s of the
default scenario (the +0.2 rad pitch and +0.4 rad yaw steps), and the runtime loop's
margins (trms_hil.design.margins; moi_rate.json's input α is checked against
python-control in test_rate_design.py). Measured when this test was written: every
interior plant and the nominal meet 2.0 / 2.5 s and 2 %; 13 of the 16 corners do (the 3
others settle pitch in 2.02-2.07 s), both variants.
"""

from __future__ import annotations

import dataclasses
import math

import pytest

from sim.scenario import load_scenario
from support.musts import assert_margin_musts
from support.rate import RATE_CONTROLLER
from trms_hil.control.artifact import load_artifact
from trms_hil.design import margins as M
from trms_hil.engine.campaign import CampaignSpec, run_campaign


@pytest.fixture(scope="module")
def moi_rate():  # type: ignore[no-untyped-def]
    return load_artifact(RATE_CONTROLLER, expected_Ts=0.01)


@pytest.mark.parametrize("variant", [7, 6])
def test_corner_including_campaign(moi_rate, variant: int) -> None:  # type: ignore[no-untyped-def]
    """0 diverged or limit-cycling loops; the nominal and every interior plant within
    spec; at least 13 of the 16 corners, none of the misses beyond 2.2 s."""
    sc = dataclasses.replace(load_scenario("default"), duration_s=30.0, plant_variant=variant)
    res = run_campaign([moi_rate], ["moi_rate"], CampaignSpec(sc, plants=16, corners=16, seed=21))
    s = res.summary["moi_rate"]
    assert s["plants"] == 33
    assert s["fraction_stable"] == 1.0 and s["diverged"] == 0 and s["limit_cycles"] == 0
    corners = [r for r in res.rows if r["kind"] == "corner"]
    others = [r for r in res.rows if r["kind"] != "corner"]
    assert len(corners) == 16 and len(others) == 17
    assert all(r["meets_spec"] == 1.0 for r in others)
    missed = [r for r in corners if r["meets_spec"] != 1.0]
    assert len(missed) <= 3
    for r in missed:
        assert r["pitch.settling_time_s"] <= 2.2 and r["yaw.settling_time_s"] <= 2.5


def test_margins_and_noise_musts(moi_rate) -> None:  # type: ignore[no-untyped-def]
    """Simultaneous disk margin >= 0.5 at the input and the sensors, >= 0.6 per loop,
    delay margin >= 60 ms per motor, γ < 1; u rms <= 0.25 / 0.15 V with the paper's 0.1°
    on the angles and the default scenario's 0.003 rad/s on the rates together (the rate
    channel carries most of it: 0.242 of 0.244 V on u1)."""
    rob = M.robustness(moi_rate)
    assert_margin_musts(moi_rate, rob)
    n = rob.noise
    assert n is not None and n.u_rms_rate_v is not None
    both = [math.hypot(a, r) for a, r in zip(n.u_rms_v, n.u_rms_rate_v)]
    assert both[0] <= 0.25 and both[1] <= 0.15, both
    assert n.u_rms_rate_v[0] > 0.9 * both[0]  # the rates' share, as docs/design.md says
