"""Export (CSV/Parquet), the metrics and export commands, and the comparison report."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest
from telemetry_helpers import scenario_run, write_run

from trms_hil.cli import main
from trms_hil.metrics import fmt_sig, metrics_from_columns
from trms_hil.telemetry.archive import TELEMETRY_FILE, read_run
from trms_hil.telemetry.export import EXPORT_HEAD, export_csv, load_columns, read_csv
from trms_hil.telemetry.report import (
    PAPER_TABLE5,
    ControllerResult,
    paper_key,
    report_json,
    write_report,
)
from trms_hil.telemetry.schema import LOOP_SCHEMA


def test_export_csv_columns_and_exact_values(scenario_dir: Path, tmp_path: Path):
    out = tmp_path / "run.csv"
    assert main(["export", str(scenario_dir), "--csv", str(out)]) == 0
    with open(out, newline="") as fh:
        header = next(csv.reader(fh))
    assert header[:7] == ["t", "ref_pitch", "pitch", "ref_yaw", "yaw", "u1", "u2"]
    rest = [n for n in LOOP_SCHEMA.names if n not in {a for _, a in EXPORT_HEAD}]
    assert header[7:] == rest
    cols = read_csv(out)
    run = read_run(scenario_dir)
    for c, a in EXPORT_HEAD:
        np.testing.assert_array_equal(cols[c], run[a])  # shortest repr round-trips exactly
    np.testing.assert_array_equal(cols["state"], run["state"])


def test_metrics_same_from_archive_csv_and_parquet(scenario_dir: Path, tmp_path: Path, capsys):
    csv_path, pq_path = tmp_path / "r.csv", tmp_path / "r.parquet"
    assert main(["export", str(scenario_dir), "--csv", str(csv_path)]) == 0
    assert main(["export", str(scenario_dir), "--parquet", str(pq_path), "--json"]) == 0
    out = capsys.readouterr().out.strip().splitlines()[-1]
    assert json.loads(out) == {
        "format": "parquet",
        "path": str(pq_path),
        "rows": 8000,
        "truncated": False,
    }
    results = []
    for p in (scenario_dir, csv_path, pq_path):
        assert main(["metrics", str(p), "--json"]) == 0
        results.append(json.loads(capsys.readouterr().out))
    assert results[0] == results[1] == results[2]
    pitch = results[0]["pitch"]
    assert len(pitch["steps"]) == 4 and len(results[0]["yaw"]["steps"]) == 4
    assert set(pitch) >= {"rise_time_s", "settling_time_s", "overshoot_pct", "worst"}
    assert pitch["worst"]["settling_time_s"] >= pitch["settling_time_s"]
    import pyarrow.parquet as pq

    meta = pq.read_schema(pq_path).metadata
    assert json.loads(meta[b"trms_hil.run"])["seed"] == 7


def test_metrics_table_output(scenario_dir: Path, capsys):
    assert main(["metrics", str(scenario_dir)]) == 0
    text = capsys.readouterr().out
    assert "pitch" in text and "yaw" in text and "settling" in text


def test_metrics_cli_exit_codes(tmp_path: Path, capsys):
    assert main(["metrics", str(tmp_path / "missing")]) == 2
    assert "no such run directory" in capsys.readouterr().err
    bad = tmp_path / "bad.csv"
    bad.write_text("t,ref_pitch,pitch,ref_yaw,yaw\n0,0,0,0,zero\n")
    assert main(["metrics", str(bad)]) == 2
    err = capsys.readouterr().err
    assert "line 2 column 'yaw': not a number" in err and err.count("\n") == 1
    short = tmp_path / "short.csv"
    short.write_text("t,pitch\n0,0\n")
    assert main(["metrics", str(short)]) == 2
    assert "missing column" in capsys.readouterr().err
    corrupt = tmp_path / "x" / TELEMETRY_FILE
    corrupt.parent.mkdir()
    corrupt.write_bytes(b"\x00\x01garbage" * 50)
    assert main(["metrics", str(corrupt.parent)]) == 2
    assert "not an Arrow IPC stream" in capsys.readouterr().err
    (tmp_path / "bad.txt").write_text("hello")
    assert main(["metrics", str(tmp_path / "bad.txt")]) == 2
    assert "missing column t_s or t (time) (the file has hello;" in capsys.readouterr().err
    assert main(["export", str(tmp_path / "missing"), "--csv", str(tmp_path / "o.csv")]) == 2


def test_csv_with_export_columns_only_is_enough(tmp_path: Path):
    sig = scenario_run(duration=30.0)
    p = tmp_path / "rig.csv"
    with open(p, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["t", "ref_pitch", "pitch", "ref_yaw", "yaw"])
        for i in range(len(sig["t_s"])):
            w.writerow(
                [
                    repr(float(sig[k][i]))
                    for k in ("t_s", "ref_pitch_rad", "pitch_rad", "ref_yaw_rad", "yaw_rad")
                ]
            )
    m = metrics_from_columns(load_columns(p))
    ref = metrics_from_columns(sig)
    assert m.pitch.settling_time_s == ref.pitch.settling_time_s
    assert np.isnan(m.pitch.steps[0].effort_v2_s)  # no u1 column: effort unknown


def test_export_of_truncated_archive_says_so(scenario_dir: Path, tmp_path: Path, capsys):
    data = (scenario_dir / TELEMETRY_FILE).read_bytes()
    d = tmp_path / "cut"
    d.mkdir()
    (d / TELEMETRY_FILE).write_bytes(data[: len(data) // 2])
    out = tmp_path / "cut.csv"
    assert main(["export", str(d), "--csv", str(out)]) == 0
    assert "truncated" in capsys.readouterr().out
    n = export_csv(read_run(d), tmp_path / "again.csv")
    assert 0 < n < 8000 and n % 100 == 0


def test_paper_key():
    assert paper_key("H∞ MOI") == "moi"
    assert paper_key("mixed_sensitivity") == "mixed_sensitivity"
    assert paper_key("loop-shaping") == "loop_shaping"
    assert paper_key("pid") is None


def test_report_tables_and_figures(tmp_path: Path):
    results = {}
    for name, zeta in (
        ("pid", 0.3),
        ("loop_shaping", 0.5),
        ("mixed_sensitivity", 0.6),
        ("moi", 0.9),
    ):
        d = tmp_path / name
        write_run(d, scenario_run(zeta=zeta, wn=2.0))
        results[name] = read_run(d)
    files = write_report(results, tmp_path / "report", scenario="default")
    assert {p.name for p in files.plots} == {
        "fig16_pitch.png",
        "fig17_yaw.png",
        "fig19_rotor_speeds.png",
        "fig20_pitch_yaw.png",
        "fig21_control_inputs.png",
    }
    for p in files.plots:
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and p.stat().st_size > 10_000
    data = json.loads(files.json.read_text())
    assert data["table5"]["paper"]["moi"]["settling_pitch_s"] == 13.16
    assert data["table5"]["paper"]["ilc"]["overshoot_yaw_pct"] == 17.69
    assert data["table4"]["paper"]["mixed_sensitivity"]["settling_yaw_s"] == 3.6
    ours = data["table5"]["ours"]
    assert list(ours) == ["pid", "loop_shaping", "mixed_sensitivity", "moi"]
    # more damping, less overshoot: the synthetic controllers are ordered
    os_ = [ours[n]["overshoot_pitch_pct"] for n in ours]
    assert os_ == sorted(os_, reverse=True)
    assert ours["moi"]["paper_counterpart"] == "moi" and ours["pid"]["paper_counterpart"] is None
    md = files.markdown.read_text()
    assert "| Settling time θ [s] |" in md and "Proposed H∞ MOI (paper, rig)" in md
    assert "13.16" in md and "19.97" in md and "moi (ours)" in md
    table5 = md[md.index("## Table 5") :]
    row = next(line for line in table5.splitlines() if line.startswith("| Settling time θ"))
    cells = [c.strip() for c in row.strip("|").split("|")]
    assert len(cells) == 1 + 4 + len(PAPER_TABLE5)
    # three significant digits in text, full floats in JSON
    assert cells[4] == fmt_sig(ours["moi"]["settling_pitch_s"])
    assert float(cells[4]) == pytest.approx(ours["moi"]["settling_pitch_s"], rel=5e-3)
    assert ours["moi"]["settling_pitch_s"] == data["controllers"]["moi"]["pitch"]["settling_time_s"]


def test_report_from_controller_results_without_plots(tmp_path: Path):
    r = ControllerResult.from_columns("moi", scenario_run(duration=30.0))
    files = write_report({"moi": r}, tmp_path, plots=False)
    assert files.plots == ()
    data = report_json({"moi": r})
    assert data["controllers"]["moi"]["pitch"]["n_steps"] == 2
    with pytest.raises(ValueError):
        write_report({}, tmp_path)


def test_figures_have_a_zoom_per_step_the_band_and_the_rails(tmp_path: Path):
    """The figure objects: whole run + one zoom panel per step, the ±2 % band (a filled
    band around the reference), each settled step's instant, the ±2.5 V lines."""
    from matplotlib.collections import PolyCollection

    from trms_hil.telemetry.report import U_ZOOM_S, build_figures

    res = [ControllerResult.from_columns(n, scenario_run(zeta=z, wn=2.0))
           for n, z in (("pid", 0.3), ("moi", 0.9))]  # fmt: skip
    figs = build_figures(res, saturation_v=2.5)
    pitch = figs["fig16_pitch.png"]
    top, *zooms = pitch.axes
    assert len(zooms) == 4  # pitch steps at 2, 22, 42, 62 s
    assert top.get_xlim() == pytest.approx((0.0, 79.99))
    # zoom windows: 0.5 s before the step to 80 % of its 10 s window
    assert [z.get_xlim() for z in zooms] == [pytest.approx((t - 0.5, t + 0.8 * 9.99))
                                             for t in (2.0, 22.0, 42.0, 62.0)]  # fmt: skip
    for ax in pitch.axes:
        bands = [c for c in ax.collections if isinstance(c, PolyCollection)]
        assert bands and bands[0].get_label() == "±2 % settling band"
    # the band is 2 % of the 0.2 rad step around the reference: 0.196 .. 0.204 at 5 s
    verts = bands[0].get_paths()[0].vertices
    near = verts[np.abs(verts[:, 0] - 5.0) < 0.006][:, 1]
    assert near.min() == pytest.approx(0.196, abs=1e-9) and near.max() == pytest.approx(0.204)
    settle = res[1].metrics.pitch.steps[0].settling_time_s
    xs = [ln.get_xdata()[0] for ln in zooms[0].lines if ln.get_linestyle() == ":"]
    assert pytest.approx(2.0 + settle) in xs
    u = figs["fig21_control_inputs.png"]
    assert len(u.axes) == 2 * (1 + 4)
    for ax in u.axes:
        levels = sorted(ln.get_ydata()[0] for ln in ax.lines if ln.get_linestyle() == "--")
        assert levels == [-2.5, 2.5]
        assert ax.get_ylim() == pytest.approx((-3.25, 3.25))
    assert u.axes[1].get_xlim() == pytest.approx((1.5, 2.0 + U_ZOOM_S))
    yaw_zooms = u.axes[6:]
    assert [z.get_title() for z in yaw_zooms][:1] == ["yaw step at 12 s"]
    both = figs["fig20_pitch_yaw.png"]
    assert len(both.axes) == 2 * (1 + 4)
