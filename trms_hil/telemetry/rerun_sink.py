"""Rerun sink: an explicit ``rr.RecordingStream`` fed with ``send_columns`` batches.

Entities (all on the ``time`` timeline, a duration from ``t_s``):

    /pitch, /yaw              reference and measured angle                     rad
    /tracking/pitch, /yaw     r − y in % of the current step, ±2 % band         %
    /tracking/*/steps         a marker at every reference step
    /control/u1, /control/u2  ±saturation rails, command before saturation,
                              applied voltage (drawn last, on top)             V
    /rotors                   main, tail                                       rad/s
    /timing                   cycle period, latency, compute, the deadline     ms
    /state                    state timeline: DISARMED, ARMED, RUNNING,
                              FAILSAFE: <reason in words>
    /link/errors              rx bad, rx stale, overruns per second of loop time
    /link/frames              rx and tx frames per second
    /rates, /ndi              angular rates (rad/s), controller output v (V)
    /events                   TextLog of the event stream
    /table5                   Table 5 of the run as text, written at the end
    /signals/<name>           any column in no group

The default blueprint (:func:`default_blueprint`), sent with the recording, shows the
whole run with every plot's time axis linked (zoom one, all follow). The ``.rrd`` is saved
into the run directory (``telemetry.rrd``); a live viewer is optional
(:class:`ViewerSpec`; :func:`plan_viewer` decides what to start, and never lets a busy
port or a headless machine hang a run).

The archive, not the ``.rrd``, is the source of truth: the ``.rrd`` format has no
compatibility guarantee across rerun versions.
"""

from __future__ import annotations

import importlib.util
import json
import math
import os
import shutil
import socket
import subprocess
import sys
import time
import uuid
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any
from urllib.parse import quote, urlparse

import numpy as np

from trms_hil.core.errors import ConfigError
from trms_hil.core.types import FailsafeReason, State
from trms_hil.core.viewer import DEFAULT_CONNECT_URL as DEFAULT_CONNECT_URL  # re-exported
from trms_hil.core.viewer import ViewerSpec as ViewerSpec
from trms_hil.core.viewer import parse_viewer as parse_viewer
from trms_hil.telemetry.recorder import Event
from trms_hil.telemetry.schema import LOOP_SCHEMA, TelemetrySchema

__all__ = [
    "GROUPS",
    "LIMIT_NEG",
    "LIMIT_POS",
    "RRD_FILE",
    "RerunSink",
    "Series",
    "SeriesGroup",
    "ViewerPlan",
    "ViewerSpec",
    "default_blueprint",
    "opt_out_of_analytics",
    "parse_viewer",
    "plan_viewer",
    "speaks_grpc",
]

RRD_FILE = "telemetry.rrd"
#: pseudo-columns: the saturation rails and the loop deadline (one nominal period)
LIMIT_POS = "+limit"
LIMIT_NEG = "-limit"
DEADLINE = "deadline"
TIMELINE = "time"
#: rows kept for the end-of-run Table 5 (beyond: the text view says so)
TABLE5_MAX_ROWS = 1_000_000
#: width of the link-counter intervals [s of loop time]
LINK_INTERVAL_S = 1.0

_BLUE, _ORANGE, _GREEN, _RED, _GREY = (
    (31, 119, 180),
    (255, 127, 14),
    (44, 160, 44),
    (214, 39, 40),
    (110, 110, 110),
)
_PURPLE, _BROWN, _LIGHT_BLUE, _LIGHT_ORANGE = (
    (148, 103, 189),
    (140, 86, 75),
    (158, 202, 225),
    (253, 190, 133),
)
_BAND = (60, 170, 60)


def _quiet_rust() -> None:
    """Keep the Rerun SDK's Rust log lines off the terminal (``RUST_LOG=off`` unless the
    user set ``RUST_LOG``); it must run before rerun is first imported."""
    os.environ.setdefault("RUST_LOG", "off")


@dataclass(frozen=True)
class Series:
    """One line of a multi-series entity.

    Attributes
    ----------
    column : str
        Schema column, or :data:`LIMIT_POS` / :data:`LIMIT_NEG` / :data:`DEADLINE`.
    label : str
        Legend label.
    color : tuple of int
        RGB.
    width : float
        Line width in UI points.
    scale : float
        Multiplies the column (1e3: s -> ms).
    """

    column: str
    label: str
    color: tuple[int, int, int]
    width: float = 1.5
    scale: float = 1.0


@dataclass(frozen=True)
class SeriesGroup:
    """One multi-series entity of schema columns and the view that shows it.

    Attributes
    ----------
    entity : str
        Entity path (no leading slash).
    title : str
        View title in the default blueprint.
    series : tuple of Series
        In drawing order: the last one is drawn on top.
    placement : str
        "main" (the grid), "tab" (the tab row) or "none" (logged, no view).
    y_range : tuple of float or None
        Fixed y axis (None: fitted to the data).
    """

    entity: str
    title: str
    series: tuple[Series, ...]
    placement: str = "main"
    y_range: tuple[float, float] | None = None

    @property
    def in_blueprint(self) -> bool:
        """Whether the group has a view in the main grid."""
        return self.placement == "main"


def _control(n: int, color: tuple[int, int, int], light: tuple[int, int, int]) -> SeriesGroup:
    return SeriesGroup(
        f"control/u{n}",
        f"u{n}: applied voltage over the command before saturation and the ±2.5 V rails [V]",
        (
            Series(LIMIT_POS, "+saturation rail", _RED, 1.0),
            Series(LIMIT_NEG, "−saturation rail", _RED, 1.0),
            Series(f"u{n}_cmd_v", f"u{n} command before saturation", light, 1.0),
            Series(f"u{n}_v", f"u{n} applied (sent)", color, 2.0),
        ),
    )


