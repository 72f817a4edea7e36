"""Scenario files: references, sensors, actuators, disturbances, drop-outs, perturbations.

A scenario is a TOML file parsed once into the frozen :class:`Scenario`. Shipped scenarios
live in ``sim/scenarios/`` and are loaded by name (``"default"``, ``"paper_disturbances"``,
...) or by path. Every field has a unit in its name, a default and a validation rule;
an unknown key, a wrong type or a non-finite number is a :class:`ConfigError` naming the
field. The format is documented in ``docs/scenarios.md``.
"""

from __future__ import annotations

import bisect
import dataclasses
import itertools
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from firmware_iface.units import VOLTAGE_MAX_V
from sim.errors import ConfigError
from sim.model import VARIANTS, TRMSParams, load_params
from sim.tomlfile import read_toml
from sim.validate import MAX_INT, FieldSpec, check_fields, from_table, number

__all__ = [
    "ActuatorSpec",
    "Disturbance",
    "DisturbanceWindow",
    "Dropout",
    "PerturbationSpec",
    "PlantSpec",
    "Reference",
    "Scenario",
    "SensorSpec",
    "available_scenarios",
    "dump_scenario",
    "load_scenario",
    "parse_scenario",
]

SCENARIO_DIR = Path(__file__).with_name("scenarios")
ENCODER_4096_RAD = 2.0 * math.pi / 4096.0


# ------------------------------------------------------------------ validation helpers
class _Table:
    """Typed access to one TOML table that reports unknown keys and bad values."""

    def __init__(self, data: Any, where: str) -> None:
        if not isinstance(data, Mapping):
            raise ConfigError(f"{where}: expected a table, got {type(data).__name__}")
        self.data = dict(data)
        self.where = where
        self.used: set[str] = set()

    def _get(self, key: str, default: Any) -> Any:
        self.used.add(key)
        return self.data.get(key, default)

    def number(
        self,
        key: str,
        default: float,
        *,
        lo: float | None = None,
        hi: float | None = None,
        lo_open: bool = False,
    ) -> float:
        # the one validation layer (sim.validate) checks type, finiteness and bounds
        spec = FieldSpec("float", "", lo, hi, lo_open)
        return float(spec.check(self._get(key, default), f"{self.where}.{key}"))

    def integer(self, key: str, default: int, *, lo: int | None = None) -> int:
        spec = FieldSpec("int", "", lo, MAX_INT)
        return int(spec.check(self._get(key, default), f"{self.where}.{key}"))

    def string(self, key: str, default: str, choices: tuple[str, ...] | None = None) -> str:
        v = self._get(key, default)
        if not isinstance(v, str):
            raise ConfigError(f"{self.where}.{key}: expected a string, got {v!r}")
        if choices is not None and v not in choices:
            raise ConfigError(f"{self.where}.{key}: must be one of {', '.join(choices)}; got {v!r}")
        return v

    def numbers(self, key: str, default: list[float]) -> tuple[float, ...]:
        v = self._get(key, default)
        if not isinstance(v, list):
            raise ConfigError(f"{self.where}.{key}: expected a list of numbers, got {v!r}")
        out = []
        for i, e in enumerate(v):
            if isinstance(e, bool) or not isinstance(e, int | float) or not math.isfinite(e):
                raise ConfigError(f"{self.where}.{key}[{i}]: expected a finite number, got {e!r}")
            out.append(float(e))
        return tuple(out)

    def table(self, key: str) -> _Table:
        return _Table(self._get(key, {}), f"{self.where}.{key}")

    def tables(self, key: str) -> list[_Table]:
        v = self._get(key, [])
        if not isinstance(v, list):
            raise ConfigError(f"{self.where}.{key}: expected an array of tables, got {v!r}")
        return [_Table(e, f"{self.where}.{key}[{i}]") for i, e in enumerate(v)]

    def done(self) -> None:
        unknown = sorted(set(self.data) - self.used)
        if unknown:
            raise ConfigError(f"{self.where}: unknown field {unknown[0]!r}")


# ------------------------------------------------------------------ dataclasses
@dataclass(frozen=True)
class AxisSteps:
    """Piecewise-constant reference of one axis: ``values_rad[i]`` from ``times_s[i]`` on."""

    initial_rad: float = 0.0
    times_s: tuple[float, ...] = ()
    values_rad: tuple[float, ...] = ()

    def value_at(self, t_s: float) -> float:
        i = bisect.bisect_right(self.times_s, t_s)
        return self.initial_rad if i == 0 else self.values_rad[i - 1]


