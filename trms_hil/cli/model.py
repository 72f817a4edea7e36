"""``trms-hil model``: the plant model on the command line.

    trms-hil model linearize [--at THETA,PHI] [--variant 6|7] [--params FILE] [--json]
    trms-hil model simulate --input FILE.csv --out FILE.csv [--variant 6|7] [--params FILE]
    trms-hil model params --out FILE.toml        (write the default parameters with notes)
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from trms_hil.cli import seconds

    sub = parser.add_subparsers(dest="model_command", metavar="ACTION")
    sub.required = True
    lin = sub.add_parser("linearize", help="trim and linearize; print A, B, C, D, x0, u0")
    lin.add_argument("--at", default="0,0", metavar="THETA,PHI", help="operating point [rad]")
    lin.add_argument("--variant", type=int, choices=(6, 7), default=6)
    lin.add_argument("--params", type=Path, help="parameter TOML file (default: MODEL.md values)")
    lin.add_argument("--json", action="store_true", help="print one JSON object")
    simp = sub.add_parser("simulate", help="run the plant open loop on a CSV of inputs")
    simp.add_argument("--input", type=Path, required=True, help="CSV with columns t, u1, u2")
    simp.add_argument("--out", type=Path, required=True, help="CSV of the states")
    simp.add_argument("--variant", type=int, choices=(6, 7), default=6)
    simp.add_argument("--params", type=Path)
    simp.add_argument("--dt", type=seconds, default=0.001, help="max RK4 step [s] (default 1 ms)")
    par = sub.add_parser("params", help="write the default parameters as TOML")
    par.add_argument("--out", type=Path, required=True)


def _params(path: Path | None):
    from sim.model import TRMSParams, load_params

    return TRMSParams() if path is None else load_params(path)


def _operating_point(text: str) -> tuple[float, float]:
    from trms_hil.core.errors import ConfigError

    parts = text.split(",")
    try:
        values = [float(p) for p in parts]
    except ValueError:
        values = []
    if len(values) != 2 or not all(math.isfinite(v) for v in values):
        raise ConfigError(f"--at expects THETA,PHI in rad (two finite numbers), got {text!r}")
    return values[0], values[1]


def _linearize(args: argparse.Namespace) -> int:
    import numpy as np

    from sim.model import linearize

    theta0, phi0 = _operating_point(args.at)
    lin = linearize(_params(args.params), theta0, phi0, args.variant)
    if args.json:
        print(json.dumps(lin.as_json()))
        return 0
    with np.printoptions(precision=5, suppress=True, linewidth=120):
        for key in ("A", "B", "C", "D", "x0", "u0"):
            print(f"{key} =\n{getattr(lin, key)}")
        print(f"poles = {np.linalg.eigvals(lin.A)}")
    return 0


def _read_inputs(path: Path):
    import numpy as np

    from trms_hil.core.errors import ConfigError

    try:
        with path.open() as fh:
            header = [h.strip() for h in fh.readline().split(",")]
            rows = [line.split(",") for line in fh if line.strip()]
    except FileNotFoundError:
        raise ConfigError(f"input file not found: {path}") from None
    for col in ("t", "u1", "u2"):
        if col not in header:
            raise ConfigError(f"{path}: missing column {col!r} (need t, u1, u2)")
    idx = [header.index(c) for c in ("t", "u1", "u2")]
    data = np.empty((len(rows), 3))
    for i, row in enumerate(rows):
        try:
            data[i] = [float(row[j]) for j in idx]
        except (ValueError, IndexError):
            raise ConfigError(f"{path}: line {i + 2}: expected numbers in t, u1, u2") from None
    if not np.all(np.isfinite(data)):
        raise ConfigError(f"{path}: non-finite value in t, u1 or u2")
    if len(data) < 2 or np.any(np.diff(data[:, 0]) <= 0):
        raise ConfigError(f"{path}: need >= 2 rows with strictly increasing t")
    return data


def _simulate(args: argparse.Namespace) -> int:
    import math as _m

    from sim.model import Plant
    from trms_hil.cli.paths import check_output_file

    check_output_file(args.out, "--out")
    data = _read_inputs(args.input)
    plant = Plant(_params(args.params), args.variant)
    names = ["theta", "theta_dot", "phi", "phi_dot", "tau1", "tau2", "z"][: plant.n_states]
    x = plant.x0()
    with _open_out(args.out) as out:
        out.write("t," + ",".join(names) + ",u1,u2\n")
        for k in range(len(data)):
            t, u1, u2 = data[k]
            out.write(f"{t:.6f}," + ",".join(f"{v:.9g}" for v in x) + f",{u1:.6g},{u2:.6g}\n")
            if k + 1 < len(data):
                dt = data[k + 1, 0] - t
                x = plant.step(x, (u1, u2), dt, substeps=max(1, _m.ceil(dt / args.dt)))
    print(f"simulated {data[-1, 0] - data[0, 0]:.3f} s, {len(data)} rows -> {args.out}", file=sys.stderr)
    return 0


def _open_out(path: Path):
    from trms_hil.core.errors import TrmsError

    try:
        return path.open("w")
    except OSError as exc:
        raise TrmsError(f"--out {path}: cannot write it ({exc.strerror})") from None


def run(args: argparse.Namespace) -> int:
    if args.model_command == "linearize":
        return _linearize(args)
    if args.model_command == "simulate":
        return _simulate(args)
    from sim.model import TRMSParams, save_params
    from trms_hil.cli.paths import check_output_file
    from trms_hil.core.errors import TrmsError

    check_output_file(args.out, "--out")
    try:
        save_params(TRMSParams(), args.out)
    except OSError as exc:
        raise TrmsError(f"--out {args.out}: cannot write it ({exc.strerror})") from None
    return 0