#: The grouping of :data:`LOOP_SCHEMA` columns into entities (and blueprint views).
GROUPS: tuple[SeriesGroup, ...] = (
    SeriesGroup(
        "pitch",
        "Pitch θ (blue) and reference (grey) [rad]",
        (Series("ref_pitch_rad", "reference", _GREY, 1.5), Series("pitch_rad", "θ", _BLUE, 2.0)),
    ),
    SeriesGroup(
        "yaw",
        "Yaw φ (orange) and reference (grey) [rad]",
        (Series("ref_yaw_rad", "reference", _GREY, 1.5), Series("yaw_rad", "φ", _ORANGE, 2.0)),
    ),
    _control(1, _BLUE, _LIGHT_BLUE),
    _control(2, _ORANGE, _LIGHT_ORANGE),
    SeriesGroup(
        "rotors",
        "Rotor speeds: main (blue), tail (orange) [rad/s]",
        (
            Series("main_rotor_rad_s", "main rotor", _BLUE),
            Series("tail_rotor_rad_s", "tail rotor", _ORANGE),
        ),
    ),
    SeriesGroup(
        "timing",
        "Loop timing [ms]: period (blue), latency (orange), compute (green), deadline (red)",
        (
            Series(DEADLINE, "deadline (one period)", _RED, 1.0),
            Series("period_s", "cycle period", _BLUE, 1.5, 1e3),
            Series("latency_s", "sensor→actuator latency", _ORANGE, 1.5, 1e3),
            Series("compute_s", "compute", _GREEN, 1.5, 1e3),
        ),
    ),
    SeriesGroup(
        "rates",
        "Angular rates: θ (blue), φ (orange) [rad/s]",
        (Series("pitch_rate_rad_s", "θ rate", _BLUE), Series("yaw_rate_rad_s", "φ rate", _ORANGE)),
        placement="tab",
    ),
    SeriesGroup(
        "ndi",
        "Controller output v (NDI input): v1 (blue), v2 (orange) [V]",
        (Series("ndi_v1", "v1", _BLUE), Series("ndi_v2", "v2", _ORANGE)),
        placement="tab",
    ),
)

#: Columns the sink turns into derived entities (state timeline, link rates, tracking).
_DERIVED = ("state", "failsafe_reason", "rx_frames", "rx_bad", "rx_dropped_stale",
            "tx_frames", "overruns")  # fmt: skip
_LINK_ERRORS = (("rx_bad", "rx bad", _RED), ("rx_dropped_stale", "rx stale", _ORANGE),
                ("overruns", "deadline overruns", _PURPLE))  # fmt: skip
_LINK_FRAMES = (("rx_frames", "rx frames", _BLUE), ("tx_frames", "tx frames", _GREEN))
_STATE_COLORS = {
    "DISARMED": (150, 150, 150),
    "ARMED": (240, 180, 40),
    "RUNNING": (44, 160, 44),
}
_TRACKING_RANGE_PCT = (-12.0, 12.0)


def state_label(state: int, reason: int) -> str:
    """The state timeline's label of a (state, failsafe reason) code pair."""
    try:
        name = State(int(state)).name
    except ValueError:
        return f"state {int(state)}"
    if name == "FAILSAFE":
        try:
            why = FailsafeReason(int(reason)).name
        except ValueError:
            why = f"reason {int(reason)}"
        return f"FAILSAFE: {why}"
    return name


def _state_values() -> tuple[list[str], list[str], list[tuple[int, int, int]]]:
    values, labels, colors = [], [], []
    for s in State:
        if s is State.FAILSAFE:
            for r in FailsafeReason:
                v = state_label(s, r)
                values.append(v)
                labels.append(v)
                colors.append(_RED)
        else:
            values.append(s.name)
            labels.append(s.name)
            colors.append(_STATE_COLORS.get(s.name, _GREY))
    return values, labels, colors


def nice_range(lo: float, hi: float) -> tuple[float, float] | None:
    """A y range around [lo, hi] that gives the viewer's axis several labels.

    Rerun's plots label powers of ten only (egui_plot's base-10 grid), and only as many
    as fit, so ±66 rad/s auto-fitted shows a single "0". With M the larger magnitude,
    d = 10^floor(log10 M) and n = ceil(M/d): the bound is (n + 0.1)·d when n <= 3
    (labels every d), else 1.1·10·d (labels every 10·d: −100, 0, 100 for M = 66).
    Symmetric when the data take both signs. None without finite data.
    """
    if not (math.isfinite(lo) and math.isfinite(hi)):
        return None
    m = max(abs(lo), abs(hi))
    if m == 0:
        return (-1.0, 1.0)
    d = 10.0 ** math.floor(math.log10(m))
    n = math.ceil(m / d - 1e-9)
    b = (n + 0.1) * d if n <= 3 else 11.0 * d
    if lo < 0 < hi:
        return (-b, b)
    return (0.0, b) if lo >= 0 else (-b, 0.0)


#: Views whose y axis is fitted by :func:`nice_range` at the end of a run (the others
#: are fixed, or label well when fitted by the viewer).
FITTED = ("rotors", "timing", "rates", "ndi", "link/errors", "link/frames")


