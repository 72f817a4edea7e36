"""Figures of closed loops run by the engine: one flat record of named values per loop.

Every loop (one plant, one controller, one seed) gives a :class:`LoopRecord`: a dict of
named floats computed from its cycles by the providers of :data:`LOOP_METRICS`, a
:class:`MetricRegistry`. The built-in providers:

``table5``   per axis (``pitch.``/``yaw.`` prefix), from :func:`trms_hil.metrics.
             compute_metrics` over the RUNNING windows (the same definitions as the
             demo's Table 5): ``rise_time_s``, ``settling_time_s``, ``overshoot_pct``
             (worst step), ``mean_rise_time_s``, ``mean_settling_time_s``,
             ``mean_overshoot_pct``, ``steady_state_error_rad`` (worst |.|),
             ``coupling_peak_rad`` (the other axis's deviation during this axis's steps),
             ``u_peak_v`` (applied) and ``u_cmd_peak_v`` (commanded) of the axis's motor,
             ``n_steps``, ``n_unsettled``. A step that never settles gets the graded
             surrogate ``segment length · (1 + |final error| / band)`` as its settling
             (and rise) time, longer than any real one, so that a search still sees a
             slope; a loop without a measurable step gets ``inf``.
``u_noise``  per axis ``u_noise_v``: the worst standard deviation of the applied voltage
             from 5 s after a reference change to the next (control activity driven by
             noise and quantization).
``stability``  ``failsafe_reason`` (code), ``diverged`` (1 if the loop latched FAILSAFE
             on a non-finite value, a rate, rotor or angle limit or a rig fault: what an
             unstable loop does), ``limit_cycle`` (1 if, in the last 30 % of any reference
             segment of at least 3 s, a measured angle oscillates: averaged over 0.1 s
             (:data:`LIMIT_CYCLE_SMOOTH_S`, so that sensor noise is not an oscillation
             while anything slower than ~5 Hz passes), its peak-to-peak is above
             ``max(4 encoder counts, 1 % of the largest step, 10 sigma of the averaged
             sensor noise)`` and it crosses its mean at least 4 times with a hysteresis of
             a quarter of that peak-to-peak), ``stable`` (neither).

A new figure is a provider registered under a name: ``LOOP_METRICS.register(name, fn,
names=...)`` with ``fn(trace) -> dict``; every consumer (campaign tables, the MOI's
``nonlinear.*``/``perturbed.*`` inequalities) then sees its names.
"""

from __future__ import annotations

import hashlib
import itertools
import math
import pickle
import threading
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from sim.model import TRMSParams
from sim.scenario import Scenario
from trms_hil.control.artifact import ControllerArtifact
from trms_hil.core.errors import ConfigError
from trms_hil.engine.batch import Engine, chunk_loops
from trms_hil.engine.figures import (
    T5,
    BatchTrace,
    limit_cycle_batch,
    table5_batch,
    u_noise_batch,
)
from trms_hil.metrics import MetricsParams, compute_metrics

__all__ = [
    "AXES",
    "LOOP_METRICS",
    "LoopRecord",
    "LoopTrace",
    "MetricRegistry",
    "evaluate_loops",
    "loop_task",
    "u_noise",
]

AXES = ("pitch", "yaw")
FloatArray = NDArray[np.float64]
#: failsafe reasons that mean the loop went unstable (not a drop-out's sensor timeout)
DIVERGED_REASONS = (2, 3, 4, 5)


@dataclass(frozen=True, eq=False)
class LoopTrace:
    """One loop's cycles as the providers see them (C cycles)."""

    t_s: FloatArray
    ref: FloatArray
    y: FloatArray
    u: FloatArray
    u_cmd: FloatArray
    state: NDArray[np.int8]
    failsafe_reason: int
    scenario: Scenario


Provider = Callable[..., dict[str, float]]
#: a provider's batch form: ``fn(batch_trace) -> {name: (N,) array}``, equal to the
#: provider on every loop of the batch
BatchProvider = Callable[[BatchTrace], dict[str, FloatArray]]


