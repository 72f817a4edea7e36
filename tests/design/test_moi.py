"""MOI spec, search and the shipped artifacts.

The shipped artifacts are reproduced by re-designing from the spec stored in them at the
recorded optimum (``spec.optimum``), which is what ``trms-hil design --no-search`` does
with that spec; the search itself is tested on a small linear-only spec (cheap and
seeded).
"""

from __future__ import annotations

import copy
import json
import math
import tomllib
from pathlib import Path

import numpy as np
import pytest
from design_specs import SMALL

from trms_hil.control.artifact import load_artifact
from trms_hil.core.errors import ConfigError
from trms_hil.design.candidates import design_from_spec
from trms_hil.design.moi import (
    AIM_OFFSET,
    inequality_results,
    load_spec,
    objective_of,
    parse_spec,
    run_moi,
)

CONTROLLERS = Path(__file__).resolve().parents[2] / "trms_hil" / "controllers"
KINDS = {"moi": "hinf_moi", "moi_rate": "hinf_moi", "lsc": "hinf_lsc", "mixsyn": "hinf_mixsyn",
         "pid": "pid"}  # fmt: skip


def test_shipped_specs_parse() -> None:
    for name, kind in KINDS.items():
        spec = load_spec(CONTROLLERS / f"{name}.toml")
        assert spec.kind == kind
        assert spec.inequalities and spec.variables


@pytest.mark.parametrize("name", sorted(KINDS))
def test_shipped_artifact_reproduces_from_its_spec(name: str) -> None:
    art = load_artifact(CONTROLLERS / f"{name}.json", expected_Ts=0.01)
    assert art.kind == KINDS[name]
    optimum = art.spec["optimum"]
    # the artifact's spec is the TOML beside it, plus the optimum the search found (a TOML
    # with its own [optimum], moi_rate's, is designed at exactly that point)
    with open(CONTROLLERS / f"{name}.toml", "rb") as fh:
        toml_spec = tomllib.load(fh)
    assert {k: v for k, v in art.spec.items() if k != "optimum"} == {
        k: v for k, v in toml_spec.items() if k != "optimum"}
    assert optimum == toml_spec.get("optimum", optimum)
    spec = parse_spec(copy.deepcopy(art.spec), f"{name}.json")
    again, gamma = design_from_spec(spec, optimum)
    for key in ("A", "B", "C", "D"):
        a, b = getattr(art, key), getattr(again, key)
        assert a.shape == b.shape
        assert np.max(np.abs(a - b)) <= 1e-9 * max(1.0, float(np.max(np.abs(a)))), key
    if art.gamma is not None:
        assert gamma is not None and abs(gamma - art.gamma) <= 1e-9 * art.gamma
    # achieved values are recorded with every inequality
    names = {q["metric"] for q in art.achieved["inequalities"]}
    assert names == {q.metric for q in spec.inequalities}


def test_shipped_moi_meets_gamma_and_records_binding() -> None:
    art = load_artifact(CONTROLLERS / "moi.json", expected_Ts=0.01)
    assert art.gamma is not None and art.gamma < 1.0
    assert art.structure == "ndi"
    ach = art.achieved
    assert isinstance(ach["binding"], list)
    for q in ach["inequalities"]:
        assert set(q) >= {"bound", "value", "ratio", "satisfied", "binding"}


def test_seeded_search_is_deterministic_and_improves() -> None:
    data = copy.deepcopy(SMALL)
    spec = parse_spec(data)
    a = run_moi(spec)
    b = run_moi(spec)
    assert a.point == b.point and a.objective == b.objective
    start = run_moi(parse_spec({**copy.deepcopy(SMALL), "search": {"method": "none"}}))
    assert a.objective <= start.objective
    assert a.evaluations == 16  # the whole budget (the target 0.9 is not reached)
    # the report covers every inequality and marks the worst as binding
    worst = max(q.ratio for q in a.inequalities)
    assert any(q.binding and q.ratio == worst for q in a.inequalities)
    assert a.artifact.achieved["objective"] == pytest.approx(a.objective)


@pytest.mark.parametrize("budget", [1, 4, 9])
def test_progress_counts_evaluations_truly(budget: int) -> None:
    """Every call reports candidates designed and evaluated so far, never above the budget
    (the population of this spec is 6: 4 is less than a generation, 9 cuts the second)."""
    seen: list[tuple[int, int]] = []
    res = run_moi(parse_spec(copy.deepcopy(SMALL)), progress=lambda d, t, b: seen.append((d, t)),
                  max_evaluations=budget)  # fmt: skip
    assert seen[-1] == (budget, budget) and res.evaluations == budget
    assert all(d <= t == budget for d, t in seen)
    assert [d for d, _ in seen] == sorted(d for d, _ in seen)


def test_objective_is_worst_normalized_violation() -> None:
    spec = parse_spec(copy.deepcopy(SMALL))
    vals = {"gamma": 0.5, "linear.pitch.settling_time_s": 3.0, "linear.yaw.settling_time_s": 1.0}
    assert objective_of(spec, vals) == pytest.approx(2.0)
    res = inequality_results(spec, vals)
    assert [q.satisfied for q in res] == [True, False, True]
    assert [q.binding for q in res] == [False, True, False]
    vals["gamma"] = math.inf
    assert objective_of(spec, vals) >= 10


