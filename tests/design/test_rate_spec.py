"""The rate-feedback option of the design spec (``[weights] Wn_rate``) and of the pipeline.

Rate feedback: the measurement is ``[θ, φ, θ̇, φ̇]`` with the noise weights ``Wn_rate``
[rad/s] on the rates, the controller a 6-input one (``e = [r; y; θ̇, φ̇]``, docs/design.md
"Rate feedback (session 6)"). Without ``Wn_rate`` every spec designs the angle-only
controller as before (its weights dictionary has no ``Wn_rate`` key either). Each
synthesis here is a few milliseconds; no search runs.
"""

from __future__ import annotations

import copy
import importlib
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from design_specs import SMALL
from test_cli_baselines import _write_spec

from support.rate import RATE_CONTROLLER
from trms_hil.cli import main
from trms_hil.control.artifact import load_artifact
from trms_hil.core.errors import ConfigError
from trms_hil.design.evaluate import EvalSettings, Evaluator
from trms_hil.design.pipeline import DesignOptions, design_hinf, design_model, with_rate_outputs
from trms_hil.design.spec import parse_spec, weights_at
from trms_hil.design.weights import NoiseWeight, WeightSet

#: SMALL as the explicit 2-DOF design (the rate option needs it) with rates measured
RATE_SPEC = copy.deepcopy(SMALL)
RATE_SPEC["design"] = {"kind": "hinf_moi", "structure": "ndi", "two_dof": "feedforward",
                       "gamma_min": 0.01, "gamma_max": 100.0}  # fmt: skip
RATE_SPEC["weights"]["M"] = [{"T_s": 0.8, "order": 5, "shape": "bessel"},
                             {"T_s": 0.2, "order": 5, "shape": "binomial"}]  # fmt: skip
RATE_SPEC["weights"]["Wn_rate"] = [2e-3, 3e-3]
RATE_SPEC["variable"] = [
    {"name": "wn_rate", "paths": ["Wn_rate.0", "Wn_rate.1"], "min": 1e-4, "max": 1e-2,
     "start": 2e-3},
]  # fmt: skip


def test_wn_rate_forms() -> None:
    ws = WeightSet.from_dict({"Wn_rate": [2e-3, 3e-3]})
    assert ws.rate_feedback
    assert ws.Wn_rate == (NoiseWeight(2e-3, 2e-3, 0.0), NoiseWeight(3e-3, 3e-3, 0.0))
    assert WeightSet.from_dict({"Wn_rate": 1e-3}).Wn_rate == (NoiseWeight(1e-3, 1e-3, 0.0),) * 2
    shaped = {"hf": 1e-2, "lf": 1e-3, "wc_rad_s": 20.0, "order": 2}
    assert WeightSet.from_dict({"Wn_rate": [shaped, 2e-3]}).Wn_rate[0] == NoiseWeight(**shaped)
    again = WeightSet.from_dict(ws.as_dict())
    assert again == ws
    # off by default, and then absent from the artifact's weights record
    plain = WeightSet.from_dict({})
    assert plain.Wn_rate is None and not plain.rate_feedback
    assert "Wn_rate" not in plain.as_dict()


@pytest.mark.parametrize(
    "value",
    [0.0, -1e-3, float("nan"), float("inf"), "2e-3", True, [1e-3], [1e-3, 1e-3, 1e-3],
     [{"hf": 0.0}, 1e-3], [{"hf": 1e-3, "bogus": 1.0}, 1e-3], [None, 1e-3]],
)  # fmt: skip
def test_bad_wn_rate_is_a_one_line_error(value: object) -> None:
    data = copy.deepcopy(RATE_SPEC)
    data["weights"]["Wn_rate"] = value
    data["variable"] = []
    with pytest.raises(ConfigError, match=r"weights\.Wn_rate") as exc:
        parse_spec(data, "rate.toml")
    assert "\n" not in str(exc.value)


