"""Rerun sink: an explicit ``rr.RecordingStream`` fed with ``send_columns`` batches.

Signals are grouped into multi-series entities (one ``send_columns`` call per group and
batch, ~0.1 ms each, instead of ~20 µs per ``rr.log`` per value):

    /pitch     reference, measured                      rad
    /yaw       reference, measured                      rad
    /control   u1, u2 (sent), u1_cmd, u2_cmd (before saturation), +limit, -limit   V
    /rotors    main, tail                               rad/s
    /rates     pitch rate, yaw rate                     rad/s
    /ndi       v1, v2                                   V
    /timing    period, compute, latency                 s
    /state     state code, failsafe reason
    /link      rx_frames, rx_bad, rx_dropped_stale, tx_frames, overruns
    /events    TextLog of the event stream

on the ``time`` timeline (duration, from ``t_s``). The default blueprint
(:func:`default_blueprint`) is built as data from :data:`GROUPS`. The ``.rrd`` is saved
into the run directory (``telemetry.rrd``); a live viewer is optional
(:class:`ViewerSpec`: spawn a native viewer, serve a web viewer bound to 127.0.0.1, or
connect to a running viewer by URL).

The archive, not the ``.rrd``, is the source of truth: the ``.rrd`` format has no
compatibility guarantee across rerun versions.
"""

from __future__ import annotations

import importlib.util
import os
import shutil
import subprocess
import sys
import uuid
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any
from urllib.parse import quote

import numpy as np

from trms_hil.core.errors import ConfigError
from trms_hil.telemetry.recorder import Event
from trms_hil.telemetry.schema import LOOP_SCHEMA, TelemetrySchema

__all__ = [
    "GROUPS",
    "LIMIT_NEG",
    "LIMIT_POS",
    "RRD_FILE",
    "RerunSink",
    "SeriesGroup",
    "ViewerSpec",
    "default_blueprint",
    "parse_viewer",
]

RRD_FILE = "telemetry.rrd"
#: pseudo-columns drawing the saturation limits in a group
LIMIT_POS = "+limit"
LIMIT_NEG = "-limit"
DEFAULT_CONNECT_URL = "rerun+http://127.0.0.1:9876/proxy"


@dataclass(frozen=True)
class SeriesGroup:
    """One multi-series entity and the view that shows it.

    Attributes
    ----------
    entity : str
        Entity path (no leading slash).
    title : str
        View title in the default blueprint.
    series : tuple of (column, label, rgb)
        Schema column (or :data:`LIMIT_POS` / :data:`LIMIT_NEG`), legend label, colour.
    in_blueprint : bool
        Whether the default blueprint shows the group in the main grid.
    """

    entity: str
    title: str
    series: tuple[tuple[str, str, tuple[int, int, int]], ...]
    in_blueprint: bool = True


_BLUE, _ORANGE, _GREEN, _RED, _GREY = (
    (31, 119, 180),
    (255, 127, 14),
    (44, 160, 44),
    (214, 39, 40),
    (127, 127, 127),
)
_PURPLE, _BROWN = (148, 103, 189), (140, 86, 75)