# ----------------------------------------------------------------------------- blueprint
def default_blueprint(
    groups: Sequence[SeriesGroup] = GROUPS,
    *,
    tracking: Sequence[str] = ("pitch", "yaw"),
    derived: bool = True,
    saturation_v: float = 2.5,
    y_ranges: Mapping[str, tuple[float, float]] | None = None,
) -> Any:
    """The default viewer layout.

    Three columns: pitch (angle and reference, tracking error in % of the step with the
    ±2 % band and step markers, u1 over its command and the rails), yaw (the same with
    u2), and the loop (rotor speeds, loop timing against the deadline in ms, link errors
    per second). Below: the state timeline (failsafe reason in words) across the width;
    then the Table 5 text and the event log (tabs) beside the remaining plots (tabs).
    Titles name the colours (legends would cover the data). Every time series shows the
    whole recording and links its time axis to the global one (which the blueprint sets
    to the whole recording), so zooming one plot zooms them all. ``y_ranges`` fixes the
    y axis of views fitted to the data (the sink sends them at the end of a run, see
    :func:`nice_range`); u1/u2 are fixed to ±1.6 × saturation, tracking to ±12 %.

    Returns
    -------
    rerun.blueprint.Blueprint
    """
    import rerun.blueprint as rrb
    import rerun.blueprint.components as rrbc

    whole = rrb.VisibleTimeRange(
        TIMELINE, start=rrb.TimeRangeBoundary.infinite(), end=rrb.TimeRangeBoundary.infinite()
    )
    linked = rrb.TimeAxis(link=rrbc.LinkAxis.LinkToGlobal)
    hidden = rrb.PlotLegend(visible=False)

    def ts(origin: str, name: str, y_range: tuple[float, float] | None = None) -> Any:
        return rrb.TimeSeriesView(origin=origin, name=name, time_ranges=whole, axis_x=linked,
                                  axis_y=rrb.ScalarAxis(range=y_range) if y_range else None,
                                  plot_legend=hidden)  # fmt: skip

    by = {g.entity: g for g in groups}
    sat = float(saturation_v)
    y_ranges = dict(y_ranges or {})

    def view(entity: str) -> Any | None:
        if entity.startswith("tracking/"):
            axis = entity.split("/")[1]
            if axis not in tracking:
                return None
            sym, col = ("θ", "blue") if axis == "pitch" else ("φ", "orange")
            return ts(f"/{entity}", f"{axis.capitalize()} tracking error r − {sym} [% of step]: "
                      "±2 % band (green), steps ◆", _TRACKING_RANGE_PCT)  # fmt: skip
        if entity.startswith("link/"):
            if not derived:
                return None
            if entity == "link/errors":
                return ts("/link/errors", "Link errors / s: rx bad (red), rx stale (orange), "
                          "overruns (purple)", y_ranges.get(entity))  # fmt: skip
            return ts("/link/frames", "Link frames / s: rx (blue), tx (green)",
                      y_ranges.get(entity))
        g = by.get(entity)
        if g is None:
            return None
        if entity.startswith("control/"):
            n = entity[-1]
            col = "blue" if n == "1" else "orange"
            return ts(f"/{entity}", f"u{n} [V]: applied ({col}), command before saturation "
                      f"(light), ±{sat:g} V rails (red)", (-1.6 * sat, 1.6 * sat))  # fmt: skip
        return ts(f"/{g.entity}", g.title, g.y_range or y_ranges.get(entity))

    columns_spec = [
        ["pitch", "tracking/pitch", "control/u1"],
        ["yaw", "tracking/yaw", "control/u2"],
        ["rotors", "timing", "link/errors"],
    ]
    placed = {e for col in columns_spec for e in col}
    columns_spec[2] += [g.entity for g in groups if g.in_blueprint and g.entity not in placed]
    columns = []
    for spec in columns_spec:
        views = [v for v in (view(e) for e in spec) if v is not None]
        if views:
            columns.append(rrb.Vertical(*views))
    tabs: list[Any] = [ts(f"/{g.entity}", g.title, g.y_range or y_ranges.get(g.entity))
                       for g in groups if g.placement == "tab"]  # fmt: skip
    frames = view("link/frames")
    if frames is not None:
        tabs.append(frames)
    rows: list[Any] = [rrb.Horizontal(*columns)]
    shares = [7.0]
    if derived:
        rows.append(rrb.StateTimelineView(origin="/state", name="Service state (a failsafe "
                                          "shows its reason in words)", time_ranges=whole,
                                          time_view=linked))  # fmt: skip
        shares.append(1.0)
        text = rrb.Tabs(rrb.TextDocumentView(origin="/table5", name="Table 5 of this run"),
                        rrb.TextLogView(origin="/events", name="Events"))  # fmt: skip
    else:
        text = rrb.Tabs(rrb.TextLogView(origin="/events", name="Events"))
    rows.append(rrb.Horizontal(text, rrb.Tabs(*tabs), column_shares=[1.2, 1]) if tabs else text)
    shares.append(2.6)
    return _blueprint_class()(rrb.Vertical(*rows, row_shares=shares), collapse_panels=True)


#: The viewer's built-in "global view" whose TimeAxis holds the range shared by every
#: plot linked to it (re_viewer_context GLOBAL_VIEW_ID, rerun 0.41). Without a stored
#: range the viewer falls back to cursor ± 30 s for data longer than 60 s.
GLOBAL_VIEW_UUID = uuid.UUID(bytes=bytes([0x5C, 0x0D, 0xCA, 0x6A, 0xE6, 0x3F, 0x9C, 0xF7,
                                          0xF6, 0x57, 0x26, 0x02, 0x59, 0x04, 0x74, 0xCC]))  # fmt: skip


def _blueprint_class() -> Any:
    import rerun as rr
    import rerun.blueprint as rrb

    class WholeRunBlueprint(rrb.Blueprint):  # type: ignore[misc]
        """A Blueprint that also stores the shared (global) time-axis range: the whole
        recording, so linked plots open on the whole run."""

        def _log_to_stream(self, stream: Any) -> None:
            super()._log_to_stream(stream)
            everything = rr.TimeRange(start=rrb.TimeRangeBoundary.infinite(),
                                      end=rrb.TimeRangeBoundary.infinite())  # fmt: skip
            stream.log(f"view/{GLOBAL_VIEW_UUID}/TimeAxis", rrb.TimeAxis(view_range=everything))

    return WholeRunBlueprint


# ----------------------------------------------------------------------------- viewer
def rerun_executable() -> str:
    """The rerun viewer binary itself (not the Python launcher script, which would leave
    the binary orphaned when killed): ``RERUN_CLI_PATH``, the ``rerun_cli`` package's
    bundled binary, or ``rerun`` on PATH."""
    env = os.environ.get("RERUN_CLI_PATH")
    if env:
        return env
    spec = importlib.util.find_spec("rerun_cli")
    if spec is not None and spec.origin is not None:
        exe = Path(spec.origin).with_name("rerun.exe" if sys.platform == "win32" else "rerun")
        if exe.exists():
            return str(exe)
    return shutil.which("rerun") or str(Path(sys.executable).with_name("rerun"))


def grpc_url(port: int, host: str = "127.0.0.1") -> str:
    """The gRPC URL of a viewer/server on ``host:port``."""
    return f"rerun+http://{host}:{port}/proxy"


