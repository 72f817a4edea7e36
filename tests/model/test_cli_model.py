"""`trms-hil model ...` and the parameter / scenario files, through the real entry point."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from sim.model import TRMSParams, linearize, load_params, save_params
from trms_hil.cli import main

CLI = [sys.executable, "-m", "trms_hil"]


def test_linearize_json_has_exactly_the_contract_keys(capsys):
    assert main(["model", "linearize", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert list(out) == ["A", "B", "C", "D", "x0", "u0"]
    np.testing.assert_allclose(out["A"], linearize().A)


def test_linearize_at_operating_point(capsys):
    assert main(["model", "linearize", "--at", "0.2,0.1", "--variant", "7", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    lin = linearize(TRMSParams(), 0.2, 0.1, 7)
    np.testing.assert_allclose(out["x0"], lin.x0)
    assert np.array(out["A"]).shape == (7, 7)
    assert out["u0"][0] > 0.3  # the main rotor holds gravity at 0.2 rad


def test_params_round_trip(tmp_path):
    p = TRMSParams().perturbed(np.random.default_rng(1), 0.1)
    save_params(p, tmp_path / "p.toml")
    assert load_params(tmp_path / "p.toml") == p


@pytest.mark.parametrize(
    ("edit", "field_name"),
    [
        (lambda s: s.replace("I2 = 0.02", ""), "I2"),  # missing
        (lambda s: s.replace("[params]", "[params]\nfoo = 1.0"), "foo"),  # unknown
        (lambda s: s.replace("kc = -0.2", "kc = nan"), "kc"),  # non-finite
        (lambda s: s.replace("Mg = 0.32", "Mg = inf"), "Mg"),
        (lambda s: s.replace("k1 = 1.1", 'k1 = "fast"'), "k1"),  # not a number
    ],
)
def test_bad_parameter_file_exits_2_with_one_line_naming_the_field(tmp_path, edit, field_name):
    path = tmp_path / "bad.toml"
    save_params(TRMSParams(), path)
    path.write_text(edit(path.read_text()))
    proc = subprocess.run(
        [*CLI, "model", "linearize", "--params", str(path)], capture_output=True, text=True
    )
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    assert f"'{field_name}'" in lines[0]
    assert "Traceback" not in proc.stderr


def test_bad_operating_point_exits_2(capsys):
    assert main(["model", "linearize", "--at", "abc"]) == 2
    assert "--at" in capsys.readouterr().err


def test_simulate_open_loop_matches_the_plant(tmp_path):
    t = np.arange(0, 2.0001, 0.01)
    u1 = np.where(t >= 0.5, 1.0, 0.0)
    u2 = np.where(t >= 1.0, -0.5, 0.0)
    inp = tmp_path / "in.csv"
    inp.write_text("t,u1,u2\n" + "".join(f"{a},{b},{c}\n" for a, b, c in zip(t, u1, u2)))
    out = tmp_path / "out.csv"
    assert main(["model", "simulate", "--input", str(inp), "--out", str(out)]) == 0
    data = np.genfromtxt(out, delimiter=",", names=True)
    assert len(data) == len(t)
    # tau1 follows its first-order lag: tau1(t) = k1/T10 (1 - exp(-(t-0.5) T10/T11))
    k = np.searchsorted(t, 1.5)
    assert data["tau1"][k] == pytest.approx(1.1 * (1 - np.exp(-1.0 / 1.1)), rel=1e-6)
    assert data["tau2"][k] == pytest.approx(-0.5 * 0.8 * (1 - np.exp(-0.5)), rel=1e-6)


def test_simulate_rejects_bad_csv(tmp_path, capsys):
    inp = tmp_path / "in.csv"
    inp.write_text("t,u1\n0,1\n")
    assert main(["model", "simulate", "--input", str(inp), "--out", str(tmp_path / "o.csv")]) == 2
    assert "u2" in capsys.readouterr().err
