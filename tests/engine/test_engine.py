"""The batched engine equals the single-run harness (service loop + inproc link +
RigCore): 20 plants of the ±10 % box (corners included), trajectories within 1e-9 rad and
every Table 5 figure within one sample; failsafe and drop-out semantics; several
controllers in one batch; the numpy backend against the compiled one."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from sim.scenario import load_scenario, parse_scenario
from trms_hil.control.artifact import load_artifact
from trms_hil.engine.batch import schedule, simulate_batch
from trms_hil.engine.box import ParameterBox
from trms_hil.engine.harness import run_harness
from trms_hil.metrics import compute_metrics
from trms_hil.runtime.session import DEFAULT_CONTROLLER

TABLE5_TIMES = ("rise_time_s", "settling_time_s")


@pytest.fixture(scope="module")
def moi():
    return load_artifact(DEFAULT_CONTROLLER)


def _metrics(t, ref, y, u):
    return compute_metrics(t, ref[:, 0], y[:, 0], ref[:, 1], y[:, 1], u[:, 0], u[:, 1])


def _max_dev_samples(ma, mb, Ts):
    """Worst disagreement of the per-step Table 5 times, in samples (NaN == NaN)."""
    worst = 0.0
    for axis in ("pitch", "yaw"):
        sa, sb = ma.axis(axis).steps, mb.axis(axis).steps
        assert len(sa) == len(sb)
        for a, b in zip(sa, sb):
            for name in TABLE5_TIMES:
                va, vb = getattr(a, name), getattr(b, name)
                if np.isnan(va) or np.isnan(vb):
                    assert np.isnan(va) and np.isnan(vb), name
                    continue
                worst = max(worst, abs(va - vb) / Ts)
            assert abs(a.overshoot_pct - b.overshoot_pct) < 1e-6
    return worst


@pytest.mark.parametrize("name", ["default", "perturbed"])
def test_engine_equals_harness_on_20_box_plants(moi, name):
    sc = load_scenario(name)  # default: 6-state plant; perturbed: the 7-state truth plant
    box = ParameterBox(relative=0.1)
    plants = box.sample(plants=8, corners=2, seed=5, nominal=False)[:10]
    assert_engine_equals_harness(moi, sc, [p.params for p in plants])


def assert_engine_equals_harness(artifact, sc, params, seed0: int = 100) -> None:
    """The batched engine against the single-run harness (the service loop on the inproc
    link), plant ``params[i]`` with seed ``seed0 + i``: the same time line and states,
    true angles and voltages within 1e-9, every Table 5 time within one sample, no
    failsafe."""
    seeds = [seed0 + i for i in range(len(params))]
    b = simulate_batch([artifact], sc, params, seeds=seeds)
    for i, p in enumerate(params):
        h = run_harness(artifact, sc, p, seed=seeds[i])
        assert h.t_s.shape == b.t_s.shape
        np.testing.assert_array_equal(h.t_s, b.t_s)
        assert np.max(np.abs(h.y_true - b.y_true[i])) <= 1e-9
        assert np.max(np.abs(h.u - b.u[i])) <= 1e-9
        np.testing.assert_array_equal(h.state, b.state[i])
        dev = _max_dev_samples(_metrics(h.t_s, h.ref, h.y, h.u),
                               _metrics(b.t_s, b.ref, b.y[i], b.u[i]), sc.period_s)  # fmt: skip
        assert dev <= 1.0
        assert b.failsafe_reason[i] == 0 and h.failsafe_reason == "NONE"


def test_actuator_filter_and_both_delays_equal_the_harness(moi):
    """The experimental-condition physics: the actuator input filter (8 Hz first-order
    low-pass, solved per RK4 step), a 10 ms transport delay of the commands and a 10 ms
    sensor delay, on the 7-state plant with quantization and noise; box corners included.
    Bitwise in trajectories and inputs (hence every Table 5 figure)."""
    base = dataclasses.replace(load_scenario("perturbed"), duration_s=25.0)
    sc = dataclasses.replace(
        base,
        actuators=dataclasses.replace(base.actuators, delay_s=0.01, filter_cutoff_hz=8.0),
        sensors=dataclasses.replace(base.sensors, delay_s=0.01),
    )
    plants = ParameterBox(relative=0.1).sample(plants=3, corners=2, seed=9, nominal=False)
    params = [p.params for p in plants]
    seeds = [40 + i for i in range(len(params))]
    b = simulate_batch([moi], sc, params, seeds=seeds)
    plain = simulate_batch([moi], base, params, seeds=seeds)
    for i, p in enumerate(params):
        h = run_harness(moi, sc, p, seed=seeds[i])
        np.testing.assert_array_equal(h.y_true, b.y_true[i])
        np.testing.assert_array_equal(h.u, b.u[i])
        np.testing.assert_array_equal(h.state, b.state[i])
        dev = _max_dev_samples(_metrics(h.t_s, h.ref, h.y, h.u),
                               _metrics(b.t_s, b.ref, b.y[i], b.u[i]), sc.period_s)  # fmt: skip
        assert dev == 0.0
        # and the features act: the loop sees other trajectories than without them
        assert np.max(np.abs(plain.y_true[i] - b.y_true[i])) > 1e-3


def test_dropout_failsafe_and_motor_cut_match_the_harness(moi):
    sc = load_scenario("dropout")  # 0.5 s drop-out at 15 s: sensor-timeout FAILSAFE
    params = [p.params for p in ParameterBox().sample(2, 1, seed=2)]
    b = simulate_batch([moi], sc, params, seeds=[1, 2, 3])
    for i, p in enumerate(params):
        h = run_harness(moi, sc, p, seed=[1, 2, 3][i])
        assert h.failsafe_reason == "SENSOR_TIMEOUT" and b.failsafe_reason[i] == 1
        np.testing.assert_array_equal(h.state, b.state[i])
        assert np.max(np.abs(h.y_true - b.y_true[i])) <= 1e-9
        assert np.max(np.abs(h.u - b.u[i])) <= 1e-9
    sch = schedule(sc)
    assert sch.k_start == 10
    k = np.flatnonzero(sch.cycle < 0)
    assert k[0] == 1500 and k[-1] == 1549  # withheld samples
    # the rig holds the last command for its 0.1 s command timeout, then cuts the motors
    assert sch.enabled[1500:1510].all() and not sch.enabled[1511:1550].any()


def test_an_unstable_loop_latches_failsafe_like_the_harness(moi):
    """Plants far outside the box the controller cannot hold (motor gains x14 and x30):
    the angle or the rate limit trips the loop's FAILSAFE, 0 V from then on, in both."""
    sc = dataclasses.replace(load_scenario("default"), duration_s=10.0)
    from sim.model import TRMSParams

    weak = TRMSParams().replace(k1=15.0)
    strong = TRMSParams().replace(k1=33.0, k2=24.0)
    b = simulate_batch([moi], sc, [weak, strong], seeds=[4, 5])
    for i, p in enumerate((weak, strong)):
        h = run_harness(moi, sc, p, seed=[4, 5][i])
        np.testing.assert_array_equal(h.state, b.state[i])
        assert h.failsafe_reason != "NONE"
        assert b.failsafe_reason[i] == {"ANGLE_LIMIT": 4, "OUT_OF_RANGE": 3}[h.failsafe_reason]
        assert np.max(np.abs(h.y_true - b.y_true[i])) <= 1e-9
        k = int(np.argmax(h.state == 3))
        assert k > 10 and np.all(b.u[i, k:] == 0.0)


