"""Rerun sink: the saved .rrd read back with rerun's own RrdReader (entities, values and the
blueprint as data), and the viewer edges against real loopback sockets: a busy port, a
silent listener, no DISPLAY. The only viewer process started is the web viewer server
(`rerun --serve-web`, no window), and only with no DISPLAY."""

from __future__ import annotations

import socket
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest

from trms_hil.core.errors import ConfigError
from trms_hil.core.types import FailsafeReason, State
from trms_hil.metrics import metrics_from_columns
from trms_hil.telemetry.recorder import Recorder
from trms_hil.telemetry.rerun_sink import (
    DEFAULT_CONNECT_URL,
    GLOBAL_VIEW_UUID,
    RRD_FILE,
    RerunSink,
    ViewerSpec,
    nice_range,
    opt_out_of_analytics,
    parse_viewer,
    plan_viewer,
    rerun_cli_argv,
    speaks_grpc,
    state_label,
)
from trms_hil.telemetry.schema import LOOP_SCHEMA

rr_chunk = pytest.importorskip("rerun.chunk")

DT = 0.01
N = 1000  # 10 s at 100 Hz


def _data_columns(chunk) -> dict[str, list]:
    b = chunk.to_record_batch()
    out = {}
    for name in b.schema.names:
        meta = b.schema.field(name).metadata or {}
        if meta.get(b"rerun:kind") in (b"data", b"index"):
            col = b.column(name)
            if meta.get(b"rerun:kind") == b"index":  # durations/timestamps as int ns
                col = col.cast("int64")
            out[name] = col.to_pylist()
    return out


def _rows(entity: str, path: Path, component: str | None = None) -> tuple[np.ndarray, list]:
    """(time [s], values) of every temporal row of ``entity``, in time order."""
    t, vals = [], []
    for c in rr_chunk.RrdReader(path).stream():
        if c.entity_path != entity or c.is_static:
            continue
        cols = _data_columns(c)
        key = component or next(k for k in cols if k != "time")
        t += cols["time"]
        vals += cols[key]
    order = np.argsort(t, kind="stable")
    return np.asarray(t)[order] * 1e-9, [vals[i] for i in order]


def _static(entity: str, component: str, path: Path) -> list:
    for c in rr_chunk.RrdReader(path).stream():
        if c.entity_path == entity and c.is_static:
            cols = _data_columns(c)
            if component in cols:
                return cols[component][-1]
    raise AssertionError(f"no static {component} on {entity}")


def _signals() -> dict[str, np.ndarray]:
    """10 s: a pitch step 0 -> 0.2 rad at 1 s with a first-order response, a FAILSAFE
    (sensor timeout) from 8 s, one malformed frame at 3.5 s and two at 6.2 s."""
    t = np.arange(N) * DT
    ref = np.where(t >= 1.0 - 1e-9, 0.2, 0.0)
    y = np.where(t >= 1.0 - 1e-9, 0.2 * (1 - np.exp(-(t - 1.0) / 0.3)), 0.0)
    state = np.where(t < 8.0 - 1e-9, int(State.RUNNING), int(State.FAILSAFE))
    reason = np.where(state == int(State.FAILSAFE), int(FailsafeReason.SENSOR_TIMEOUT), 0)
    rx_bad = (t >= 3.5 - 1e-9).astype(int) + 2 * (t >= 6.2 - 1e-9)
    return {
        "t_s": t, "ref_pitch_rad": ref, "pitch_rad": y, "ref_yaw_rad": np.zeros(N),
        "yaw_rad": np.zeros(N), "u1_cmd_v": 20.0 * (ref - y), "u1_v": np.clip(20.0 * (ref - y),
        -2.5, 2.5), "u2_v": np.zeros(N), "u2_cmd_v": np.zeros(N), "state": state,
        "failsafe_reason": reason, "rx_bad": rx_bad, "rx_frames": np.arange(N) + 1,
        "tx_frames": np.arange(N), "period_s": np.full(N, DT), "compute_s": np.full(N, 5e-5),
        "latency_s": np.full(N, 2e-3), "main_rotor_rad_s": 300.0 * y,
    }  # fmt: skip


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict]:
    d = tmp_path_factory.mktemp("rr")
    sig = _signals()
    sink = RerunSink(d, LOOP_SCHEMA, saturation_v=2.5, recording_id="test-run")
    rec = Recorder(LOOP_SCHEMA, [sink], start=False)
    names = list(sig)
    for i in range(N):
        rec.record(LOOP_SCHEMA.make_row(**{k: sig[k][i] for k in names}))
        if (i + 1) % 150 == 0:  # batches that straddle the link intervals
            rec.flush()
    rec.record_event(8.0, "failsafe", "sensor timeout")
    stats = rec.close()
    assert stats.sink_errors == 0, stats.last_sink_error
    return d / RRD_FILE, sig


