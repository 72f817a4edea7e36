#!/usr/bin/env python3
"""Re-design shipped controller artifacts at their recorded optimum.

    python tools/redesign_artifacts.py [NAME ...] [--workers N] [--check]

For each ``trms_hil/controllers/NAME.json`` (default: every shipped artifact, each designed
from its spec: moi, its rate-feedback variant moi_rate, mixsyn and the other baselines lsc,
pid): read the spec it carries (the TOML beside it plus ``[optimum]``), design again at
that optimum
(``design.candidates.design_from_spec``, what ``trms-hil design --no-search`` does),
evaluate it over the spec's whole evaluation (the engine, in process or on a
LocalCluster of ``--workers``), and write the artifact back with its ``achieved`` block
re-evaluated and the search's evaluation count kept. ``--check`` only reports the
largest matrix change and the γ change (exit 1 if the matrices moved by more than 1e-9
relative, the tolerance of ``tests/design/test_moi.py``).

Use it when the synthesis changes its arithmetic (the shipped artifacts must reproduce
from their spec); a new design point is a new search (``trms-hil design``), not this.
"""

from __future__ import annotations

import argparse
import copy
import sys
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
CONTROLLERS = ROOT / "trms_hil" / "controllers"
DEFAULT = ("moi", "moi_rate", "mixsyn", "lsc", "pid")


def matrices_moved(a: Any, b: Any) -> float:
    """Largest change of A, B, C, D and the stored anti-windup gain L relative to
    max(1, max |entry|); inf on a shape change or when only one of the two stores L."""
    pairs = [(getattr(a, k), getattr(b, k)) for k in "ABCD"]
    aw_a, aw_b = getattr(a, "antiwindup", None), getattr(b, "antiwindup", None)
    La = None if aw_a is None else aw_a.L
    Lb = None if aw_b is None else aw_b.L
    if La is not None and Lb is not None:
        pairs.append((La, Lb))
    elif (La is None) != (Lb is None):
        return float("inf")  # one stores its anti-windup gain, the other does not
    return max(
        float(np.max(np.abs(x - y), initial=0.0)) / max(1.0, float(np.max(np.abs(x), initial=0.0)))
        if x.shape == y.shape
        else float("inf")
        for x, y in pairs
    )


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("names", nargs="*", default=list(DEFAULT))
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--check", action="store_true")
    args = ap.parse_args(argv)
    sys.path.insert(0, str(ROOT))
    from trms_hil.control.artifact import load_artifact, save_artifact
    from trms_hil.design.candidates import design_from_spec
    from trms_hil.design.moi import (
        MOIResult,
        _annotate,
        _evaluator,
        evaluate_points,
        inequality_results,
        parse_spec,
    )
    from trms_hil.engine.dist import open_executor

    moved = False
    for name in args.names:
        path = CONTROLLERS / f"{name}.json"
        art = load_artifact(path, expected_Ts=0.01)
        if "optimum" not in art.spec:
            print(f"{name}: {path} records no spec with an [optimum] to design at",
                  file=sys.stderr)  # fmt: skip
            return 2
        spec = parse_spec(copy.deepcopy(art.spec), path.name)
        point = dict(art.spec["optimum"])
        again, gamma = design_from_spec(spec, point)
        dev = matrices_moved(art, again)
        print(f"{name}: matrices moved {dev:.3g} (relative), gamma {art.gamma} -> {gamma}")
        moved |= dev > 1e-9
        if args.check:
            continue
        with open_executor(args.workers if args.workers > 1 else None, None) as ex:
            final = evaluate_points(spec, [point], _evaluator(spec, ex), final=True,
                                    keep_artifacts=True)[0]  # fmt: skip
        if final.error or final.artifact is None:
            print(f"{name}: design failed: {final.error}", file=sys.stderr)
            return 2
        evaluations = int(art.achieved.get("evaluations", 1))
        res = MOIResult(spec, point, final.objective, inequality_results(spec, final.values),
                        final.values, None, evaluations, 0.0, (), 0, 0)  # fmt: skip
        save_artifact(_annotate(final.artifact, res), path)
        print(f"{name}: written, objective {final.objective:.4g}")
    return 1 if args.check and moved else 0


if __name__ == "__main__":
    sys.exit(main())