#: The grouping of :data:`LOOP_SCHEMA` columns into entities (and blueprint views).
GROUPS: tuple[SeriesGroup, ...] = (
    SeriesGroup(
        "pitch",
        "Pitch θ and reference [rad]",
        (("ref_pitch_rad", "reference", _GREY), ("pitch_rad", "θ measured", _BLUE)),
    ),
    SeriesGroup(
        "yaw",
        "Yaw φ and reference [rad]",
        (("ref_yaw_rad", "reference", _GREY), ("yaw_rad", "φ measured", _ORANGE)),
    ),
    SeriesGroup(
        "control",
        "Control inputs u1, u2 with saturation limits [V]",
        (
            ("u1_v", "u1 sent", _BLUE),
            ("u2_v", "u2 sent", _ORANGE),
            ("u1_cmd_v", "u1 before saturation", _PURPLE),
            ("u2_cmd_v", "u2 before saturation", _BROWN),
            (LIMIT_POS, "+saturation", _RED),
            (LIMIT_NEG, "-saturation", _RED),
        ),
    ),
    SeriesGroup(
        "rotors",
        "Rotor speeds [rad/s]",
        (("main_rotor_rad_s", "main rotor", _BLUE), ("tail_rotor_rad_s", "tail rotor", _ORANGE)),
    ),
    SeriesGroup(
        "timing",
        "Loop period, compute time and latency [s]",
        (
            ("period_s", "period", _BLUE),
            ("compute_s", "compute", _GREEN),
            ("latency_s", "sensor→actuator latency", _ORANGE),
        ),
    ),
    SeriesGroup(
        "state",
        "State (0 DISARMED 1 ARMED 2 RUNNING 3 FAILSAFE) and failsafe reason",
        (("state", "state", _BLUE), ("failsafe_reason", "failsafe reason", _RED)),
    ),
    SeriesGroup(
        "rates",
        "Angular rates [rad/s]",
        (("pitch_rate_rad_s", "θ rate", _BLUE), ("yaw_rate_rad_s", "φ rate", _ORANGE)),
        in_blueprint=False,
    ),
    SeriesGroup(
        "ndi",
        "NDI/decoupling output [V]",
        (("ndi_v1", "v1", _BLUE), ("ndi_v2", "v2", _ORANGE)),
        in_blueprint=False,
    ),
    SeriesGroup(
        "link",
        "Link counters",
        (
            ("rx_frames", "rx frames", _BLUE),
            ("rx_bad", "rx bad", _RED),
            ("rx_dropped_stale", "rx stale", _ORANGE),
            ("tx_frames", "tx frames", _GREEN),
            ("overruns", "overruns", _PURPLE),
        ),
        in_blueprint=False,
    ),
)


def default_blueprint(groups: Sequence[SeriesGroup] = GROUPS) -> Any:
    """The default viewer layout, built from ``groups``.

    Main grid: pitch+reference, yaw+reference, control inputs with the saturation
    limits, rotor speeds, loop timing, state; a tab row with the remaining groups and
    the event log.

    Returns
    -------
    rerun.blueprint.Blueprint
    """
    import rerun.blueprint as rrb

    main = [
        rrb.TimeSeriesView(origin=f"/{g.entity}", name=g.title) for g in groups if g.in_blueprint
    ]
    extra: list[Any] = [
        rrb.TimeSeriesView(origin=f"/{g.entity}", name=g.title)
        for g in groups
        if not g.in_blueprint
    ]
    extra.append(rrb.TextLogView(origin="/events", name="Events"))
    return rrb.Blueprint(
        rrb.Vertical(
            rrb.Grid(*main, grid_columns=2),
            rrb.Tabs(*extra),
            row_shares=[3, 1],
        ),
        collapse_panels=True,
    )


# ----------------------------------------------------------------------------- viewer
@dataclass(frozen=True)
class ViewerSpec:
    """How to show the recording live.

    Attributes
    ----------
    mode : str
        "spawn" (native viewer subprocess, bound to 127.0.0.1), "web" (gRPC server and
        web viewer bound to 127.0.0.1) or "connect" (stream to a running viewer).
    url : str
        gRPC URL for "connect".
    grpc_port, web_port : int
        Ports for "spawn"/"web".
    """

    mode: str
    url: str = DEFAULT_CONNECT_URL
    grpc_port: int = 9876
    web_port: int = 9090

    def __post_init__(self) -> None:
        if self.mode not in ("spawn", "web", "connect"):
            raise ConfigError(f"viewer: unknown mode {self.mode!r} (spawn, web or connect URL)")
        if not self.url.startswith(("rerun://", "rerun+http://", "rerun+https://")):
            raise ConfigError(
                f"viewer: URL {self.url!r} must start with rerun://, rerun+http:// or rerun+https://"
            )
        for name in ("grpc_port", "web_port"):
            port = getattr(self, name)
            if not 0 <= port <= 65535:
                raise ConfigError(f"viewer: {name} {port} out of range")


