"""Campaign and engine benchmarks (``python tools/bench.py campaign --json``).

Keys
----
campaign_1000_s : a 1000-plant campaign (nominal + 2 corners + 997 interior plants of the
    ±10 % box, 7-state plant, default scenario 80 s at 100 Hz, the shipped MOI, runtime
    semantics with quantization and noise) on a LocalCluster of 2 workers, wall time
    (workers warmed up first: kernel loaded, imports done): the median of ``REPEATS`` (3)
    runs on the same cluster, the runs themselves in ``campaign_1000_runs_s`` (the first
    is often the slowest: 5.38 s then 4.86 s on a quiet machine).
campaign_1000_1_worker_s : the same on a LocalCluster of 1 worker (median of 3), same run.
dask_speedup_2_workers : their ratio (needs both cores free).
dask_tasks_2_workers, dask_busy_fraction_2_workers : the last 2-worker run's tasks and the
    fraction of its wall time the two workers spent computing them (Dask's task stream):
    near 1 means nothing structural (task size, serialization, start-up) limits the
    speedup, only the CPU the workers get.
campaign_1000_in_process_s : the same campaign in this process (no Dask), CPU seconds.
engine_us_per_loop_sample : in-process engine cost per loop and control period (CPU time).
engine_numpy_vs_numba : the numpy backend's time over the numba kernel's, 128 loops, 20 s,
    same run (CPU time).
engine_vs_harness_max_dev_samples : 20 box plants (the slow and fast corners, 18 interior
    plants), engine batch against one harness run each (service loop + inproc link +
    RigCore): the worst disagreement of any step's rise or settling time, in samples.
engine_vs_harness_max_traj_dev_rad : the worst difference of the true pitch/yaw
    trajectories, same runs.

load_1m_start / load_1m_end : the 1-minute load average (``os.getloadavg``) when the
    group starts and ends: the Dask figures need two free cores (4 engineers share this
    machine), so quote them with the load.

Set ``TRMS_BENCH_CAMPAIGN_QUICK=1`` to skip the Dask figures.
"""

from __future__ import annotations

import dataclasses
import os
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
REPEATS = 3  # timed campaigns per cluster size (their median is reported)
MOI = ROOT / "trms_hil" / "controllers" / "moi.json"


def _campaign(ex: Any, n: int = 1000, busy: list[float] | None = None) -> float:
    """Wall time of an n-plant campaign; ``busy`` gets the compute time of every task
    (Dask's task stream) when the executor has a client."""
    from contextlib import nullcontext

    from sim.scenario import load_scenario
    from trms_hil.control.artifact import load_artifact
    from trms_hil.engine.campaign import CampaignSpec, run_campaign

    sc = dataclasses.replace(load_scenario("default"), plant_variant=7)
    spec = CampaignSpec(sc, plants=n - 3, corners=2, perturbation=0.1, seed=0)
    stream: Any = nullcontext()
    if busy is not None and ex.client is not None:
        from distributed import get_task_stream

        stream = get_task_stream(client=ex.client)
    with stream as ts:
        t = time.perf_counter()
        res = run_campaign([load_artifact(MOI)], ["moi"], spec, ex)
        dt = time.perf_counter() - t
    if ts is not None and busy is not None:
        busy += [s["stop"] - s["start"] for r in ts.data for s in r["startstops"]
                 if s["action"] == "compute"]  # fmt: skip
    assert len(res.rows) == n
    return dt


