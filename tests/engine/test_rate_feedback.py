"""Rate feedback in the engine: 6-input artifacts (e = [r; y; θ̇, φ̇]).

(a) The shipped angle-only moi.json with two zero rate columns appended (and the design
plant's rate rows) runs bit for bit as moi.json, in the runtime Controller (the harness:
the service loop on the inproc link) and in the engine. The Controller runs such an
artifact as the 4-input one (rate columns all exactly zero read nothing): the 6-wide
products sum in another order (checked without it: 1 ulp on u at cycle 13 of the first
plant, 0.37 V after encoder quantization amplified it). (b) The shipped rate controller
moi_rate.json: the engine equals the single-run harness on box plants, with the
tolerances of test_engine.py (1e-9 on the true angles and the voltages, Table 5 times
within one sample).
"""

from __future__ import annotations

import numpy as np
import pytest
from test_engine import assert_engine_equals_harness

from sim.model import TRMSParams
from sim.scenario import load_scenario
from support.rate import RATE_CONTROLLER, with_zero_rate_columns
from trms_hil.control.artifact import ControllerArtifact, load_artifact
from trms_hil.control.controller import Controller
from trms_hil.engine.batch import simulate_batch
from trms_hil.engine.box import ParameterBox
from trms_hil.engine.harness import run_harness
from trms_hil.runtime.session import DEFAULT_CONTROLLER


@pytest.fixture(scope="module")
def moi() -> ControllerArtifact:
    return load_artifact(DEFAULT_CONTROLLER)


@pytest.fixture(scope="module")
def moi_rate() -> ControllerArtifact:
    return load_artifact(RATE_CONTROLLER)


def _plants(n: int) -> list:
    box = ParameterBox(relative=0.1)
    return [p.params for p in box.sample(plants=n - 2, corners=2, seed=5, nominal=False)[:n]]


def test_zero_rate_columns_run_bit_for_bit_as_the_angle_only_controller(moi):
    wide = with_zero_rate_columns(moi)
    assert wide.B.shape[1] == 6 and wide.design_plant.C.shape[0] == 4
    assert Controller(wide, TRMSParams()).n_e == 4
    sc = load_scenario("default")  # rate noise 0.003 rad/s: the rates entering e are not 0
    params = _plants(3)
    seeds = [100 + i for i in range(len(params))]
    b4 = simulate_batch([moi], sc, params, seeds=seeds)
    b6 = simulate_batch([wide], sc, params, seeds=seeds)
    np.testing.assert_array_equal(b4.u, b6.u)
    np.testing.assert_array_equal(b4.y_true, b6.y_true)
    np.testing.assert_array_equal(b4.state, b6.state)
    h4 = run_harness(moi, sc, params[0], seed=seeds[0], duration_s=20.0)
    h6 = run_harness(wide, sc, params[0], seed=seeds[0], duration_s=20.0)
    np.testing.assert_array_equal(h4.u, h6.u)
    np.testing.assert_array_equal(h4.y_true, h6.y_true)
    np.testing.assert_array_equal(h4.state, h6.state)


@pytest.mark.parametrize("name", ["default", "perturbed"])
def test_rate_controller_engine_equals_harness_on_box_plants(moi_rate, name):
    assert moi_rate.B.shape[1] == 6
    sc = load_scenario(name)  # default: 6-state plant; perturbed: the 7-state truth plant
    assert_engine_equals_harness(moi_rate, sc, _plants(3))