@dataclass
class MetricRegistry:
    """Named providers of figures; each declares the value names it produces, and may
    have a batch form (:meth:`compute_batch` uses it; the others run loop by loop)."""

    providers: dict[str, tuple[Provider, tuple[str, ...]]] = field(default_factory=dict)
    batch: dict[str, BatchProvider] = field(default_factory=dict)

    def register(self, name: str, fn: Provider, names: Iterable[str],
                 batch: BatchProvider | None = None) -> None:  # fmt: skip
        """Add (or replace) provider ``name`` producing the values ``names``; ``batch``
        computes them for every loop of a :class:`BatchTrace` at once (it must equal
        ``fn`` on each loop)."""
        self.providers[name] = (fn, tuple(names))
        self.batch.pop(name, None)
        if batch is not None:
            self.batch[name] = batch

    def names(self) -> tuple[str, ...]:
        """Every value name some provider produces."""
        return tuple(n for _, ns in self.providers.values() for n in ns)

    def compute(self, obj: Any, only: Iterable[str] | None = None, *args: Any) -> dict[str, float]:
        """``fn(obj, *args)`` of every provider (or of the providers named in ``only``)."""
        sel = set(self.providers) if only is None else set(only)
        out: dict[str, float] = {}
        for name, (fn, _) in self.providers.items():
            if name in sel:
                out.update(fn(obj, *args))
        return out

    def compute_batch(self, bt: BatchTrace, only: Iterable[str] | None = None,
                      vectorized: bool = True) -> list[dict[str, float]]:  # fmt: skip
        """The figures of every loop of ``bt`` (one dict per loop, in the order of
        :meth:`compute`): batch forms where registered (unless ``vectorized`` is
        false), the other providers on each loop's :class:`LoopTrace`."""
        sel = set(self.providers) if only is None else set(only)
        out: list[dict[str, float]] = [{} for _ in range(bt.n)]
        for name, (fn, _) in self.providers.items():
            if name not in sel:
                continue
            bfn = self.batch.get(name) if vectorized else None
            if bfn is not None:
                cols = {k: v.tolist() for k, v in bfn(bt).items()}
                for j, d in enumerate(out):
                    for k, v in cols.items():
                        d[k] = v[j]
            else:
                for j, d in enumerate(out):
                    d.update(fn(loop_trace(bt, j)))
        return out


def loop_trace(bt: BatchTrace, j: int) -> LoopTrace:
    """Loop ``j`` of a batch as the per-loop providers see it."""
    return LoopTrace(bt.t_s, bt.ref, bt.y[j], bt.u[j], bt.u_cmd[j], bt.state[j],
                     int(bt.failsafe_reason[j]), bt.scenario)  # fmt: skip


_T5 = T5


#: The sample definitions (metrics' noise treatment off): the engine's figures are those
#: of the samples, which the vectorized path (figures.py) reproduces bit for bit.
_SAMPLE_DEFS = MetricsParams(noise_sigma_rad=0.0)


def _table5(tr: LoopTrace) -> dict[str, float]:
    fr = np.where(tr.state == 3, tr.failsafe_reason, 0)
    run = compute_metrics(
        tr.t_s, tr.ref[:, 0], tr.y[:, 0], tr.ref[:, 1], tr.y[:, 1], tr.u[:, 0], tr.u[:, 1],
        _SAMPLE_DEFS, state=tr.state, failsafe_reason=fr, end_s=tr.scenario.duration_s,
    )  # fmt: skip
    out: dict[str, float] = {}
    for i, axis in enumerate(AXES):
        am = run.axis(axis)
        w = am.worst()
        p = f"{axis}."
        if not am.steps:
            for m in _T5:
                out[p + m] = math.inf
            out[p + "n_steps"] = 0.0
            out[p + "n_unsettled"] = 0.0
            continue
        for m in ("rise_time_s", "settling_time_s", "overshoot_pct", "steady_state_error_rad",
                  "coupling_peak_rad"):  # fmt: skip
            out[p + m] = float(w.get(m, math.nan))
        # commanded and applied peaks of this axis's motor over its measured steps
        pk = cmd = 0.0
        for st in am.steps:
            a, b = np.searchsorted(tr.t_s, (st.t_start_s, st.t_end_s), side="left")
            pk = max(pk, float(np.max(np.abs(tr.u[a : b + 1, i]))))
            cmd = max(cmd, float(np.max(np.abs(tr.u_cmd[a : b + 1, i]))))
        out[p + "u_peak_v"] = pk
        out[p + "u_cmd_peak_v"] = cmd
        if am.n_unsettled or am.n_no_rise:
            worst_s = 0.0
            for st in am.steps:
                if math.isfinite(st.settling_time_s):
                    continue
                size = abs(st.final_rad - st.initial_rad) or 1.0
                seg = st.t_end_s - st.t_start_s
                miss = abs(st.steady_state_error_rad) / (0.02 * size)
                worst_s = max(worst_s, seg * (1.0 + (miss if math.isfinite(miss) else 100.0)))
            if am.n_unsettled:
                out[p + "settling_time_s"] = worst_s if worst_s > 0 else math.inf
            if am.n_no_rise:
                out[p + "rise_time_s"] = worst_s if worst_s > 0 else math.inf
        out[p + "mean_settling_time_s"] = float(am.settling_time_s)
        out[p + "mean_overshoot_pct"] = float(am.overshoot_pct)
        out[p + "mean_rise_time_s"] = float(am.rise_time_s)
        out[p + "n_steps"] = float(len(am.steps))
        out[p + "n_unsettled"] = float(am.n_unsettled)
    return {k: (v if math.isfinite(v) else math.inf) for k, v in out.items()}


