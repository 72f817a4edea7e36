"""The documented telemetry row schema.

One row per control cycle. The loop builds it as a typed record,
:class:`trms_hil.telemetry.rows.LoopRow`, generated from :data:`LOOP_SCHEMA` by
:meth:`TelemetrySchema.record_source` (``python tools/gen_telemetry_rows.py``; a test
checks the committed module is current): a ``NamedTuple`` built by keyword, one field per
column in column order, so the recorder and the writer thread still see a tuple and turn
batches of rows into columns. Every column has an Arrow/numpy type, a unit (SI, radians)
and a description, and the archive embeds them in its Arrow schema so a file describes
itself.

Events (state changes, failsafe reasons, operator commands) are a separate small stream
of ``(t_s, kind, text)`` triples, see :data:`EVENT_COLUMNS`.
"""

from __future__ import annotations

import json
from collections.abc import Generator, Iterable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from trms_hil.core.types import State

__all__ = [
    "EVENT_COLUMNS",
    "LOOP_COLUMNS",
    "LOOP_SCHEMA",
    "ColumnSpec",
    "LoopStateCode",
    "TelemetrySchema",
]

_DTYPES = ("float64", "float32", "int8", "int16", "int32", "int64", "uint8", "bool")


#: Codes of the ``state`` column: the service's state machine (trms_hil.core.types.State).
LoopStateCode = State


@dataclass(frozen=True)
class ColumnSpec:
    """One telemetry column.

    Parameters
    ----------
    name : str
        Column name (carries the unit where ambiguous, e.g. ``pitch_rad``).
    dtype : str
        numpy/Arrow primitive type name: float64, float32, int8 ... int64, uint8, bool.
    unit : str
        SI unit ("s", "rad", "rad/s", "V", "1" for counts/codes).
    description : str
        One sentence.
    """

    name: str
    dtype: str
    unit: str
    description: str

    def __post_init__(self) -> None:
        if not self.name.isidentifier():
            raise ValueError(f"column name {self.name!r} is not an identifier")
        if self.dtype not in _DTYPES:
            raise ValueError(f"column {self.name!r}: unsupported dtype {self.dtype!r}")

    @property
    def numpy_dtype(self) -> np.dtype:
        """The numpy dtype of the column."""
        return np.dtype(self.dtype)

    @property
    def is_float(self) -> bool:
        """Whether the column is floating point (missing values are NaN)."""
        return self.dtype.startswith("float")

    def arrow_type(self) -> Any:
        """The pyarrow type of the column (imports pyarrow)."""
        import pyarrow as pa

        return pa.from_numpy_dtype(self.numpy_dtype)