@dataclass(frozen=True)
class Reference:
    """Step references of both axes [rad]."""

    pitch: AxisSteps = AxisSteps()
    yaw: AxisSteps = AxisSteps()

    def reference_at(self, t_s: float) -> tuple[float, float]:
        """(pitch_rad, yaw_rad) at time ``t_s``."""
        return self.pitch.value_at(t_s), self.yaw.value_at(t_s)

    @property
    def step_times_s(self) -> tuple[float, ...]:
        """All step instants of both axes, sorted."""
        return tuple(sorted(set(self.pitch.times_s) | set(self.yaw.times_s)))


@dataclass(frozen=True)
class SensorSpec:
    """Measurement model: encoder quantization, Gaussian noise, delay."""

    encoder_resolution_rad: float = ENCODER_4096_RAD
    noise_std_rad: tuple[float, float] = (0.0, 0.0)
    rate_noise_std_rad_s: tuple[float, float] = (0.0, 0.0)
    rotor_speed_noise_std_rad_s: float = 0.0
    delay_s: float = 0.0


@dataclass(frozen=True)
class ActuatorSpec:
    """Actuator model: symmetric voltage saturation, and the actuator path after the
    firmware (:class:`sim.model.ActuatorPath`): a transport delay of the commands and a
    first-order low-pass filter on the motor voltages, both off by default."""

    saturation_v: float = number(2.5, unit="V", lo=0.0, lo_open=True, hi=VOLTAGE_MAX_V,
                                 doc="symmetric limit of the motor drive")  # fmt: skip
    delay_s: float = number(0.0, unit="s", lo=0.0, hi=1.0,
                            doc="transport delay of the commands to the motors, rounded to "
                                "whole periods (0 = none)")  # fmt: skip
    filter_cutoff_hz: float = number(0.0, unit="Hz", lo=0.0, hi=10000.0,
                                     doc="cutoff of the first-order (Butterworth) low-pass "
                                         "on the motor voltages (0 = no filter)")  # fmt: skip

    def __post_init__(self) -> None:
        check_fields(self, "actuators")


@dataclass(frozen=True)
class Disturbance:
    """Disturbance in force at one instant: plant-input voltage and axis torque."""

    voltage_v: tuple[float, float] = (0.0, 0.0)
    torque_nm: tuple[float, float] = (0.0, 0.0)


@dataclass(frozen=True)
class DisturbanceWindow:
    """A disturbance active for ``start_s <= t < end_s``.

    ``kind`` is ``"input_voltage"`` (added to the motor voltages after saturation, the
    ``d`` of the paper's Eq. 30 with ``Gd = I``) or ``"torque"`` (added to the pitch and yaw
    torque balances).
    """

    start_s: float
    end_s: float
    kind: str
    pitch: float
    yaw: float


@dataclass(frozen=True)
class Dropout:
    """No sensor frame is sent for ``start_s <= t < end_s``."""

    start_s: float
    end_s: float


@dataclass(frozen=True)
class PerturbationSpec:
    """Uniform relative perturbation of every physical parameter (0 = nominal plant)."""

    relative: float = 0.0
    seed: int = 0


@dataclass(frozen=True)
class PlantSpec:
    """The scenario's own plant (TOML table ``[plant]``).

    Attributes
    ----------
    params : TRMSParams or None
        The parameter file named by ``parameters`` (the format of ``trms-hil model params
        --out``), read when the scenario is parsed; it replaces the base parameters
        (nominal, or what the caller passes). None: the base parameters.
    parameters_file : str
        The file as written in the scenario (relative to the scenario file), for messages
        and for writing the scenario back.
    scale : tuple of (name, factor)
        ``[plant.scale]``: per-parameter factors (finite, > 0) applied after the file, e.g.
        ``k2 = 1.1``; any field of :class:`~sim.model.TRMSParams`.
    """

    params: TRMSParams | None = None
    parameters_file: str = ""
    scale: tuple[tuple[str, float], ...] = ()

    def apply(self, base: TRMSParams) -> TRMSParams:
        """The plant of this spec given the caller's ``base`` parameters."""
        p = self.params if self.params is not None else base
        if not self.scale:
            return p
        return p.replace(**{name: getattr(p, name) * k for name, k in self.scale})