def parse_viewer(words: str | Sequence[str] | None) -> ViewerSpec | None:
    """Parse ``--viewer`` words: ``spawn``, ``web``, ``connect [URL]`` or a bare URL.

    Returns None for None/empty/"none".
    """
    if words is None:
        return None
    parts = words.split() if isinstance(words, str) else list(words)
    if not parts or parts == ["none"]:
        return None
    mode = parts[0]
    if mode.startswith("rerun"):
        parts = ["connect", mode, *parts[1:]]
        mode = "connect"
    if mode == "connect":
        if len(parts) > 2:
            raise ConfigError("viewer: 'connect' takes one URL")
        return ViewerSpec("connect", url=parts[1] if len(parts) == 2 else DEFAULT_CONNECT_URL)
    if len(parts) != 1:
        raise ConfigError(f"viewer: {mode!r} takes no argument")
    return ViewerSpec(mode)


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


def rerun_cli_argv(spec: ViewerSpec, grpc_url: str) -> list[str]:
    """Command line of the viewer subprocess for "spawn" and "web" (all on 127.0.0.1)."""
    exe = rerun_executable()
    if spec.mode == "spawn":
        return [exe, "--bind", "127.0.0.1", "--port", str(spec.grpc_port)]
    if spec.mode == "web":
        # --serve-web with a URL only hosts the web viewer (no browser is opened); the
        # gRPC server is this process's GrpcServerSink, also on 127.0.0.1.
        return [
            exe,
            "--serve-web",
            "--bind",
            "127.0.0.1",
            "--web-viewer-port",
            str(spec.web_port),
            grpc_url,
        ]
    raise ValueError(f"no subprocess for viewer mode {spec.mode!r}")