@dataclass(frozen=True)
class TelemetrySchema:
    """An ordered tuple of :class:`ColumnSpec` (the row layout)."""

    columns: tuple[ColumnSpec, ...]

    def __post_init__(self) -> None:
        names = [c.name for c in self.columns]
        if not names:
            raise ValueError("a telemetry schema needs at least one column")
        dup = {n for n in names if names.count(n) > 1}
        if dup:
            raise ValueError(f"duplicate column names: {sorted(dup)}")

    @property
    def names(self) -> tuple[str, ...]:
        """Column names in row order."""
        return tuple(c.name for c in self.columns)

    def __len__(self) -> int:
        return len(self.columns)

    def __iter__(self):  # type: ignore[no-untyped-def]
        return iter(self.columns)

    def index(self, name: str) -> int:
        """Position of column ``name`` in a row."""
        return self.names.index(name)

    def spec(self, name: str) -> ColumnSpec:
        """The :class:`ColumnSpec` named ``name``."""
        return self.columns[self.index(name)]

    def make_row(self, **values: float | int) -> tuple[Any, ...]:
        """Build a row tuple by name (slow path, for tools and tests).

        Missing float columns are NaN, missing integer columns 0.
        """
        unknown = set(values) - set(self.names)
        if unknown:
            raise ValueError(f"unknown columns: {sorted(unknown)}")
        return tuple(values.get(c.name, float("nan") if c.is_float else 0) for c in self.columns)

    def empty_columns(self) -> dict[str, np.ndarray]:
        """Zero-length arrays, one per column."""
        return {c.name: np.empty(0, dtype=c.numpy_dtype) for c in self.columns}

    def rows_to_columns(self, rows: Iterable[tuple[Any, ...]]) -> dict[str, np.ndarray]:
        """Transpose a batch of row tuples into typed numpy columns.

        Raises
        ------
        ValueError
            If a row has the wrong length or a value cannot be converted.
        """
        steps = self.rows_to_columns_steps(rows)
        while True:
            try:
                next(steps)
            except StopIteration as done:
                return done.value  # type: ignore[no-any-return]

    def rows_to_columns_steps(
        self, rows: Iterable[tuple[Any, ...]], chunk: int = 13
    ) -> Generator[None, None, dict[str, np.ndarray]]:
        """:meth:`rows_to_columns` in steps of ``chunk`` columns (~7 us each when the
        caches are cold): the recorder's writer may pause at each yield. Returns the
        columns; raises as :meth:`rows_to_columns` (a row without a length: TypeError)."""
        rows = list(rows)
        if not rows:
            return self.empty_columns()
        n = len(self.columns)
        for r in rows:
            if len(r) != n:
                raise ValueError(f"row has {len(r)} values, schema has {n} columns")
        cols = list(zip(*rows, strict=True))
        out: dict[str, np.ndarray] = {}
        for i, c in enumerate(self.columns):
            if i and i % chunk == 0:
                yield
            out[c.name] = np.asarray(cols[i], dtype=c.numpy_dtype)
        return out

    def arrow_schema(self, metadata: Mapping[str, Any] | None = None) -> Any:
        """The Arrow schema with units/descriptions as field metadata.

        ``metadata`` (JSON-serialisable) is embedded under the schema metadata key
        ``trms_hil.run``; the column specs under ``trms_hil.schema``.
        """
        import pyarrow as pa

        fields = [
            pa.field(
                c.name,
                c.arrow_type(),
                nullable=False,
                metadata={"unit": c.unit, "description": c.description},
            )
            for c in self.columns
        ]
        meta = {
            "trms_hil.schema": json.dumps(self.to_json()),
            "trms_hil.run": json.dumps(dict(metadata or {}), default=json_default),
        }
        return pa.schema(fields, metadata=meta)

    def record_source(self, class_name: str, schema_name: str) -> str:
        """Python source of a typed row record for this schema (a ``NamedTuple``).

        ``schema_name`` is the module-level name of the schema the record is made from
        (written into the generated module's docstring).
        """
        py = {"float": "float", "int": "int", "bool": "bool"}
        lines = [
            f'"""Typed telemetry rows: generated from trms_hil.telemetry.schema.{schema_name}.',
            "",
            "Do not edit: run ``python tools/gen_telemetry_rows.py`` after changing the schema",
            "(tests/telemetry check that this file is current).",
            '"""',
            "",
            "from __future__ import annotations",
            "",
            "from typing import NamedTuple",
            "",
            f'__all__ = ["{class_name}"]',
            "",
            "",
            f"class {class_name}(NamedTuple):",
            f'    """One row of ``{schema_name}``: build it by keyword, one field per column."""',
            "",
        ]
        for c in self.columns:
            kind = "float" if c.is_float else ("bool" if c.dtype == "bool" else "int")
            lines.append(f"    {c.name}: {py[kind]}")
            unit = "" if c.unit in ("", "1") else f" [{c.unit}]"
            lines.append(f'    """{c.description}{unit}"""')
        return "\n".join(lines) + "\n"

    def to_markdown(self) -> str:
        """The schema as a Markdown table (name, type, unit, description)."""
        lines = ["| column | type | unit | description |", "|---|---|---|---|"]
        lines += [f"| `{c.name}` | {c.dtype} | {c.unit} | {c.description} |" for c in self.columns]
        return "\n".join(lines) + "\n"

    def to_json(self) -> list[dict[str, str]]:
        """The schema as a list of ``{name, dtype, unit, description}``."""
        return [
            {"name": c.name, "dtype": c.dtype, "unit": c.unit, "description": c.description}
            for c in self.columns
        ]

    @classmethod
    def from_json(cls, data: list[dict[str, str]]) -> TelemetrySchema:
        """Inverse of :meth:`to_json`."""
        return cls(
            tuple(
                ColumnSpec(d["name"], d["dtype"], d.get("unit", ""), d.get("description", ""))
                for d in data
            )
        )

    @classmethod
    def from_arrow(cls, schema: Any) -> TelemetrySchema:
        """Rebuild from an Arrow schema written by :meth:`arrow_schema` (or any flat one)."""
        meta = schema.metadata or {}
        raw = meta.get(b"trms_hil.schema")
        if raw is not None:
            try:
                return cls.from_json(json.loads(raw))
            except (ValueError, KeyError, TypeError):
                pass
        specs = []
        for f in schema:
            fm = f.metadata or {}
            specs.append(
                ColumnSpec(
                    f.name,
                    np.dtype(f.type.to_pandas_dtype()).name,
                    fm.get(b"unit", b"").decode(),
                    fm.get(b"description", b"").decode(),
                )
            )
        return cls(tuple(specs))


