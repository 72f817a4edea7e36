"""The versioned JSON controller artifact: format, validation, save and load.

Format (schema 1), keys in this order::

    schema        1
    kind          "hinf_moi" | "hinf_lsc" | "hinf_mixsyn" | "pid"
                  | "lqi" (the reference servo of trms_hil.design.lqi, tests only)
    Ts            sampling period [s]
    A, B, C, D    discrete controller, e = [r_pitch, r_yaw, y_pitch, y_yaw] -> [u1, u2]
                  (all signs included; for "ndi" structure the output is the NDI's
                  virtual input v [V], for "linear" it is u - u0 [V])
    design_plant  {"A", "B", "C", "D", ...}: the discrete plant (v or u - u0 -> [θ, φ])
                  the controller was verified on
    gamma         achieved H∞ norm (null for PID)
    structure     "ndi" | "linear"
    u0            [u1, u2] trim voltage added for the "linear" structure (default [0, 0])
    antiwindup    {"method": "observer", "L": [[...]] | null, "q": 1.0, "r": 1.0,
                  "L_for": "sha256"} or {"method": "none"}; L null = computed when the
                  runtime Controller is built (Riccati, see
                  trms_hil.control.statespace.antiwindup_gain; the designers store it);
                  L_for (written with L) fingerprints the A, C, q, r it belongs to: a file
                  whose A or C was edited after is refused (delete L to recompute it)
    pid           optional, kind "pid": {"pitch": {kp, ki, kd, tf_s, tt_s,
                  setpoint_weight}, "yaw": {...}}; the runtime then runs the PID law (with
                  back-calculation) and A..D is its realization (pid_realization)
    weights, spec, achieved   free-form objects from the design
    plant_hash    sha256 of the nominal TRMSParams (TRMSParams.hash())
    versions      library versions {"numpy": ..., "slycot": ...}
    created_utc   ISO 8601 time
    (any further keys are kept verbatim in ``extra``)

Loading refuses, with one line naming file and field: unreadable or non-JSON files, files
over 4 MiB or nested deeper than 32 levels (``sim.validate.read_json``), controllers of
more than 64 states (checked before anything is computed), an
unknown schema, a Ts that differs from the loop period, non-finite numbers, wrong shapes,
an unstable controller (spectral radius of A >= 1; for a "pid" block, integrators on the
unit circle are allowed, > 1 is refused), an anti-windup gain that does not make
``A - L C`` stable, and a controller that does not stabilize its own design plant.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import tempfile
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from firmware_iface.units import VOLTAGE_MAX_V
from sim.errors import ConfigError
from sim.validate import FieldSpec, read_json
from trms_hil.control.pid import PIDParams
from trms_hil.control.statespace import spectral_radius
from trms_hil.core.errors import ArtifactError
from trms_hil.linsys import IllPosedLoop, StateSpace, discrete_loop

__all__ = [
    "KINDS",
    "SCHEMA_VERSION",
    "STRUCTURES",
    "AntiWindupSpec",
    "ControllerArtifact",
    "DesignPlant",
    "artifact_from_dict",
    "artifact_to_dict",
    "check_plant_hash",
    "closed_loop_matrices",
    "load_artifact",
    "save_artifact",
    "validate_artifact",
]

SCHEMA_VERSION = 1
KINDS = ("hinf_moi", "hinf_lsc", "hinf_mixsyn", "pid", "lqi")
STRUCTURES = ("ndi", "linear")
N_IN = 4  # [r_pitch, r_yaw, y_pitch, y_yaw]
#: with rate feedback (moi_rate.json): [r_pitch, r_yaw, y_pitch, y_yaw, pitch_rate, yaw_rate];
#: the design plant then has the outputs [θ, φ, θ̇, φ̇]
N_IN_RATE = 6
N_INS = (N_IN, N_IN_RATE)
N_OUT = 2  # [u1, u2]
TS_RTOL = 1e-9
#: Largest controller and design-plant order accepted (the shipped ones have 4..16).
MAX_STATES = 64
#: Field specs of the artifact's scalars (the validation layer, sim.validate).
_TS_SPEC = FieldSpec("float", "s", 0.0, 1.0, lo_open=True, doc="sampling period")
_GAMMA_SPEC = FieldSpec("float", "1", 0.0, 1e6, lo_open=True, doc="achieved H-infinity norm")
_U0_SPEC = FieldSpec("float", "V", -VOLTAGE_MAX_V, VOLTAGE_MAX_V, doc="trim voltage")
_FINITE = FieldSpec("float")
_POSITIVE = FieldSpec("float", lo=0.0, lo_open=True)
PID_MARGIN = 1e-9  # integrators of a PID realization sit at 1 (to rounding)

FloatArray = NDArray[np.float64]


@dataclass(frozen=True, eq=False)
class DesignPlant:
    """Discrete plant ``x+ = A x + B u``, ``y = C x + D u`` (u: 2, y: [θ, φ])."""

    A: FloatArray
    B: FloatArray
    C: FloatArray
    D: FloatArray
    extra: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class AntiWindupSpec:
    """Anti-windup of the state-space controller.

    ``method`` "observer": ``x+ = (A-LC)x + (B-LD)e + L u_real`` with ``L`` given, or
    computed when the runtime ``Controller`` is built, from the Riccati equation with
    weights ``q``, ``r``, when ``L`` is
    None. "none": plain update (the state ignores saturation).
    """

    method: str = "observer"
    L: FloatArray | None = None
    q: float = 1.0
    r: float = 1.0


@dataclass(frozen=True, eq=False)
class ControllerArtifact:
    """A controller as designed offline (see the module docstring for the file format)."""

    kind: str
    Ts: float
    A: FloatArray
    B: FloatArray
    C: FloatArray
    D: FloatArray
    design_plant: DesignPlant
    gamma: float | None = None
    structure: str = "ndi"
    u0: tuple[float, float] = (0.0, 0.0)
    antiwindup: AntiWindupSpec = AntiWindupSpec()
    pid: tuple[PIDParams, PIDParams] | None = None
    weights: dict[str, Any] = field(default_factory=dict)
    spec: dict[str, Any] = field(default_factory=dict)
    achieved: dict[str, Any] = field(default_factory=dict)
    plant_hash: str = ""
    versions: dict[str, Any] = field(default_factory=dict)
    created_utc: str = ""
    extra: dict[str, Any] = field(default_factory=dict)
    schema: int = SCHEMA_VERSION

    @property
    def n_states(self) -> int:
        """Controller order."""
        return int(self.A.shape[0])

    def replace(self, **changes: Any) -> ControllerArtifact:
        """A copy with ``changes`` applied (not validated: call :func:`validate_artifact`).

        A stored anti-windup gain belongs to ``A``, ``C`` and its weights ``q``, ``r``: a
        copy with another of them and the same stored ``L`` computes its gain at load
        again (``L`` None).
        """
        old, aw = self.antiwindup, changes.get("antiwindup", self.antiwindup)
        moved = "A" in changes or "C" in changes or (aw.q, aw.r) != (old.q, old.r)
        if moved and aw.L is not None and aw.L is old.L:
            changes["antiwindup"] = replace(aw, L=None)
        return replace(self, **changes)


def antiwindup_fingerprint(A: FloatArray, C: FloatArray, q: float, r: float) -> str:
    """sha256 of the exact ``A``, ``C`` (float64, shape and bytes) and weights a stored
    anti-windup gain was computed for (``antiwindup.L_for``)."""
    h = hashlib.sha256()
    for m in (A, C):
        a = np.ascontiguousarray(m, dtype=np.float64)
        h.update(repr(a.shape).encode())
        h.update(a.tobytes())
    h.update(repr((float(q), float(r))).encode())
    return h.hexdigest()


# ------------------------------------------------------------------ parsing helpers
def _matrix(value: Any, where: str, name: str, shape: tuple[int | None, int | None]) -> FloatArray:
    """A finite float matrix from nested lists, with its shape checked."""
    if not isinstance(value, list):
        raise ArtifactError(f"{where}: field {name!r}: expected a list of rows, got {_t(value)}")
    rows = value
    n_cols = shape[1]
    if len(rows) == 0:
        arr = np.zeros((0, n_cols if n_cols is not None else 0))
    else:
        out: list[list[float]] = []
        for i, row in enumerate(rows):
            if not isinstance(row, list):
                raise ArtifactError(f"{where}: field {name!r}[{i}]: expected a list, got {_t(row)}")
            vals = []
            for j, v in enumerate(row):
                if isinstance(v, bool) or not isinstance(v, int | float):
                    raise ArtifactError(
                        f"{where}: field {name!r}[{i}][{j}]: expected a number, got {v!r}"
                    )
                if not math.isfinite(v):
                    raise ArtifactError(
                        f"{where}: field {name!r}[{i}][{j}]: non-finite value {v!r}"
                    )
                vals.append(float(v))
            out.append(vals)
        if len({len(r) for r in out}) != 1:
            raise ArtifactError(f"{where}: field {name!r}: rows of different lengths")
        arr = np.array(out, dtype=float)
    for axis, want in enumerate(shape):
        if want is not None and arr.shape[axis] != want and not (arr.size == 0 and want == 0):
            raise ArtifactError(
                f"{where}: field {name!r}: shape {arr.shape}, expected "
                f"({_d(shape[0])}, {_d(shape[1])})"
            )
    return arr


def _t(v: Any) -> str:
    return type(v).__name__


def _d(v: int | None) -> str:
    return "n" if v is None else str(v)


def _number(value: Any, where: str, name: str, *, positive: bool = False,
            spec: FieldSpec | None = None) -> float:  # fmt: skip
    """A finite number checked by the validation layer (``spec``, or > 0 / any)."""
    if spec is None:
        spec = _POSITIVE if positive else _FINITE
    try:
        return float(spec.check(value, f"{where}: field {name!r}"))
    except ConfigError as exc:
        raise ArtifactError(str(exc)) from None


def _order(value: Any, where: str, name: str) -> None:
    """Refuse a matrix of more than MAX_STATES rows before parsing it."""
    if isinstance(value, list) and len(value) > MAX_STATES:
        raise ArtifactError(
            f"{where}: field {name!r}: {len(value)} states, at most {MAX_STATES} are accepted"
        )


def _object(value: Any, where: str, name: str) -> dict[str, Any]:
    if value is None:
        return {}
    if not isinstance(value, Mapping):
        raise ArtifactError(f"{where}: field {name!r}: expected an object, got {_t(value)}")
    return dict(value)


_KNOWN = (
    "schema", "kind", "Ts", "A", "B", "C", "D", "design_plant", "gamma", "structure", "u0",
    "antiwindup", "pid", "weights", "spec", "achieved", "plant_hash", "versions",
    "created_utc",
)  # fmt: skip


def artifact_from_dict(
    data: Any, where: str = "artifact", expected_Ts: float | None = None
) -> ControllerArtifact:
    """Parse and validate an artifact from its JSON object.

    Parameters
    ----------
    data : dict
        The decoded JSON object.
    where : str
        Name used in error messages (the file path).
    expected_Ts : float, optional
        The loop period; a different ``Ts`` (relative tolerance 1e-9) is refused.

    Raises
    ------
    ArtifactError
        One line naming ``where`` and the field.
    """
    if not isinstance(data, Mapping):
        raise ArtifactError(f"{where}: expected a JSON object at the top level, got {_t(data)}")
    schema = data.get("schema")
    if schema != SCHEMA_VERSION or isinstance(schema, bool):
        raise ArtifactError(
            f"{where}: unknown artifact schema {schema!r} (this version reads schema "
            f"{SCHEMA_VERSION})"
        )
    for key in ("kind", "Ts", "A", "B", "C", "D", "design_plant"):
        if key not in data:
            raise ArtifactError(f"{where}: missing field {key!r}")
    kind = data["kind"]
    if kind not in KINDS:
        raise ArtifactError(
            f"{where}: field 'kind': must be one of {', '.join(KINDS)}; got {kind!r}"
        )
    Ts = _number(data["Ts"], where, "Ts", spec=_TS_SPEC)
    _order(data["A"], where, "A")
    A = _matrix(data["A"], where, "A", (None, None))
    n = A.shape[0]
    if A.shape != (n, n):
        raise ArtifactError(f"{where}: field 'A': shape {A.shape} is not square")
    D = _matrix(data["D"], where, "D", (N_OUT, None))
    n_in = D.shape[1]
    if n_in not in N_INS:
        raise ArtifactError(
            f"{where}: field 'D': shape {D.shape}, expected ({N_OUT}, {N_IN}) or "
            f"({N_OUT}, {N_IN_RATE})"
        )
    B = _matrix(data["B"], where, "B", (n, n_in))
    C = _matrix(data["C"], where, "C", (N_OUT, n))
    B = B.reshape(n, n_in)
    C = C.reshape(N_OUT, n)

    dp_raw = data["design_plant"]
    if not isinstance(dp_raw, Mapping):
        raise ArtifactError(f"{where}: field 'design_plant': expected an object, got {_t(dp_raw)}")
    for key in ("A", "B", "C", "D"):
        if key not in dp_raw:
            raise ArtifactError(f"{where}: missing field 'design_plant.{key}'")
    _order(dp_raw["A"], where, "design_plant.A")
    pA = _matrix(dp_raw["A"], where, "design_plant.A", (None, None))
    m = pA.shape[0]
    if pA.shape != (m, m):
        raise ArtifactError(f"{where}: field 'design_plant.A': shape {pA.shape} is not square")
    pB = _matrix(dp_raw["B"], where, "design_plant.B", (m, 2)).reshape(m, 2)
    ny = n_in - 2
    pC = _matrix(dp_raw["C"], where, "design_plant.C", (ny, m)).reshape(ny, m)
    pD = _matrix(dp_raw["D"], where, "design_plant.D", (ny, 2))
    plant = DesignPlant(
        A=pA, B=pB, C=pC, D=pD, extra={k: v for k, v in dp_raw.items() if k not in "ABCD"}
    )

    gamma_raw = data.get("gamma")
    gamma = None if gamma_raw is None else _number(gamma_raw, where, "gamma", spec=_GAMMA_SPEC)
    structure = data.get("structure", "ndi")
    if structure not in STRUCTURES:
        raise ArtifactError(
            f"{where}: field 'structure': must be one of {', '.join(STRUCTURES)}; got {structure!r}"
        )
    u0_raw = data.get("u0", [0.0, 0.0])
    if not isinstance(u0_raw, list) or len(u0_raw) != 2:
        raise ArtifactError(f"{where}: field 'u0': expected [u1, u2], got {u0_raw!r}")
    u0 = (_number(u0_raw[0], where, "u0[0]", spec=_U0_SPEC),
          _number(u0_raw[1], where, "u0[1]", spec=_U0_SPEC))  # fmt: skip

    aw_raw = _object(data.get("antiwindup"), where, "antiwindup")
    method = aw_raw.get("method", "observer")
    if method not in ("observer", "none"):
        raise ArtifactError(
            f"{where}: field 'antiwindup.method': must be observer or none; got {method!r}"
        )
    L = None
    if aw_raw.get("L") is not None:
        L = _matrix(aw_raw["L"], where, "antiwindup.L", (n, N_OUT)).reshape(n, N_OUT)
    aw = AntiWindupSpec(
        method=method,
        L=L,
        q=_number(aw_raw.get("q", 1.0), where, "antiwindup.q", positive=True),
        r=_number(aw_raw.get("r", 1.0), where, "antiwindup.r", positive=True),
    )
    L_for = aw_raw.get("L_for")
    if L is not None and L_for is not None:
        if L_for != antiwindup_fingerprint(A, C, aw.q, aw.r):
            raise ArtifactError(
                f"{where}: field 'antiwindup.L': computed for other A, C, q or r than the "
                "file's (edited after?); delete antiwindup.L to have it recomputed"
            )

    pid = None
    if data.get("pid") is not None:
        pid_raw = _object(data["pid"], where, "pid")
        axes = []
        for axis in ("pitch", "yaw"):
            blk = _object(pid_raw.get(axis), where, f"pid.{axis}")
            unknown = sorted(set(blk) - set(PIDParams(0.0, 0.0).as_dict()))
            if unknown:
                raise ArtifactError(f"{where}: field 'pid.{axis}': unknown key {unknown[0]!r}")
            for k, v in blk.items():
                _number(v, where, f"pid.{axis}.{k}")
            try:
                axes.append(PIDParams(**blk))
            except (TypeError, ValueError) as exc:
                raise ArtifactError(f"{where}: field 'pid.{axis}': {exc}") from None
        pid = (axes[0], axes[1])
    if kind == "pid" and pid is None and n == 0:
        pass  # a static-gain "pid" (P only) is allowed

    plant_hash = data.get("plant_hash", "")
    if not isinstance(plant_hash, str):
        raise ArtifactError(f"{where}: field 'plant_hash': expected a string")
    created = data.get("created_utc", "")
    if not isinstance(created, str):
        raise ArtifactError(f"{where}: field 'created_utc': expected a string")

    art = ControllerArtifact(
        kind=kind,
        Ts=Ts,
        A=A,
        B=B,
        C=C,
        D=D,
        design_plant=plant,
        gamma=gamma,
        structure=structure,
        u0=u0,
        antiwindup=aw,
        pid=pid,
        weights=_object(data.get("weights"), where, "weights"),
        spec=_object(data.get("spec"), where, "spec"),
        achieved=_object(data.get("achieved"), where, "achieved"),
        plant_hash=plant_hash,
        versions=_object(data.get("versions"), where, "versions"),
        created_utc=created,
        extra={k: v for k, v in data.items() if k not in _KNOWN},
    )
    validate_artifact(art, where, expected_Ts)
    return art


def closed_loop_matrices(
    art: ControllerArtifact,
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """Discrete closed loop of the controller with its design plant.

    Inputs ``r = [r_pitch, r_yaw]``, outputs ``[y_pitch, y_yaw, u1, u2]`` (u: the
    controller output, v for the NDI structure), state ``[x_plant; x_controller]``.

    Raises
    ------
    ArtifactError
        If the feedback has an algebraic loop that is not well posed.
    """
    P = art.design_plant
    try:
        cl = discrete_loop(StateSpace(art.A, art.B, art.C, art.D, art.Ts),
                           StateSpace(P.A, P.B, P.C, P.D, art.Ts))  # fmt: skip
    except IllPosedLoop:
        raise ArtifactError("controller and design plant form an ill-posed algebraic loop") from None
    ny = P.C.shape[0]
    if ny != 2:  # rate feedback: keep the outputs [θ, φ, u1, u2]
        rows = [0, 1, ny, ny + 1]
        return cl.A, cl.B, cl.C[rows], cl.D[rows]
    return cl.A, cl.B, cl.C, cl.D


def validate_artifact(
    art: ControllerArtifact, where: str = "artifact", expected_Ts: float | None = None
) -> None:
    """Check the invariants the runtime relies on; raise :class:`ArtifactError` if broken."""
    if art.schema != SCHEMA_VERSION:
        raise ArtifactError(f"{where}: unknown artifact schema {art.schema!r}")
    if art.kind not in KINDS:
        raise ArtifactError(f"{where}: field 'kind': unknown kind {art.kind!r}")
    if art.structure not in STRUCTURES:
        raise ArtifactError(f"{where}: field 'structure': unknown structure {art.structure!r}")
    if not (math.isfinite(art.Ts) and art.Ts > 0):
        raise ArtifactError(f"{where}: field 'Ts': must be a finite number > 0, got {art.Ts!r}")
    if expected_Ts is not None and abs(art.Ts - expected_Ts) > TS_RTOL * expected_Ts:
        raise ArtifactError(
            f"{where}: artifact Ts = {art.Ts!r} s differs from the loop period "
            f"{expected_Ts!r} s (re-discretize the controller)"
        )
    n = art.A.shape[0] if art.A.ndim == 2 else -1
    n_in = art.D.shape[1] if art.D.ndim == 2 and art.D.shape[1] in N_INS else N_IN
    ny = n_in - 2
    shapes = {
        "A": (art.A, (n, n)),
        "B": (art.B, (n, n_in)),
        "C": (art.C, (N_OUT, n)),
        "D": (art.D, (N_OUT, n_in)),
    }
    m = art.design_plant.A.shape[0] if art.design_plant.A.ndim == 2 else -1
    shapes.update(
        {
            "design_plant.A": (art.design_plant.A, (m, m)),
            "design_plant.B": (art.design_plant.B, (m, 2)),
            "design_plant.C": (art.design_plant.C, (ny, m)),
            "design_plant.D": (art.design_plant.D, (ny, 2)),
        }
    )
    if art.antiwindup.L is not None:
        shapes["antiwindup.L"] = (art.antiwindup.L, (n, N_OUT))
    for name, (arr, shape) in shapes.items():
        if arr.shape != shape:
            raise ArtifactError(f"{where}: field {name!r}: shape {arr.shape}, expected {shape}")
        if not np.all(np.isfinite(arr)):
            raise ArtifactError(f"{where}: field {name!r}: non-finite value")
    if art.gamma is not None and not (math.isfinite(art.gamma) and art.gamma > 0):
        raise ArtifactError(f"{where}: field 'gamma': must be a finite number > 0 or null")
    if not all(math.isfinite(v) for v in art.u0):
        raise ArtifactError(f"{where}: field 'u0': non-finite value")
    rho = spectral_radius(art.A)
    limit = 1.0 + PID_MARGIN if art.pid is not None else 1.0
    if (rho >= limit) if art.pid is None else (rho > limit):
        raise ArtifactError(
            f"{where}: controller is unstable: spectral radius of A is {rho:.6g} (must be < 1)"
        )
    if art.antiwindup.method == "observer" and art.antiwindup.L is not None:
        rho_aw = spectral_radius(art.A - art.antiwindup.L @ art.C)
        if rho_aw >= 1.0:
            raise ArtifactError(
                f"{where}: anti-windup gain leaves A - L C unstable (spectral radius {rho_aw:.6g})"
            )
    try:
        Acl = closed_loop_matrices(art)[0]
    except ArtifactError as exc:
        raise ArtifactError(f"{where}: {exc}") from None
    rho_cl = spectral_radius(Acl)
    if rho_cl >= 1.0:
        raise ArtifactError(
            f"{where}: controller does not stabilize its design plant (closed-loop spectral "
            f"radius {rho_cl:.6g}); check the signs of B and D"
        )


def check_plant_hash(art: ControllerArtifact, plant_hash: str, where: str = "artifact") -> None:
    """Refuse an artifact designed for other plant parameters than the runtime's.

    The runtime controller inverts the plant (NDI) and takes its trim with its own
    parameters; ``plant_hash`` is theirs (``TRMSParams.hash()``). The artifact must carry
    the same hash: a missing one cannot be checked and is refused as well.

    Raises
    ------
    ArtifactError
        One line naming both hashes.
    """
    if not art.plant_hash:
        raise ArtifactError(
            f"{where}: field 'plant_hash' is empty: cannot check that the controller was "
            f"designed for the runtime's plant parameters (sha256 {plant_hash[:12]}...)"
        )
    if art.plant_hash != plant_hash:
        raise ArtifactError(
            f"{where}: field 'plant_hash' {art.plant_hash[:12]}... is not the runtime's "
            f"plant parameters {plant_hash[:12]}... (the NDI would invert another plant)"
        )


def artifact_to_dict(art: ControllerArtifact) -> dict[str, Any]:
    """The JSON object of ``art``, keys in the documented order."""
    out: dict[str, Any] = {
        "schema": art.schema,
        "kind": art.kind,
        "Ts": art.Ts,
        "A": art.A.tolist(),
        "B": art.B.tolist(),
        "C": art.C.tolist(),
        "D": art.D.tolist(),
        "design_plant": {
            "A": art.design_plant.A.tolist(),
            "B": art.design_plant.B.tolist(),
            "C": art.design_plant.C.tolist(),
            "D": art.design_plant.D.tolist(),
            **art.design_plant.extra,
        },
        "gamma": art.gamma,
        "structure": art.structure,
        "u0": list(art.u0),
    }
    aw = art.antiwindup
    if aw.method == "none":
        out["antiwindup"] = {"method": "none"}
    else:
        out["antiwindup"] = {
            "method": "observer",
            "L": None if aw.L is None else aw.L.tolist(),
            "q": aw.q,
            "r": aw.r,
        }
        if aw.L is not None:
            out["antiwindup"]["L_for"] = antiwindup_fingerprint(art.A, art.C, aw.q, aw.r)
    if art.pid is not None:
        out["pid"] = {"pitch": art.pid[0].as_dict(), "yaw": art.pid[1].as_dict()}
    out.update(
        {
            "weights": art.weights,
            "spec": art.spec,
            "achieved": art.achieved,
            "plant_hash": art.plant_hash,
            "versions": art.versions,
            "created_utc": art.created_utc,
        }
    )
    for k, v in art.extra.items():
        if k not in out:
            out[k] = v
    return out


def save_artifact(art: ControllerArtifact, path: str | Path) -> None:
    """Validate ``art`` and write it as JSON (atomically: temporary file + rename).

    Raises
    ------
    ArtifactError
        If ``art`` breaks an invariant (nothing is written) or the file cannot be written.
    """
    path = Path(path)
    validate_artifact(art, str(path))
    text = json.dumps(artifact_to_dict(art), indent=1, allow_nan=False) + "\n"
    try:
        fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=".tmp", dir=path.parent or ".")
        with os.fdopen(fd, "w") as fh:
            fh.write(text)
        os.replace(tmp, path)
    except OSError as exc:
        raise ArtifactError(f"{path}: cannot write artifact: {exc.strerror or exc}") from None


def load_artifact(path: str | Path, expected_Ts: float | None = None) -> ControllerArtifact:
    """Read and validate a controller artifact.

    Parameters
    ----------
    path : str or Path
        JSON file.
    expected_Ts : float, optional
        The loop period [s]; the artifact must have been discretized for it.

    Raises
    ------
    ArtifactError
        One clear line for every refusal (see the module docstring).
    """
    path = Path(path)
    data = read_json(path, "controller artifact", ArtifactError)
    return artifact_from_dict(data, str(path), expected_Ts)
