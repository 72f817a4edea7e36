"""`trms-hil compare` through the service on a short scenario: the four-way summary, the
box campaign and the robustness tables, checked against the files the command wrote."""

from __future__ import annotations

import json
import subprocess
import sys

import pyarrow.parquet as pq
import pytest

from trms_hil.cli.compare import TARGETS
from trms_hil.telemetry.report import _own_row_fraction


def test_own_target_fraction_by_hand() -> None:
    rows = [
        {"controller": "a", "stable": 1.0, "pitch.settling_time_s": 1.0,
         "yaw.settling_time_s": 2.0, "pitch.overshoot_pct": 1.0, "yaw.overshoot_pct": 0.0},
        {"controller": "a", "stable": 1.0, "pitch.settling_time_s": 3.0,  # too slow
         "yaw.settling_time_s": 2.0, "pitch.overshoot_pct": 1.0, "yaw.overshoot_pct": 0.0},
        {"controller": "a", "stable": 0.0, "pitch.settling_time_s": 1.0,  # unstable
         "yaw.settling_time_s": 2.0, "pitch.overshoot_pct": 1.0, "yaw.overshoot_pct": 0.0},
        {"controller": "b", "stable": 1.0, "pitch.settling_time_s": 9.0,
         "yaw.settling_time_s": 9.0, "pitch.overshoot_pct": 0.0, "yaw.overshoot_pct": 0.0},
    ]  # fmt: skip
    assert _own_row_fraction(rows, "a", (2.0, 2.5, 2.0)) == pytest.approx(1 / 3)
    assert _own_row_fraction(rows, "b", (10.0, 10.0, 1.0)) == 1.0
    assert _own_row_fraction(rows, "c", (1.0, 1.0, 1.0)) is None


@pytest.mark.slow
def test_compare_writes_tables_and_figures(tmp_path, short_scenario):
    out = tmp_path / "cmp"
    proc = subprocess.run(
        [sys.executable, "-m", "trms_hil", "compare", "--scenario", str(short_scenario),
         "--experimental", str(short_scenario), "--box-plants", "2", "--box-corners", "2",
         "--no-limit", "--out", str(out), "--json"],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-2000:]
    res = json.loads(proc.stdout)
    names = res["controllers"]
    assert names == ["pid", "loop_shaping", "mixed_sensitivity", "moi"]
    assert all(v == "NONE" for v in res["failsafes"].values())
    md = (out / "report.md").read_text()
    assert "Table 4" in md and "Table 5" in md and "13.16" in md  # the paper's own column
    assert md.index("## Summary") < md.index("Table 4")
    for name in names:
        assert (out / name / "telemetry.arrows").exists()
        assert (out / "experimental" / name / "telemetry.arrows").exists()
    assert len(list(out.glob("fig*.png"))) >= 5  # Figs 16-21 and the margins
    summ = res["report"]["summary"]
    table5 = res["report"]["table5"]["ours"]
    rows = pq.read_table(out / "box-7state" / "plants.parquet").to_pylist()
    for name in names:
        s = summ[name]
        assert s["target"]["settling_s"] == list(TARGETS[name][:2])
        assert s["nominal.pitch.settling_time_s"] == table5[name]["settling_pitch_s"]
        # the own-target fraction, recomputed from the campaign's own file
        mine = [r for r in rows if r["controller"] == name]
        t = TARGETS[name]
        ok = sum(r["stable"] == 1.0 and r["pitch.settling_time_s"] <= t[0]
                 and r["yaw.settling_time_s"] <= t[1] and r["pitch.overshoot_pct"] <= t[2]
                 and r["yaw.overshoot_pct"] <= t[2] for r in mine)  # fmt: skip
        assert s["box.7-state.fraction_meeting_own_target"] == pytest.approx(ok / len(mine))
        assert 0 < s["alpha_sim.input"] < 2 and s["delay_margin_ms.both"] > 0
        assert "experimental.pitch.settling_time_s" in s
        assert "experimental_true.pitch.settling_time_s" in s
