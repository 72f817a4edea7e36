"""Benchmark group ``sim``: plant stepping speed.

Keys
----
rk4_steps_per_s : one trajectory, 6 states, plain-float RK4 (``Plant.step``), steps of 1 ms.
rk4_numpy_steps_per_s : the same trajectory stepped with numpy (``BatchPlant`` with N = 1),
    the alternative the plain-float version was chosen over.
rk4_variant7_steps_per_s : the 7-state truth variant (``rk4_step7``, inlined like variant 6).
batch_plant_steps_per_s : ``BatchPlant`` with N = 1000 parameter sets, plant-steps per second.
"""

from __future__ import annotations

import time

import numpy as np

from sim.model import BatchPlant, Plant, TRMSParams


def _rate(fn, n: int, repeats: int = 5) -> float:
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn(n)
        best = min(best, time.perf_counter() - t0)
    return n / best


def run() -> dict:
    plant = Plant(TRMSParams(), 6)

    def single(n: int) -> None:
        x = plant.x0()
        for _ in range(n):
            x = plant.step(x, (0.8, 0.3), 0.001)

    plant7 = Plant(TRMSParams(), 7)

    def single7(n: int) -> None:
        x = plant7.x0()
        for _ in range(n):
            x = plant7.step(x, (0.8, 0.3), 0.001)

    one = BatchPlant([TRMSParams()], 6)

    def numpy_single(n: int) -> None:
        X = np.zeros((1, 6))
        U = np.array([[0.8, 0.3]])
        for _ in range(n):
            X = one.step(X, U, 0.001)

    rng = np.random.default_rng(0)
    params = [TRMSParams().perturbed(rng, 0.1) for _ in range(1000)]
    batch = BatchPlant(params, 6)
    U = rng.uniform(-2.5, 2.5, size=(1000, 2))

    def batched(n_steps: int) -> None:
        X = np.zeros((1000, 6))
        X = batch.step(X, U, 0.001 * n_steps, substeps=n_steps)

    return {
        "rk4_steps_per_s": round(_rate(single, 50_000)),
        "rk4_numpy_steps_per_s": round(_rate(numpy_single, 5_000)),
        "rk4_variant7_steps_per_s": round(_rate(single7, 20_000)),
        "batch_plant_steps_per_s": round(1000 * _rate(batched, 200)),
    }