def test_rrd_holds_the_batches(run):
    path, sig = run
    reader = rr_chunk.RrdReader(path)
    store = reader.recordings()[0]
    assert store.application_id == "trms-hil" and store.recording_id == "test-run"
    t, v = _rows("/pitch", path)
    np.testing.assert_allclose(t, sig["t_s"], atol=1e-9)
    np.testing.assert_allclose([r[1] for r in v], sig["pitch_rad"])
    np.testing.assert_allclose([r[0] for r in v], sig["ref_pitch_rad"])


def test_control_views_draw_the_applied_voltage_last_over_command_and_rails(run):
    path, sig = run
    names = _static("/control/u1", "SeriesLines:names", path)
    assert names == ["+saturation rail", "−saturation rail", "u1 command before saturation",
                     "u1 applied (sent)"]  # fmt: skip
    widths = _static("/control/u1", "SeriesLines:widths", path)
    assert widths[3] > widths[2]  # the applied line is the thick one, drawn on top
    _, v = _rows("/control/u1", path)
    block = np.asarray(v)
    np.testing.assert_allclose(block[:, 0], 2.5)
    np.testing.assert_allclose(block[:, 1], -2.5)
    np.testing.assert_allclose(block[:, 2], sig["u1_cmd_v"])
    np.testing.assert_allclose(block[:, 3], sig["u1_v"])
    assert block[:, 2].max() > 2.5 and block[:, 3].max() == 2.5  # saturation visible


def test_tracking_error_in_percent_of_the_step_with_band_and_marker(run):
    path, sig = run
    t, v = _rows("/tracking/pitch", path)
    block = np.asarray(v, dtype=float)
    before = t < 1.0 - 1e-9
    assert np.all(np.isnan(block[before]))  # no step yet: nothing to be in % of
    after = ~before
    e_pct = 100 * (sig["ref_pitch_rad"] - sig["pitch_rad"]) / 0.2
    np.testing.assert_allclose(block[after, 0], e_pct[after])
    np.testing.assert_allclose(block[after, 1], 2.0)
    np.testing.assert_allclose(block[after, 2], -2.0)
    ts, _ = _rows("/tracking/pitch/steps", path)
    np.testing.assert_allclose(ts, [1.0])
    assert _static("/tracking/pitch/steps", "SeriesPoints:names", path) == ["reference step"]


def test_loop_timing_in_ms_against_the_deadline(run):
    path, _ = run
    assert _static("/timing", "SeriesLines:names", path)[0] == "deadline (one period)"
    _, v = _rows("/timing", path)
    block = np.asarray(v, dtype=float)
    np.testing.assert_allclose(block[:, 0], 10.0)  # deadline = median period, ms
    np.testing.assert_allclose(block[:, 1], 10.0)
    np.testing.assert_allclose(block[:, 2], 2.0)
    np.testing.assert_allclose(block[:, 3], 0.05)


