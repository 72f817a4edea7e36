"""One set of bounds: every ground-station parameter's bounds are its field spec's (the
configuration file's) and lie within what the wire carries, and every field of every
validated dataclass has its spec (unit, bounds, default, doc).

The bounds are exercised, not only compared: each parameter's lowest and highest value
are taken by a PARAM_SET over real UDP and by the configuration file, the next float
beyond either is refused by both."""

from __future__ import annotations

import dataclasses
import importlib
import math
import pkgutil
import socket
import time

import numpy as np
import pytest

import sim
import trms_hil
from firmware_iface.mavlink.codec import MAV, MavlinkCodec
from firmware_iface.units import ANGLE_MAX_RAD, RATE_MAX_RAD_S, ROTOR_MAX_RAD_S, VOLTAGE_MAX_V
from sim.errors import ConfigError
from sim.scenario import load_scenario
from sim.validate import SPEC, FieldSpec, spec_of
from trms_hil.links.inproc import InprocLink
from trms_hil.runtime.gcs import GroundStation, standard_params
from trms_hil.runtime.loop import LoopConfig, ServiceLoop
from trms_hil.runtime.service import ActuatorsSection, ServiceConfig, parse_service_config
from trms_hil.runtime.session import build_controller
from trms_hil.runtime.state import SafetyLimits, Tunables, max_timeout_periods

#: Where a tunable lives in the configuration file ([safety] for the limits).
FILE_FIELD = {
    "pitch_limit_rad": ("safety", SafetyLimits),
    "yaw_limit_rad": ("safety", SafetyLimits),
    "sensor_timeout_periods": ("safety", SafetyLimits),
}
#: What the wire carries for the quantity a limit bounds (firmware_iface.units).
WIRE_MAX = {
    "pitch_limit_rad": ANGLE_MAX_RAD,
    "yaw_limit_rad": ANGLE_MAX_RAD,
    "rate_limit_rad_s": RATE_MAX_RAD_S,
    "rotor_limit_rad_s": ROTOR_MAX_RAD_S,
    "saturation_v": VOLTAGE_MAX_V,
}


@pytest.fixture
def loop(servo_artifact):
    sc = load_scenario("default")
    ctrl, _ = build_controller(servo_artifact, ServiceConfig())
    lp = ServiceLoop(InprocLink(sc), ctrl, sc.reference_at, LoopConfig())
    lp.ingest(lp.link.recv(0.0))
    lp.cycle(0.0)
    return lp


def test_every_param_has_its_field_spec_bounds_within_the_wire(loop):
    params = standard_params(loop)
    assert {p.field for p in params} == {f.name for f in dataclasses.fields(Tunables)}
    for p in params:
        spec = spec_of(Tunables, p.field)
        hi = spec.hi
        if p.field == "sensor_timeout_periods":  # also at most 1 s at the loop's rate
            hi = min(spec.hi, max_timeout_periods(loop.config.period_s))
        assert (p.lo, p.hi) == (spec.lo, hi), p
        assert p.integer == (spec.kind == "int"), p
        if p.field in FILE_FIELD:  # the file's spec is the very same
            _section, cls = FILE_FIELD[p.field]
            assert spec_of(cls, p.field) == spec, p
        if p.field in WIRE_MAX:
            assert p.hi <= WIRE_MAX[p.field], p
    # the file's limits of the wire's quantities: exactly the wire's range
    assert spec_of(SafetyLimits, "rate_limit_rad_s").hi == RATE_MAX_RAD_S
    assert spec_of(SafetyLimits, "rotor_limit_rad_s").hi == ROTOR_MAX_RAD_S
    assert spec_of(ActuatorsSection, "saturation_v").hi == VOLTAGE_MAX_V


def _values(p) -> list[tuple[float, bool]]:
    """The bounds and the next values beyond, as PARAM_SET carries them (float32: the
    float32 values next to each bound, inside and outside)."""
    if p.integer:
        return [(p.lo, True), (p.hi, True), (p.lo - 1, False), (p.hi + 1, False)]

    def f32(v: float, toward: float) -> float:
        x = np.float32(v)
        if (float(x) > v) if toward < v else (float(x) < v):  # rounded outside: step inside
            x = np.nextafter(x, np.float32(toward))
        return float(x)

    lo_in, hi_in = f32(p.lo, math.inf), f32(p.hi, -math.inf)
    lo_out = float(np.nextafter(np.float32(lo_in), np.float32(-math.inf)))
    hi_out = float(np.nextafter(np.float32(hi_in), np.float32(math.inf)))
    return [(lo_in, True), (hi_in, True), (lo_out, False), (hi_out, False)]


