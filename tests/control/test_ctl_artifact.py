"""Artifact format: round trip and every refusal, each as one clear line."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from trms_hil.control.artifact import (
    ControllerArtifact,
    artifact_to_dict,
    load_artifact,
    save_artifact,
)
from trms_hil.control.pid import PIDParams, pid_realization
from trms_hil.core.errors import ArtifactError


def _write(tmp_path: Path, data: dict, name: str = "c.json") -> Path:
    path = tmp_path / name
    path.write_text(json.dumps(data))
    return path


def test_round_trip_is_exact(tmp_path: Path, lqi_ndi: ControllerArtifact) -> None:
    art = lqi_ndi.replace(
        weights={"wp": [1.0, 2.0]}, spec={"rise_s": 1.0}, plant_hash="abc", extra={"note": "x"}
    )
    path = tmp_path / "a.json"
    save_artifact(art, path)
    back = load_artifact(path, expected_Ts=0.01)
    for name in ("A", "B", "C", "D"):
        assert np.array_equal(getattr(back, name), getattr(art, name))
        assert np.array_equal(getattr(back.design_plant, name), getattr(art.design_plant, name))
    assert back.kind == "lqi" and back.Ts == 0.01 and back.structure == "ndi"
    assert back.weights == {"wp": [1.0, 2.0]} and back.plant_hash == "abc"
    assert back.extra == {"note": "x"}
    keys = list(json.loads(path.read_text()))
    assert keys[:9] == ["schema", "kind", "Ts", "A", "B", "C", "D", "design_plant", "gamma"]
    assert artifact_to_dict(back) == artifact_to_dict(art)


def test_pid_block_round_trip(tmp_path: Path, lqi_ndi: ControllerArtifact) -> None:
    # gains found stabilizing for the NDI design model by a grid search (closed-loop
    # spectral radius 0.9985)
    pp, py = PIDParams(1.0, 0.2, 2.0), PIDParams(1.0, 0.2, 2.0)
    A, B, C, D = pid_realization(pp, py, 0.01)
    # verified on a simple stable plant (double lag per axis)
    plant = lqi_ndi.design_plant
    art = lqi_ndi.replace(kind="pid", A=A, B=B, C=C, D=D, pid=(pp, py), design_plant=plant)
    path = tmp_path / "pid.json"
    try:
        save_artifact(art, path)
    except ArtifactError as exc:  # the PID must stabilize the plant for the check to pass
        pytest.fail(str(exc))
    back = load_artifact(path)
    assert back.pid == (pp, py)


def _base(lqi_ndi: ControllerArtifact) -> dict:
    """The servo as a file without its stored anti-windup gain (recomputed at load): the
    tests below edit A, C and the rest, which the stored gain's fingerprint would refuse
    first (tests/control/test_ctl_stored_antiwindup.py)."""
    d = artifact_to_dict(lqi_ndi)
    d["antiwindup"] = {k: v for k, v in d["antiwindup"].items() if k not in ("L", "L_for")}
    return d


def _refused(tmp_path: Path, data: dict, match: str, expected_Ts: float | None = None) -> str:
    path = _write(tmp_path, data)
    with pytest.raises(ArtifactError, match=match) as info:
        load_artifact(path, expected_Ts=expected_Ts)
    msg = str(info.value)
    assert "\n" not in msg and str(path) in msg
    return msg


def test_refuses_unknown_schema(tmp_path: Path, lqi_ndi: ControllerArtifact) -> None:
    d = _base(lqi_ndi)
    d["schema"] = 2
    _refused(tmp_path, d, "unknown artifact schema 2")
    del d["schema"]
    _refused(tmp_path, d, "unknown artifact schema None")


def test_refuses_ts_mismatch(tmp_path: Path, lqi_ndi: ControllerArtifact) -> None:
    _refused(tmp_path, _base(lqi_ndi), "differs from the loop period 0.001", expected_Ts=0.001)


def test_refuses_nan(tmp_path: Path, lqi_ndi: ControllerArtifact) -> None:
    d = _base(lqi_ndi)
    d["A"][1][2] = float("nan")  # json writes NaN, which Python's json reads back
    _refused(tmp_path, d, r"field 'A'\[1\]\[2\]: non-finite value nan")
    d = _base(lqi_ndi)
    d["design_plant"]["B"][0][0] = float("inf")
    _refused(tmp_path, d, r"design_plant.B.*non-finite")
    d = _base(lqi_ndi)
    d["Ts"] = float("nan")
    _refused(tmp_path, d, "'Ts': not a finite number")


def test_refuses_unstable_controller(tmp_path: Path, lqi_ndi: ControllerArtifact) -> None:
    d = _base(lqi_ndi)
    n = len(d["A"])
    d["A"][n - 1][n - 1] = 1.01
    msg = _refused(tmp_path, d, "controller is unstable: spectral radius")
    assert "must be < 1" in msg


def test_refuses_wrong_shapes_and_types(tmp_path: Path, lqi_ndi: ControllerArtifact) -> None:
    d = _base(lqi_ndi)
    d["B"] = [row[:3] for row in d["B"]]
    _refused(tmp_path, d, r"field 'B': shape")
    d = _base(lqi_ndi)
    d["C"] = d["C"][:1]
    _refused(tmp_path, d, r"field 'C': shape")
    d = _base(lqi_ndi)
    d["D"][0][0] = "1.0"
    _refused(tmp_path, d, "expected a number")
    d = _base(lqi_ndi)
    d["kind"] = "lqr"
    _refused(tmp_path, d, "field 'kind'")
    d = _base(lqi_ndi)
    d["structure"] = "both"
    _refused(tmp_path, d, "field 'structure'")
    d = _base(lqi_ndi)
    del d["design_plant"]
    _refused(tmp_path, d, "missing field 'design_plant'")


def test_refuses_controller_that_does_not_stabilize_its_plant(
    tmp_path: Path, lqi_ndi: ControllerArtifact
) -> None:
    d = _base(lqi_ndi)
    d["C"] = (-np.array(d["C"])).tolist()  # positive feedback: a sign error
    _refused(tmp_path, d, "does not stabilize its design plant")


def test_refuses_bad_files(tmp_path: Path) -> None:
    with pytest.raises(ArtifactError, match="not found"):
        load_artifact(tmp_path / "missing.json")
    bad = tmp_path / "bad.json"
    bad.write_text('{"schema": 1, ')
    with pytest.raises(ArtifactError, match="not valid JSON"):
        load_artifact(bad)
    lst = tmp_path / "list.json"
    lst.write_text("[1, 2]")
    with pytest.raises(ArtifactError, match="top level"):
        load_artifact(lst)


def test_save_refuses_invalid_artifact(tmp_path: Path, lqi_ndi: ControllerArtifact) -> None:
    A = lqi_ndi.A.copy()
    A[0, 0] = np.nan
    path = tmp_path / "x.json"
    with pytest.raises(ArtifactError, match="non-finite"):
        save_artifact(lqi_ndi.replace(A=A), path)
    assert not path.exists()