def web_viewer_url(web_port: int, grpc: str) -> str:
    """The URL to open in a browser for the web viewer on ``web_port`` showing ``grpc``."""
    return f"http://127.0.0.1:{web_port}/?url=" + quote(grpc, safe="")


def rerun_cli_argv(spec: ViewerSpec, grpc: str) -> list[str]:
    """Command line of the viewer subprocess for "spawn" and "web" (all on 127.0.0.1)."""
    exe = rerun_executable()
    if spec.mode == "spawn":
        return [exe, "--bind", "127.0.0.1", "--port", str(spec.grpc_port)]
    if spec.mode == "web":
        # --serve-web with a URL only hosts the web viewer (no browser is opened); the
        # gRPC server is this process's GrpcServerSink, also on 127.0.0.1.
        return [exe, "--serve-web", "--bind", "127.0.0.1", "--web-viewer-port",
                str(spec.web_port), grpc]  # fmt: skip
    raise ValueError(f"no subprocess for viewer mode {spec.mode!r}")


_H2_PREFACE = b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n" + b"\x00\x00\x00\x04\x00\x00\x00\x00\x00"


def speaks_grpc(host: str, port: int, timeout_s: float = 1.0) -> bool:
    """Whether ``host:port`` answers like a Rerun gRPC server: it accepts a TCP
    connection and answers the HTTP/2 connection preface with a SETTINGS frame within
    ``timeout_s``. False for a refused port, a silent listener or another protocol."""
    try:
        with socket.create_connection((host, port), timeout=timeout_s) as s:
            s.settimeout(timeout_s)
            s.sendall(_H2_PREFACE)
            head = b""
            deadline = time.monotonic() + timeout_s
            while len(head) < 9 and time.monotonic() < deadline:
                chunk = s.recv(9 - len(head))
                if not chunk:
                    break
                head += chunk
    except OSError:
        return False
    return len(head) == 9 and head[3] == 0x04  # frame type SETTINGS


