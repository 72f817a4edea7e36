"""``trms-hil demo``: the main job on the simulated rig.

Until the HIL service lands this runs the most complete real thing there is: the
nonlinear plant of the default scenario driven open loop by the trim (feed-forward)
voltages of each reference, through the scenario's sensor model, and prints what the
sensors measured per step.
"""

from __future__ import annotations

import argparse
import json
import time


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--scenario", default="default", help="scenario name or TOML file")
    parser.add_argument("--json", action="store_true", help="print one JSON object")


def run(args: argparse.Namespace) -> int:
    import numpy as np

    from sim.model import Plant, trim
    from sim.scenario import load_scenario
    from sim.sensors import SensorModel

    t0 = time.perf_counter()
    sc = load_scenario(args.scenario)
    params = sc.plant_params()
    plant = Plant(params, sc.plant_variant)
    sensors = SensorModel(sc.sensors, np.random.default_rng(sc.seed), sc.period_s, params)
    lim = sc.actuators.saturation_v
    x = plant.x0()
    rows = []
    for k in range(sc.n_steps):
        t = k * sc.period_s
        r_pitch, r_yaw = sc.reference_at(t)
        u0 = trim(params, r_pitch, r_yaw, 6).u0
        d = sc.disturbance_at(t)
        u = (
            min(lim, max(-lim, float(u0[0]))) + d.voltage_v[0],
            min(lim, max(-lim, float(u0[1]))) + d.voltage_v[1],
        )
        m = sensors.measure(x)
        rows.append((t, r_pitch, m.pitch_rad, r_yaw, m.yaw_rad))
        x = plant.step(x, u, sc.period_s, sc.substeps, d.torque_nm)
    data = np.array(rows)
    steps = []
    for ts in sc.reference.step_times_s:
        seg = data[(data[:, 0] >= ts) & (data[:, 0] < ts + 10.0)]
        steps.append(
            {
                "t_s": ts,
                "pitch_ref_rad": float(seg[0, 1]),
                "pitch_min_rad": float(seg[:, 2].min()),
                "pitch_max_rad": float(seg[:, 2].max()),
                "yaw_ref_rad": float(seg[0, 3]),
                "yaw_end_rad": float(seg[-1, 4]),
            }
        )
    out = {
        "mode": "open loop, trim feed-forward (no controller)",
        "scenario": sc.name,
        "steps": steps,
        "wall_s": round(time.perf_counter() - t0, 3),
    }
    if args.json:
        print(json.dumps(out))
        return 0
    print(f"open-loop plant, scenario {sc.name!r}, trim feed-forward u0(r); no feedback:")
    print(f"{'t [s]':>6} {'r_pitch':>8} {'pitch min..max [rad]':>22} {'r_yaw':>7} {'yaw@+10s':>9}")
    for s in steps:
        print(
            f"{s['t_s']:6.1f} {s['pitch_ref_rad']:8.3f} "
            f"{s['pitch_min_rad']:10.3f}..{s['pitch_max_rad']:<10.3f} "
            f"{s['yaw_ref_rad']:7.3f} {s['yaw_end_rad']:9.3f}"
        )
    print(f"wall time {out['wall_s']} s")
    return 0
