"""Robustness campaigns: controllers side by side over plants of the parameter box.

A campaign runs every controller on the same plants: the box's nominal plant, K corners
and M random interior plants (:class:`~trms_hil.engine.box.ParameterBox`), plant i with
sensor-noise seed ``seed + i`` for every controller, on the batched engine with the
runtime semantics of the service (quantization, noise, saturation, start-up, failsafes).
Batches of loops are the tasks of an :class:`~trms_hil.engine.dist.Executor` (this
process, a LocalCluster or a dask scheduler).

Output: one row per (plant, controller) with the plant's factors and every figure of
:data:`trms_hil.engine.evaluate.LOOP_METRICS`; a summary per controller (fraction stable,
fraction meeting the spec, median/p95/max of every figure, peak commanded and applied
voltage, the worst plant with a scenario that replays it) and histograms.

Stable: no divergence and no limit cycle (``trms_hil.engine.evaluate``). Meeting the
spec: stable, worst-step settling <= 2.0 s pitch / 2.5 s yaw and overshoot <= 2 % on
both axes (the paper's Table 4 targets; configurable). The worst plant is the one with the
largest normalized spec violation ``max(settling/bound, overshoot/bound)`` (unstable:
infinite).
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from sim.model import TRMSParams, save_params
from sim.scenario import Scenario, dump_scenario
from trms_hil.control.artifact import ControllerArtifact
from trms_hil.core.errors import ConfigError
from trms_hil.engine.box import BoxPlant, ParameterBox
from trms_hil.engine.dist import Executor, chunks
from trms_hil.engine.evaluate import AXES, loop_task

__all__ = ["CampaignResult", "CampaignSpec", "run_campaign", "write_outputs"]

#: figures summarized by median / p95 / max
SUMMARY_FIGURES = tuple(
    f"{a}.{m}"
    for a in AXES
    for m in ("rise_time_s", "settling_time_s", "overshoot_pct", "mean_rise_time_s",
              "mean_settling_time_s", "mean_overshoot_pct", "steady_state_error_rad",
              "coupling_peak_rad", "u_peak_v", "u_cmd_peak_v", "u_noise_v")
)


@dataclass(frozen=True)
class CampaignSpec:
    """What a campaign runs.

    Attributes
    ----------
    scenario : Scenario
        References, sensors, disturbances ...; its ``[plant]`` section is the box's centre.
    plants : int
        M random interior plants.
    corners : int or "all"
        K corners (the slow and fast ones first), or all 2**p.
    perturbation : float
        The box's half-width (0.1 = ±10 %).
    vary : tuple of str
        The varied parameters (default: every physical one).
    seed : int
        Seeds the plant draws and the sensor noise (plant i: ``seed + i``).
    settling_s : (float, float)
        Spec: worst-step settling time bounds, pitch and yaw.
    overshoot_pct : float
        Spec: worst-step overshoot bound.
    nominal : bool
        Include the box's centre as plant 0.
    """

    scenario: Scenario
    plants: int = 100
    corners: int | Literal["all"] = 2
    perturbation: float = 0.1
    vary: tuple[str, ...] = field(default_factory=TRMSParams.physical_fields)
    seed: int = 0
    settling_s: tuple[float, float] = (2.0, 2.5)
    overshoot_pct: float = 2.0
    nominal: bool = True

    def box(self) -> ParameterBox:
        center = self.scenario.plant.apply(TRMSParams())
        return ParameterBox(center, self.perturbation, self.vary)

    def plant_set(self) -> list[BoxPlant]:
        return self.box().sample(self.plants, self.corners, self.seed, nominal=self.nominal)


@dataclass(frozen=True)
class CampaignResult:
    """Rows (one per plant and controller), the per-controller summary, the plants."""

    spec: CampaignSpec
    names: tuple[str, ...]
    plants: tuple[BoxPlant, ...]
    rows: list[dict[str, Any]]
    summary: dict[str, Any]
    elapsed_s: float


def score(values: dict[str, float], spec: CampaignSpec) -> float:
    """Largest normalized spec violation (inf when not stable)."""
    if values.get("stable", 0.0) != 1.0:
        return math.inf
    r = [values["pitch.settling_time_s"] / spec.settling_s[0],
         values["yaw.settling_time_s"] / spec.settling_s[1],
         values["pitch.overshoot_pct"] / spec.overshoot_pct,
         values["yaw.overshoot_pct"] / spec.overshoot_pct]  # fmt: skip
    return max(v if math.isfinite(v) else math.inf for v in r)


def run_campaign(
    controllers: Sequence[ControllerArtifact],
    names: Sequence[str],
    spec: CampaignSpec,
    executor: Executor | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> CampaignResult:
    """Run the campaign; ``progress(loops_done, loops_total)`` after every batch."""
    if not controllers:
        raise ConfigError("campaign: at least one controller")
    if len(set(names)) != len(names):
        raise ConfigError("campaign: controller names must differ")
    t0 = time.perf_counter()
    ex = executor or Executor()
    plants = spec.plant_set()
    if not plants:
        raise ConfigError("campaign: no plants (--plants 0 and --corners 0)")
    nc = len(controllers)
    loops = [(i, c) for i in range(len(plants)) for c in range(nc)]
    params = [plants[i].params for i, _ in loops]
    seeds = [spec.seed + i for i, _ in loops]
    cidx = [c for _, c in loops]
    parts = chunks(len(loops), ex.workers)
    payloads = [(list(controllers), spec.scenario, [params[j] for j in r],
                 [seeds[j] for j in r], [cidx[j] for j in r], list(r)) for r in parts]  # fmt: skip
    done = [0]

    def _prog(_i: int, res: list[Any]) -> None:
        done[0] += len(res)
        if progress is not None:
            progress(done[0], len(loops))

    if progress is not None:
        progress(0, len(loops))
    results = ex.map(loop_task, payloads, _prog)
    values: dict[int, dict[str, float]] = {}
    for part in results:
        for j, v in part:
            values[j] = v
    box = spec.box()
    rows = []
    for j, (i, c) in enumerate(loops):
        p = plants[i]
        row: dict[str, Any] = {"plant": i, "label": p.label, "kind": p.kind,
                               "controller": names[c], "seed": seeds[j]}  # fmt: skip
        for n_, k in zip(box.names, p.factors):
            row[f"factor.{n_}"] = k
        v = values[j]
        row.update(v)
        row["meets_spec"] = float(score(v, spec) <= 1.0)
        row["score"] = score(v, spec)
        rows.append(row)
    summary = _summarize(rows, names, plants, spec)
    return CampaignResult(spec, tuple(names), tuple(plants), rows, summary,
                          time.perf_counter() - t0)  # fmt: skip


def _stats(x: np.ndarray) -> dict[str, float | None]:
    x = x[~np.isnan(x)]
    if x.size == 0:
        return {"median": None, "p95": None, "max": None}

    def j(v: float) -> float | None:
        return float(v) if math.isfinite(v) else None

    with np.errstate(invalid="ignore"):  # inf among the values (unsettled steps)
        return {"median": j(float(np.median(x))), "p95": j(float(np.percentile(x, 95))),
                "max": j(float(np.max(x)))}  # fmt: skip


def _summarize(rows: list[dict[str, Any]], names: Sequence[str], plants: Sequence[BoxPlant],
               spec: CampaignSpec) -> dict[str, Any]:  # fmt: skip
    out: dict[str, Any] = {}
    for name in names:
        rs = [r for r in rows if r["controller"] == name]
        col = {k: np.array([float(r.get(k, math.nan)) for r in rs]) for k in SUMMARY_FIGURES}
        worst = max(rs, key=lambda r: (r["score"], -r["plant"]))
        wp = plants[worst["plant"]]
        out[name] = {
            "plants": len(rs),
            "fraction_stable": float(np.mean([r["stable"] for r in rs])),
            "fraction_meeting_spec": float(np.mean([r["meets_spec"] for r in rs])),
            "diverged": int(sum(r["diverged"] for r in rs)),
            "limit_cycles": int(sum(r["limit_cycle"] for r in rs)),
            "figures": {k: _stats(v) for k, v in col.items()},
            "peak_u_v": _stats(np.maximum(col["pitch.u_peak_v"], col["yaw.u_peak_v"]))["max"],
            "peak_u_cmd_v": _stats(np.maximum(col["pitch.u_cmd_peak_v"],
                                              col["yaw.u_cmd_peak_v"]))["max"],
            "worst_plant": {
                "plant": worst["plant"], "label": wp.label, "seed": worst["seed"],
                "score": worst["score"] if math.isfinite(worst["score"]) else None,
                "factors": dict(zip(spec.vary, wp.factors)),
                "params": wp.params.as_dict(),
            },
        }
    return out


def write_outputs(res: CampaignResult, out_dir: str | Path) -> dict[str, str]:
    """``plants.parquet``, ``summary.json``, ``histograms.png`` and, per controller, the
    worst plant as ``worst-NAME.params.toml`` + ``worst-NAME.scenario.toml`` (replay:
    ``trms-hil demo --scenario worst-NAME.scenario.toml --controller ...``)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    files: dict[str, str] = {}
    pq.write_table(pa.Table.from_pylist(res.rows), out / "plants.parquet")
    files["table"] = str(out / "plants.parquet")
    for name, s in res.summary.items():
        w = s["worst_plant"]
        stem = f"worst-{_safe(name)}"
        pfile = out / f"{stem}.params.toml"
        save_params(res.plants[w["plant"]].params, pfile)
        sc = res.spec.scenario.for_plant(res.plants[w["plant"]].params, seed=w["seed"])
        sc = dataclasses.replace(sc, name=f"{res.spec.scenario.name}-{stem}",
                                 description=f"campaign worst plant of {name}: {w['label']}")
        sfile = out / f"{stem}.scenario.toml"
        sfile.write_text(dump_scenario(sc, pfile.name))
        w["replay_scenario"] = str(sfile)
        w["params_file"] = str(pfile)
    files["histograms"] = str(_histograms(res, out / "histograms.png"))
    doc = summary_json(res, files)
    (out / "summary.json").write_text(json.dumps(doc, indent=2, allow_nan=False) + "\n")
    files["summary"] = str(out / "summary.json")
    return files