def test_state_timeline_names_the_failsafe_reason(run):
    path, _ = run
    t, v = _rows("/state", path)
    assert [x[0] for x in v] == ["RUNNING", "FAILSAFE: SENSOR_TIMEOUT"]  # changes only
    np.testing.assert_allclose(t, [0.0, 8.0])
    values = _static("/state", "StateConfiguration:values", path)
    assert "FAILSAFE: LINK_ERROR" in values and "DISARMED" in values
    assert state_label(3, 6) == "FAILSAFE: LINK_ERROR" and state_label(1, 0) == "ARMED"


def test_link_errors_per_second_on_their_own_scale(run):
    path, _ = run
    t, v = _rows("/link/errors", path)
    np.testing.assert_allclose(t, np.arange(1, 11))  # one row per second of loop time
    rx_bad = [r[0] for r in v]
    assert rx_bad == [0, 0, 0, 1, 0, 0, 2, 0, 0, 0]  # 1 in [3, 4) s, 2 in [6, 7) s
    _, f = _rows("/link/frames", path)
    np.testing.assert_allclose([r[0] for r in f][1:], 100.0)  # rx frames per second


def test_table5_text_at_the_end_equals_the_metrics(run):
    path, sig = run
    text = _static("/table5", "TextDocument:text", path)[0]
    assert "Table 5 of this run" in text and "settling [s]" in text
    # the step's window (1 s to the end) holds the failsafe: excluded, with the reason
    m = metrics_from_columns(sig)
    (e,) = m.pitch.excluded
    assert e.reason == "FAILSAFE (SENSOR_TIMEOUT) from 8.00 s"
    assert f"excluded: pitch step at 1.00 s (0 → 0.2 rad): {e.reason}" in text
    # and the numbers of a measured step are the metrics' own (3 significant digits)
    ok = {k: v[: 700] for k, v in sig.items()}
    ok["state"] = np.full(700, int(State.RUNNING))
    from trms_hil.metrics import fmt_sig

    (s,) = metrics_from_columns(ok).pitch.steps
    sink = RerunSink(path.parent / "again", LOOP_SCHEMA)
    sink.write_batch(LOOP_SCHEMA.rows_to_columns(
        [LOOP_SCHEMA.make_row(**{k: ok[k][i] for k in ok}) for i in range(700)]))  # fmt: skip
    text2 = sink.table5_text()
    sink.close()
    assert f"{fmt_sig(s.settling_time_s)} ({fmt_sig(s.settling_time_s)})" in text2
    assert f"{fmt_sig(s.rise_time_s)} ({fmt_sig(s.rise_time_s)})" in text2
    assert _static("/table5", "TextDocument:media_type", path) == ["text/markdown"]


def test_events_are_a_text_log(run):
    path, _ = run
    _, v = _rows("/events", path, "TextLog:text")
    assert v == [["[failsafe] sensor timeout"]]
    _, lv = _rows("/events", path, "TextLog:level")
    assert lv == [["WARN"]]


def _blueprints(path: Path) -> tuple[dict, dict]:
    """(the blueprint sent at the start, the one sent at the end with fitted axes)."""
    reader = rr_chunk.RrdReader(path)
    stores = []
    for bp in reader.blueprints():
        out: dict[str, dict[str, list]] = {}
        for c in reader.stream(store=bp):
            out.setdefault(c.entity_path, {}).update(_data_columns(c))
        stores.append(out)
    assert len(stores) == 2
    first, last = sorted(stores, key=lambda b: "ScalarAxis:range" in _views(b)["/rotors"])
    return first, last


def _views(bp: dict) -> dict[str, dict]:
    views = {}
    for path, comps in bp.items():
        if "ViewBlueprint:space_origin" in comps:
            props = {k: v for p, c in bp.items() if p.startswith(path + "/") for k, v in c.items()}
            views[comps["ViewBlueprint:space_origin"][0][0]] = {
                "class": comps["ViewBlueprint:class_identifier"][0][0],
                "name": comps["ViewBlueprint:display_name"][0][0],
                **props,
            }
    return views


