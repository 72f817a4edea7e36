#!/usr/bin/env python3
"""Check that the rate-feedback spec ``controllers/moi_rate.toml`` builds ``moi_rate.json``.

    python tools/rate_design.py --check FILE [--spec TOML] [--angle-only] [--out FILE]

A thin wrapper over the pipeline: it loads the spec (default
``trms_hil/controllers/moi_rate.toml``), designs at its ``[optimum]`` / start values with
``design.candidates.design_from_spec`` (what ``trms-hil design --spec TOML --no-search``
designs; the rate measurement and its noise weights are the spec's ``[weights] Wn_rate``,
docs/design.md "Rate feedback (session 6)") and, with ``--check FILE``, prints the largest
matrix change against FILE (relative, ``tools/redesign_artifacts.py``'s measure); exit 1
if it exceeds 1e-9. ``--angle-only`` does the same for ``controllers/moi.toml``, the
angle-only spec (check it with ``--angle-only --check trms_hil/controllers/moi.json``).
``--out FILE`` writes the design with its spec and ``[optimum]`` recorded but without
the evaluation (``achieved`` empty); ``trms-hil design --no-search`` writes the shipped
file with it.

Where ``tools/redesign_artifacts.py moi_rate --check`` re-designs from the spec the
artifact records, this re-designs from the TOML file beside it.

History: until the spec format had a rate option this script held the design point
("es1") as Python constants and repeated the pipeline's steps with the rate rows; both
now live in ``moi_rate.toml`` and ``trms_hil.design`` (``pipeline.with_rate_outputs``,
``plant.build_rate_feedback_plant``, ``pipeline.rate_feedforward_generator``), and the
shipped matrices are unchanged (moved 0).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))
from redesign_artifacts import matrices_moved  # the same check as that tool's

ROOT = Path(__file__).resolve().parents[1]
CONTROLLERS = ROOT / "trms_hil" / "controllers"
SPEC = CONTROLLERS / "moi_rate.toml"
ANGLE_SPEC = CONTROLLERS / "moi.toml"


def design(spec_path: str | Path = SPEC) -> Any:
    """The artifact of ``spec_path`` at its ``[optimum]`` / start values, with the spec
    (and that point as ``[optimum]``) recorded."""
    from trms_hil.design.candidates import design_from_spec
    from trms_hil.design.spec import load_spec
    from trms_hil.linsys import blas_single_thread

    spec = load_spec(spec_path)
    point = spec.start_point()
    with blas_single_thread():
        art, _ = design_from_spec(spec, point)
    return art.replace(spec={**spec.raw, "optimum": dict(point)})


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    ap.add_argument("--spec", metavar="TOML", help=f"the spec (default {SPEC.relative_to(ROOT)})")
    ap.add_argument("--out", metavar="FILE", help="write the artifact (no achieved block)")
    ap.add_argument(
        "--check",
        metavar="FILE",
        help="compare with FILE's matrices (exit 1 if moved by more than 1e-9)",
    )
    ap.add_argument(
        "--angle-only",
        action="store_true",
        help=f"design {ANGLE_SPEC.relative_to(ROOT)} instead (the angle-only moi.json)",
    )
    args = ap.parse_args(argv)
    sys.path.insert(0, str(ROOT))
    from trms_hil.control.artifact import load_artifact, save_artifact

    path = Path(args.spec) if args.spec else (ANGLE_SPEC if args.angle_only else SPEC)
    art = design(path)
    print(f"designed {path.name}: order {art.A.shape[0]}, inputs {art.B.shape[1]}, "
          f"gamma {art.gamma}")  # fmt: skip
    if args.out:
        save_artifact(art, args.out)
        print(f"written {args.out}")
    if args.check:
        ref = load_artifact(args.check, expected_Ts=0.01)
        dev = matrices_moved(ref, art)
        print(f"{args.check}: matrices moved {dev:.3g} (relative), gamma {ref.gamma} -> "
              f"{art.gamma}")  # fmt: skip
        return 1 if dev > 1e-9 else 0
    return 0


if __name__ == "__main__":
    sys.exit(main())