def u_noise(
    t_s: FloatArray, ref: FloatArray, u: FloatArray, settle_s: float = 5.0
) -> tuple[float, float]:
    """Worst steady-segment standard deviation of u1 and u2 (see the module docstring)."""
    change = np.flatnonzero(np.any(np.abs(np.diff(ref, axis=0)) > 0, axis=1)) + 1
    bounds = [0, *change.tolist(), len(t_s)]
    worst = [0.0, 0.0]
    for a, b in itertools.pairwise(bounds):
        if b <= a:
            continue
        # t_s increases: the samples from settle_s after the change on are a suffix
        a2 = a + int(np.searchsorted(t_s[a:b], t_s[a] + settle_s, side="left"))
        if b - a2 < 10:
            continue
        sd = np.std(u[a2:b], axis=0)
        worst[0] = max(worst[0], float(sd[0]))
        worst[1] = max(worst[1], float(sd[1]))
    return worst[0], worst[1]


def _u_noise(tr: LoopTrace) -> dict[str, float]:
    run = tr.state == 2
    nrun = int(np.count_nonzero(run))
    k0 = int(np.argmax(run))
    if nrun <= 10:
        n1, n2 = math.inf, math.inf
    elif nrun == run.size - k0:  # RUNNING from k0 to the end (the usual case): a view
        n1, n2 = u_noise(tr.t_s[k0:], tr.ref[k0:], tr.u[k0:])
    else:
        n1, n2 = u_noise(tr.t_s[run], tr.ref[run], tr.u[run])
    return {"pitch.u_noise_v": n1, "yaw.u_noise_v": n2}


#: The moving-average window of the limit-cycle check [s] (see the module docstring).
LIMIT_CYCLE_SMOOTH_S = 0.1


def _moving_average(y: FloatArray, w: int) -> FloatArray:
    """Column-wise mean over ``w`` consecutive samples (``len(y) - w + 1`` rows)."""
    if w <= 1 or len(y) < w:
        return y
    c = np.cumsum(np.vstack([np.zeros((1, y.shape[1])), y]), axis=0)
    return (c[w:] - c[:-w]) / w


def limit_cycle(tr: LoopTrace) -> bool:
    """Sustained oscillation of a measured angle (see the module docstring)."""
    change = np.flatnonzero(np.any(np.abs(np.diff(tr.ref, axis=0)) > 0, axis=1)) + 1
    bounds = [0, *change.tolist(), len(tr.t_s)]
    steps = np.abs(np.diff(tr.ref, axis=0))
    big = float(steps.max()) if steps.size else 0.0
    sensors = tr.scenario.sensors
    res = sensors.encoder_resolution_rad
    period_s = float(np.median(np.diff(tr.t_s))) if len(tr.t_s) > 1 else 1.0
    w = max(1, round(LIMIT_CYCLE_SMOOTH_S / period_s)) if period_s > 0 else 1
    noise = max(sensors.noise_std_rad) / math.sqrt(w)
    thr = max(4.0 * res, 0.01 * big, 10.0 * noise, 1e-4)
    for a, b in itertools.pairwise(bounds):
        if b - a < 2 or tr.t_s[b - 1] - tr.t_s[a] < 3.0:
            continue
        lo = a + int(0.7 * (b - a))
        if not np.all(tr.state[lo:b] == 2):
            continue
        ys = tr.y[lo:b]
        if not np.isfinite(ys).all():
            return True
        ys = _moving_average(ys, w)
        ptps = np.ptp(ys, axis=0)
        for i in (0, 1):
            ptp = float(ptps[i])
            if ptp <= thr:
                continue
            d = ys[:, i] - float(np.mean(ys[:, i]))
            # sides with a hysteresis of a quarter of the peak-to-peak; a crossing is a
            # change of side between consecutive samples that are off the dead band
            side = np.where(d > 0.25 * ptp, 1, np.where(d < -0.25 * ptp, -1, 0))
            side = side[side != 0]
            if int(np.count_nonzero(side[1:] != side[:-1])) >= 4:
                return True
    return False