def port_free(port: int, host: str = "127.0.0.1") -> bool:
    """Whether a TCP port can be bound on ``host`` right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        try:
            s.bind((host, port))
        except OSError:
            return False
    return True


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port that is free on ``host`` (picked by the kernel)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


def has_display(env: Mapping[str, str] | None = None) -> bool:
    """Whether a native window can be opened (``DISPLAY`` or ``WAYLAND_DISPLAY`` set)."""
    e = os.environ if env is None else env
    return bool(e.get("DISPLAY") or e.get("WAYLAND_DISPLAY"))


@dataclass(frozen=True)
class ViewerPlan:
    """What :class:`RerunSink` does for a :class:`ViewerSpec` on this machine.

    Attributes
    ----------
    action : str
        "connect" (stream to ``url``), "spawn" (start the native viewer on
        ``grpc_port``, then stream to it), "web" (serve gRPC on ``grpc_port`` here and
        start the web viewer on ``web_port``) or "none" (save the .rrd only).
    url : str
        gRPC URL streamed to or served.
    grpc_port, web_port : int
    notes : tuple of str
        One line each, for the user (why a port or the mode changed).
    """

    action: str
    url: str
    grpc_port: int
    web_port: int
    notes: tuple[str, ...] = ()

    @property
    def web_url(self) -> str | None:
        """Where to point a browser ("web" only)."""
        return web_viewer_url(self.web_port, self.url) if self.action == "web" else None


def plan_viewer(
    spec: ViewerSpec,
    *,
    display: bool | None = None,
    is_free: Callable[[int], bool] = port_free,
    is_viewer: Callable[[str, int], bool] = speaks_grpc,
    pick_port: Callable[[], int] = free_port,
) -> ViewerPlan:
    """Decide how to honour ``spec`` here, probing ports first (never hangs).

    - ``connect``: stream only if the URL answers like a Rerun gRPC server; otherwise
      "none" with the reason (the run goes on, the .rrd is saved).
    - ``spawn`` without a display (no ``DISPLAY``/``WAYLAND_DISPLAY``): the web viewer
      instead, its URL printed. With one: if the gRPC port is held by a Rerun viewer,
      stream to it; if by another program, start the viewer on a free port.
    - ``web``: a held gRPC or web port is replaced by a free one.

    The probes are injectable (tests); by default they are real loopback sockets.
    """
    notes: list[str] = []
    if spec.mode == "connect":
        u = urlparse(spec.url)
        host = u.hostname or "127.0.0.1"
        port = u.port or 9876
        if u.scheme == "rerun+https" or is_viewer(host, port):
            return ViewerPlan("connect", spec.url, port, spec.web_port)
        return ViewerPlan("none", spec.url, port, spec.web_port, (
            f"no Rerun viewer answers at {spec.url} (refused, silent or another program): "
            "recording to telemetry.rrd only",))  # fmt: skip
    mode = spec.mode
    if mode == "spawn" and not (has_display() if display is None else display):
        notes.append("no DISPLAY: the native viewer cannot open a window here; serving the "
                     "web viewer instead")  # fmt: skip
        mode = "web"
    grpc_port = spec.grpc_port
    if not is_free(grpc_port):
        if mode == "spawn" and is_viewer("127.0.0.1", grpc_port):
            notes.append(f"a Rerun viewer already listens on 127.0.0.1:{grpc_port}: streaming "
                         "to it")  # fmt: skip
            return ViewerPlan("connect", grpc_url(grpc_port), grpc_port, spec.web_port,
                              tuple(notes))  # fmt: skip
        new = pick_port()
        notes.append(f"127.0.0.1:{grpc_port} is held by another program: the viewer's gRPC "
                     f"port is {new}")  # fmt: skip
        grpc_port = new
    web_port = spec.web_port
    if mode == "web" and not is_free(web_port):
        new = pick_port()
        notes.append(f"127.0.0.1:{web_port} is held by another program: the web viewer is on "
                     f"port {new}")  # fmt: skip
        web_port = new
    return ViewerPlan(mode, grpc_url(grpc_port), grpc_port, web_port, tuple(notes))


def analytics_config_path(env: Mapping[str, str] | None = None) -> Path:
    """Where the Rerun viewer keeps its analytics choice (``rerun analytics config``)."""
    e = os.environ if env is None else env
    base = e.get("XDG_CONFIG_HOME") or str(Path(e.get("HOME", str(Path.home()))) / ".config")
    return Path(base) / "rerun" / "analytics.json"


def opt_out_of_analytics(exe: str | None = None, env: Mapping[str, str] | None = None,
                         timeout_s: float = 10.0) -> bool:  # fmt: skip
    """Rerun's documented opt-out, ``rerun analytics disable``, unless it is already off
    or ``TRMS_HIL_RERUN_ANALYTICS=1`` keeps it on. Returns True if it ran it."""
    e = dict(os.environ if env is None else env)
    if e.get("TRMS_HIL_RERUN_ANALYTICS") == "1":
        return False
    try:
        cfg = json.loads(analytics_config_path(e).read_text())
        if cfg.get("analytics_enabled") is False:
            return False
    except (OSError, ValueError, AttributeError):
        pass
    try:
        subprocess.run([exe or rerun_executable(), "analytics", "disable"], env=e,
                       capture_output=True, timeout=timeout_s, stdin=subprocess.DEVNULL,
                       check=False)  # fmt: skip
    except (OSError, subprocess.SubprocessError):
        return False
    return True


def _stderr_note(text: str) -> None:
    print(f"trms-hil: viewer: {text}", file=sys.stderr, flush=True)


# ----------------------------------------------------------------------------- sink
@dataclass
class _Derived:
    """State carried across batches for the derived entities."""

    ref_prev: dict[str, float] = field(default_factory=dict)
    step: dict[str, float] = field(default_factory=dict)
    state_prev: str | None = None
    counters_prev: dict[str, float] = field(default_factory=dict)
    bin_index: int | None = None
    bin_counts: dict[str, float] = field(default_factory=dict)


class RerunSink:
    """Recorder sink logging batches to Rerun and saving ``telemetry.rrd``.

    Parameters
    ----------
    run_dir : path
        Directory of the run; the recording is saved to ``run_dir/telemetry.rrd``
        (pass a path ending in ``.rrd`` to choose the file).
    schema : TelemetrySchema
        Row layout; groups whose columns are absent are skipped, columns in no group
        go to ``/signals/<name>``.
    saturation_v : float
        Drawn as the ± rails of ``/control/u1`` and ``/control/u2``.
    viewer : ViewerSpec, optional
        Live viewing; None only saves the file.
    application_id, recording_id : str
        Rerun identifiers (recording id random if None).
    groups : sequence of SeriesGroup
        Grouping and blueprint (default :data:`GROUPS`).
    period_s : float, optional
        Nominal loop period, drawn as the deadline in ``/timing`` (default: the median
        ``period_s`` of the first batch).
    min_step : float
        Smallest reference change that marks a step [rad] (as the metrics).
    notify : callable
        Receives one-line messages for the user (default: stderr).
    viewer_timeout_s : float
        How long a started viewer may take to answer before the run goes on without it.
    send_period_s : float
        Batches are sent to Rerun at most this often (0.2 s: a live view a human reads,
        at a quarter of the per-batch cost of sending every 50 ms writer batch).
    """

    def __init__(
        self,
        run_dir: str | os.PathLike[str],
        schema: TelemetrySchema = LOOP_SCHEMA,
        *,
        saturation_v: float = 2.5,
        viewer: ViewerSpec | None = None,
        application_id: str = "trms-hil",
        recording_id: str | None = None,
        groups: Sequence[SeriesGroup] = GROUPS,
        period_s: float | None = None,
        min_step: float = 1e-3,
        notify: Callable[[str], None] = _stderr_note,
        viewer_timeout_s: float = 15.0,
        send_period_s: float = 0.2,
    ) -> None:
        _quiet_rust()
        import rerun as rr

        self._rr = rr
        p = Path(run_dir)
        if p.suffix == ".rrd":
            p.parent.mkdir(parents=True, exist_ok=True)
            self.path = p
        else:
            p.mkdir(parents=True, exist_ok=True)
            self.path = p / RRD_FILE
        self.schema = schema
        self.saturation_v = float(saturation_v)
        self.period_s = period_s
        self.min_step = float(min_step)
        self.viewer = viewer
        self.notify = notify
        self.viewer_timeout_s = float(viewer_timeout_s)
        self.viewer_process: subprocess.Popen[bytes] | None = None
        self.viewer_plan: ViewerPlan | None = None
        self.viewer_url: str | None = None
        self.web_url: str | None = None
        self.viewer_error: str | None = None
        self.viewer_notes: list[str] = []
        names = set(schema.names)
        if "t_s" not in names:
            raise ConfigError("rerun sink: schema has no t_s column")
        pseudo = (LIMIT_POS, LIMIT_NEG, DEADLINE)
        used: set[str] = {"t_s"}
        kept: list[SeriesGroup] = []
        for g in groups:
            series = tuple(s for s in g.series if s.column in names or s.column in pseudo)
            if not any(s.column in names for s in series):
                continue
            kept.append(SeriesGroup(g.entity, g.title, series, g.placement, g.y_range))
            used.update(s.column for s in series)
        self.groups = tuple(kept)
        self._tracking = [a for a in ("pitch", "yaw")
                          if {f"ref_{a}_rad", f"{a}_rad"} <= names]  # fmt: skip
        self._derived_on = "state" in names
        used.update(c for c in _DERIVED if c in names)
        self._extras = [n for n in schema.names if n not in used]
        self.blueprint = default_blueprint(self.groups, tracking=self._tracking,
                                           derived=self._derived_on,
                                           saturation_v=self.saturation_v)  # fmt: skip
        self._d = _Derived()
        self._ranges: dict[str, tuple[float, float]] = {}
        self.send_period_s = float(send_period_s)
        self._pending: list[dict[str, np.ndarray]] = []
        self._last_send = -math.inf
        keep = ("t_s", "ref_pitch_rad", "pitch_rad", "ref_yaw_rad", "yaw_rad", "u1_v", "u2_v",
                "state", "failsafe_reason")  # fmt: skip
        self._keep = [c for c in keep if c in names]
        self._kept: dict[str, list[np.ndarray]] = {c: [] for c in self._keep}
        self._kept_rows = 0
        self.rec = rr.RecordingStream(application_id, recording_id=recording_id or uuid.uuid4().hex)
        sinks: list[Any] = [rr.FileSink(str(self.path))]
        if viewer is not None:
            live = self._viewer_sink(viewer)
            if live is not None:
                sinks.append(live)
        self.rec.set_sinks(*sinks, default_blueprint=self.blueprint)
        self._log_styles()
        self._closed = False
        self.rows_written = 0
        self.close_timeout_s = 2.0

    # ------------------------------------------------------------------ styles
    def _log_styles(self) -> None:
        rr = self._rr
        for g in self.groups:
            style = rr.SeriesLines(
                names=[s.label for s in g.series],
                colors=[s.color for s in g.series],
                widths=[s.width for s in g.series],
            )
            self.rec.log(g.entity, style, static=True)
        for axis in self._tracking:
            color = _BLUE if axis == "pitch" else _ORANGE
            sym = "θ" if axis == "pitch" else "φ"
            self.rec.log(f"tracking/{axis}", rr.SeriesLines(
                names=[f"r − {sym} [% of the step]", "+2 % band", "−2 % band"],
                colors=[color, _BAND, _BAND], widths=[1.5, 1.0, 1.0]), static=True)  # fmt: skip
            self.rec.log(f"tracking/{axis}/steps", rr.SeriesPoints(
                names=["reference step"], colors=[(0, 0, 0)], markers=["diamond"],
                marker_sizes=[6.0]), static=True)  # fmt: skip
        if self._derived_on:
            values, labels, colors = _state_values()
            self.rec.log("state", rr.StateConfiguration(values=values, labels=labels,
                                                        colors=colors), static=True)  # fmt: skip
            errs = [c for c in _LINK_ERRORS if c[0] in self.schema.names]
            if errs:
                self.rec.log("link/errors", rr.SeriesLines(
                    names=[e[1] for e in errs], colors=[e[2] for e in errs],
                    widths=[1.5] * len(errs)), static=True)  # fmt: skip
            frames = [c for c in _LINK_FRAMES if c[0] in self.schema.names]
            if frames:
                self.rec.log("link/frames", rr.SeriesLines(
                    names=[f[1] for f in frames], colors=[f[2] for f in frames]), static=True)  # fmt: skip
            self.rec.log("table5", rr.TextDocument(
                "Table 5 of this run is written here when the run ends.",
                media_type="text/markdown"), static=True)  # fmt: skip

    # ------------------------------------------------------------------ viewer
    def _note(self, text: str) -> None:
        self.viewer_notes.append(text)
        self.notify(text)

    def viewer_report(self) -> dict[str, Any] | None:
        """The live viewer for ``summary.json`` (None when none was asked for): what was
        asked, what runs (``spawn``, ``web``, ``connect`` or ``none``), where, and the
        notes the user was told (a fallback, a busy port, no DISPLAY, an error)."""
        if self.viewer is None:
            return None
        plan = self.viewer_plan
        return {
            "asked": self.viewer.mode,
            "mode": "none" if plan is None or self.viewer_error else plan.action,
            "url": self.viewer_url,
            "web_url": self.web_url,
            "error": self.viewer_error,
            "notes": list(self.viewer_notes),
        }

    def _viewer_sink(self, spec: ViewerSpec) -> Any:
        rr = self._rr
        plan = plan_viewer(spec)
        self.viewer_plan = plan
        for n in plan.notes:
            self._note(n)
        if plan.action == "none":
            self.viewer_error = plan.notes[0] if plan.notes else "viewer unreachable"
            return None
        self.viewer_url = plan.url
        if plan.action == "connect":
            return rr.GrpcSink(plan.url)
        if opt_out_of_analytics():
            self._note("Rerun analytics disabled (rerun analytics disable; "
                       "`rerun analytics enable` turns them back on)")  # fmt: skip
        started = ViewerSpec(plan.action, grpc_port=plan.grpc_port, web_port=plan.web_port)
        if plan.action == "spawn":
            self._start_viewer(started, plan.url)
            if not self._wait(lambda: speaks_grpc("127.0.0.1", plan.grpc_port, 0.5)):
                return None
            return rr.GrpcSink(plan.url)
        server = rr.GrpcServerSink(bind_ip="127.0.0.1", port=plan.grpc_port)
        self._start_viewer(started, plan.url)
        if self._wait(lambda: not port_free(plan.web_port)):
            self.web_url = plan.web_url
            self._note(f"Rerun web viewer at {self.web_url}")
        return server

    def _wait(self, ready: Callable[[], bool]) -> bool:
        """Poll ``ready`` until the viewer answers, exits or the timeout passes."""
        deadline = time.monotonic() + self.viewer_timeout_s
        p = self.viewer_process
        while time.monotonic() < deadline:
            if ready():
                return True
            if p is not None and p.poll() is not None:
                break
            time.sleep(0.1)
        log = self.path.with_name("viewer.log")
        last = ""
        try:
            lines = [ln for ln in log.read_text(errors="replace").splitlines() if ln.strip()]
            last = lines[-1] if lines else ""
        except OSError:
            pass
        code = None if p is None else p.poll()
        why = f"exited with {code}" if code is not None else f"no answer in {self.viewer_timeout_s:g} s"
        self.viewer_error = f"the viewer did not start ({why}; see {log})" + (
            f": {' '.join(last.split())[-160:]}" if last else "")  # fmt: skip
        self._note(f"{self.viewer_error}; recording to telemetry.rrd only")
        self.stop_viewer()
        return False

    def _start_viewer(self, spec: ViewerSpec, url: str) -> None:
        log = open(self.path.with_name("viewer.log"), "ab")
        env = {**os.environ, "RUST_LOG": os.environ.get("TRMS_HIL_VIEWER_LOG", "warn")}
        try:
            self.viewer_process = subprocess.Popen(
                rerun_cli_argv(spec, url), stdin=subprocess.DEVNULL, stdout=log,
                stderr=subprocess.STDOUT, start_new_session=True, env=env,
            )  # fmt: skip
        except OSError as exc:
            self.viewer_process = None
            self.viewer_error = f"cannot start the viewer {rerun_executable()}: {exc.strerror}"
            self._note(self.viewer_error)
        finally:
            log.close()

    def stop_viewer(self) -> None:
        """Terminate the viewer subprocess this sink started (if any)."""
        p = self.viewer_process
        if p is not None and p.poll() is None:
            p.terminate()
            try:
                p.wait(timeout=5)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()

    # ------------------------------------------------------------------ batches
    def _scalars(self, entity: str, t: np.ndarray, block: np.ndarray) -> None:
        rr = self._rr
        n, k = block.shape
        self.rec.send_columns(
            entity,
            indexes=[rr.TimeColumn(TIMELINE, duration=t)],
            columns=rr.Scalars.columns(scalars=block.ravel()).partition([k] * n),
        )

    def write_batch(self, columns: dict[str, np.ndarray]) -> None:
        """Take one batch; send what has accumulated every ``send_period_s`` (one
        ``send_columns`` per entity and send, whatever the number of batches)."""
        if len(columns["t_s"]) == 0:
            return
        self._pending.append(columns)
        now = time.monotonic()
        if now - self._last_send >= self.send_period_s:
            self._send_pending()
            self._last_send = now

    def _send_pending(self) -> None:
        if not self._pending:
            return
        if len(self._pending) == 1:
            cols = self._pending[0]
        else:
            cols = {k: np.concatenate([b[k] for b in self._pending]) for k in self._pending[0]}
        self._pending = []
        self._send(cols)

    def _send(self, columns: dict[str, np.ndarray]) -> None:
        rr = self._rr
        t = np.asarray(columns["t_s"], dtype=np.float64)
        n = len(t)
        if n == 0:
            return
        if self.period_s is None and "period_s" in columns:
            per = np.asarray(columns["period_s"], dtype=np.float64)
            per = per[np.isfinite(per)]
            if per.size:
                self.period_s = float(np.median(per))
        lim = self.saturation_v
        for g in self.groups:
            block = np.empty((n, len(g.series)), dtype=np.float64)
            for j, s in enumerate(g.series):
                if s.column == LIMIT_POS:
                    block[:, j] = lim
                elif s.column == LIMIT_NEG:
                    block[:, j] = -lim
                elif s.column == DEADLINE:
                    block[:, j] = (self.period_s or math.nan) * 1e3
                else:
                    block[:, j] = np.asarray(columns[s.column], dtype=np.float64) * s.scale
            self._scalars(g.entity, t, block)
            if g.y_range is None:
                self._extend_range(g.entity, block)
        for axis in self._tracking:
            self._tracking_batch(axis, t, columns)
        if self._derived_on:
            self._state_batch(t, columns)
            self._link_batch(t, columns)
        for c in self._extras:
            self.rec.send_columns(
                f"signals/{c}",
                indexes=[rr.TimeColumn(TIMELINE, duration=t)],
                columns=rr.Scalars.columns(scalars=np.asarray(columns[c], dtype=np.float64)),
            )
        if self._kept_rows + n <= TABLE5_MAX_ROWS:
            for c in self._keep:
                self._kept[c].append(np.array(columns[c], dtype=np.float64))
        self._kept_rows += n
        self.rows_written += n

    def _tracking_batch(self, axis: str, t: np.ndarray, columns: dict[str, np.ndarray]) -> None:
        rr = self._rr
        r = np.asarray(columns[f"ref_{axis}_rad"], dtype=np.float64)
        y = np.asarray(columns[f"{axis}_rad"], dtype=np.float64)
        prev = self._d.ref_prev.get(axis, r[0])
        d = np.diff(np.concatenate([[prev], r]))
        with np.errstate(invalid="ignore"):
            steps = np.flatnonzero(np.abs(d) > self.min_step)
        size = np.full(len(r), np.nan)
        last = self._d.step.get(axis, math.nan)
        start = 0
        for k in steps:
            size[start:k] = last
            last = float(d[k])
            start = int(k)
        size[start:] = last
        self._d.step[axis] = last
        self._d.ref_prev[axis] = float(r[-1])
        with np.errstate(invalid="ignore", divide="ignore"):
            e_pct = 100.0 * (r - y) / size
        band = np.where(np.isfinite(size), 2.0, np.nan)
        self._scalars(f"tracking/{axis}", t, np.column_stack([e_pct, band, -band]))
        if steps.size:
            self.rec.send_columns(
                f"tracking/{axis}/steps",
                indexes=[rr.TimeColumn(TIMELINE, duration=t[steps])],
                columns=rr.Scalars.columns(scalars=np.zeros(steps.size)),
            )

    def _state_batch(self, t: np.ndarray, columns: dict[str, np.ndarray]) -> None:
        rr = self._rr
        st = np.asarray(columns["state"], dtype=np.int64)
        fr = np.asarray(columns.get("failsafe_reason", np.zeros(len(st))), dtype=np.int64)
        # a reason only names a FAILSAFE; elsewhere it does not start a new label
        code = st * 256 + np.where(st == int(State.FAILSAFE), fr, 0)
        changes = np.flatnonzero(np.diff(code)) + 1
        idx = np.concatenate([[0], changes]).astype(np.int64)
        times, labels = [], []
        prev = self._d.state_prev
        for i in idx:
            lab = state_label(int(st[i]), int(fr[i]))
            if lab != prev:
                times.append(float(t[i]))
                labels.append(lab)
                prev = lab
        self._d.state_prev = prev
        if times:
            self.rec.send_columns(
                "state",
                indexes=[rr.TimeColumn(TIMELINE, duration=np.asarray(times))],
                columns=rr.StateChange.columns(state=labels),
            )

    def _link_batch(self, t: np.ndarray, columns: dict[str, np.ndarray]) -> None:
        names = [c for c, _, _ in (*_LINK_ERRORS, *_LINK_FRAMES) if c in columns]
        if not names:
            return
        incs = {}
        for c in names:
            v = np.asarray(columns[c], dtype=np.float64)
            prev = self._d.counters_prev.get(c, v[0])
            incs[c] = np.maximum(np.diff(np.concatenate([[prev], v])), 0.0)
            self._d.counters_prev[c] = float(v[-1])
        bins = np.floor(t / LINK_INTERVAL_S).astype(np.int64)
        out_t: list[float] = []
        out_rows: list[list[float]] = []
        cur = self._d.bin_index
        for b in np.unique(bins):
            sel = bins == b
            if cur is not None and b != cur:
                out_t.append((cur + 1) * LINK_INTERVAL_S)
                out_rows.append([self._d.bin_counts.get(c, 0.0) for c in names])
                self._d.bin_counts = {}
            cur = int(b)
            for c in names:
                self._d.bin_counts[c] = self._d.bin_counts.get(c, 0.0) + float(incs[c][sel].sum())
        self._d.bin_index = cur
        if out_t:
            self._send_link(np.asarray(out_t), np.asarray(out_rows), names)

    def _send_link(self, t: np.ndarray, rows: np.ndarray, names: list[str]) -> None:
        err = [i for i, c in enumerate(names) if c in {e[0] for e in _LINK_ERRORS}]
        frm = [i for i, c in enumerate(names) if c in {f[0] for f in _LINK_FRAMES}]
        if err:
            self._scalars("link/errors", t, rows[:, err])
            self._extend_range("link/errors", rows[:, err])
        if frm:
            self._scalars("link/frames", t, rows[:, frm] / LINK_INTERVAL_S)
            self._extend_range("link/frames", rows[:, frm] / LINK_INTERVAL_S)

    def _extend_range(self, entity: str, block: np.ndarray) -> None:
        finite = block[np.isfinite(block)]
        if finite.size == 0:
            return
        lo, hi = float(finite.min()), float(finite.max())
        old = self._ranges.get(entity)
        self._ranges[entity] = (lo, hi) if old is None else (min(lo, old[0]), max(hi, old[1]))

    def fitted_blueprint(self) -> Any:
        """The default blueprint with the y axes of the data-fitted views set to
        :func:`nice_range` of what was recorded (sent at the end of a run)."""
        ranges = {e: r for e, (lo, hi) in self._ranges.items()
                  if e in FITTED and (r := nice_range(lo, hi)) is not None}  # fmt: skip
        return default_blueprint(self.groups, tracking=self._tracking, derived=self._derived_on,
                                 saturation_v=self.saturation_v, y_ranges=ranges)  # fmt: skip

    def write_events(self, events: list[Event]) -> None:
        """Send events as TextLog rows on ``/events``."""
        if not events:
            return
        rr = self._rr
        level = ["WARN" if e.kind in ("failsafe", "error") else "INFO" for e in events]
        self.rec.send_columns(
            "events",
            indexes=[rr.TimeColumn(TIMELINE, duration=np.array([e.t_s for e in events]))],
            columns=rr.TextLog.columns(text=[f"[{e.kind}] {e.text}" for e in events], level=level),
        )

    # ------------------------------------------------------------------ end of run
    def table5_text(self) -> str:
        """Table 5 of what this sink received, as Markdown (the ``/table5`` view)."""
        from trms_hil.metrics import format_steps, format_table, metrics_from_columns

        self._send_pending()
        if self._kept_rows > TABLE5_MAX_ROWS:
            return (f"The run has {self._kept_rows} rows, more than the live view keeps "
                    f"({TABLE5_MAX_ROWS}): run `trms-hil metrics` on the run directory.")  # fmt: skip
        if not self._kept_rows:
            return "No rows were recorded."
        cols = {c: np.concatenate(v) for c, v in self._kept.items() if v}
        try:
            m = metrics_from_columns(cols)
        except (KeyError, ValueError) as exc:
            return f"No Table 5: {exc}"
        text = format_table(m, title="Table 5 of this run (mean over the measured steps, "
                            "worst in parentheses)")  # fmt: skip
        return f"```\n{text}\n\n{format_steps(m)}\n```\n"

    def close(self) -> None:
        """Flush and finalize the ``.rrd`` (idempotent).

        Writes the last link interval and the Table 5 text first. A spawned native viewer
        keeps running (it holds the data); the web viewer subprocess is stopped. The
        viewer's output goes to ``viewer.log`` beside the .rrd.
        """
        if self._closed:
            return
        self._closed = True
        rr = self._rr
        try:
            self._send_pending()
            if self._derived_on and self._d.bin_index is not None and self._d.bin_counts:
                names = [c for c, _, _ in (*_LINK_ERRORS, *_LINK_FRAMES)
                         if c in self._d.bin_counts]  # fmt: skip
                self._send_link(np.asarray([(self._d.bin_index + 1) * LINK_INTERVAL_S]),
                                np.asarray([[self._d.bin_counts[c] for c in names]]), names)  # fmt: skip
            if self._derived_on:
                self.rec.log("table5", rr.TextDocument(self.table5_text(),
                                                       media_type="text/markdown"), static=True)  # fmt: skip
            if self._ranges:
                # the y axes fitted to the data: active in the saved file, only the default
                # ("reset blueprint") in a live viewer, whose user keeps the layout they have
                live = self.viewer_plan is not None and self.viewer_plan.action != "none"
                self.rec.send_blueprint(self.fitted_blueprint(), make_active=not live,
                                        make_default=True)  # fmt: skip
        except Exception as exc:  # the .rrd must still be finalized below
            self.viewer_error = self.viewer_error or f"end of run: {' '.join(str(exc).split())}"
        # bounded: a viewer that went away must not hang the end of the run, nor keep
        # the .rrd from being finalized (rerun raises when a gRPC sink never connected)
        try:
            self.rec.flush(timeout_sec=self.close_timeout_s)
        except RuntimeError as exc:
            self.viewer_error = " ".join(str(exc).split())
        self.rec.disconnect()
        if self.viewer_plan is not None and self.viewer_plan.action == "web":
            # the web viewer only serves this process's gRPC server, which is gone now;
            # the .rrd stays viewable with `rerun <run_dir>/telemetry.rrd`
            self.stop_viewer()
            if self.web_url:
                self.notify(f"web viewer stopped with the run; view the recording with "
                            f"`rerun {self.path}`")  # fmt: skip