def _equality() -> dict[str, float]:
    from sim.scenario import load_scenario
    from trms_hil.control.artifact import load_artifact
    from trms_hil.engine.batch import simulate_batch
    from trms_hil.engine.box import ParameterBox
    from trms_hil.engine.harness import run_harness
    from trms_hil.metrics import compute_metrics

    art = load_artifact(MOI)
    sc = dataclasses.replace(load_scenario("default"), plant_variant=7)
    plants = [p.params for p in ParameterBox().sample(18, 2, seed=11)]
    seeds = list(range(20))
    b = simulate_batch([art], sc, plants, seeds=seeds)
    dev_s = dev_x = 0.0
    for i, p in enumerate(plants):
        h = run_harness(art, sc, p, seed=seeds[i])
        dev_x = max(dev_x, float(np.max(np.abs(h.y_true - b.y_true[i]))))
        mh = compute_metrics(h.t_s, h.ref[:, 0], h.y[:, 0], h.ref[:, 1], h.y[:, 1],
                             h.u[:, 0], h.u[:, 1], state=h.state)  # fmt: skip
        mb = compute_metrics(b.t_s, b.ref[:, 0], b.y[i, :, 0], b.ref[:, 1], b.y[i, :, 1],
                             b.u[i, :, 0], b.u[i, :, 1], state=b.state[i])  # fmt: skip
        for axis in ("pitch", "yaw"):
            for sa, sb in zip(mh.axis(axis).steps, mb.axis(axis).steps, strict=True):
                for k in ("rise_time_s", "settling_time_s"):
                    va, vb = getattr(sa, k), getattr(sb, k)
                    if np.isnan(va) != np.isnan(vb):
                        dev_s = float("inf")
                    elif not np.isnan(va):
                        dev_s = max(dev_s, abs(va - vb) / sc.period_s)
    return {"engine_vs_harness_max_dev_samples": dev_s, "engine_vs_harness_max_traj_dev_rad": dev_x}


def _backends() -> dict[str, float]:
    from sim.scenario import load_scenario
    from trms_hil.control.artifact import load_artifact
    from trms_hil.engine.batch import simulate_batch
    from trms_hil.engine.box import ParameterBox

    art = load_artifact(MOI)
    sc = dataclasses.replace(load_scenario("default"), plant_variant=7, duration_s=20.0)
    plants = [p.params for p in ParameterBox().sample(126, 2, seed=3)]
    simulate_batch([art], sc, plants[:2], duration_s=1.0)  # compile / load the kernel
    t = time.process_time()
    b = simulate_batch([art], sc, plants, seeds=range(128))
    tn = time.process_time() - t
    t = time.process_time()
    simulate_batch([art], sc, plants, seeds=range(128), backend="numpy")
    tp = time.process_time() - t
    return {"engine_us_per_loop_sample": round(1e6 * tn / (128 * b.t_s.size), 3),
            "engine_numpy_vs_numba": round(tp / tn, 1)}  # fmt: skip


def run() -> dict[str, Any]:
    out: dict[str, Any] = {"load_1m_start": round(os.getloadavg()[0], 2)}
    out.update(_backends())
    out.update({k: (round(v, 4) if np.isfinite(v) else v) for k, v in _equality().items()})
    from trms_hil.engine.dist import Executor

    t = time.process_time()
    _campaign(Executor())
    out["campaign_1000_in_process_s"] = round(time.process_time() - t, 2)
    if os.environ.get("TRMS_BENCH_CAMPAIGN_QUICK"):
        return out
    from trms_hil.engine.dist import open_executor

    times: dict[int, float] = {}
    runs: dict[int, list[float]] = {}
    busy: list[float] = []
    for n in (1, 2):
        with open_executor(workers=n) as ex:
            _campaign(ex, 40)  # warm-up: imports and the kernel in every worker
            runs[n] = []
            for r in range(REPEATS):
                last = n == 2 and r == REPEATS - 1
                runs[n].append(_campaign(ex, busy=busy if last else None))
            times[n] = float(np.median(runs[n]))
    out["campaign_1000_1_worker_s"] = round(times[1], 2)
    out["campaign_1000_s"] = round(times[2], 2)
    out["campaign_1000_runs_s"] = [round(t, 2) for t in runs[2]]
    out["dask_speedup_2_workers"] = round(times[1] / times[2], 2)
    out["dask_tasks_2_workers"] = len(busy)
    out["dask_busy_fraction_2_workers"] = round(sum(busy) / (2 * runs[2][-1]), 3)
    out["cores"] = os.cpu_count()
    out["load_1m_end"] = round(os.getloadavg()[0], 2)
    return out
