"""Honest Table 5: RUNNING windows only, excluded steps with reasons, the settled rule,
user files (column map, units, delimiters, one axis, truncation) and one rounding."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from telemetry_helpers import scenario_run, second_order_step

from trms_hil.cli import main
from trms_hil.core.types import FailsafeReason, State
from trms_hil.metrics import (
    MetricsParams,
    compute_metrics,
    fmt_sig,
    format_steps,
    format_table,
    metrics_from_columns,
    metrics_from_run,
)
from trms_hil.telemetry.archive import TELEMETRY_FILE, read_run

DT = 0.01


def _with_state(sig: dict, failsafe_at_s: float | None = None, running_from_s: float = 0.0):
    t = sig["t_s"]
    state = np.full(len(t), int(State.RUNNING), dtype=np.int8)
    reason = np.zeros(len(t), dtype=np.int8)
    state[t < running_from_s] = int(State.ARMED)
    if failsafe_at_s is not None:
        state[t >= failsafe_at_s] = int(State.FAILSAFE)
        reason[t >= failsafe_at_s] = int(FailsafeReason.SENSOR_TIMEOUT)
    return {**sig, "state": state, "failsafe_reason": reason}


def test_failsafe_windows_are_excluded_with_the_reason():
    sig = _with_state(scenario_run(), failsafe_at_s=45.3)
    m = metrics_from_columns(sig)
    # pitch steps at 2, 22 measured; 42 (window 42-52 s holds the failsafe) and 62 excluded
    assert [s.t_start_s for s in m.pitch.steps] == pytest.approx([2.0, 22.0])
    assert [e.t_start_s for e in m.pitch.excluded] == pytest.approx([42.0, 62.0])
    assert m.pitch.excluded[0].reason == "FAILSAFE (SENSOR_TIMEOUT) from 45.30 s"
    # the reason names the start of the episode, not the window's first sample
    assert m.pitch.excluded[1].reason == "FAILSAFE (SENSOR_TIMEOUT) from 45.30 s"
    assert [s.t_start_s for s in m.yaw.steps] == pytest.approx([12.0, 32.0])
    # the means are over the measured steps only: equal to a run cut at 42 s
    clean = metrics_from_columns(scenario_run())
    assert m.pitch.settling_time_s == pytest.approx(clean.pitch.settling_time_s)
    out = m.to_json()
    json.dumps(out, allow_nan=False)
    assert out["pitch"]["n_excluded"] == 2 and out["pitch"]["n_steps"] == 2
    assert out["pitch"]["excluded"][0]["reason"].startswith("FAILSAFE (SENSOR_TIMEOUT)")
    text = format_table(m)
    assert "2 of 4" in text
    assert "excluded: pitch step at 42.00 s (0 → -0.2 rad): FAILSAFE (SENSOR_TIMEOUT)" in text


def test_a_step_before_running_is_excluded():
    sig = _with_state(scenario_run(duration=30.0), running_from_s=5.0)
    m = metrics_from_columns(sig)
    (e,) = m.pitch.excluded
    assert e.t_start_s == pytest.approx(2.0) and e.reason == "ARMED from 0.00 s"
    assert [s.t_start_s for s in m.pitch.steps] == pytest.approx([22.0])


def test_a_run_that_stopped_early_loses_its_last_window():
    sig = {k: v[v.size * 0 : int(45.3 / DT)] for k, v in scenario_run().items()}
    m = metrics_from_columns(sig, end_s=80.0)
    (e,) = m.pitch.excluded
    assert e.t_start_s == pytest.approx(42.0)
    assert e.reason == "recording ends at 45.29 s, before the run's end at 80 s"
    assert len(m.pitch.steps) == 2 and len(m.yaw.steps) == 2
    # a window that reaches the end (within one sample period) is complete
    full = metrics_from_columns(scenario_run(), end_s=80.0)
    assert len(full.pitch.steps) == 4 and not full.pitch.excluded


def test_truncated_archive_excludes_the_cut_window(scenario_dir: Path, tmp_path: Path, capsys):
    data = (scenario_dir / TELEMETRY_FILE).read_bytes()
    d = tmp_path / "cut"
    d.mkdir()
    (d / TELEMETRY_FILE).write_bytes(data[: int(len(data) * 0.6)])
    run = read_run(d)
    assert run.truncated
    m = metrics_from_run(run)
    cut = [e for a in ("pitch", "yaw") for e in m.axis(a).excluded]
    assert len(cut) == 1 and cut[0].reason.startswith("recording cut at")
    assert m.notes and "truncated" in m.notes[0]
    # the command prints what the file holds and exits 1 with one line
    assert main(["metrics", str(d), "--json"]) == 1
    cap = capsys.readouterr()
    assert json.loads(cap.out)["truncated"] is True
    assert cap.err.count("\n") == 1 and "file truncated" in cap.err


def _band_entry_run(enter_s: float, window_s: float = 10.0):
    """One pitch step at 1 s to 0.2 rad whose response sits at 95 % until ``enter_s``
    after the step, then exactly on the reference (a band entry at a known sample)."""
    n_pre, n_win = int(1.0 / DT), int(round(window_s / DT))
    t = np.arange(n_pre + n_win) * DT
    ref = np.where(np.arange(len(t)) >= n_pre, 0.2, 0.0)
    y = np.zeros(len(t))
    k = np.arange(n_win)
    y[n_pre:] = np.where(k * DT < enter_s - 1e-9, 0.19, 0.2)
    zero = np.zeros(len(t))
    return compute_metrics(t, ref, y, zero, zero).pitch


def test_settled_rule_needs_the_whole_tail_inside_the_band():
    """10 s window, tail = last 10 % = 1 s: entering the band at 8.9 s counts, at 9.92 s
    (what step_info would call settled: the last sample is inside) does not."""
    ok = _band_entry_run(8.9)
    (s,) = ok.steps
    assert s.settled and s.settling_time_s == pytest.approx(8.9)
    late = _band_entry_run(9.92)
    (s,) = late.steps
    assert not s.settled and math.isnan(s.settling_time_s)
    assert late.n_unsettled == 1 and math.isnan(late.worst()["settling_time_s"])
    out = compute_metrics(*_single(9.92)).to_json()["pitch"]
    assert out["settling_time_s"] is None and out["steps"][0]["settled"] is False
    assert out["worst"]["settling_time_s"] is None
    text = format_table(compute_metrics(*_single(9.92)))
    assert "— (not settled)" in text and "not settled: pitch step at 1.00 s" in text


def _single(enter_s: float):
    n_pre, n_win = 100, 1000
    t = np.arange(n_pre + n_win) * DT
    ref = np.where(np.arange(len(t)) >= n_pre, 0.2, 0.0)
    y = np.where(np.arange(len(t)) >= n_pre, 0.19, 0.0)
    y[n_pre + int(round(enter_s / DT)) :] = 0.2
    zero = np.zeros(len(t))
    return t, ref, y, zero, zero


def test_mean_excludes_unsettled_steps_and_worst_says_not_settled():
    T = np.arange(0, 10.0, DT)
    fast = second_order_step(T, 0.7, 3.0)
    slow = second_order_step(np.arange(0, 15.0, DT), 1.0, 0.3)  # far from settled at 15 s
    t = np.arange(0, 30.0, DT)
    ref = np.zeros(len(t))
    y = np.zeros(len(t))
    ref[(t >= 5) & (t < 15)] = 0.2
    y[(t >= 5 - 1e-9) & (t < 15 - 1e-9)] = 0.2 * fast
    y[t >= 15 - 1e-9] = 0.2 - 0.2 * slow[: int((t >= 15 - 1e-9).sum())]
    zero = np.zeros(len(t))
    m = compute_metrics(t, ref, y, zero, zero).pitch
    assert [s.settled for s in m.steps] == [True, False]
    assert m.settling_time_s == m.steps[0].settling_time_s
    assert m.n_unsettled == 1


def test_evaluate_signature_still_positional():
    """trms_hil.design.evaluate calls compute_metrics(t, rp, p, ry, y, u1, u2)."""
    sig = scenario_run(duration=30.0)
    m = compute_metrics(*(sig[k] for k in ("t_s", "ref_pitch_rad", "pitch_rad", "ref_yaw_rad",
                                           "yaw_rad", "u1_v", "u2_v")))  # fmt: skip
    assert len(m.pitch.steps) == 2 and m.pitch.excluded == ()


@pytest.mark.parametrize(
    ("value", "text"),
    [
        (0.8699999999999999, "0.870"),
        (13.164, "13.2"),
        (2.0, "2.00"),
        (0.0, "0"),
        (-0.2, "-0.200"),
        (1234.5, "1234"),
        (123.45, "123"),
        (0.0123456, "0.0123"),
        (-1.5625e-05, "-1.56e-05"),
        (9.9951, "10.0"),
        (0.99951, "1.00"),
        (float("nan"), "—"),
        (None, "—"),
    ],
)
def test_fmt_sig(value, text):
    assert fmt_sig(value) == text


def test_every_table_has_one_column_order(scenario_dir: Path, tmp_path: Path, capsys):
    """settling, rise, overshoot: the demo/metrics table, the step table, the report."""
    m = metrics_from_run(read_run(scenario_dir))
    for text in (format_table(m, source="simulation"), format_steps(m)):
        head = text.splitlines()[1] if text.startswith("Table") else text.splitlines()[0]
        assert head.index("settling") < head.index("rise") < head.index("overshoot")
    from trms_hil.telemetry.report import report_markdown

    md = report_markdown({"moi": read_run(scenario_dir)})
    t5 = md[md.index("## Table 5") :]
    rows = [ln.split("|")[1].strip() for ln in t5.splitlines() if ln.startswith("| ")]
    rows = [r for r in rows if r]
    assert [r.split()[0] for r in rows] == ["Settling", "Settling", "Rise", "Rise", "Overshoot",
                                            "Overshoot"]  # fmt: skip
    assert "0.8699999" not in md and "00000000" not in md
    assert main(["metrics", str(scenario_dir)]) == 0
    out = capsys.readouterr().out
    assert out.splitlines()[1].split()[:4] == ["axis", "steps", "settling", "[s]"]


def test_demo_table_marks_simulation_and_puts_the_rig_figures_apart():
    m = metrics_from_columns(scenario_run())
    text = format_table(m, source="simulation")
    i4 = text.index("simulation (Table 4), comparable with this run")
    i5 = text.index("on its rig (Table 5), apart")
    assert i4 < i5 and "not comparable with a simulated run" in text[i5:]
    assert "13.16" in text[i5:] and "13.16" not in text[:i5]
    assert "2.5" in text[i4:i5]


# ----------------------------------------------------------------------------- user files
def _write_user_csv(path: Path, sig: dict, *, delim=",", time_scale=1.0, deg=False,
                    header=("time", "theta_ref", "theta", "phi_ref", "phi"),
                    decimal_comma=False, cut=False) -> None:  # fmt: skip
    keys = ("t_s", "ref_pitch_rad", "pitch_rad", "ref_yaw_rad", "yaw_rad")[: len(header) or 5]
    scale = [time_scale] + [180 / math.pi if deg else 1.0] * 4
    lines = ["# exported by the rig PC", delim.join(header)] if header else []
    for i in range(len(sig["t_s"])):
        cells = [repr(float(sig[k][i]) * s) for k, s in zip(keys, scale, strict=False)]
        if decimal_comma:
            cells = [c.replace(".", ",") for c in cells]
        lines.append(delim.join(cells))
    text = "\n".join(lines) + "\n"
    if cut:
        text = text[: text.rindex(delim)]  # last line cut inside its last field separator
    path.write_text(text)


COLS = "t=time,ref_pitch=theta_ref,pitch=theta,ref_yaw=phi_ref,yaw=phi"


@pytest.fixture(scope="module")
def short_sig():
    return scenario_run(duration=30.0)


@pytest.fixture(scope="module")
def short_ref(short_sig):
    return metrics_from_columns(short_sig).to_json()


def _metrics_json(capsys, *argv) -> tuple[int, dict, str]:
    code = main(["metrics", *argv, "--json"])
    cap = capsys.readouterr()
    return code, (json.loads(cap.out) if cap.out.strip() else {}), cap.err


@pytest.mark.parametrize(
    ("delim", "unit", "scale", "deg", "comma"),
    [(";", "ms", 1e3, False, True), ("\t", "us", 1e6, False, False), (" ", "s", 1.0, True, False)],
)
def test_user_csv_with_column_map_units_and_delimiters(
    tmp_path, capsys, short_sig, short_ref, delim, unit, scale, deg, comma
):
    p = tmp_path / "rig.csv"
    _write_user_csv(p, short_sig, delim=delim, time_scale=scale, deg=deg, decimal_comma=comma)
    argv = [str(p), "--columns", COLS, "--time-unit", unit] + (["--angle-unit", "deg"] if deg else [])
    code, out, err = _metrics_json(capsys, *argv)
    assert code == 0, err
    for axis in ("pitch", "yaw"):
        for key in ("settling_time_s", "rise_time_s", "overshoot_pct"):
            assert out[axis][key] == pytest.approx(short_ref[axis][key], rel=1e-9)


def test_times_in_ms_read_as_seconds_get_a_warning(tmp_path, capsys, short_sig):
    p = tmp_path / "rig.csv"
    _write_user_csv(p, short_sig, time_scale=1e3)
    _code, _out, err = _metrics_json(capsys, str(p), "--columns", COLS)
    assert "median sample interval 10 s: are the times in ms or us?" in err


def test_single_axis_file(tmp_path, capsys, short_sig, short_ref):
    p = tmp_path / "pitch_only.csv"
    _write_user_csv(p, short_sig, header=("t", "ref_pitch", "pitch"))
    code, out, err = _metrics_json(capsys, str(p))
    assert code == 0, err
    assert out["pitch"]["settling_time_s"] == pytest.approx(short_ref["pitch"]["settling_time_s"])
    assert out["yaw"]["in_data"] is False and out["yaw"]["n_steps"] == 0
    assert main(["metrics", str(p)]) == 0
    assert "not in the data" in capsys.readouterr().out


def test_headerless_file_by_column_index(tmp_path, capsys, short_sig, short_ref):
    p = tmp_path / "raw.dat"
    _write_user_csv(p, short_sig, header=())
    code, out, err = _metrics_json(capsys, str(p), "--columns", "t=0,ref_pitch=1,pitch=2")
    assert code == 0, err
    assert out["pitch"]["rise_time_s"] == pytest.approx(short_ref["pitch"]["rise_time_s"])


def test_truncated_csv_exits_1_with_the_complete_rows(tmp_path, capsys, short_sig):
    p = tmp_path / "cut.csv"
    _write_user_csv(p, short_sig, header=("t", "ref_pitch", "pitch", "ref_yaw", "yaw"), cut=True)
    code, out, err = _metrics_json(capsys, str(p))
    assert code == 1 and out["truncated"] is True
    assert "line 3002 cut short (file truncated): dropped" in err
    assert err.strip().splitlines()[-1].startswith("trms-hil: file truncated")
    # the last window (pitch step at 22 s, to the end) is excluded: its end was not recorded
    (e,) = out["pitch"]["excluded"]
    assert e["t_start_s"] == pytest.approx(22.0)
    assert e["reason"] == "recording cut at 29.98 s (file truncated)"
    assert out["pitch"]["n_steps"] == 1 and out["yaw"]["n_steps"] == 1


def test_no_step_exits_1_with_a_reason(tmp_path, capsys):
    p = tmp_path / "flat.csv"
    p.write_text("t,ref_pitch,pitch\n" + "".join(f"{i * DT},0,0\n" for i in range(100)))
    code, _out, err = _metrics_json(capsys, str(p))
    assert code == 1 and err.count("\n") == 1
    assert "no step found: no reference changes by more than 0.001 rad" in err
    armed = tmp_path / "armed.csv"
    armed.write_text(
        "t,ref_pitch,pitch,state\n"
        + "".join(f"{i * DT},{0.2 * (i >= 50)},0,1\n" for i in range(500))
    )
    code, _out, err = _metrics_json(capsys, str(armed))
    assert code == 1 and err.count("\n") == 1
    assert "no step measured: 1 found, all excluded (first: ARMED from 0.00 s)" in err


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--columns", "t=time,angle=theta"], "unknown signal 'angle'"),
        (["--columns", "t=nope"], "--columns t=nope: no column 'nope'"),
        (["--columns", "t"], "'t' is not SIGNAL=COLUMN"),
        (["--band", "nan"], "settling_band must be in (0, 1)"),
        (["--min-step", "-1"], "min_step must be > 0"),
    ],
)
def test_bad_options_one_line_exit_2(tmp_path, capsys, short_sig, argv, message):
    p = tmp_path / "rig.csv"
    _write_user_csv(p, short_sig)
    assert main(["metrics", str(p), *argv]) == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1 and "Traceback" not in err


def test_text_options_refused_on_an_archive(scenario_dir, capsys):
    assert main(["metrics", str(scenario_dir), "--time-unit", "ms"]) == 2
    assert "--time-unit applies to text tables" in capsys.readouterr().err


def test_params_validation():
    with pytest.raises(ValueError, match="min_step"):
        MetricsParams(min_step=float("nan"))