def _stability(tr: LoopTrace) -> dict[str, float]:
    diverged = tr.failsafe_reason in DIVERGED_REASONS or not np.all(np.isfinite(tr.y))
    lc = (not diverged) and limit_cycle(tr)
    return {"failsafe_reason": float(tr.failsafe_reason), "diverged": float(diverged),
            "limit_cycle": float(lc), "stable": float(not diverged and not lc)}  # fmt: skip


# ------------------------------------------------------------------ batch forms
def _per_loop(bt: BatchTrace, rows: Iterable[int], fn: Provider,
              out: dict[str, FloatArray]) -> None:  # fmt: skip
    """``fn`` on the loops ``rows`` one by one, into the columns ``out``."""
    for j in rows:
        for k, v in fn(loop_trace(bt, int(j))).items():
            out[k][j] = v


def _table5_batch(bt: BatchTrace) -> dict[str, FloatArray]:
    """``table5`` of every loop (:func:`trms_hil.engine.figures.table5_batch`; a loop with
    a non-finite measured angle while RUNNING goes through :func:`_table5`)."""
    running = bt.state == 2
    fin = np.all(np.isfinite(bt.y) | ~running[:, :, None], axis=(1, 2))
    fast = np.flatnonzero(fin)
    out = {f"{a}.{m}": np.full(bt.n, math.inf) for a in AXES for m in _T5}
    if fast.size:
        for k, v in table5_batch(bt, fast, _SAMPLE_DEFS).items():
            out[k][fast] = v
    _per_loop(bt, np.flatnonzero(~fin), _table5, out)
    return out


def _u_noise_batch(bt: BatchTrace) -> dict[str, FloatArray]:
    """``u_noise`` of every loop: loops whose RUNNING cycles are one block [k0, k1) of
    more than 10 cycles in groups of the same block (one group but for failsafes), the
    rest through :func:`_u_noise`."""
    run = bt.state == 2
    nrun = run.sum(axis=1)
    k0 = np.argmax(run, axis=1)
    k1 = run.shape[1] - np.argmax(run[:, ::-1], axis=1)
    block = (nrun > 10) & (nrun == k1 - k0)
    out = {f"{a}.u_noise_v": np.full(bt.n, math.inf) for a in AXES}
    keys = np.stack([k0, k1], axis=1)
    for a, b in np.unique(keys[block], axis=0):
        g = np.flatnonzero(block & (k0 == a) & (k1 == b))
        n1, n2 = u_noise_batch(bt.t_s[a:b], bt.ref[a:b], bt.u[g, a:b])
        out["pitch.u_noise_v"][g] = n1
        out["yaw.u_noise_v"][g] = n2
    _per_loop(bt, np.flatnonzero(~block & (nrun > 10)), _u_noise, out)
    return out


def _stability_batch(bt: BatchTrace) -> dict[str, FloatArray]:
    """``stability`` of every loop (:func:`trms_hil.engine.figures.limit_cycle_batch`)."""
    fsr = np.asarray(bt.failsafe_reason, dtype=np.int64)
    diverged = np.isin(fsr, DIVERGED_REASONS) | ~np.all(np.isfinite(bt.y), axis=(1, 2))
    lc = np.zeros(bt.n, dtype=bool)
    calm = np.flatnonzero(~diverged)
    if calm.size:
        lc[calm] = limit_cycle_batch(bt, calm, LIMIT_CYCLE_SMOOTH_S)
    return {"failsafe_reason": fsr.astype(float), "diverged": diverged.astype(float),
            "limit_cycle": lc.astype(float), "stable": (~diverged & ~lc).astype(float)}  # fmt: skip


#: The figures every engine evaluation computes (see the module docstring).
LOOP_METRICS = MetricRegistry()
LOOP_METRICS.register("table5", _table5, [f"{a}.{m}" for a in AXES for m in _T5],
                      batch=_table5_batch)  # fmt: skip
LOOP_METRICS.register("u_noise", _u_noise, [f"{a}.u_noise_v" for a in AXES],
                      batch=_u_noise_batch)  # fmt: skip