def test_blueprint_shows_the_whole_run_linked_in_time(run):
    path, _ = run
    bp, _ = _blueprints(path)
    views = _views(bp)
    plots = {o: v for o, v in views.items() if v["class"] == "TimeSeries"}
    assert {"/pitch", "/yaw", "/tracking/pitch", "/tracking/yaw", "/control/u1", "/control/u2",
            "/rotors", "/timing", "/link/errors", "/link/frames", "/rates",
            "/ndi"} <= set(plots)  # fmt: skip
    # (as stored: LinkAxis 2 = LinkToGlobal; a null boundary = infinite)
    whole = [[{"timeline": "time", "range": {"start": None, "end": None}}]]
    for origin, v in plots.items():
        assert v["TimeAxis:link"] == [[2]], origin
        assert v["VisibleTimeRanges:ranges"] == whole, origin
        assert v["PlotLegend:visible"] == [[False]], origin  # the titles name the colours
    # the global view's range (the one linked plots share) is the whole recording
    glob = bp[f"/view/{GLOBAL_VIEW_UUID}/TimeAxis"]["TimeAxis:view_range"]
    assert glob == [[{"start": None, "end": None}]]
    assert views["/state"]["class"] == "StateTimeline"
    assert views["/state"]["TimeAxis:link"] == [[2]]
    assert views["/table5"]["class"] == "TextDocument"
    assert views["/events"]["class"] == "TextLog"
    assert np.ravel(plots["/control/u1"]["ScalarAxis:range"]).tolist() == [-4.0, 4.0]  # ±1.6·2.5
    assert np.ravel(plots["/tracking/pitch"]["ScalarAxis:range"]).tolist() == [-12.0, 12.0]
    assert "±2.5 V rails (red)" in plots["/control/u1"]["name"]
    assert plots["/timing"]["name"].startswith("Loop timing [ms]")


def test_blueprint_sent_at_the_end_fits_the_data_axes(run):
    path, _ = run
    fitted = _views(_blueprints(path)[1])
    # main rotor 0 .. 60 rad/s: 0 .. 110 (labels 0 and 100, not a lone "0")
    def rng(o: str) -> list[float]:
        return np.ravel(fitted[o]["ScalarAxis:range"]).tolist()

    assert rng("/rotors") == [0.0, 110.0]
    assert rng("/timing") == pytest.approx([0.0, 11.0])
    assert rng("/link/errors") == pytest.approx([0.0, 2.1])
    assert "ScalarAxis:range" not in fitted["/pitch"]  # the viewer's own fit labels well


@pytest.mark.parametrize(
    ("lo", "hi", "expected"),
    [(-66.6, 66.2, (-110.0, 110.0)), (0.0, 10.0, (0.0, 11.0)), (0.0, 30.5, (0.0, 110.0)),
     (0.0, 0.21, (0.0, 0.31)), (-0.6, 0.3, (-1.1, 1.1)), (0.0, 0.0, (-1.0, 1.0))],
)  # fmt: skip
def test_nice_range(lo, hi, expected):
    got = nice_range(lo, hi)
    assert got == pytest.approx(expected)
    assert nice_range(float("nan"), 1.0) is None


# ----------------------------------------------------------------------------- viewer
def test_parse_viewer():
    assert parse_viewer(None) is None and parse_viewer("none") is None
    assert parse_viewer("spawn") == ViewerSpec("spawn")
    assert parse_viewer(["web"]).mode == "web"
    assert parse_viewer("connect").url == DEFAULT_CONNECT_URL
    url = "rerun+http://127.0.0.1:9999/proxy"
    assert parse_viewer(["connect", url]).url == url
    assert parse_viewer(url) == ViewerSpec("connect", url=url)
    with pytest.raises(ConfigError, match="unknown mode"):
        parse_viewer("browser")
    with pytest.raises(ConfigError, match="must start with"):
        parse_viewer(["connect", "http://example.org"])
    with pytest.raises(ConfigError, match="takes no argument"):
        parse_viewer(["spawn", "x"])
    with pytest.raises(ConfigError, match="no valid port"):
        parse_viewer(["connect", "rerun+http://127.0.0.1:99999/proxy"])