def json_default(obj: Any) -> Any:
    """``json.dumps`` fallback for run metadata: numpy values and arrays, paths,
    dataclasses, sets; anything else as its ``str``."""
    import dataclasses
    import os

    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, os.PathLike):
        return os.fspath(obj)
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return dataclasses.asdict(obj)
    if isinstance(obj, (set, frozenset)):
        return sorted(obj, key=str)
    return str(obj)


def _f(name: str, unit: str, description: str) -> ColumnSpec:
    return ColumnSpec(name, "float64", unit, description)


def _i(name: str, dtype: str, description: str) -> ColumnSpec:
    return ColumnSpec(name, dtype, "1", description)


#: The default loop row: one per control cycle, in this order.
LOOP_SCHEMA = TelemetrySchema(
    (
        _f("t_s", "s", "loop time of the cycle (monotonic clock or stepped simulation clock)"),
        _f("ref_pitch_rad", "rad", "pitch reference r_theta"),
        _f("ref_yaw_rad", "rad", "yaw reference r_phi"),
        _f("pitch_rad", "rad", "measured pitch angle theta"),
        _f("yaw_rad", "rad", "measured yaw angle phi"),
        _f("pitch_rate_rad_s", "rad/s", "measured pitch rate"),
        _f("yaw_rate_rad_s", "rad/s", "measured yaw rate"),
        _f("main_rotor_rad_s", "rad/s", "main rotor speed"),
        _f("tail_rotor_rad_s", "rad/s", "tail rotor speed"),
        _f("u1_cmd_v", "V", "main rotor command before saturation"),
        _f("u2_cmd_v", "V", "tail rotor command before saturation"),
        _f("u1_v", "V", "main rotor command after saturation (what was sent)"),
        _f("u2_v", "V", "tail rotor command after saturation (what was sent)"),
        _f("ndi_v1", "V", "controller output v1: the NDI/decoupling input (u1_cmd_v is its output)"),
        _f("ndi_v2", "V", "controller output v2: the NDI/decoupling input (u2_cmd_v is its output)"),
        _f("period_s", "s", "measured cycle-to-cycle period"),
        _f("compute_s", "s", "decode-to-encode compute time"),
        _f(
            "latency_s",
            "s",
            "sensor-to-actuator latency: age of the measurement used when the actuator frame "
            "was encoded (NaN if unknown)",
        ),
        _i("state", "int8", "state machine: 0 DISARMED, 1 ARMED, 2 RUNNING, 3 FAILSAFE"),
        _i("sensor_seq", "int64", "sequence number of the sensor frame used"),
        _i("rx_frames", "int64", "frames received (cumulative)"),
        _i("rx_bad", "int64", "frames rejected as malformed (cumulative)"),
        _i("rx_dropped_stale", "int64", "frames dropped as stale/out of order (cumulative)"),
        _i("tx_frames", "int64", "actuator frames sent (cumulative)"),
        _i("overruns", "int64", "deadline overruns (cumulative)"),
        _i("failsafe_reason", "int8", "failsafe reason code, 0 none (codes: trms_hil.runtime)"),
    )
)

#: Column names of :data:`LOOP_SCHEMA` in row order.
LOOP_COLUMNS: tuple[str, ...] = LOOP_SCHEMA.names

#: The event stream: (t_s float64 [s], kind str, text str).
EVENT_COLUMNS: tuple[str, ...] = ("t_s", "kind", "text")


if __name__ == "__main__":  # pragma: no cover - documentation helper
    print(LOOP_SCHEMA.to_markdown())
