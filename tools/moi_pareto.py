#!/usr/bin/env python3
"""The MOI trade-off: nominal settling against the simultaneous disk margin, from search
histories (``trms-hil design --history``).

    python tools/moi_pareto.py --spec SPEC.toml --history H.jsonl [H2.jsonl ...]
        [--shipped trms_hil/controllers/moi.json] [--csv OUT.csv] [--png OUT.png]
    python tools/moi_pareto.py --from-csv docs/figures/moi_pareto.csv [--shipped ...]
        [--previous OLD.json=LABEL ...]

Every history row without a design error and with finite margins is one point: its
simultaneous disk margin α (the smaller of plant input and sensors, from the row's
``robust.inv_sim_alpha.*``) and the nominal settling of the design at that point, measured
here on the ``default`` scenario (80 s, nominal plant, the batched engine: the service's
own loop), because the search's stage 2 only runs for candidates that pass the linear
screen. The nondominated points (larger α, smaller worst normalized settling
``max(pitch/2.0, yaw/2.5)``) form the front; the shipped artifact is marked.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
FIELDS = ("alpha", "alpha_input", "alpha_sensor", "pitch_settling_s", "yaw_settling_s",
          "pitch_overshoot_pct", "yaw_overshoot_pct", "musts_met", "box_violation_p90")  # fmt: skip


def _points(spec_path: str, histories: list[str]) -> list[dict[str, float]]:
    from sim.scenario import load_scenario
    from trms_hil.design.moi import _design, load_spec
    from trms_hil.engine.evaluate import evaluate_loops
    from trms_hil.linsys import blas_single_thread

    spec = load_spec(spec_path)
    rows = []
    for h in histories:
        for line in Path(h).read_text().splitlines():
            r = json.loads(line)
            v = r["values"]
            a_in, a_se = v.get("robust.inv_sim_alpha.input"), v.get("robust.inv_sim_alpha.sensor")
            if r["error"] or a_in is None or a_se is None:
                continue
            if not (math.isfinite(a_in) and math.isfinite(a_se) and a_in > 0 and a_se > 0):
                continue
            obj = r["objective"]
            p90 = v.get("perturbed.violation_p90")
            rows.append((r["point"], {"alpha_input": 1 / a_in, "alpha_sensor": 1 / a_se,
                                      "alpha": min(1 / a_in, 1 / a_se),
                                      "musts_met": float(obj is not None and obj < 100.0),
                                      "box_violation_p90": math.nan if p90 is None else p90}))  # fmt: skip
    arts, out = [], []
    with blas_single_thread():
        for point, row in rows:
            art, _, _ = _design(spec, point)
            if art is not None:
                arts.append(art)
                out.append(row)
    sc = load_scenario("default")
    for lo in range(0, len(arts), 64):
        part = arts[lo : lo + 64]
        recs = evaluate_loops(part, sc, [sc.plant_params()] * len(part),
                              controller_index=list(range(len(part))))  # fmt: skip
        for rec, row in zip(recs, out[lo : lo + 64]):
            v = rec.values
            ok = v["stable"] == 1.0
            for ax in ("pitch", "yaw"):
                row[f"{ax}_settling_s"] = v[f"{ax}.settling_time_s"] if ok else math.inf
                row[f"{ax}_overshoot_pct"] = v[f"{ax}.overshoot_pct"] if ok else math.inf
    return out


def _worst(r: dict[str, float]) -> float:
    return max(r["pitch_settling_s"] / 2.0, r["yaw_settling_s"] / 2.5)


def front(points: list[dict[str, float]], key: str | None = None) -> list[dict[str, float]]:
    """Nondominated points: no other has a larger α and a smaller settling (``key``, or the
    worst normalized one of both axes)."""

    def f(p: dict[str, float]) -> float:
        return p[key] if key is not None else _worst(p)

    pts = sorted((p for p in points if math.isfinite(f(p))), key=lambda p: (-p["alpha"], f(p)))
    out, best = [], math.inf
    for p in pts:
        if f(p) < best:
            out.append(p)
            best = f(p)
    return out


_PREVIOUS_STYLE = (("X", "tab:purple"), ("P", "tab:brown"), ("D", "tab:olive"))


def _mark_previous(ax: object, previous: list[tuple[str, dict[str, float]]], key: str) -> None:
    for (label, m), (marker, colour) in zip(previous, _PREVIOUS_STYLE, strict=False):
        if math.isfinite(m.get(key, math.nan)):
            ax.scatter([m["alpha"]], [m[key]], marker=marker, s=120, c=colour,  # type: ignore[attr-defined]
                       edgecolors="k", zorder=5, label=label)  # fmt: skip


def plot(points: list[dict[str, float]], shipped: dict[str, float] | None, png: Path,
         previous: list[tuple[str, dict[str, float]]] | None = None) -> None:  # fmt: skip
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axs = plt.subplots(1, 3, figsize=(15, 4.6), sharex=True)
    for ax, key, bound, aim, title in ((axs[0], "pitch_settling_s", 2.0, 1.4, "pitch (0.2 rad)"),
                                        (axs[1], "yaw_settling_s", 2.5, 1.5, "yaw (0.4 rad)")):  # fmt: skip
        met = [p for p in points if p["musts_met"] and math.isfinite(p[key])]
        rest = [p for p in points if not p["musts_met"] and math.isfinite(p[key])]
        ax.scatter([p["alpha"] for p in rest], [p[key] for p in rest], s=9, c="0.7",
                   label="candidate (misses a must)")  # fmt: skip
        ax.scatter([p["alpha"] for p in met], [p[key] for p in met], s=14, c="tab:blue",
                   label="candidate meeting every must but the box")  # fmt: skip
        fr = front(points, key)
        ax.step([p["alpha"] for p in fr], [p[key] for p in fr], "-", c="tab:orange", lw=1.5,
                where="post", label="Pareto front (larger α, faster)")  # fmt: skip
        if shipped is not None:
            ax.scatter([shipped["alpha"]], [shipped[key]], marker="*", s=260, c="tab:red",
                       edgecolors="k", zorder=5, label="shipped moi.json")  # fmt: skip
        _mark_previous(ax, previous or [], key)
        ax.axvline(0.5, c="k", ls="--", lw=1)
        ax.axhline(bound, c="k", ls="--", lw=1)
        ax.axhline(aim, c="tab:green", ls=":", lw=1)
        ax.text(0.505, 0.97, "must α ≥ 0.5", transform=ax.get_xaxis_transform(), va="top", fontsize=8)
        ax.text(0.02, bound, f" must {bound} s", va="bottom", fontsize=8,
                transform=ax.get_yaxis_transform())  # fmt: skip
        ax.text(0.02, aim, f" aim {aim} s", va="bottom", fontsize=8, color="tab:green",
                transform=ax.get_yaxis_transform())  # fmt: skip
        ax.set_ylim(0.8, 6.0)
        ax.set_xlim(0.0, 1.0)
        ax.set_xlabel("simultaneous disk margin α (min of plant input, sensors)")
        ax.set_ylabel("nominal settling (2 %) [s]")
        ax.set_title(f"nominal settling, {title}")
        ax.grid(alpha=0.3)
    ax = axs[2]
    met = [p for p in points if p["musts_met"] and math.isfinite(p["box_violation_p90"])]
    ax.scatter([p["alpha"] for p in met], [p["box_violation_p90"] for p in met], s=14,
               c="tab:blue", label="candidate meeting every must but the box")  # fmt: skip
    fr = front(met, "box_violation_p90")
    ax.step([p["alpha"] for p in fr], [p["box_violation_p90"] for p in fr], "-", c="tab:orange",
            lw=1.5, where="post", label="Pareto front")  # fmt: skip
    if shipped is not None and math.isfinite(shipped.get("box_violation_p90", math.nan)):
        ax.scatter([shipped["alpha"]], [shipped["box_violation_p90"]], marker="*", s=260,
                   c="tab:red", edgecolors="k", zorder=5, label="shipped moi.json")  # fmt: skip
    _mark_previous(ax, previous or [], "box_violation_p90")
    ax.axhline(1.0, c="k", ls="--", lw=1)
    ax.axvline(0.5, c="k", ls="--", lw=1)
    ax.set_yscale("log")
    ax.set_xlabel("simultaneous disk margin α (min of plant input, sensors)")
    ax.set_ylabel("p90 over plants of max(settling/bound, overshoot/2 %)")
    ax.set_title("±10 % box (64 plants, 40 s): spec violation, p90")
    ax.text(0.02, 1.0, " meets the spec", va="bottom", fontsize=8, transform=ax.get_yaxis_transform())
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=7, loc="lower right")
    axs[0].legend(fontsize=7, loc="upper left")
    fig.suptitle("MOI search (every candidate of the searches): nominal settling and box performance"
                 " vs simultaneous disk margin")
    fig.tight_layout()
    fig.savefig(png, dpi=90)


def _marker(path: str) -> dict[str, float]:
    """α (min of input and sensors) and nominal settling of an artifact, measured as the
    points are; the box p90 violation from its ``achieved`` block (NaN if none)."""
    from sim.scenario import load_scenario
    from trms_hil.control.artifact import load_artifact
    from trms_hil.design.margins import robustness
    from trms_hil.engine.evaluate import evaluate_loops

    art = load_artifact(path)
    rob = robustness(art, delay_margins=False)
    sc = load_scenario("default")
    (rec,) = evaluate_loops([art], sc, [sc.plant_params()])
    p90 = (art.achieved or {}).get("values", {}).get("perturbed.violation_p90")
    return {"alpha": min(rob.simultaneous_at("input").alpha, rob.simultaneous_at("sensor").alpha),
            "pitch_settling_s": rec.values["pitch.settling_time_s"],
            "yaw_settling_s": rec.values["yaw.settling_time_s"],
            "box_violation_p90": float(p90) if p90 is not None else math.nan}  # fmt: skip


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--spec")
    ap.add_argument("--history", nargs="+")
    ap.add_argument("--previous", nargs="*", default=[], metavar="FILE[=LABEL]",
                    help="earlier artifacts to mark (LABEL: the legend's text)")  # fmt: skip
    ap.add_argument("--from-csv", metavar="CSV", help="re-plot the points of an earlier run")
    ap.add_argument("--shipped", default=str(ROOT / "trms_hil" / "controllers" / "moi.json"),
                    help="artifact to mark ('' for none)")  # fmt: skip
    ap.add_argument("--csv", default=str(ROOT / "docs" / "figures" / "moi_pareto.csv"))
    ap.add_argument("--png", default=str(ROOT / "docs" / "figures" / "moi_pareto.png"))
    args = ap.parse_args()
    sys.path.insert(0, str(ROOT))
    if args.from_csv:
        with open(args.from_csv, encoding="utf-8") as fh:
            pts = [{k: float(v) for k, v in r.items()} for r in csv.DictReader(fh)]
        args.csv = args.from_csv
    elif args.spec and args.history:
        pts = _points(args.spec, args.history)
    else:
        ap.error("--spec and --history, or --from-csv")
    shipped = _marker(args.shipped) if args.shipped else None
    previous = []
    for item in args.previous:
        path, _, label = item.partition("=")
        previous.append((label or f"previous {Path(path).name}", _marker(path)))
    if not args.from_csv:
        Path(args.csv).parent.mkdir(parents=True, exist_ok=True)
        with open(args.csv, "w", newline="", encoding="utf-8") as fh:
            w = csv.DictWriter(fh, fieldnames=FIELDS)
            w.writeheader()
            for p in sorted(pts, key=lambda p: -p["alpha"]):
                w.writerow({k: f"{p[k]:.4g}" for k in FIELDS})
    plot(pts, shipped, Path(args.png), previous)
    fr = front(pts)
    print(json.dumps({"points": len(pts), "front": [{k: round(p[k], 3) for k in FIELDS} for p in fr],
                      "shipped": shipped, "csv": args.csv, "png": args.png}, indent=1))  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
