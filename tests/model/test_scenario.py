"""Scenario files: the shipped ones parse; broken ones fail with one line naming the field."""

from __future__ import annotations

import math
import tomllib

import numpy as np
import pytest

from sim.errors import ConfigError
from sim.scenario import SCENARIO_DIR, available_scenarios, load_scenario, parse_scenario
from sim.sensors import SensorModel


def test_default_scenario_is_the_design_one():
    s = load_scenario("default")
    assert (s.duration_s, s.rate_hz, s.n_steps) == (80.0, 100.0, 8000)
    assert s.reference.pitch.times_s == (2.0, 22.0, 42.0, 62.0)
    assert s.reference.pitch.values_rad == (0.2, 0.0, -0.2, 0.0)
    assert s.reference.yaw.times_s == (12.0, 32.0, 52.0, 72.0)
    assert s.reference.yaw.values_rad == (0.4, 0.0, -0.4, 0.0)
    # each step has 10 s before the other axis moves
    assert np.all(np.diff(s.reference.step_times_s) == 10.0)
    assert s.sensors.encoder_resolution_rad == pytest.approx(2 * math.pi / 4096)
    assert s.actuators.saturation_v == 2.5
    assert s.reference_at(1.99) == (0.0, 0.0)
    assert s.reference_at(2.0) == (0.2, 0.0)
    assert s.reference_at(52.5) == (-0.2, -0.4)


def test_paper_disturbance_scenario():
    s = load_scenario("paper_disturbances")
    d = s.disturbance_at(10.0)
    assert d.voltage_v == (0.2, 0.1)
    assert s.sensors.noise_std_rad == pytest.approx((math.radians(0.1), math.radians(0.1)))


def test_all_shipped_scenarios_parse():
    names = available_scenarios()
    assert {"default", "paper_disturbances", "perturbed", "dropout"} <= set(names)
    for n in names:
        load_scenario(n)


def test_perturbation_is_seeded_and_bounded():
    s = load_scenario("perturbed")
    a, b = s.plant_params(), s.plant_params()
    assert a == b
    nominal = load_scenario("default").plant_params()
    for name in nominal.physical_fields():
        ratio = getattr(a, name) / getattr(nominal, name)
        assert 0.9 <= ratio <= 1.1
    assert a != nominal


def _default_doc():
    return tomllib.loads((SCENARIO_DIR / "default.toml").read_text())


@pytest.mark.parametrize(
    ("mutate", "needle"),
    [
        (lambda d: d["scenario"].update(rate_hz=float("nan")), "scenario.rate_hz"),
        (lambda d: d["scenario"].update(bogus=1), "'bogus'"),
        (lambda d: d["reference"]["pitch"].update(times_s=[2.0, 1.0, 3.0, 4.0]), "times_s"),
        (lambda d: d["reference"]["yaw"].update(values_rad=[0.4]), "differ in length"),
        (lambda d: d["sensors"].update(noise_std_rad=[0.1]), "noise_std_rad"),
        (lambda d: d["actuators"].update(saturation_v=-1.0), "saturation_v"),
        (lambda d: d.update(dropout=[{"start_s": 5.0, "end_s": 4.0}]), "end_s"),
        (lambda d: d["scenario"].update(plant_variant=5), "plant_variant"),
    ],
)
def test_broken_scenario_names_the_field(mutate, needle):
    doc = _default_doc()
    mutate(doc)
    with pytest.raises(ConfigError) as err:
        parse_scenario(doc, "x.toml")
    assert needle in str(err.value)
    assert "\n" not in str(err.value)


def test_unknown_scenario_name():
    with pytest.raises(ConfigError, match="unknown scenario"):
        load_scenario("nope")


def test_sensor_model_quantizes_and_is_seeded():
    s = load_scenario("default")
    x = [0.123456, 0.0, -0.3, 0.0, 0.5, 0.2]
    m1 = SensorModel(s.sensors, np.random.default_rng(3), s.period_s).measure(x)
    m2 = SensorModel(s.sensors, np.random.default_rng(3), s.period_s).measure(x)
    assert m1 == m2
    res = s.sensors.encoder_resolution_rad
    assert m1.pitch_rad / res == pytest.approx(round(m1.pitch_rad / res), abs=1e-9)
    assert abs(m1.pitch_rad - x[0]) < res / 2 + 5 * s.sensors.noise_std_rad[0]


def test_sensor_delay_in_whole_periods():
    s = load_scenario("default")
    spec = type(s.sensors)(encoder_resolution_rad=0.0, delay_s=0.02)
    sm = SensorModel(spec, np.random.default_rng(0), 0.01)
    outs = [sm.measure([float(k), 0, 0, 0, 0, 0]).pitch_rad for k in range(5)]
    assert outs == [0.0, 0.0, 0.0, 1.0, 2.0]


