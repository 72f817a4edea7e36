"""The design/analyze commands (real files, real processes of the dispatcher) and the
baseline designs (loop shaping, mixed sensitivity, PID)."""

from __future__ import annotations

import copy
import json
from pathlib import Path

import numpy as np
import pytest
from design_specs import SMALL

from trms_hil.cli import main
from trms_hil.control.artifact import load_artifact
from trms_hil.design.baselines import LoopShapingWeights, lsc_design, mixsyn_design
from trms_hil.design.lti import StateSpace, feedback_lft, hinf_norm
from trms_hil.design.pipeline import design_model
from trms_hil.design.weights import ControlWeight, PerformanceWeight

CONTROLLERS = Path(__file__).resolve().parents[2] / "trms_hil" / "controllers"


def _write_spec(path: Path, data: dict) -> None:
    lines: list[str] = []

    def val(v: object) -> str:
        if isinstance(v, str):
            return json.dumps(v)
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, dict):
            return "{ " + ", ".join(f"{k} = {val(x)}" for k, x in v.items()) + " }"
        if isinstance(v, list):
            return "[" + ", ".join(val(x) for x in v) + "]"
        return repr(v)

    for table, body in data.items():
        if isinstance(body, list):
            for item in body:
                lines.append(f"[[{table}]]")
                lines.extend(f"{k} = {val(v)}" for k, v in item.items())
        else:
            lines.append(f"[{table}]")
            lines.extend(f"{k} = {val(v)}" for k, v in body.items())
    path.write_text("\n".join(lines) + "\n")


def test_design_and_analyze_commands(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    spec = tmp_path / "small.toml"
    data = copy.deepcopy(SMALL)
    data["search"] = {**data["search"], "max_evaluations": 6}
    _write_spec(spec, data)
    out = tmp_path / "k.json"
    assert main(["design", "--spec", str(spec), "--out", str(out), "--json", "--quiet"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["kind"] == "hinf_moi" and summary["gamma"] > 0
    assert {q["metric"] for q in summary["inequalities"]} == {
        q["metric"] for q in SMALL["inequality"]
    }
    art = load_artifact(out, expected_Ts=0.01)
    assert art.gamma == pytest.approx(summary["gamma"])

    plots = tmp_path / "plots"
    assert main(["analyze", "--controller", str(out), "--out", str(plots), "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["gamma"] == pytest.approx(art.gamma)
    assert res["closed_loop_spectral_radius"] < 1
    assert {m["channel"] for m in res["margins"]} == {"u1", "u2", "multiloop"}
    for p in res["plots"]:
        assert Path(p).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert len(res["plots"]) >= 4


def test_design_command_bad_spec_is_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    spec = tmp_path / "bad.toml"
    spec.write_text('[design]\nkind = "hinf_moi"\nstructure = "magic"\n')
    assert main(["design", "--spec", str(spec), "--out", str(tmp_path / "x.json")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("trms-hil: error:") and "structure" in err and "\n" not in err
    assert not (tmp_path / "x.json").exists()
    assert main(["analyze", "--controller", str(tmp_path / "missing.json")]) == 2


def test_analyze_shipped_controller_text(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["analyze", "--controller", str(CONTROLLERS / "moi.json")]) == 0
    text = capsys.readouterr().out
    assert "gamma" in text and "disk alpha" in text


def test_loop_shaping_riccati_and_margin() -> None:
    """γ_min = sqrt(1 + ρ(XZ)); the central controller's four-block norm is within
    (1+α)γ_min and above γ_min; b_max = 1/γ_min."""
    G = design_model("ndi").G
    w = LoopShapingWeights(k=(3.0, 2.0), z_rad_s=(0.3, 0.3), alpha=0.1)
    r = lsc_design(G, w)
    assert r.gamma_min > 1
    assert r.gamma_min * (1 - 1e-6) <= r.gamma <= 1.1 * r.gamma_min * (1 + 1e-6)
    assert r.b_max == pytest.approx(1 / r.gamma_min)
    assert r.epsilon == pytest.approx(1 / r.gamma)
    # the closed loop with the plant (positive feedback u = K y) is stable
    P = StateSpace(G.A, np.hstack([np.zeros((6, 2)), G.B]), np.vstack([G.C, G.C]), np.zeros((4, 4)))
    cl = feedback_lft(P, r.K, 2, 2)
    assert np.max(cl.poles().real) < 0


def test_mixed_sensitivity_gamma_verified() -> None:
    G = design_model("ndi").G
    W1 = (PerformanceWeight(2.0, 1.0, 1e-3),) * 2
    W2 = (ControlWeight(0.1, 0.01, 5.0),) * 2
    r = mixsyn_design(G, W1, W2)
    assert r.gamma_lower <= r.gamma * (1 + 1e-9)
    assert r.gamma / r.gamma_lower - 1 < 2e-3
    # u = K (r - y): as positive feedback the controller is -K; the loop is stable
    P = StateSpace(G.A, np.hstack([np.zeros((6, 2)), G.B]), np.vstack([G.C, G.C]), np.zeros((4, 4)))
    cl = feedback_lft(P, StateSpace(r.K.A, r.K.B, -r.K.C, -r.K.D), 2, 2)
    assert np.max(cl.poles().real) < 0
    assert (
        hinf_norm(StateSpace.make([], np.zeros((0, 2)), np.zeros((2, 0)), np.zeros((2, 2)))).norm
        == 0.0
    )


def test_shipped_baselines_are_loadable_and_stable() -> None:
    for name in ("lsc", "mixsyn", "pid"):
        art = load_artifact(CONTROLLERS / f"{name}.json", expected_Ts=0.01)
        assert art.structure in ("ndi", "linear")
        if name == "pid":
            assert art.pid is not None and art.gamma is None
        else:
            assert art.gamma is not None and art.gamma > 0