def test_aims_make_the_objective_lexicographic(tmp_path: Path) -> None:
    """With aims, any design meeting every must beats every one that misses a must, even
    one without aim values (screened out after stage 1); the history streams every row."""
    data = copy.deepcopy(SMALL)
    data["inequality"] = [*data["inequality"][:2],
                          {"metric": "linear.yaw.settling_time_s", "bound": 1.0, "priority": "aim"}]  # fmt: skip
    spec = parse_spec(data)
    assert [q.priority for q in spec.inequalities] == ["must", "must", "aim"]
    meets = {"gamma": 0.5, "linear.pitch.settling_time_s": 1.0, "linear.yaw.settling_time_s": 30.0}
    misses = {"gamma": 1.2, "linear.pitch.settling_time_s": 1.0}  # no aim value
    assert objective_of(spec, meets) == pytest.approx(30.0)
    assert objective_of(spec, misses) == pytest.approx(AIM_OFFSET + 1.2)
    assert objective_of(spec, meets) < objective_of(spec, misses)
    res = inequality_results(spec, meets)
    assert [q.priority for q in res] == ["must", "must", "aim"]
    with pytest.raises(ConfigError, match="priority"):
        parse_spec({**copy.deepcopy(SMALL), "inequality": [{"metric": "gamma", "bound": 1.0,
                                                             "priority": "nice"}]})  # fmt: skip
    rows: list[dict] = []
    out = run_moi(spec, max_evaluations=4, record=rows.append)
    assert len(rows) == 4 == len(out.evaluated)
    assert [r["objective"] for r in rows] == [r["objective"] for r in out.evaluated]


@pytest.mark.parametrize(
    ("patch", "match"),
    [
        ({"bogus": {}}, "unknown table"),
        ({"design": {"kind": "lqr"}}, "unknown kind"),
        ({"design": {"structure": "magic"}}, "structure"),
        ({"inequality": [{"metric": "nonlinear.pitch.bogus", "bound": 1.0}]}, "unknown metric"),
        ({"inequality": [{"metric": "gamma", "bound": -1.0}]}, "bound"),
        ({"variable": [{"name": "x", "paths": ["Wp.0.nope.x"], "min": 1, "max": 2}]}, "path"),
        ({"variable": [{"name": "x", "paths": ["Wp.0.Ms"], "min": 2, "max": 1}]}, "max must be"),
        ({"search": {"method": "annealing"}}, "search.method"),
        ({"search": {"method": "local"}}, "replaced by scipy"),
        ({"evaluation": {"perturbation": 1.5}}, "perturbation"),
    ],
)
def test_bad_specs_give_one_line_errors(patch: dict, match: str) -> None:
    data = copy.deepcopy(SMALL)
    for k, v in patch.items():
        if isinstance(v, dict) and isinstance(data.get(k), dict):
            data[k] = {**data[k], **v}
        else:
            data[k] = v
    with pytest.raises(ConfigError, match=match) as exc:
        parse_spec(data, "bad.toml")
    assert "\n" not in str(exc.value)


def test_load_spec_errors(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="not found"):
        load_spec(tmp_path / "missing.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[design\nkind = 1")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_spec(bad)


def test_artifact_json_has_documented_key_order() -> None:
    data = json.loads((CONTROLLERS / "moi.json").read_text())
    keys = list(data)
    assert keys[:9] == ["schema", "kind", "Ts", "A", "B", "C", "D", "design_plant", "gamma"]
    assert data["plant_hash"] and data["versions"]["slycot"]


def test_campaign_spec_per_plant_matches_the_engine_campaign_score() -> None:
    """evaluate.meets_spec / spec_violation against engine.campaign.score (the campaign's
    own verdict), plus the unsettled-step rule the campaign does not have."""
    from sim.scenario import load_scenario
    from trms_hil.design.evaluate import meets_spec, spec_violation
    from trms_hil.engine.campaign import CampaignSpec, score

    cs = CampaignSpec(load_scenario("default"))
    base = {"stable": 1.0, "pitch.settling_time_s": 1.9, "yaw.settling_time_s": 2.4,
            "pitch.overshoot_pct": 1.0, "yaw.overshoot_pct": 1.5,
            "pitch.n_unsettled": 0.0, "yaw.n_unsettled": 0.0}  # fmt: skip
    for patch in ({}, {"yaw.settling_time_s": 2.6}, {"pitch.overshoot_pct": 3.0},
                  {"stable": 0.0}, {"pitch.settling_time_s": 2.0}):  # fmt: skip
        v = {**base, **patch}
        assert meets_spec(v) == (score(v, cs) <= 1.0), patch
        ref = score(v, cs)
        assert spec_violation(v) == (pytest.approx(ref) if math.isfinite(ref) else 100.0)
    assert not meets_spec({**base, "yaw.n_unsettled": 1.0})


def test_no_search_designs_exactly_at_an_optimum_table() -> None:
    """``[optimum]`` is a design point: ``trms-hil design --no-search`` (method none) designs
    at its values exactly, not at their image in the unit cube mapped back (an ulp off
    here: 0.47 -> 0.4699999999999999, 0.05 -> 0.05000000000000001; an ulp of a weight moves
    moi_rate.json's near-optimal controller by 2e-5). Start values without ``[optimum]``
    keep the old mapping (the shipped baselines' recorded optima are those images)."""
    point = {"T_pitch": 0.47, "wu": 0.05}
    data = {**copy.deepcopy(SMALL), "search": {"method": "none"}, "optimum": dict(point)}
    res = run_moi(parse_spec(data))
    assert res.point == point and res.artifact.spec["optimum"] == point
    exact, _ = design_from_spec(parse_spec(copy.deepcopy(data)), point)
    assert np.array_equal(res.artifact.A, exact.A) and np.array_equal(res.artifact.B, exact.B)
    starts = copy.deepcopy(SMALL)
    for v in starts["variable"]:
        v["start"] = point[v["name"]]
    spec = parse_spec({**starts, "search": {"method": "none"}})
    mapped = {v.name: v.from_unit(v.to_unit(point[v.name])) for v in spec.variables}
    assert mapped != point and run_moi(spec).point == mapped