# ----------------------------------------------------------------------------- sink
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
        Drawn as the ±limit lines of ``/control``.
    viewer : ViewerSpec, optional
        Live viewing; None only saves the file.
    application_id, recording_id : str
        Rerun identifiers (recording id random if None).
    groups : sequence of SeriesGroup
        Grouping and blueprint (default :data:`GROUPS`).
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
    ) -> None:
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
        self.viewer = viewer
        self.viewer_process: subprocess.Popen[bytes] | None = None
        self.viewer_url: str | None = None
        self.web_url: str | None = None
        self.viewer_error: str | None = None
        names = set(schema.names)
        if "t_s" not in names:
            raise ConfigError("rerun sink: schema has no t_s column")
        plan: list[tuple[str, tuple[str, ...]]] = []
        used: set[str] = {"t_s"}
        kept_groups: list[SeriesGroup] = []
        for g in groups:
            series = tuple(s for s in g.series if s[0] in names or s[0] in (LIMIT_POS, LIMIT_NEG))
            if not any(s[0] in names for s in series):
                continue
            kept = SeriesGroup(g.entity, g.title, series, g.in_blueprint)
            kept_groups.append(kept)
            plan.append((g.entity, tuple(s[0] for s in series)))
            used.update(s[0] for s in series)
        self._extras = [n for n in schema.names if n not in used]
        self._plan = plan
        self.groups = tuple(kept_groups)
        self.blueprint = default_blueprint(self.groups)
        self.rec = rr.RecordingStream(application_id, recording_id=recording_id or uuid.uuid4().hex)
        sinks: list[Any] = [rr.FileSink(str(self.path))]
        if viewer is not None:
            sinks.append(self._viewer_sink(viewer))
        self.rec.set_sinks(*sinks, default_blueprint=self.blueprint)
        for g in self.groups:
            self.rec.log(
                g.entity,
                rr.SeriesLines(names=[s[1] for s in g.series], colors=[s[2] for s in g.series]),
                static=True,
            )
        self._closed = False
        self.rows_written = 0
        self.close_timeout_s = 2.0

    def _viewer_sink(self, spec: ViewerSpec) -> Any:
        rr = self._rr
        if spec.mode == "connect":
            self.viewer_url = spec.url
            return rr.GrpcSink(spec.url)
        self.viewer_url = f"rerun+http://127.0.0.1:{spec.grpc_port}/proxy"
        if spec.mode == "spawn":
            self._start_viewer(spec)
            return rr.GrpcSink(self.viewer_url)
        # web: gRPC server in this process on loopback, web viewer subprocess on loopback
        server = rr.GrpcServerSink(bind_ip="127.0.0.1", port=spec.grpc_port)
        self.web_url = f"http://127.0.0.1:{spec.web_port}/?url=" + quote(self.viewer_url, safe="")
        self._start_viewer(spec)
        return server

    def _start_viewer(self, spec: ViewerSpec) -> None:
        assert self.viewer_url is not None
        log = open(self.path.with_name("viewer.log"), "ab")
        try:
            self.viewer_process = subprocess.Popen(
                rerun_cli_argv(spec, self.viewer_url),
                stdin=subprocess.DEVNULL,
                stdout=log,
                stderr=subprocess.STDOUT,
                start_new_session=True,
            )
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

    def write_batch(self, columns: dict[str, np.ndarray]) -> None:
        """Send one batch: one ``send_columns`` per group."""
        rr = self._rr
        t = np.asarray(columns["t_s"], dtype=np.float64)
        n = len(t)
        if n == 0:
            return
        index = [rr.TimeColumn("time", duration=t)]
        lim = self.saturation_v
        for entity, cols in self._plan:
            block = np.empty((n, len(cols)), dtype=np.float64)
            for j, c in enumerate(cols):
                if c == LIMIT_POS:
                    block[:, j] = lim
                elif c == LIMIT_NEG:
                    block[:, j] = -lim
                else:
                    block[:, j] = columns[c]
            self.rec.send_columns(
                entity,
                indexes=index,
                columns=rr.Scalars.columns(scalars=block.ravel()).partition([len(cols)] * n),
            )
        for c in self._extras:
            self.rec.send_columns(
                f"signals/{c}",
                indexes=index,
                columns=rr.Scalars.columns(scalars=np.asarray(columns[c], dtype=np.float64)),
            )
        self.rows_written += n

    def write_events(self, events: list[Event]) -> None:
        """Send events as TextLog rows on ``/events``."""
        if not events:
            return
        rr = self._rr
        level = ["WARN" if e.kind in ("failsafe", "error") else "INFO" for e in events]
        self.rec.send_columns(
            "events",
            indexes=[rr.TimeColumn("time", duration=np.array([e.t_s for e in events]))],
            columns=rr.TextLog.columns(text=[f"[{e.kind}] {e.text}" for e in events], level=level),
        )

    def close(self) -> None:
        """Flush and finalize the ``.rrd`` (idempotent).

        A spawned native viewer keeps running (it holds the data); the web viewer
        subprocess is stopped. The viewer's output goes to ``viewer.log`` beside the .rrd.
        """
        if self._closed:
            return
        self._closed = True
        # bounded: a viewer that went away must not hang the end of the run, nor keep
        # the .rrd from being finalized (rerun raises when a gRPC sink never connected)
        try:
            self.rec.flush(timeout_sec=self.close_timeout_s)
        except RuntimeError as exc:
            self.viewer_error = " ".join(str(exc).split())
        self.rec.disconnect()
        if self.viewer is not None and self.viewer.mode == "web":
            # the web viewer only serves this process's gRPC server, which is gone now;
            # the .rrd stays viewable with `rerun <run_dir>/telemetry.rrd`
            self.stop_viewer()
