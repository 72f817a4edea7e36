"""The loop figures of :mod:`trms_hil.engine.evaluate`, vectorized over a batch of loops.

A batch of the engine shares its time axis and references (one scenario, one schedule):
every step window, reference segment and tail is the same slice for every loop. The
functions here compute the ``table5``, ``u_noise`` and limit-cycle figures of all loops
of a batch at once, with numpy over the loops axis, **equal bit for bit** to the per-loop
reference implementations (``_table5`` on :func:`trms_hil.metrics.compute_metrics`,
``u_noise``, ``limit_cycle``): the same slices, the same elementwise operations, and every
sum over the same samples in the same order (``tests/engine/test_figures.py`` compares
them with ``==`` on batches that include loops that never settle, never rise, have no
overshoot, latch FAILSAFE, diverge to NaN, and a step at the end of the run).

Loops the vectorized path cannot take exactly (a non-finite measured angle inside a
measured window, RUNNING cycles that are not one contiguous block) are handed back to the
per-loop reference implementation: :func:`batch_figures` returns their indices.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from sim.scenario import Scenario
from trms_hil.metrics import MetricsParams, _step_indices

__all__ = ["BatchTrace", "limit_cycle_batch", "table5_batch", "u_noise_batch"]

FloatArray = NDArray[np.float64]
AXES = ("pitch", "yaw")
RUNNING = 2
#: the figures of one axis computed by ``table5`` (see trms_hil.engine.evaluate)
T5 = ("rise_time_s", "settling_time_s", "overshoot_pct", "mean_rise_time_s",
      "mean_settling_time_s", "mean_overshoot_pct", "steady_state_error_rad",
      "coupling_peak_rad", "u_peak_v", "u_cmd_peak_v", "n_steps", "n_unsettled")  # fmt: skip


@dataclass(frozen=True, eq=False)
class BatchTrace:
    """N loops over the same C cycles (what :class:`~trms_hil.engine.evaluate.LoopTrace`
    is for one loop): ``t_s`` (C,), ``ref`` (C, 2), ``y``/``u``/``u_cmd`` (N, C, 2),
    ``state`` (N, C) int8, ``failsafe_reason`` (N,)."""

    t_s: FloatArray
    ref: FloatArray
    y: FloatArray
    u: FloatArray
    u_cmd: FloatArray
    state: NDArray[np.int8]
    failsafe_reason: NDArray[np.int8]
    scenario: Scenario

    @property
    def n(self) -> int:
        return int(self.y.shape[0])


def _pymax(acc: FloatArray, x: FloatArray) -> FloatArray:
    """``max(acc, x)`` elementwise with Python's semantics (``x`` taken only if ``x >
    acc``: a NaN never replaces a value)."""
    return np.where(x > acc, x, acc)


def _row_mean(vals: FloatArray, mask: NDArray[np.bool_]) -> FloatArray:
    """Per row, ``np.mean`` of the entries where ``mask`` (and finite) holds, NaN if none:
    ``metrics._mean`` of a list (rows with every entry taken reduce as one 2-D call)."""
    take = mask & np.isfinite(vals)
    out = np.full(vals.shape[0], np.nan)
    full = np.all(take, axis=1)
    if full.any():
        out[full] = np.mean(np.ascontiguousarray(vals[full]), axis=1)
    for i in np.flatnonzero(~full & take.any(axis=1)):
        out[i] = float(np.mean(vals[i][take[i]]))
    return out


def _row_max(vals: FloatArray, mask: NDArray[np.bool_]) -> FloatArray:
    """Per row, the max of the finite entries where ``mask`` holds, NaN if none
    (``metrics._max``)."""
    take = mask & np.isfinite(vals)
    m = np.max(np.where(take, vals, -np.inf), axis=1, initial=-np.inf)
    return np.where(take.any(axis=1), m, np.nan)


def table5_batch(
    bt: BatchTrace, rows: NDArray[np.intp], params: MetricsParams
) -> dict[str, FloatArray]:
    """The ``table5`` figures of the loops ``rows`` (their measured angles finite in
    every RUNNING window), as ``{name: (len(rows),) array}``.

    The same definitions as :func:`trms_hil.metrics.compute_metrics` with ``params``
    (the sample definitions: its noise treatment off, ``noise_sigma_rad=0``, the only
    one vectorized) over the RUNNING windows (``end_s`` the scenario's duration), then
    the aggregation and the unsettled surrogate of ``trms_hil.engine.evaluate._table5``.
    """
    p = params
    if p.noise_sigma_rad != 0.0 or p.final_value != "reference":
        raise ValueError("table5_batch: the sample definitions only (noise_sigma_rad=0, "
                         "final_value='reference')")  # fmt: skip
    t = np.asarray(bt.t_s, dtype=np.float64)
    n = t.size
    N = rows.size
    ref = np.asarray(bt.ref, dtype=np.float64)
    state = bt.state[rows]
    starts = {a: _step_indices(ref[:, i], p.min_step) for i, a in enumerate(AXES)}
    boundaries = np.unique(np.concatenate([starts["pitch"], starts["yaw"], [n]]))
    cut = False
    end_s = bt.scenario.duration_s
    if n:
        dt = float(np.median(np.diff(t))) if n > 1 else 0.0
        cut = float(t[-1]) < end_s - 1.5 * dt
    lo_f, hi_f = p.rise_limits
    out: dict[str, FloatArray] = {}
    for ai, axis in enumerate(AXES):
        oi = 1 - ai
        ks = starts[axis]
        S = ks.size
        meas = np.zeros((N, S), dtype=bool)
        figs = {k: np.full((N, S), np.nan) for k in
                ("rise", "settling", "overshoot", "sse", "coupling", "upk", "ucmd")}  # fmt: skip
        seg = np.zeros(S)
        size = np.ones(S)
        for s, k in enumerate(ks):
            k = int(k)
            end = int(boundaries[np.searchsorted(boundaries, k, side="right")])
            L = end - k
            r0, r1 = float(ref[k - 1, ai]), float(ref[k, ai])
            d = r1 - r0  # final_value = "reference"
            if (end == n and cut) or L < p.min_samples or abs(d) < 1e-12:
                continue
            ok = np.all(state[:, k:end] == RUNNING, axis=1)
            meas[:, s] = ok
            seg[s] = float(t[end - 1]) - float(t[k])
            size[s] = abs(r1 - r0) or 1.0
            if not ok.any():
                continue
            rr = rows[ok]
            tv = t[k:end] - float(t[k])
            Y = np.ascontiguousarray(bt.y[rr, k:end, ai])
            n_tail = max(1, int(math.ceil(p.tail_fraction * L)))
            y_tail = np.mean(Y[:, -n_tail:], axis=1)
            z = (Y - r0) / d
            up_lo, up_hi = z >= lo_f, z >= hi_f
            has = up_lo.any(axis=1) & up_hi.any(axis=1)
            rise = tv[np.argmax(up_hi, axis=1)] - tv[np.argmax(up_lo, axis=1)]
            outside = np.abs(z - 1.0) >= p.settling_band
            last_out = L - 1 - np.argmax(outside[:, ::-1], axis=1)
            settled = np.where(outside.any(axis=1), last_out + 1, 0)
            settling = np.where(settled <= L - n_tail, tv[np.minimum(settled, L - 1)], np.nan)
            zmax = np.max(z, axis=1)
            ro = ref[k:end, oi]
            yo = bt.y[rr, k:end, oi]
            f = figs
            f["rise"][ok, s] = np.where(has, rise, np.nan)
            f["settling"][ok, s] = settling
            f["overshoot"][ok, s] = np.where(zmax > 1.0, 100.0 * (zmax - 1.0), 0.0)
            f["sse"][ok, s] = r1 - y_tail
            f["coupling"][ok, s] = np.max(np.abs(ro - yo), axis=1)
            f["upk"][ok, s] = np.max(np.abs(bt.u[rr, k:end, ai]), axis=1)
            f["ucmd"][ok, s] = np.max(np.abs(bt.u_cmd[rr, k:end, ai]), axis=1)
        n_steps = meas.sum(axis=1)
        unsettled = meas & ~np.isfinite(figs["settling"])
        no_rise = meas & ~np.isfinite(figs["rise"])
        n_uns, n_nor = unsettled.sum(axis=1), no_rise.sum(axis=1)
        pre = f"{axis}."
        w_set = np.where(n_uns > 0, np.nan, _row_max(figs["settling"], meas))
        w_rise = np.where(n_nor > 0, np.nan, _row_max(figs["rise"], meas))
        vals = {
            "rise_time_s": w_rise,
            "settling_time_s": w_set,
            "overshoot_pct": _row_max(figs["overshoot"], meas),
            "steady_state_error_rad": _row_max(np.abs(figs["sse"]), meas),
            "coupling_peak_rad": _row_max(figs["coupling"], meas),
        }
        pk = np.zeros(N)
        cmd = np.zeros(N)
        worst_s = np.zeros(N)
        with np.errstate(invalid="ignore", divide="ignore"):
            for s in range(S):
                m = meas[:, s]
                pk = np.where(m, _pymax(pk, figs["upk"][:, s]), pk)
                cmd = np.where(m, _pymax(cmd, figs["ucmd"][:, s]), cmd)
                miss = np.abs(figs["sse"][:, s]) / (0.02 * size[s])
                cand = seg[s] * (1.0 + np.where(np.isfinite(miss), miss, 100.0))
                worst_s = np.where(unsettled[:, s], _pymax(worst_s, cand), worst_s)
        surrogate = np.where(worst_s > 0, worst_s, math.inf)
        vals["settling_time_s"] = np.where(n_uns > 0, surrogate, vals["settling_time_s"])
        vals["rise_time_s"] = np.where(n_nor > 0, surrogate, vals["rise_time_s"])
        vals["u_peak_v"] = pk
        vals["u_cmd_peak_v"] = cmd
        vals["mean_settling_time_s"] = _row_mean(figs["settling"], meas)
        vals["mean_overshoot_pct"] = _row_mean(figs["overshoot"], meas)
        vals["mean_rise_time_s"] = _row_mean(figs["rise"], meas)
        vals["n_steps"] = n_steps.astype(float)
        vals["n_unsettled"] = n_uns.astype(float)
        none = n_steps == 0
        for m_ in T5:
            v = np.where(none, math.inf, vals[m_])
            out[pre + m_] = np.where(np.isfinite(v), v, math.inf)
        out[pre + "n_steps"] = np.where(none, 0.0, vals["n_steps"])
        out[pre + "n_unsettled"] = np.where(none, 0.0, vals["n_unsettled"])
    return out


def _segments(ref: FloatArray, n: int) -> list[tuple[int, int]]:
    change = np.flatnonzero(np.any(np.abs(np.diff(ref, axis=0)) > 0, axis=1)) + 1
    return list(itertools.pairwise([0, *change.tolist(), n]))


def u_noise_batch(
    t_s: FloatArray, ref: FloatArray, u: FloatArray, settle_s: float = 5.0
) -> tuple[FloatArray, FloatArray]:
    """:func:`trms_hil.engine.evaluate.u_noise` of N loops on the same ``t_s`` (C,) and
    ``ref`` (C, 2): ``u`` (N, C, 2) -> the u1 and u2 figures, (N,) each."""
    N = u.shape[0]
    worst = np.zeros((N, 2))
    for a, b in _segments(ref, len(t_s)):
        if b <= a:
            continue
        a2 = a + int(np.searchsorted(t_s[a:b], t_s[a] + settle_s, side="left"))
        if b - a2 < 10:
            continue
        sd = np.std(u[:, a2:b], axis=1)
        worst = _pymax(worst, sd)
    return worst[:, 0], worst[:, 1]


def _moving_average(y: FloatArray, w: int) -> FloatArray:
    """``evaluate._moving_average`` of each loop: ``y`` (N, L, 2) along axis 1."""
    if w <= 1 or y.shape[1] < w:
        return y
    c = np.cumsum(np.concatenate([np.zeros((y.shape[0], 1, y.shape[2])), y], axis=1), axis=1)
    return (c[:, w:] - c[:, :-w]) / w


def _crossings(side: NDArray[np.int64]) -> NDArray[np.int64]:
    """Per row, the changes of sign between consecutive non-zero entries of ``side``."""
    L = side.shape[1]
    nz = side != 0
    idx = np.where(nz, np.arange(L)[None, :], -1)
    last = np.maximum.accumulate(idx, axis=1)  # the last non-zero position up to k
    prev = last[:, :-1]
    prev_side = np.take_along_axis(side, np.maximum(prev, 0), axis=1)
    change = nz[:, 1:] & (prev >= 0) & (side[:, 1:] != prev_side)
    return change.sum(axis=1)


def limit_cycle_batch(bt: BatchTrace, rows: NDArray[np.intp], smooth_s: float) -> NDArray[np.bool_]:
    """``trms_hil.engine.evaluate.limit_cycle`` of the loops ``rows``."""
    t = bt.t_s
    N = rows.size
    steps = np.abs(np.diff(bt.ref, axis=0))
    big = float(steps.max()) if steps.size else 0.0
    sensors = bt.scenario.sensors
    res = sensors.encoder_resolution_rad
    period_s = float(np.median(np.diff(t))) if len(t) > 1 else 1.0
    w = max(1, round(smooth_s / period_s)) if period_s > 0 else 1
    noise = max(sensors.noise_std_rad) / math.sqrt(w)
    thr = max(4.0 * res, 0.01 * big, 10.0 * noise, 1e-4)
    hit = np.zeros(N, dtype=bool)
    for a, b in _segments(bt.ref, len(t)):
        if b - a < 2 or t[b - 1] - t[a] < 3.0:
            continue
        lo = a + int(0.7 * (b - a))
        ok = np.all(bt.state[rows, lo:b] == RUNNING, axis=1) & ~hit
        if not ok.any():
            continue
        sel = np.flatnonzero(ok)
        ys = bt.y[rows[sel], lo:b]
        fin = np.all(np.isfinite(ys), axis=(1, 2))
        hit[sel[~fin]] = True
        sel, ys = sel[fin], ys[fin]
        if not sel.size:
            continue
        ys = _moving_average(ys, w)
        ptps = np.ptp(ys, axis=1)
        for i in (0, 1):
            big_pp = ptps[:, i] > thr
            if not big_pp.any():
                continue
            yi = np.ascontiguousarray(ys[big_pp, :, i])
            ptp = ptps[big_pp, i][:, None]
            d = yi - np.mean(yi, axis=1)[:, None]
            side = np.where(d > 0.25 * ptp, 1, np.where(d < -0.25 * ptp, -1, 0))
            hit[sel[big_pp][_crossings(side) >= 4]] = True
    return hit