QUIET = """
[scenario]
duration_s = 12.0
seed = 3
[reference.pitch]
times_s = [1.0, 6.0]
values_rad = [0.3, -0.1]
[reference.yaw]
times_s = [3.0, 9.0]
values_rad = [0.6, 0.0]
[sensors]
encoder_resolution_rad = 0.0
[[disturbance]]
kind = "input_voltage"
start_s = 0.0
end_s = 12.0
pitch = 0.1
yaw = 0.05
"""


def test_several_controllers_in_one_batch(moi, tmp_path):
    """MOI, the LQI servo (linear structure) and the shipped PID side by side, each loop
    against its own harness run (noise-free, unquantized: the PID's realization differs
    from the runtime PID law by rounding only)."""
    from trms_hil.control.ndi import linear_design_model
    from trms_hil.design.lqi import lqi_artifact

    sc = parse_scenario(__import__("tomllib").loads(QUIET))
    lin = lqi_artifact(linear_design_model(), 0.01, structure="linear")
    pid = load_artifact(DEFAULT_CONTROLLER.with_name("pid.json"))
    arts = [moi, lin, pid]
    plants = [p.params for p in ParameterBox().sample(1, 2, seed=9)] * 2
    cidx = [0, 1, 2, 2, 1, 0]
    b = simulate_batch(arts, sc, plants, controller_index=cidx, seeds=range(6))
    for i, p in enumerate(plants):
        h = run_harness(arts[cidx[i]], sc, p, seed=i)
        assert np.max(np.abs(h.y_true - b.y_true[i])) <= 1e-9, i
        assert np.max(np.abs(h.u - b.u[i])) <= 1e-9, i


@pytest.mark.parametrize("path", [{}, {"delay_s": 0.02, "filter_cutoff_hz": 6.0}])
def test_numpy_backend_agrees_with_the_compiled_kernel(moi, path):
    sc = parse_scenario(__import__("tomllib").loads(QUIET))
    sc = dataclasses.replace(sc, plant_variant=7,
                             actuators=dataclasses.replace(sc.actuators, **path))  # fmt: skip
    plants = [p.params for p in ParameterBox().sample(3, 1, seed=1)]
    a = simulate_batch([moi], sc, plants, seeds=range(4))
    b = simulate_batch([moi], sc, plants, seeds=range(4), backend="numpy")
    assert np.max(np.abs(a.y_true - b.y_true)) <= 1e-9
    assert np.max(np.abs(a.u - b.u)) <= 1e-9
    np.testing.assert_array_equal(a.state, b.state)
