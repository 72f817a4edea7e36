"""Wiring of one service run: controller, reference, telemetry sinks, loop, ground station.

Used by ``trms-hil serve`` (a rig) and ``trms-hil demo`` (the virtual rig). Each piece
gets only its own configuration section.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import asdict
from pathlib import Path
from typing import Any

from sim.model import TRMSParams
from sim.scenario import Scenario
from trms_hil.control.artifact import load_artifact
from trms_hil.control.controller import Controller
from trms_hil.links.base import Link
from trms_hil.runtime.loop import LoopConfig, ServiceLoop
from trms_hil.runtime.service import RunSummary, ServiceConfig, run_service

#: The controller the demo runs by default.
DEFAULT_CONTROLLER = Path(__file__).resolve().parents[1] / "controllers" / "moi.json"


def build_controller(path: str | Path, config: ServiceConfig) -> tuple[Controller, Any]:
    """Load and validate an artifact for the loop period; build the runtime controller."""
    art = load_artifact(path, expected_Ts=config.period_s)
    return Controller(art, TRMSParams(), saturation_v=config.saturation_v), art


def scaled_reference(
    scenario: Scenario, gains: list[float]
) -> Callable[[float], tuple[float, float]]:
    """The scenario's references times the (ground-station tunable) gains."""

    def reference(t_s: float) -> tuple[float, float]:
        r = scenario.reference_at(t_s)
        return (r[0] * gains[0], r[1] * gains[1])

    return reference


def run_session(
    link: Link,
    *,
    controller_path: str | Path,
    scenario: Scenario,
    config: ServiceConfig,
    run_dir: Path,
    duration_s: float | None,
    arm: bool = True,
    viewer: Any = None,
    gcs_url: str | None = None,
    metadata_extra: dict[str, Any] | None = None,
) -> RunSummary:
    """Run the service loop on ``link`` with telemetry into ``run_dir``."""
    from trms_hil.telemetry.archive import ArchiveSink, run_metadata
    from trms_hil.telemetry.recorder import Recorder
    from trms_hil.telemetry.schema import LOOP_SCHEMA

    controller, art = build_controller(controller_path, config)
    run_dir.mkdir(parents=True, exist_ok=True)
    meta = run_metadata(
        config=_jsonable(asdict(config)),
        scenario=_jsonable(asdict(scenario)),
        controller={"path": str(controller_path), "kind": art.kind, "gamma": art.gamma},
        seed=scenario.seed,
        link=link.url,
        extra=metadata_extra,
    )
    sinks: list[Any] = [ArchiveSink(run_dir, LOOP_SCHEMA, meta)]
    if config.telemetry.rerun:
        from trms_hil.telemetry.rerun_sink import RerunSink

        sinks.append(RerunSink(run_dir, LOOP_SCHEMA, saturation_v=config.saturation_v,
                               viewer=viewer))  # fmt: skip
    lockstep = config.loop.pacing == "lockstep"
    # In lockstep the recorder is drained by its thread as usual; rows are never lost
    # because the queue holds 65 s at 1 kHz and the writer keeps up (see bench telemetry).
    recorder = Recorder(LOOP_SCHEMA, sinks, capacity=1 << 17 if lockstep else 1 << 16)
    gains = [1.0, 1.0]
    loop = ServiceLoop(
        link,
        controller,
        scaled_reference(scenario, gains),
        LoopConfig(period_s=config.period_s, limits=config.safety),
        recorder,
    )
    gcs = None
    url = config.gcs.url if gcs_url is None else gcs_url
    if url:
        from trms_hil.runtime.gcs import GroundStation, standard_params

        gcs = GroundStation(url, loop, standard_params(loop, gains),
                            system_id=config.gcs.system_id,
                            attitude_rate_hz=config.gcs.attitude_rate_hz,
                            signing_key=config.link.signing_key or None)  # fmt: skip
    return run_service(link, loop, config, run_dir=run_dir, recorder=recorder,
                       duration_s=duration_s, arm=arm, gcs=gcs)  # fmt: skip


def _jsonable(obj: Any) -> Any:
    return json.loads(json.dumps(obj, default=str))