def summary_json(res: CampaignResult, files: dict[str, str] | None = None) -> dict[str, Any]:
    sp = res.spec
    return {
        "scenario": sp.scenario.name,
        "variant": sp.scenario.plant_variant,
        "plants": len(res.plants),
        "corners": sum(p.kind == "corner" for p in res.plants),
        "random": sum(p.kind == "random" for p in res.plants),
        "perturbation": sp.perturbation,
        "varied": list(sp.vary),
        "seed": sp.seed,
        "spec": {"settling_s": list(sp.settling_s), "overshoot_pct": sp.overshoot_pct},
        "stable_definition": "no divergence (FAILSAFE on non-finite, rate, rotor or angle "
        "limit, rig fault) and no limit cycle (see trms_hil.engine.evaluate)",
        "controllers": res.summary,
        "elapsed_s": round(res.elapsed_s, 3),
        "files": files or {},
    }


def _safe(name: str) -> str:
    return "".join(ch if ch.isalnum() or ch in "-_" else "_" for ch in name)


def _histograms(res: CampaignResult, path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    sp = res.spec
    panels = [("pitch.settling_time_s", sp.settling_s[0], "pitch settling [s]"),
              ("yaw.settling_time_s", sp.settling_s[1], "yaw settling [s]"),
              ("pitch.overshoot_pct", sp.overshoot_pct, "pitch overshoot [%]"),
              ("yaw.overshoot_pct", sp.overshoot_pct, "yaw overshoot [%]")]  # fmt: skip
    fig, axs = plt.subplots(2, 2, figsize=(10, 7))
    for ax, (key, bound, label) in zip(axs.ravel(), panels):
        cap = 4.0 * bound
        for k, name in enumerate(res.names):
            v = np.array([r[key] for r in res.rows if r["controller"] == name], dtype=float)
            v = np.where(np.isfinite(v), np.minimum(v, cap), cap)
            ax.hist(v, bins=40, range=(0.0, cap), alpha=0.5, color=f"C{k}",
                    label=f"{name} ({np.mean(v <= bound):.0%} <= bound)")  # fmt: skip
        ax.axvline(bound, color="k", ls="--", lw=1)
        ax.set(xlabel=label + f" (values > {cap:g} at {cap:g})", ylabel="plants")
        ax.legend(fontsize=8)
        ax.grid(alpha=0.3)
    fig.suptitle(f"campaign: {len(res.plants)} plants (±{sp.perturbation:.0%} box), "
                 f"scenario {sp.scenario.name}, {sp.scenario.plant_variant}-state plant")  # fmt: skip
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path