@dataclass(frozen=True)
class Scenario:
    """One experiment: timing, references, sensor/actuator models, faults.

    Notes
    -----
    Build with :func:`load_scenario` or :func:`parse_scenario`; all times in seconds,
    angles in radians, voltages in volts, torques in N·m.
    """

    name: str = "unnamed"
    description: str = ""
    duration_s: float = 80.0
    rate_hz: float = 100.0
    seed: int = 0
    plant_variant: int = 6
    substeps: int = 4
    reference: Reference = Reference()
    sensors: SensorSpec = SensorSpec()
    actuators: ActuatorSpec = ActuatorSpec()
    disturbances: tuple[DisturbanceWindow, ...] = ()
    dropouts: tuple[Dropout, ...] = ()
    perturbation: PerturbationSpec = PerturbationSpec()
    plant: PlantSpec = PlantSpec()
    source: str = field(default="", compare=False)

    @property
    def period_s(self) -> float:
        """Control period [s]."""
        return 1.0 / self.rate_hz

    @property
    def n_steps(self) -> int:
        """Number of control periods in the run."""
        return round(self.duration_s * self.rate_hz)

    def reference_at(self, t_s: float) -> tuple[float, float]:
        """(pitch_rad, yaw_rad) reference at ``t_s``."""
        return self.reference.reference_at(t_s)

    def disturbance_at(self, t_s: float) -> Disturbance:
        """Sum of the disturbance windows active at ``t_s``."""
        v1 = v2 = m1 = m2 = 0.0
        for w in self.disturbances:
            if w.start_s <= t_s < w.end_s:
                if w.kind == "input_voltage":
                    v1 += w.pitch
                    v2 += w.yaw
                else:
                    m1 += w.pitch
                    m2 += w.yaw
        return Disturbance(voltage_v=(v1, v2), torque_nm=(m1, m2))

    def in_dropout(self, t_s: float) -> bool:
        """True if the sensor is silent at ``t_s``."""
        return any(d.start_s <= t_s < d.end_s for d in self.dropouts)

    def plant_params(self, base: TRMSParams | None = None) -> TRMSParams:
        """The plant's parameters.

        ``base`` (nominal by default), replaced by the ``[plant]`` parameter file if the
        scenario names one, times the ``[plant.scale]`` factors, then perturbed by
        ``[perturbation]`` if requested.
        """
        p = self.plant.apply(base if base is not None else TRMSParams())
        if self.perturbation.relative == 0.0:
            return p
        rng = np.random.default_rng(self.perturbation.seed)
        return p.perturbed(rng, self.perturbation.relative)

    def for_plant(self, params: TRMSParams, seed: int | None = None) -> Scenario:
        """This scenario on exactly ``params`` (no file, scale or perturbation on top), with
        the sensor-noise ``seed`` if given: how a campaign plant is replayed."""
        return dataclasses.replace(
            self,
            plant=PlantSpec(params=params),
            perturbation=PerturbationSpec(),
            seed=self.seed if seed is None else seed,
        )


# ------------------------------------------------------------------ parsing
def _axis(t: _Table) -> AxisSteps:
    initial = t.number("initial_rad", 0.0, lo=-math.pi, hi=math.pi)
    times = t.numbers("times_s", [])
    values = t.numbers("values_rad", [])
    t.done()
    if len(times) != len(values):
        raise ConfigError(
            f"{t.where}: times_s and values_rad differ in length ({len(times)} vs {len(values)})"
        )
    if any(b <= a for a, b in itertools.pairwise(times)):
        raise ConfigError(f"{t.where}.times_s: must be strictly increasing")
    if any(x < 0 for x in times):
        raise ConfigError(f"{t.where}.times_s: must be >= 0")
    if any(abs(v) > math.pi for v in (initial, *values)):
        raise ConfigError(f"{t.where}.values_rad: |value| must be <= pi")
    return AxisSteps(initial_rad=initial, times_s=times, values_rad=values)


def _pair(t: _Table, key: str, default: tuple[float, float], lo: float = 0.0) -> tuple[float, float]:
    v = t.numbers(key, list(default))
    if len(v) != 2:
        raise ConfigError(f"{t.where}.{key}: expected [pitch, yaw], got {len(v)} values")
    if any(x < lo for x in v):
        raise ConfigError(f"{t.where}.{key}: values must be >= {lo}")
    return (v[0], v[1])


