"""Rerun sink: the saved .rrd read back with rerun's own RrdReader; never a viewer."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from trms_hil.core.errors import ConfigError
from trms_hil.telemetry.recorder import Recorder
from trms_hil.telemetry.rerun_sink import (
    DEFAULT_CONNECT_URL,
    RRD_FILE,
    RerunSink,
    ViewerSpec,
    parse_viewer,
    rerun_cli_argv,
)
from trms_hil.telemetry.schema import LOOP_SCHEMA

rr_chunk = pytest.importorskip("rerun.chunk")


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


@pytest.fixture(scope="module")
def rrd(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("rr")
    sink = RerunSink(d, LOOP_SCHEMA, saturation_v=2.5, recording_id="test-run")
    rec = Recorder(LOOP_SCHEMA, [sink], start=False)
    for b in range(3):
        for i in range(50):
            k = 50 * b + i
            rec.record(
                LOOP_SCHEMA.make_row(
                    t_s=k * 0.01,
                    ref_pitch_rad=0.2,
                    pitch_rad=0.001 * k,
                    u1_v=1.0,
                    u2_v=-0.5,
                    state=2,
                )
            )
        rec.flush()
    rec.record_event(0.3, "failsafe", "sensor timeout")
    stats = rec.close()
    assert stats.sink_errors == 0, stats.last_sink_error
    return d / RRD_FILE


def test_rrd_holds_the_batches(rrd: Path):
    reader = rr_chunk.RrdReader(rrd)
    (store,) = reader.recordings()
    assert store.application_id == "trms-hil" and store.recording_id == "test-run"
    pitch = [c for c in reader.stream() if c.entity_path == "/pitch" and not c.is_static]
    assert sum(c.num_rows for c in pitch) == 150
    t, ref, meas = [], [], []
    for c in pitch:
        cols = _data_columns(c)
        t += cols["time"]
        for pair in cols["Scalars:scalars"]:
            ref.append(pair[0])
            meas.append(pair[1])
    order = np.argsort(t)
    np.testing.assert_allclose(np.array(t)[order], np.arange(150) * 1e7)  # ns
    np.testing.assert_allclose(np.array(ref), 0.2)
    np.testing.assert_allclose(np.array(meas)[order], 0.001 * np.arange(150))


def test_control_entity_carries_saturation_limits(rrd: Path):
    reader = rr_chunk.RrdReader(rrd)
    chunks = [c for c in reader.stream() if c.entity_path == "/control"]
    static = [c for c in chunks if c.is_static]
    names = _data_columns(static[0])["SeriesLines:names"][0]
    assert names == [
        "u1 sent",
        "u2 sent",
        "u1 before saturation",
        "u2 before saturation",
        "+saturation",
        "-saturation",
    ]
    rows = [r for c in chunks if not c.is_static for r in _data_columns(c)["Scalars:scalars"]]
    assert len(rows) == 150
    assert all(r[0] == 1.0 and r[1] == -0.5 and r[4] == 2.5 and r[5] == -2.5 for r in rows)


def test_events_are_a_text_log(rrd: Path):
    reader = rr_chunk.RrdReader(rrd)
    (ev,) = [c for c in reader.stream() if c.entity_path == "/events"]
    cols = _data_columns(ev)
    assert cols["TextLog:text"] == [["[failsafe] sensor timeout"]]
    assert cols["TextLog:level"] == [["WARN"]]


def test_default_blueprint_is_saved_in_the_rrd(rrd: Path):
    reader = rr_chunk.RrdReader(rrd)
    (bp,) = reader.blueprints()
    views = {}
    for c in reader.stream(store=bp):
        cols = _data_columns(c)
        if "ViewBlueprint:space_origin" in cols:
            views[cols["ViewBlueprint:space_origin"][0][0]] = (
                cols["ViewBlueprint:class_identifier"][0][0],
                cols["ViewBlueprint:display_name"][0][0],
            )
    assert views["/pitch"] == ("TimeSeries", "Pitch θ and reference [rad]")
    assert views["/yaw"] == ("TimeSeries", "Yaw φ and reference [rad]")
    assert views["/control"][1].startswith("Control inputs u1, u2 with saturation limits")
    assert views["/rotors"][0] == "TimeSeries"
    assert views["/timing"][1].startswith("Loop period")
    assert views["/state"][0] == "TimeSeries"
    assert views["/events"][0] == "TextLog"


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


@pytest.mark.slow
def test_unreachable_viewer_does_not_hang_or_lose_the_rrd(tmp_path: Path):
    """connect to a closed loopback port: close is bounded and the .rrd is complete."""
    spec = ViewerSpec("connect", url="rerun+http://127.0.0.1:1/proxy")
    sink = RerunSink(tmp_path, LOOP_SCHEMA, viewer=spec)
    sink.close_timeout_s = 0.5
    sink.write_batch(
        LOOP_SCHEMA.rows_to_columns(
            [LOOP_SCHEMA.make_row(t_s=i * 0.01, pitch_rad=0.5) for i in range(40)]
        )
    )
    sink.close()
    assert sink.viewer_error  # a timeout or "unable to connect", reported not raised
    reader = rr_chunk.RrdReader(tmp_path / RRD_FILE)
    rows = sum(c.num_rows for c in reader.stream() if c.entity_path == "/pitch" and not c.is_static)
    assert rows == 40