LOOP_METRICS.register("stability", _stability,
                      ["failsafe_reason", "diverged", "limit_cycle", "stable"],
                      batch=_stability_batch)  # fmt: skip


def loop_task(payload: tuple[Any, ...]) -> list[tuple[int, dict[str, float]]]:
    """One batch of loops on a worker (or here): ``(controllers, scenario, params, seeds,
    controller_index, ids[, duration_s])`` -> ``[(id, figures), ...]``."""
    from trms_hil.linsys import blas_single_thread

    controllers, scenario, params, seeds, cidx, ids = payload[:6]
    duration = payload[6] if len(payload) > 6 else None
    with blas_single_thread():
        recs = evaluate_loops(controllers, scenario, params, controller_index=cidx, seeds=seeds,
                              duration_s=duration)  # fmt: skip
    return [(ids[r.index], r.values) for r in recs]


_LOCAL = threading.local()  # per thread: the prepared engines of recent batches


def _engine(
    controllers: Sequence[ControllerArtifact], scenario: Scenario, duration_s: float | None,
    backend: str,
) -> Engine:  # fmt: skip
    """A prepared :class:`Engine`, reused by the next batch of the same controllers,
    scenario and duration in this thread (a campaign's tasks on one worker): the
    controllers' runtime form, the schedule and the record buffers are built once.

    The key is the content (pickled) of the arguments, not their identity: every task
    unpickles its own copies.
    """
    key = hashlib.sha1(
        pickle.dumps((list(controllers), scenario, duration_s, backend), protocol=5)
    ).digest()
    cache: dict[bytes, Engine] = getattr(_LOCAL, "engines", None) or {}
    _LOCAL.engines = cache
    eng = cache.get(key)
    if eng is None:
        eng = Engine(controllers, scenario, duration_s=duration_s, backend=backend)
        if len(cache) >= 4:
            cache.pop(next(iter(cache)))
        cache[key] = eng
    return eng


@dataclass(frozen=True)
class LoopRecord:
    """The figures of one loop: ``values[name]`` (see the module docstring)."""

    index: int
    values: dict[str, float]


def evaluate_loops(
    controllers: Sequence[ControllerArtifact],
    scenario: Scenario,
    plants: Sequence[TRMSParams],
    *,
    controller_index: Sequence[int] | None = None,
    seeds: Sequence[int] | None = None,
    duration_s: float | None = None,
    registry: MetricRegistry | None = None,
    only: Iterable[str] | None = None,
    backend: str = "numba",
    progress: Callable[[int], None] | None = None,
    vectorized: bool = True,
) -> list[LoopRecord]:
    """Run N loops on the engine and return their figures (no trajectories kept).

    Parameters are those of :func:`trms_hil.engine.batch.simulate_batch`; ``registry``
    (default :data:`LOOP_METRICS`) and ``only`` (provider names) select the figures;
    ``progress(n_done)`` is called after every chunk of loops; ``vectorized=False``
    computes every figure loop by loop (the reference the batch forms equal).
    """
    n = len(plants)
    if n == 0:
        return []
    cidx = np.zeros(n, dtype=np.int64) if controller_index is None else np.asarray(
        controller_index, dtype=np.int64
    )
    if cidx.shape != (n,) or cidx.min() < 0 or cidx.max() >= len(controllers):
        raise ConfigError("controller_index: one index into controllers per plant")
    seed_list = [scenario.seed] * n if seeds is None else [int(s) for s in seeds]
    reg = registry or LOOP_METRICS
    eng = _engine(controllers, scenario, duration_s, backend)
    sch = eng.schedule
    ref = sch.ref[sch.cycle >= 0]
    out: list[LoopRecord] = []
    step = chunk_loops(backend)
    for lo in range(0, n, step):
        hi = min(n, lo + step)
        recs, fsr = eng.run(list(plants[lo:hi]), seed_list[lo:hi], cidx[lo:hi])
        bt = BatchTrace(sch.t_s, ref, recs["y"], recs["u"], recs["u_cmd"],
                        recs["state"].astype(np.int8), fsr, scenario)  # type: ignore[arg-type]  # fmt: skip
        for j, values in enumerate(reg.compute_batch(bt, only, vectorized)):
            out.append(LoopRecord(lo + j, values))
        if progress is not None:
            progress(hi)
    return out


def _jsonable(v: Any) -> Any:  # pragma: no cover - helper for reports
    return v if not isinstance(v, float) or math.isfinite(v) else None
