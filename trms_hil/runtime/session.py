"""Wiring of one service run: controller, reference, telemetry sinks, loop, ground station.

Used by ``trms-hil serve`` (a rig) and ``trms-hil demo`` (the virtual rig). Each piece
gets only its own configuration section.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import asdict
from pathlib import Path
from typing import Any

from sim.model import TRMSParams
from sim.scenario import Scenario
from trms_hil.control.artifact import artifact_to_dict, check_plant_hash, load_artifact
from trms_hil.control.controller import Controller
from trms_hil.links.base import Link
from trms_hil.runtime.config import signing_for as signing_for  # re-exported
from trms_hil.runtime.loop import LoopConfig, ServiceLoop
from trms_hil.runtime.service import (
    RunSummary,
    ServiceConfig,
    TelemetryAlarm,
    run_service,
)
from trms_hil.telemetry.rundir import RunDir

#: The controller the demo runs by default.
DEFAULT_CONTROLLER = Path(__file__).resolve().parents[1] / "controllers" / "moi.json"


def build_controller(
    path: str | Path, config: ServiceConfig, params: TRMSParams | None = None
) -> tuple[Controller, Any]:
    """Load and validate an artifact for the loop period, check that it was designed for
    the runtime's plant parameters (``plant_hash``), build the runtime controller."""
    params = params if params is not None else TRMSParams()
    art = load_artifact(path, expected_Ts=config.period_s)
    check_plant_hash(art, params.hash(), str(path))
    return Controller(art, params, saturation_v=config.saturation_v), art


def config_for_scenario(
    config: ServiceConfig, scenario: Scenario, *, pacing: str, rerun: bool = True,
    spin: bool = True,
) -> ServiceConfig:
    """``config`` adapted to run ``scenario`` against the virtual rig: the scenario's rate
    and saturation, the given pacing, ``.rrd`` only if both ask for it, and no lockstep
    spinning when the rig is a thread of this process (``spin=False``)."""
    loop = dataclasses.replace(config.loop, rate_hz=scenario.rate_hz, pacing=pacing,
                               lockstep_spin_s=config.loop.lockstep_spin_s if spin else 0.0)  # fmt: skip
    telemetry = dataclasses.replace(config.telemetry, rerun=config.telemetry.rerun and rerun)
    actuators = dataclasses.replace(config.actuators, saturation_v=scenario.actuators.saturation_v)
    return dataclasses.replace(config, loop=loop, telemetry=telemetry, actuators=actuators)


def choose_viewer(words: list[str] | None, configured: str) -> Any:
    """The live Rerun viewer: the ``--viewer`` words, else ``[telemetry] viewer``
    ("none": no viewer)."""
    from trms_hil.telemetry.rerun_sink import parse_viewer

    return parse_viewer(words if words else configured)


def run_session(
    link: Link,
    *,
    controller_path: str | Path,
    scenario: Scenario,
    config: ServiceConfig,
    run_dir: Path | RunDir,
    duration_s: float | None,
    arm: bool = True,
    viewer: Any = None,
    gcs_url: str | None = None,
    metadata_extra: dict[str, Any] | None = None,
    crash: bool = False,
    status: bool = False,
) -> RunSummary:
    """Run the service loop on ``link`` with telemetry into ``run_dir`` (a
    :class:`~trms_hil.telemetry.rundir.RunDir`, or a path created new here); ``status``:
    draw the live status line (see :func:`~trms_hil.runtime.service.run_service`)."""
    from trms_hil.telemetry.archive import run_metadata
    from trms_hil.telemetry.session import open_recorder

    controller, art = build_controller(controller_path, config)
    url = config.gcs.url if gcs_url is None else gcs_url
    # before anything is written: a refused ground-station link leaves no run behind
    try:
        gcs_signing = signing_for(url, config.link, "gcs") if url else None
    except BaseException:
        if isinstance(run_dir, RunDir):
            run_dir.discard_if_empty()
        raise
    if not isinstance(run_dir, RunDir):
        run_dir = RunDir.create(run_dir)
    meta = run_metadata(
        config=_jsonable(asdict(config)),
        scenario=_jsonable(asdict(scenario)),
        controller={"path": str(controller_path), "artifact": artifact_to_dict(art)},
        seed=scenario.seed,
        link=link.url,
        extra=metadata_extra,
    )
    lockstep = config.loop.pacing == "lockstep"
    alarm = TelemetryAlarm()
    recorder = open_recorder(run_dir, metadata=meta, rerun=config.telemetry.rerun, viewer=viewer,
                             saturation_v=config.saturation_v, period_s=config.period_s,
                             capacity=1 << 17 if lockstep else 1 << 16,
                             on_error=alarm.report)  # fmt: skip
    loop = ServiceLoop(
        link,
        controller,
        scenario.reference_at,
        LoopConfig(period_s=config.period_s, limits=config.safety,
                   arm_timeout_s=config.loop.arm_timeout_s),
        recorder,
    )
    gcs = None
    if url:
        from trms_hil.runtime.gcs import GroundStation, standard_params

        try:
            gcs = GroundStation(url, loop, standard_params(loop),
                                system_id=config.gcs.system_id,
                                attitude_rate_hz=config.gcs.attitude_rate_hz,
                                values_rate_hz=config.gcs.values_rate_hz,
                                signing=gcs_signing,
                                allowed_ids=config.gcs.ground_station_ids)  # fmt: skip
        except BaseException:
            recorder.close()
            raise
    return run_service(link, loop, config, run_dir=run_dir, recorder=recorder,
                       duration_s=duration_s, arm=arm, gcs=gcs, alarm=alarm,
                       crash=crash, status=status)  # fmt: skip


def _jsonable(obj: Any) -> Any:
    return json.loads(json.dumps(obj, default=str))