def _plant(t: _Table, base_dir: Path | None) -> PlantSpec:
    file = t.string("parameters", "")
    params = None
    if file:
        path = Path(file)
        if not path.is_absolute() and base_dir is not None:
            path = base_dir / path
        try:
            params = load_params(path)
        except ConfigError as exc:
            raise ConfigError(f"{t.where}.parameters: {exc}") from None
    st = t.table("scale")
    names = {f.name for f in dataclasses.fields(TRMSParams)}
    scale = []
    for key in st.data:
        if key not in names:
            raise ConfigError(f"{st.where}: unknown parameter {key!r}")
        k = st.number(key, 1.0, lo=0.0, lo_open=True)
        scale.append((key, k))
    st.done()
    t.done()
    spec = PlantSpec(params=params, parameters_file=file, scale=tuple(scale))
    try:
        spec.apply(TRMSParams())
    except ConfigError as exc:
        raise ConfigError(f"{st.where}: {exc}") from None
    return spec


def parse_scenario(
    data: Mapping[str, Any], where: str = "scenario", base_dir: str | Path | None = None
) -> Scenario:
    """Validate a parsed TOML document and build the :class:`Scenario`.

    ``base_dir`` is where a relative ``[plant] parameters`` file is looked up (the scenario
    file's folder; default the current directory).
    """
    root = _Table(data, where)
    sc = root.table("scenario")
    name = sc.string("name", "unnamed")
    description = sc.string("description", "")
    duration_s = sc.number("duration_s", 80.0, lo=0.0, lo_open=True, hi=86400.0)
    rate_hz = sc.number("rate_hz", 100.0, lo=1.0, hi=10000.0)
    seed = sc.integer("seed", 0, lo=0)
    variant = sc.integer("plant_variant", 6)
    if variant not in VARIANTS:
        raise ConfigError(f"{sc.where}.plant_variant: must be 6 or 7, got {variant}")
    substeps = sc.integer("substeps", 4, lo=1)
    sc.done()

    ref = root.table("reference")
    reference = Reference(pitch=_axis(ref.table("pitch")), yaw=_axis(ref.table("yaw")))
    ref.done()

    se = root.table("sensors")
    sensors = SensorSpec(
        encoder_resolution_rad=se.number("encoder_resolution_rad", ENCODER_4096_RAD, lo=0.0),
        noise_std_rad=_pair(se, "noise_std_rad", (0.0, 0.0)),
        rate_noise_std_rad_s=_pair(se, "rate_noise_std_rad_s", (0.0, 0.0)),
        rotor_speed_noise_std_rad_s=se.number("rotor_speed_noise_std_rad_s", 0.0, lo=0.0),
        delay_s=se.number("delay_s", 0.0, lo=0.0, hi=1.0),
    )
    se.done()

    actuators = from_table(ActuatorSpec, root._get("actuators", {}), f"{where}.actuators")

    disturbances = []
    for t in root.tables("disturbance"):
        w = DisturbanceWindow(
            start_s=t.number("start_s", 0.0, lo=0.0),
            end_s=t.number("end_s", duration_s, lo=0.0),
            kind=t.string("kind", "input_voltage", ("input_voltage", "torque")),
            pitch=t.number("pitch", 0.0),
            yaw=t.number("yaw", 0.0),
        )
        t.done()
        if w.end_s <= w.start_s:
            raise ConfigError(f"{t.where}: end_s must be > start_s")
        disturbances.append(w)

    dropouts = []
    for t in root.tables("dropout"):
        d = Dropout(start_s=t.number("start_s", 0.0, lo=0.0), end_s=t.number("end_s", 0.0, lo=0.0))
        t.done()
        if d.end_s <= d.start_s:
            raise ConfigError(f"{t.where}: end_s must be > start_s")
        dropouts.append(d)

    pe = root.table("perturbation")
    perturbation = PerturbationSpec(
        relative=pe.number("relative", 0.0, lo=0.0, hi=0.5),
        seed=pe.integer("seed", 0, lo=0),
    )
    pe.done()
    plant = _plant(root.table("plant"), Path(base_dir) if base_dir is not None else None)
    root.done()
    return Scenario(
        name=name,
        description=description,
        duration_s=duration_s,
        rate_hz=rate_hz,
        seed=seed,
        plant_variant=variant,
        substeps=substeps,
        reference=reference,
        sensors=sensors,
        actuators=actuators,
        disturbances=tuple(disturbances),
        dropouts=tuple(dropouts),
        perturbation=perturbation,
        plant=plant,
        source=where,
    )


