"""`trms-hil compare` through the service on a short scenario."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest


@pytest.mark.slow
def test_compare_writes_tables_and_figures(tmp_path, short_scenario):
    out = tmp_path / "cmp"
    proc = subprocess.run(
        [sys.executable, "-m", "trms_hil", "compare", "--scenario", str(short_scenario),
         "--out", str(out), "--json"],
        capture_output=True, text=True, timeout=180,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-2000:]
    res = json.loads(proc.stdout)
    assert "moi" in res["controllers"]
    assert all(v == "NONE" for v in res["failsafes"].values())
    md = (out / "report.md").read_text()
    assert "Table 4" in md and "Table 5" in md and "13.16" in md  # the paper's own column
    for name in res["controllers"]:
        assert (out / name / "telemetry.arrows").exists()
    assert len(list(out.glob("fig*.png"))) >= 4