def test_each_bound_is_taken_and_the_next_value_refused_by_gcs_and_file(loop):
    """Disarmed (no tightening-only rule): PARAM_SET of lo and hi is taken, of the next
    value beyond refused; the configuration file likewise."""
    gcs = GroundStation("mavlink:udpin:127.0.0.1:0", loop, standard_params(loop))
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    codec = MavlinkCodec(255, 190)
    port = gcs.endpoint.local_address[1]
    try:
        for p in standard_params(loop):
            for v, ok in _values(p):
                before = (gcs.counters.params_set, gcs.counters.params_refused)
                sock.sendto(codec.encode_message(MAV.MAVLink_param_set_message(
                    1, 1, p.name.encode(), v, 9)), ("127.0.0.1", port))  # fmt: skip
                deadline = time.monotonic() + 2
                while (gcs.counters.params_set, gcs.counters.params_refused) == before:
                    assert time.monotonic() < deadline, (p, v)
                    gcs.poll(0.0)
                    time.sleep(0.001)  # a real socket (no test clock here)
                taken = gcs.counters.params_set > before[0]
                assert taken == ok, (p.name, v)
                if p.field in FILE_FIELD:
                    section, _ = FILE_FIELD[p.field]
                    fv = int(v) if p.integer else v
                    if ok:
                        cfg = parse_service_config({section: {p.field: fv}})
                        assert getattr(getattr(cfg, section), p.field) == fv
                    else:
                        with pytest.raises(ConfigError, match=p.field):
                            parse_service_config({section: {p.field: fv}})
                loop.propose(Tunables())  # back to the defaults for the next value
                loop.cycle(0.0)
    finally:
        gcs.close()
        sock.close()


# ------------------------------------------------------------------ every field
def _validated_dataclasses() -> dict[str, type]:
    """Every dataclass of sim and trms_hil with at least one field spec."""
    found: dict[str, type] = {}
    for pkg in (sim, trms_hil):
        for m in pkgutil.walk_packages(pkg.__path__, pkg.__name__ + "."):
            if m.name.endswith("__main__"):
                continue
            mod = importlib.import_module(m.name)
            for obj in vars(mod).values():
                if (isinstance(obj, type) and dataclasses.is_dataclass(obj)
                        and obj.__module__ == mod.__name__
                        and any(SPEC in f.metadata for f in dataclasses.fields(obj))):  # fmt: skip
                    found[f"{obj.__module__}.{obj.__qualname__}"] = obj
    return found


def test_every_field_of_every_validated_dataclass_has_unit_bounds_default_and_doc():
    found = _validated_dataclasses()
    # the sections of the service config, the rig config, the scenario's actuators,
    # the faults and the loop's tunables and limits at least
    for name in ("trms_hil.runtime.config.LoopSection", "trms_hil.runtime.state.Tunables",
                 "trms_hil.runtime.state.SafetyLimits", "sim.rig.RigConfig",
                 "sim.faults.WireFaultSpec", "sim.scenario.ActuatorSpec"):  # fmt: skip
        assert name in found, sorted(found)
    problems = []
    for name, cls in sorted(found.items()):
        for f in dataclasses.fields(cls):
            spec: FieldSpec | None = f.metadata.get(SPEC)
            where = f"{name}.{f.name}"
            if spec is None:
                fac = f.default_factory
                if not (isinstance(fac, type) and dataclasses.is_dataclass(fac)):
                    problems.append(f"{where}: no field spec")
                continue
            if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
                problems.append(f"{where}: no default")
            if not spec.doc:
                problems.append(f"{where}: no doc")
            if spec.kind in ("float", "int", "ints"):
                if not spec.unit:
                    problems.append(f"{where}: no unit")
                if spec.lo is None or spec.hi is None:
                    problems.append(f"{where}: unbounded ({spec.bounds_text()})")
                if f.default is not None and f.default is not dataclasses.MISSING:
                    spec.check(f.default, where)  # the default within its own bounds
            if spec.kind == "str" and spec.choices is not None and f.default is not None:
                assert f.default in spec.choices, where
    assert problems == []