# ------------------------------------------------------------------ [plant]
def _with_plant(tmp_path, plant_toml: str, name: str = "s.toml"):
    text = (SCENARIO_DIR / "default.toml").read_text() + "\n" + plant_toml
    path = tmp_path / name
    path.write_text(text)
    return path


def test_plant_parameter_file_relative_to_the_scenario(tmp_path):
    from sim.model import TRMSParams, save_params

    sub = tmp_path / "rig"
    sub.mkdir()
    mine = TRMSParams().replace(k1=1.3, I1=0.07)
    save_params(mine, sub / "mine.toml")
    path = _with_plant(sub, '[plant]\nparameters = "mine.toml"\n')
    sc = load_scenario(path)
    assert sc.plant_params() == mine
    # the file replaces whatever base the caller passes (it *is* the plant)
    assert sc.plant_params(TRMSParams().replace(k2=0.5)) == mine


def test_plant_scale_multiplies_after_the_file_and_before_the_perturbation(tmp_path):
    from sim.model import TRMSParams

    path = _with_plant(tmp_path, "[plant.scale]\nk2 = 1.1\nI1 = 0.9\n")
    sc = load_scenario(path)
    nominal = TRMSParams()
    p = sc.plant_params()
    assert p.k2 == pytest.approx(nominal.k2 * 1.1, rel=1e-15)
    assert p.I1 == pytest.approx(nominal.I1 * 0.9, rel=1e-15)
    assert p.replace(k2=nominal.k2, I1=nominal.I1) == nominal
    text = path.read_text() + "\n[perturbation]\nrelative = 0.1\nseed = 3\n"
    path.write_text(text)
    q = load_scenario(path).plant_params()
    expected = p.perturbed(np.random.default_rng(3), 0.1)
    assert q == expected


@pytest.mark.parametrize(
    ("plant", "needle"),
    [
        ("[plant.scale]\nkk2 = 1.1\n", "unknown parameter 'kk2'"),
        ("[plant.scale]\nk2 = nan\n", "plant.scale.k2: not a finite number"),
        ("[plant.scale]\nk2 = inf\n", "plant.scale.k2: not a finite number"),
        ("[plant.scale]\nk2 = 0.0\n", "plant.scale.k2: must be > 0"),
        ("[plant.scale]\nk2 = -1.1\n", "plant.scale.k2: must be > 0"),
        ('[plant.scale]\nk2 = "big"\n', "plant.scale.k2: expected a number"),
        ('[plant]\nparameters = "missing.toml"\n', "plant.parameters: parameter file not found"),
        ('[plant]\nparams = "x.toml"\n', "unknown field 'params'"),
    ],
)
def test_bad_plant_section_is_one_line(tmp_path, plant, needle):
    path = _with_plant(tmp_path, plant)
    with pytest.raises(ConfigError) as err:
        load_scenario(path)
    msg = str(err.value)
    assert needle in msg and "\n" not in msg
    assert str(path) in msg


def test_bad_parameter_file_is_one_line(tmp_path):
    (tmp_path / "p.toml").write_text("[params]\nI1 = nan\n")
    path = _with_plant(tmp_path, '[plant]\nparameters = "p.toml"\n')
    with pytest.raises(ConfigError) as err:
        load_scenario(path)
    assert "plant.parameters" in str(err.value) and "\n" not in str(err.value)


@pytest.mark.parametrize("name", ["default", "paper_disturbances", "perturbed", "dropout"])
def test_dump_and_parse_round_trip(tmp_path, name):
    from sim.model import TRMSParams, save_params
    from sim.scenario import dump_scenario

    sc = load_scenario(name)
    back = parse_scenario(tomllib.loads(dump_scenario(sc)))
    assert back == sc
    plant = TRMSParams().perturbed(np.random.default_rng(9), 0.1)
    replay = sc.for_plant(plant, seed=17)
    save_params(plant, tmp_path / "plant.toml")
    (tmp_path / "replay.toml").write_text(dump_scenario(replay, "plant.toml"))
    again = load_scenario(tmp_path / "replay.toml")
    assert again.plant_params() == plant and again.seed == 17
    assert again.plant_params(TRMSParams().replace(k1=2.0)) == plant


def test_bad_plant_scale_through_demo_and_sim_is_one_line_exit_2(tmp_path, capsys):
    from trms_hil.cli import main

    path = _with_plant(tmp_path, "[plant.scale]\nk2 = -1.0\n")
    for argv in (
        ["demo", "--link", "inproc", "--scenario", str(path), "--out", str(tmp_path / "run")],
        ["sim", "--link", "mavlink:udpout:127.0.0.1:9", "--scenario", str(path)],
    ):
        assert main(argv) == 2
        err = capsys.readouterr().err.strip()
        assert err.count("\n") == 0 and "plant.scale.k2: must be > 0" in err
    assert not (tmp_path / "run").exists()