def available_scenarios() -> tuple[str, ...]:
    """Names of the shipped scenarios."""
    return tuple(sorted(p.stem for p in SCENARIO_DIR.glob("*.toml")))


def load_scenario(name_or_path: str | Path = "default") -> Scenario:
    """Load a shipped scenario by name, or a scenario file by path."""
    text = str(name_or_path)
    path = Path(text)
    if not text.endswith(".toml") and path.parent == Path(".") and "/" not in text:
        path = SCENARIO_DIR / f"{text}.toml"
        if not path.exists():
            raise ConfigError(
                f"unknown scenario {text!r}; shipped: {', '.join(available_scenarios())}"
            )
    return parse_scenario(read_toml(path, "scenario file"), where=str(path), base_dir=path.parent)


# ------------------------------------------------------------------ writing
def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if not math.isfinite(v):
            raise ConfigError(f"cannot write the non-finite number {v!r} to a scenario file")
        return repr(v)
    if isinstance(v, str):
        esc = v.replace("\\", "\\\\").replace('"', '\\"').replace("\n", "\\n")
        return '"' + esc.replace("\t", "\\t").replace("\r", "\\r") + '"'
    if isinstance(v, tuple | list):
        return "[" + ", ".join(_toml_value(e) for e in v) + "]"
    raise TypeError(f"no TOML form for {v!r}")


def dump_scenario(sc: Scenario, parameters_file: str | None = None) -> str:
    """The TOML text of ``sc`` (``parse_scenario`` of it gives ``sc`` back).

    A plant given as parameters (``for_plant``) is written as ``[plant] parameters =
    parameters_file``: the caller writes that file (``sim.model.save_params``) beside it.
    """
    lines = ["# Written by sim.scenario.dump_scenario", "[scenario]"]
    for key in ("name", "description", "duration_s", "rate_hz", "seed", "plant_variant",
                "substeps"):  # fmt: skip
        lines.append(f"{key} = {_toml_value(getattr(sc, key))}")
    for axis in ("pitch", "yaw"):
        a = getattr(sc.reference, axis)
        lines += [f"\n[reference.{axis}]", f"initial_rad = {_toml_value(a.initial_rad)}",
                  f"times_s = {_toml_value(a.times_s)}", f"values_rad = {_toml_value(a.values_rad)}"]  # fmt: skip
    s = sc.sensors
    lines += ["\n[sensors]"] + [
        f"{k} = {_toml_value(getattr(s, k))}"
        for k in ("encoder_resolution_rad", "noise_std_rad", "rate_noise_std_rad_s",
                  "rotor_speed_noise_std_rad_s", "delay_s")
    ]
    lines += ["\n[actuators]"] + [
        f"{k} = {_toml_value(getattr(sc.actuators, k))}"
        for k in ("saturation_v", "delay_s", "filter_cutoff_hz")
    ]
    for w in sc.disturbances:
        lines += ["\n[[disturbance]]"] + [
            f"{k} = {_toml_value(getattr(w, k))}" for k in ("kind", "start_s", "end_s", "pitch", "yaw")
        ]
    for d in sc.dropouts:
        lines += ["\n[[dropout]]", f"start_s = {_toml_value(d.start_s)}", f"end_s = {_toml_value(d.end_s)}"]
    pe = sc.perturbation
    lines += ["\n[perturbation]", f"relative = {_toml_value(pe.relative)}", f"seed = {pe.seed}"]
    pl = sc.plant
    file = pl.parameters_file if parameters_file is None else parameters_file
    if pl.params is not None and not file:
        raise ConfigError("dump_scenario: a plant given as parameters needs parameters_file")
    if pl.params is not None or pl.scale:
        lines.append("\n[plant]")
        if pl.params is not None:
            lines.append(f"parameters = {_toml_value(file)}")
        if pl.scale:
            lines.append("\n[plant.scale]")
            lines += [f"{k} = {_toml_value(v)}" for k, v in pl.scale]
    return "\n".join(lines) + "\n"