def test_viewer_subprocesses_bind_loopback_only():
    for mode in ("spawn", "web"):
        argv = rerun_cli_argv(ViewerSpec(mode), "rerun+http://127.0.0.1:9876/proxy")
        assert argv[argv.index("--bind") + 1] == "127.0.0.1"
    web = rerun_cli_argv(ViewerSpec("web", web_port=9191), "rerun+http://127.0.0.1:9876/proxy")
    assert "--serve-web" in web and web[web.index("--web-viewer-port") + 1] == "9191"
    assert web[-1] == "rerun+http://127.0.0.1:9876/proxy"


def test_viewer_binary_is_the_real_executable_not_the_launcher():
    from trms_hil.telemetry.rerun_sink import rerun_executable

    exe = Path(rerun_executable())
    assert exe.exists() and exe.read_bytes()[:4] == b"\x7fELF"  # not the Python shim


def test_plan_spawn_decisions():
    """The decisions, with injected probes (no window can open here)."""
    busy = lambda p: p != 9876  # noqa: E731 - 9876 held
    plan = plan_viewer(ViewerSpec("spawn"), display=True, is_free=busy,
                       is_viewer=lambda h, p: False, pick_port=lambda: 40000)  # fmt: skip
    assert plan.action == "spawn" and plan.grpc_port == 40000
    assert "held by another program" in plan.notes[0]
    plan = plan_viewer(ViewerSpec("spawn"), display=True, is_free=busy,
                       is_viewer=lambda h, p: True, pick_port=lambda: 40000)  # fmt: skip
    assert plan.action == "connect" and plan.url == "rerun+http://127.0.0.1:9876/proxy"
    plan = plan_viewer(ViewerSpec("spawn"), display=False, is_free=lambda p: True,
                       is_viewer=lambda h, p: False, pick_port=lambda: 40000)  # fmt: skip
    assert plan.action == "web" and plan.notes[0].startswith("no DISPLAY")
    assert plan.web_url == "http://127.0.0.1:9090/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A9876%2Fproxy"
    plan = plan_viewer(ViewerSpec("web"), is_free=lambda p: p not in (9876, 9090),
                       is_viewer=lambda h, p: False, pick_port=iter([41000, 42000]).__next__)  # fmt: skip
    assert (plan.grpc_port, plan.web_port) == (41000, 42000) and len(plan.notes) == 2


@pytest.fixture()
def silent_port():
    """A real listener on 127.0.0.1 that accepts and never answers (not a viewer)."""
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    s.listen(8)
    yield s.getsockname()[1]
    s.close()


def test_speaks_grpc_tells_a_rerun_server_from_a_silent_port(silent_port):
    import rerun as rr

    t0 = time.monotonic()
    assert speaks_grpc("127.0.0.1", silent_port, timeout_s=0.3) is False
    assert time.monotonic() - t0 < 2.0
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        closed = probe.getsockname()[1]
    assert speaks_grpc("127.0.0.1", closed, timeout_s=0.3) is False
    # a real Rerun gRPC server (in process, no viewer) answers the HTTP/2 preface
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    rec = rr.RecordingStream("probe-test")
    rec.set_sinks(rr.GrpcServerSink(bind_ip="127.0.0.1", port=port))
    try:
        deadline = time.monotonic() + 5
        while not speaks_grpc("127.0.0.1", port, 0.5) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert speaks_grpc("127.0.0.1", port, 0.5) is True
    finally:
        rec.disconnect()


