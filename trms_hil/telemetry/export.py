"""Export a run archive to CSV or Parquet, and load any of them back as columns.

CSV layout: ``t, ref_pitch, pitch, ref_yaw, yaw, u1, u2`` (s, rad, V; ``u1``/``u2`` are
the inputs after saturation, what was sent) followed by every other archive column
under its archive name (units in :data:`~trms_hil.telemetry.schema.LOOP_SCHEMA`). Floats
are written with Python's shortest round-trip repr, so a CSV reads back bit-exact; NaN
is ``nan``.

Parquet: the archive table as stored (archive column names, units as field metadata,
run metadata in the schema metadata).
"""

from __future__ import annotations

import csv
import math
import os
from pathlib import Path
from typing import Any

import numpy as np

from trms_hil.telemetry.archive import TELEMETRY_FILE, ArchiveError, Run, read_run

__all__ = ["EXPORT_HEAD", "export_csv", "export_parquet", "load_columns", "read_csv"]

#: (CSV name, archive name) of the leading CSV columns.
EXPORT_HEAD: tuple[tuple[str, str], ...] = (
    ("t", "t_s"),
    ("ref_pitch", "ref_pitch_rad"),
    ("pitch", "pitch_rad"),
    ("ref_yaw", "ref_yaw_rad"),
    ("yaw", "yaw_rad"),
    ("u1", "u1_v"),
    ("u2", "u2_v"),
)


def _csv_layout(run: Run) -> list[tuple[str, str]]:
    head = [(c, a) for c, a in EXPORT_HEAD if a in run.columns]
    missing = [a for _, a in EXPORT_HEAD if a not in run.columns]
    if missing:
        raise ArchiveError(f"{run.path}: archive lacks columns {missing} needed for export")
    used = {a for _, a in head}
    return head + [(n, n) for n in run.schema.names if n not in used and n in run.columns]


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return repr(v) if math.isfinite(v) else ("nan" if math.isnan(v) else repr(v))
    return str(v)


def export_csv(run: Run, path: str | os.PathLike[str]) -> int:
    """Write ``run`` as CSV (layout above). Returns the number of data rows."""
    layout = _csv_layout(run)
    cols = [run.columns[a].tolist() for _, a in layout]
    with open(path, "w", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh)
        w.writerow([c for c, _ in layout])
        for row in zip(*cols, strict=True):
            w.writerow([_fmt(v) for v in row])
    return run.n_rows


def export_parquet(run: Run, path: str | os.PathLike[str]) -> int:
    """Write ``run`` as one Parquet file (archive names and metadata). Returns rows."""
    import pyarrow.parquet as pq

    pq.write_table(run.to_arrow(), str(path))
    return run.n_rows


def read_csv(path: str | os.PathLike[str]) -> dict[str, np.ndarray]:
    """Read a numeric CSV with a header row into float64 columns.

    Raises
    ------
    ArchiveError
        Empty file, no header, ragged rows or a non-numeric value (one line, with the
        line number and column).
    """
    p = Path(path)
    try:
        fh = open(p, newline="", encoding="utf-8")
    except FileNotFoundError:
        raise ArchiveError(f"{p}: no such file") from None
    with fh:
        reader = csv.reader(fh)
        try:
            header = next(reader)
        except StopIteration:
            raise ArchiveError(f"{p}: empty CSV file") from None
        except (csv.Error, UnicodeDecodeError) as exc:
            raise ArchiveError(f"{p}: not a CSV file ({exc})") from None
        header = [h.strip() for h in header]
        if not header or any(not h for h in header):
            raise ArchiveError(f"{p}: header row has empty column names")
        values: list[list[float]] = [[] for _ in header]
        try:
            for lineno, row in enumerate(reader, start=2):
                if not row:
                    continue
                if len(row) != len(header):
                    raise ArchiveError(
                        f"{p} line {lineno}: {len(row)} fields, header has {len(header)}"
                    )
                for j, cell in enumerate(row):
                    try:
                        values[j].append(float(cell))
                    except ValueError:
                        raise ArchiveError(
                            f"{p} line {lineno} column {header[j]!r}: not a number {cell!r}"
                        ) from None
        except (csv.Error, UnicodeDecodeError) as exc:
            raise ArchiveError(f"{p}: unreadable CSV ({exc})") from None
    return {h: np.asarray(v, dtype=np.float64) for h, v in zip(header, values, strict=True)}


def load_columns(path: str | os.PathLike[str]) -> dict[str, np.ndarray]:
    """Columns of a run directory, ``.arrows`` archive, ``.csv`` or ``.parquet`` file.

    Raises
    ------
    ArchiveError
        Missing or unreadable input (one line).
    """
    p = Path(path)
    if not p.exists():
        raise ArchiveError(f"{p}: no such run directory or file")
    suffix = p.suffix.lower()
    if p.is_dir() or suffix == ".arrows" or p.name == TELEMETRY_FILE:
        return dict(read_run(p).columns)
    if suffix == ".csv":
        return read_csv(p)
    if suffix in (".parquet", ".pq"):
        import pyarrow as pa
        import pyarrow.parquet as pq

        try:
            table = pq.read_table(str(p))
        except (pa.ArrowException, OSError) as exc:
            raise ArchiveError(
                f"{p}: unreadable Parquet file: {' '.join(str(exc).split())}"
            ) from None
        return {n: table.column(n).to_numpy() for n in table.column_names}
    raise ArchiveError(
        f"{p}: unknown file type (expected a run directory, .arrows, .csv or .parquet)"
    )