@pytest.mark.parametrize(
    ("design", "match"),
    [({"two_dof": "model_matching"}, "two_dof = 'feedforward'"),
     ({"kind": "hinf_lsc"}, "design.kind = 'hinf_moi'")],
)  # fmt: skip
def test_wn_rate_needs_the_explicit_2dof_moi(design: dict, match: str) -> None:
    data = copy.deepcopy(RATE_SPEC)
    data["design"].update(design)
    data["variable"] = []
    with pytest.raises(ConfigError, match=match):
        parse_spec(data, "rate.toml")
    # the pipeline refuses it too (a WeightSet built by hand)
    if design.get("two_dof") == "model_matching":
        ws = WeightSet.from_dict(RATE_SPEC["weights"])
        with pytest.raises(ConfigError, match="two_dof"):
            design_hinf(ws, DesignOptions(two_dof="model_matching"))


def test_design_command_bad_wn_rate_is_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    data = copy.deepcopy(RATE_SPEC)
    data["weights"]["Wn_rate"] = [2e-3, -1.0]
    spec = tmp_path / "bad.toml"
    _write_spec(spec, data)
    assert main(["design", "--spec", str(spec), "--out", str(tmp_path / "x.json")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "weights.Wn_rate (yaw)" in err[0] and "-1.0" in err[0]


def test_rate_noise_level_of_the_evaluation_is_validated() -> None:
    for bad in (0.0, -0.003, float("nan"), "0.003"):
        data = copy.deepcopy(SMALL)
        data["evaluation"] = {"rate_noise_std_rad_s": bad}
        with pytest.raises(ConfigError, match="rate_noise_std_rad_s"):
            parse_spec(data, "small.toml")


@pytest.mark.parametrize("structure", ["ndi", "linear"])
def test_rate_outputs_are_the_angle_derivatives(structure: str) -> None:
    G = design_model(structure).G
    Gr = with_rate_outputs(G)
    assert Gr.C.shape == (4, G.nstates) and np.array_equal(Gr.C[:2], G.C)
    expect = np.zeros((2, G.nstates))
    expect[0, 1] = expect[1, 3] = 1.0  # states [θ, θ̇, φ, φ̇, ...]
    assert np.array_equal(Gr.C[2:], expect) and not np.any(Gr.D)


def test_pipeline_builds_the_6_input_controller() -> None:
    spec = parse_spec(copy.deepcopy(RATE_SPEC), "rate.toml")
    ws = weights_at(spec, spec.start_point())
    assert ws.Wn_rate == (NoiseWeight(2e-3, 2e-3, 0.0),) * 2  # the variable set both axes
    d = design_hinf(ws, spec.options)
    assert d.plant.ny == 4 and d.plant.nw == 6
    assert d.Kd.B.shape[1] == 6 and d.Kd.D.shape == (2, 6)
    assert d.Gd.C.shape[0] == 4 and d.discrete.stable
    assert np.max(np.abs(d.Kd.D[:, 4:])) > 0  # the rates are fed back
    # angle-only: the same spec without Wn_rate gives the 4-input controller
    plain = copy.deepcopy(RATE_SPEC)
    del plain["weights"]["Wn_rate"]
    plain["variable"] = []
    sp = parse_spec(plain, "plain.toml")
    d4 = design_hinf(weights_at(sp, {}), sp.options)
    assert d4.Kd.B.shape[1] == 4 and d4.Gd.C.shape[0] == 2


def test_rate_noise_metrics_of_the_shipped_rate_controller() -> None:
    """``robust.<axis>.u_noise_rate_v`` / ``u_noise_total_v``: the rate noise's share of the
    motor noise. Golden (the rate spike's table in docs/design.md, Lyapunov on the runtime
    loop): moi_rate.json puts 0.244 / 0.119 V rms on u1 / u2 at 0.1° angle and 0.003 rad/s
    rate noise, 0.242 / 0.117 V of it from the rates."""
    names = {f"robust.{a}.{m}" for a in ("pitch", "yaw")
             for m in ("u_noise_v", "u_noise_rate_v", "u_noise_total_v")}  # fmt: skip
    art = load_artifact(RATE_CONTROLLER)
    v, _ = Evaluator(EvalSettings(), names).linear_staged(art, None)
    for a, total, rate in (("pitch", 0.244, 0.242), ("yaw", 0.119, 0.117)):
        assert v[f"robust.{a}.u_noise_total_v"] == pytest.approx(total, abs=1e-3)
        assert v[f"robust.{a}.u_noise_rate_v"] == pytest.approx(rate, abs=1e-3)
        assert v[f"robust.{a}.u_noise_total_v"] == pytest.approx(
            np.hypot(v[f"robust.{a}.u_noise_v"], v[f"robust.{a}.u_noise_rate_v"]), rel=1e-12)
    v2, _ = Evaluator(EvalSettings(rate_noise_std_rad_s=0.006), names).linear_staged(art, None)
    assert v2["robust.pitch.u_noise_rate_v"] == pytest.approx(2 * v["robust.pitch.u_noise_rate_v"])


# ------------------------------------------------------------------ the shipped files
CONTROLLERS = Path(__file__).resolve().parents[2] / "trms_hil" / "controllers"
TOOLS = Path(__file__).resolve().parents[2] / "tools"


def _tool(name: str) -> Any:
    sys.path.insert(0, str(TOOLS))
    try:
        return importlib.import_module(name)
    finally:
        sys.path.remove(str(TOOLS))


def test_pipeline_with_rates_reproduces_moi_rate_json() -> None:
    """Golden: ``moi_rate.json``'s matrices. Provenance: computed in session 6 by
    ``tools/rate_design.py`` as of commit ae3a84b (the es1 point as Python constants over
    ``moi.toml``, its own rate rows around the pipeline's functions) with numpy 2.4.6,
    scipy 1.17.1, slycot 0.7.1 (the artifact's ``versions``); when the spec got its rate
    option the file was re-written by ``trms-hil design --spec moi_rate.toml --no-search``
    with those matrices unchanged (bit for bit; only spec, achieved, weights and the
    rate_feedback record added). Here: the pipeline on ``moi_rate.toml`` at its
    ``[optimum]``, within the shipped check's 1e-9 (0 on those library versions)."""
    from trms_hil.design.candidates import design_from_spec
    from trms_hil.design.spec import load_spec

    ref = load_artifact(CONTROLLERS / "moi_rate.json")
    spec = load_spec(CONTROLLERS / "moi_rate.toml")
    art, gamma = design_from_spec(spec, spec.start_point())
    moved = _tool("redesign_artifacts").matrices_moved
    assert moved(ref, art) <= 1e-9
    assert moved(ref.design_plant, art.design_plant) <= 1e-9
    assert gamma == pytest.approx(ref.gamma, rel=1e-9) and ref.gamma == pytest.approx(0.010549, abs=1e-6)
    assert art.B.shape == (27, 6) and art.design_plant.C.shape[0] == 4
    # the records: the rate noise weights, in the weights and in rate_feedback
    wr = [0.0016088506843097144, 0.0028464668208996887]
    assert ref.extra["rate_feedback"]["Wn_rate"] == wr == art.extra["rate_feedback"]["Wn_rate"]
    assert [w["hf"] for w in ref.weights["Wn_rate"]] == wr
    assert ref.spec["optimum"] == spec.start_point()


def test_redesign_check_covers_every_shipped_artifact(capsys: pytest.CaptureFixture[str]) -> None:
    """``tools/redesign_artifacts.py --check``: every shipped artifact (the angle-only ones
    unchanged by the rate option, and moi_rate) re-designs from its recorded spec with its
    matrices moved 0 (measured: 0 for each); ``tools/rate_design.py`` checks the TOML files
    (moi_rate.toml -> moi_rate.json, ``--angle-only``: moi.toml -> moi.json)."""
    assert _tool("redesign_artifacts").main(["--check"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert [ln.split(":")[0] for ln in lines] == ["moi", "moi_rate", "mixsyn", "lsc", "pid"]
    assert all("matrices moved 0 (relative)" in ln for ln in lines), lines
    rd = _tool("rate_design")
    assert rd.main(["--check", str(CONTROLLERS / "moi_rate.json")]) == 0
    assert rd.main(["--angle-only", "--check", str(CONTROLLERS / "moi.json")]) == 0
    assert rd.main(["--check", str(CONTROLLERS / "moi.json")]) == 1  # 6 inputs against 4
    out = capsys.readouterr().out
    assert out.count("matrices moved 0 (relative)") == 2 and "moved inf" in out