def test_connect_to_a_busy_silent_port_never_hangs_and_keeps_the_rrd(tmp_path, silent_port):
    notes: list[str] = []
    t0 = time.monotonic()
    spec = ViewerSpec("connect", url=f"rerun+http://127.0.0.1:{silent_port}/proxy")
    sink = RerunSink(tmp_path, LOOP_SCHEMA, viewer=spec, notify=notes.append)
    sink.write_batch(LOOP_SCHEMA.rows_to_columns(
        [LOOP_SCHEMA.make_row(t_s=i * DT, pitch_rad=0.5, state=2) for i in range(40)]))  # fmt: skip
    sink.close()
    assert time.monotonic() - t0 < 10.0  # the unprobed SDK waited forever here
    assert sink.viewer_plan.action == "none"
    assert notes and "no Rerun viewer answers" in notes[0] and notes[0].count("\n") == 0
    t, _ = _rows("/pitch", tmp_path / RRD_FILE)
    assert len(t) == 40


def test_spawn_without_display_falls_back_to_the_web_viewer(tmp_path, silent_port, monkeypatch):
    """No DISPLAY and the gRPC port held: the web viewer on a free port, its URL said
    once; analytics opted out in a private config; the viewer stops with the run."""
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    monkeypatch.setenv("XDG_CONFIG_HOME", str(tmp_path / "config"))
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        web_port = probe.getsockname()[1]
    notes: list[str] = []
    spec = ViewerSpec("spawn", grpc_port=silent_port, web_port=web_port)
    sink = RerunSink(tmp_path / "run", LOOP_SCHEMA, viewer=spec, notify=notes.append)
    try:
        assert sink.viewer_plan.action == "web" and sink.viewer_plan.grpc_port != silent_port
        assert notes[0].startswith("no DISPLAY") and "held by another program" in notes[1]
        url_notes = [n for n in notes if n.startswith("Rerun web viewer at http://127.0.0.1:")]
        assert url_notes and sink.web_url in url_notes[0]
        with urllib.request.urlopen(f"http://127.0.0.1:{web_port}/", timeout=5) as resp:
            assert resp.status == 200
        cfg = (tmp_path / "config" / "rerun" / "analytics.json").read_text()
        assert '"analytics_enabled":false' in cfg.replace(" ", "")
        assert opt_out_of_analytics() is False  # already off: not run again
        rep = sink.viewer_report()  # what summary.json says of the viewer
        assert (rep["asked"], rep["mode"], rep["web_url"], rep["error"]) == ("spawn", "web",
                                                                            sink.web_url, None)  # fmt: skip
        assert rep["notes"] == notes and any("held by another program" in n for n in rep["notes"])
    finally:
        sink.close()
    assert sink.viewer_process is not None and sink.viewer_process.poll() is not None
    assert "recording with `rerun" in notes[-1]


def test_open_recorder_passes_the_period_and_reports_the_viewer(tmp_path, silent_port):
    """The loop's nominal period reaches the Rerun sink (the timing view's deadline, not a
    median guessed from the first batch), and the viewer's outcome reaches the recorder's
    final stats, which the service writes into summary.json (counters.telemetry.viewer)."""
    from trms_hil.telemetry.session import open_recorder

    rec = open_recorder(tmp_path / "run", rerun=True, start=False, period_s=0.004,
                        viewer=ViewerSpec("connect", url=f"rerun+http://127.0.0.1:{silent_port}/proxy"))  # fmt: skip
    sink = next(s for s in rec._sinks if isinstance(s, RerunSink))
    assert sink.period_s == 0.004
    for i in range(20):
        rec.record(LOOP_SCHEMA.make_row(t_s=i * DT, period_s=0.01, state=2))
    stats = rec.close()
    assert sink.period_s == 0.004  # the measured 10 ms did not replace it
    v = stats.to_json()["viewer"]
    assert v["asked"] == "connect" and v["mode"] == "none"
    assert v["error"] and "no Rerun viewer answers" in v["notes"][0]
    none = open_recorder(tmp_path / "run2", rerun=True, start=False)
    assert none.close().viewer is None  # no viewer asked: nothing said
