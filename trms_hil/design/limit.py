"""The minimum-time settling bound of a step under the actuator limit.

For a step of one axis (the scenario's 0.2 rad pitch or 0.4 rad yaw) from rest, what is
the shortest settling time (Table 5's: the 2 % band of the step size entered and never
left again) that any controller running at the loop period can achieve with
``|u1|, |u2| <= saturation``? The answer is an optimal-control problem on the sampled
nonlinear plant (``sim.model.Plant``, RK4 with the scenario's substeps, the input held
over each period as the runtime does):

    find u[0..N-1], |u| <= u_max, such that
      |y_axis[k] − r| <= band·|step|      for K <= k <= N,
      x[N] = the trim at the target (rates zero, rotor states at trim, the other
             angle free for yaw-type integrators / back at its level for pitch),

and the smallest such K. The other axis is free during the transient (its rotor may
help, e.g. the main rotor's reaction torque on yaw), so the result is a lower bound for
any controller that also limits coupling (``other_band_rad`` keeps the other angle in a
band instead). Holding the trim input after N keeps the plant at rest, so "never left
again" holds for all time.

Results on the nominal 6-state plant, Ts = 10 ms, ±2.5 V (``tests/design/test_limit.py``
checks the first): pitch 0.2 rad 0.94 s (yaw free; 0.95 s with yaw held within 2 mrad);
yaw 0.4 rad 0.89 s with pitch free (the main rotor's reaction torque helps), 0.97 s with
pitch within the spec's 0.02 rad coupling limit, 1.00 s within 2 mrad. The LP on the
linearization at the origin gives 0.97 s and 0.93 s (1.02 s): the thrust maps'
``a·τ|τ|`` term gives the nonlinear rotors 40 % more thrust at full voltage.

Method: for each K, sequential linear programming (SLP): the sampled dynamics are
linearized along the current trajectory (the RK4 step's Jacobians by central
differences, all steps in one batched evaluation), the band and terminal constraints
become an LP in the input change (HiGHS via ``scipy.optimize.linprog``) that minimizes
the largest violation inside a trust region; the step is accepted when the violation
measured on the *nonlinear* simulation decreases. The first iterate is the LP on the
linearization at the origin (:attr:`MinimumTime.linear_settling_time_s` is the smallest
K for which that LP alone is feasible, a certificate on the linear model). K is then
lowered while the SLP finds a feasible input and raised while it does not. The returned
input is checked by simulating the nonlinear plant (also 5 s past the horizon with the
trim input held) and measuring its settling with :mod:`trms_hil.metrics`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

__all__ = ["STEPS_RAD", "MinimumTime", "minimum_time_settling"]

FloatArray = NDArray[np.float64]
STEPS_RAD = {"pitch": 0.2, "yaw": 0.4}  # the default scenario's steps
_ANGLE = {"pitch": 0, "yaw": 2}


@dataclass(frozen=True, eq=False)
class MinimumTime:
    """Result of :func:`minimum_time_settling`.

    Attributes
    ----------
    axis : str
        ``pitch`` or ``yaw``.
    step_rad, saturation_v, Ts, band : float
        The problem: step size, input limit, loop period, settling band (fraction).
    settling_time_s : float
        Smallest K·Ts for which an admissible input was found (nonlinear plant).
    infeasible_below : bool
        The SLP found no admissible input at K − 1 (it is a local method: this is not a
        proof, the LP certificate is for the linear model only).
    linear_settling_time_s : float
        Smallest K·Ts for which the LP on the linearization at the origin is feasible.
    verified_settling_time_s : float
        Settling time of the nonlinear simulation of :attr:`u` (plus 5 s at the trim
        input) measured by :func:`trms_hil.metrics.compute_metrics`.
    t_s : (N+1,) array
        Sample instants.
    u : (N, 2) array
        The input sequence [V].
    x : (N+1, n) array
        The plant state at the samples.
    iterations : int
        SLP iterations over all K tried.
    """

    axis: str
    step_rad: float
    saturation_v: float
    Ts: float
    band: float
    settling_time_s: float
    infeasible_below: bool
    linear_settling_time_s: float
    verified_settling_time_s: float
    t_s: FloatArray
    u: FloatArray
    x: FloatArray
    iterations: int

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready summary (without the trajectories)."""
        return {
            "axis": self.axis,
            "step_rad": self.step_rad,
            "saturation_v": self.saturation_v,
            "Ts": self.Ts,
            "band": self.band,
            "settling_time_s": _j(self.settling_time_s),
            "infeasible_below": self.infeasible_below,
            "linear_settling_time_s": _j(self.linear_settling_time_s),
            "verified_settling_time_s": _j(self.verified_settling_time_s),
            "u_peak_v": [float(np.max(np.abs(self.u[:, i]))) for i in (0, 1)],
            "iterations": self.iterations,
        }


def _j(x: float) -> float | None:
    return round(float(x), 9) if math.isfinite(x) else None


class _Problem:
    """The sampled plant along a trajectory and the constraints of one axis."""

    def __init__(
        self,
        axis: str,
        step: float,
        u_max: float,
        Ts: float,
        band: float,
        params: Any,
        variant: int,
        substeps: int,
        horizon: int,
        other_band_rad: float | None = None,
    ) -> None:
        from sim.model import Plant, trim

        self.axis = axis
        self.i_y = _ANGLE[axis]
        self.step = step
        self.u_max = u_max
        self.Ts = Ts
        self.band = band * abs(step)
        self.substeps = substeps
        self.N = horizon
        self.plant = Plant(params, variant)
        self.params = params
        self.variant = variant
        n = variant
        self.n = n
        th, ph = (step, 0.0) if axis == "pitch" else (0.0, step)
        self.x0 = np.zeros(n)
        tr = trim(params, th, ph, variant)
        self.x_end = tr.x0.astype(float)
        self.u_end = tr.u0.astype(float)
        # terminal constraints: everything but the free yaw angle of a pitch step
        self.term = [i for i in range(n) if not (axis == "pitch" and i == 2)]
        self.r = step
        self.i_other = 2 if axis == "pitch" else 0
        self.other_band = other_band_rad

    def simulate(self, u: FloatArray) -> FloatArray:
        x = np.empty((self.N + 1, self.n))
        x[0] = self.x0
        xs = self.x0.tolist()
        for k in range(self.N):
            xs = self.plant.step(xs, (float(u[k, 0]), float(u[k, 1])), self.Ts, self.substeps)
            x[k + 1] = xs
        return x

    def jacobians(
        self, x: FloatArray, u: FloatArray, h: float = 1e-6
    ) -> tuple[FloatArray, FloatArray]:
        """∂x[k+1]/∂x[k] (N, n, n) and ∂x[k+1]/∂u[k] (N, n, 2) by central differences."""
        n, N = self.n, self.N
        m = 2 * (n + 2)
        X = np.repeat(x[:N, None, :], m, axis=1)
        U = np.repeat(u[:, None, :], m, axis=1)
        for i in range(n):
            X[:, 2 * i, i] += h
            X[:, 2 * i + 1, i] -= h
        for j in range(2):
            U[:, 2 * (n + j), j] += h
            U[:, 2 * (n + j) + 1, j] -= h
        from sim.model import BatchPlant

        bp = BatchPlant([self.params] * (N * m), self.variant)
        Y = bp.step(X.reshape(N * m, n), U.reshape(N * m, 2), self.Ts, self.substeps)
        Y = Y.reshape(N, m, n)
        D = (Y[:, 0::2, :] - Y[:, 1::2, :]) / (2 * h)  # (N, n+2, n)
        A = np.transpose(D[:, :n, :], (0, 2, 1))
        B = np.transpose(D[:, n:, :], (0, 2, 1))
        return A, B

    def violation(self, x: FloatArray, K: int) -> float:
        """Largest constraint violation (band in units of the band, terminal scaled)."""
        e = np.abs(x[K:, self.i_y] - self.r) - self.band
        v = float(np.max(e)) / self.band if e.size else 0.0
        t = float(np.max(np.abs(x[-1, self.term] - self.x_end[self.term]))) / self.band
        o = 0.0
        if self.other_band is not None:
            o = float(np.max(np.abs(x[:, self.i_other]) - self.other_band)) / self.band
        return max(v, t, o, 0.0)

    def lp_step(
        self, x: FloatArray, u: FloatArray, K: int, radius: float
    ) -> tuple[FloatArray, float] | None:
        """The LP on the linearization along (x, u): minimize s subject to the band
        (± band + s·band) for k >= K, the terminal state within s·band, the input limit
        and |Δu| <= radius. Returns (Δu, s) or None."""
        from scipy.optimize import linprog

        A, B = self.jacobians(x, u)
        n, N = self.n, self.N
        nv = 2 * N
        G = np.zeros((N + 1, n, nv))
        for k in range(N):
            G[k + 1] = A[k] @ G[k]
            G[k + 1][:, 2 * k : 2 * k + 2] += B[k]
        rows, rhs = [], []
        b = self.band * (1.0 - 1e-3)
        for k in range(K, N + 1):
            g = G[k, self.i_y]
            off = x[k, self.i_y] - self.r
            rows.append(np.append(g, -b))  # off + gΔ <= b + s b
            rhs.append(b - off)
            rows.append(np.append(-g, -b))
            rhs.append(b + off)
        if self.other_band is not None:
            ob = self.other_band * (1.0 - 1e-3)
            for k in range(1, N + 1):
                g = G[k, self.i_other]
                off = x[k, self.i_other]
                rows.append(np.append(g, -self.band))
                rhs.append(ob - off)
                rows.append(np.append(-g, -self.band))
                rhs.append(ob + off)
        for i in self.term:
            g = G[N, i]
            off = x[N, i] - self.x_end[i]
            rows.append(np.append(g, -self.band))
            rhs.append(-off)
            rows.append(np.append(-g, -self.band))
            rhs.append(off)
        uf = u.reshape(-1)
        lo = np.maximum(-self.u_max - uf, -radius)
        hi = np.minimum(self.u_max - uf, radius)
        c = np.zeros(nv + 1)
        c[-1] = 1.0
        res = linprog(
            c,
            A_ub=np.array(rows),
            b_ub=np.array(rhs),
            bounds=[*zip(lo, hi), (0.0, None)],
            method="highs",
        )
        if res.status != 0:
            return None
        return res.x[:nv].reshape(N, 2), float(res.x[-1])

    def solve(
        self, K: int, u0: FloatArray, max_iter: int = 40
    ) -> tuple[bool, FloatArray, FloatArray, int]:
        """SLP with a trust region for settling index K, from input ``u0``."""
        u = u0.copy()
        x = self.simulate(u)
        v = self.violation(x, K)
        radius = self.u_max
        it = 0
        while it < max_iter and v > 1e-6 and radius > 1e-6:
            it += 1
            st = self.lp_step(x, u, K, radius)
            if st is None:
                radius *= 0.5
                continue
            du, s_pred = st
            if s_pred > 0.999 * v and radius >= self.u_max:
                break  # not even the linearization can do better: infeasible at K
            u_new = np.clip(u + du, -self.u_max, self.u_max)
            x_new = self.simulate(u_new)
            v_new = self.violation(x_new, K)
            if v_new < v:
                u, x, v = u_new, x_new, v_new
                radius = min(self.u_max, radius * 2.0)
            else:
                radius *= 0.3
        return v <= 1e-6, u, x, it


def _settling_of(prob: _Problem, u: FloatArray) -> float:
    """Settling time of the nonlinear simulation of ``u`` followed by 5 s of trim input,
    measured by trms_hil.metrics (the step at sample 0)."""
    from trms_hil.metrics import compute_metrics

    extra = round(5.0 / prob.Ts)
    uu = np.vstack([u, np.tile(prob.u_end, (extra, 1))])
    N = len(uu)
    xs = prob.x0.tolist()
    y = np.zeros((N + 1, 2))
    for k in range(N):
        xs = prob.plant.step(xs, (float(uu[k, 0]), float(uu[k, 1])), prob.Ts, prob.substeps)
        y[k + 1] = (xs[0], xs[2])
    # one sample at rest before the step, as a run has
    t = np.arange(N + 2) * prob.Ts
    ref = np.zeros((N + 2, 2))
    ref[1:, 0 if prob.axis == "pitch" else 1] = prob.step
    yy = np.vstack([[0.0, 0.0], y])
    uu2 = np.vstack([[0.0, 0.0], uu, uu[-1:]])
    run = compute_metrics(t, ref[:, 0], yy[:, 0], ref[:, 1], yy[:, 1], uu2[:, 0], uu2[:, 1])
    return float(run.axis(prob.axis).steps[0].settling_time_s)


def minimum_time_settling(
    axis: str,
    step_rad: float | None = None,
    saturation_v: float = 2.5,
    *,
    Ts: float = 0.01,
    band: float = 0.02,
    params: Any = None,
    variant: int = 6,
    substeps: int = 4,
    hold_s: float = 1.0,
    other_band_rad: float | None = None,
) -> MinimumTime:
    """The shortest settling time of a step with the input limit (see the module doc).

    Parameters
    ----------
    axis : {"pitch", "yaw"}
    step_rad : float, optional
        Step size (default: the scenario's, 0.2 rad pitch, 0.4 rad yaw).
    saturation_v : float
        Input limit [V] on both motors.
    Ts : float
        Loop period [s] (the input is held over each period).
    band : float
        Settling band as a fraction of the step (0.02).
    params : TRMSParams, optional
        Plant (default nominal).
    variant : {6, 7}
    substeps : int
        RK4 substeps per period (the default scenario's 4).
    hold_s : float
        How long the band must hold before the terminal rest constraint [s].
    other_band_rad : float, optional
        Keep the other angle within ± this of its rest value throughout (a coupling
        limit); None: free.

    Returns
    -------
    MinimumTime
    """
    from sim.model import TRMSParams, linearize

    if axis not in _ANGLE:
        raise ValueError(f"axis must be 'pitch' or 'yaw', got {axis!r}")
    step = STEPS_RAD[axis] if step_rad is None else float(step_rad)
    p = params if params is not None else TRMSParams()
    hold = round(hold_s / Ts)

    def problem(K: int) -> _Problem:
        return _Problem(
            axis, step, saturation_v, Ts, band, p, variant, substeps, K + hold, other_band_rad
        )

    # 1. the LP on the linearization at the origin (one LP per K, exact for that model)
    lin = linearize(p, 0.0, 0.0, variant)

    x_rest = _linear_rest(lin.A, lin.B, _ANGLE[axis], step)

    def linear_feasible(K: int) -> tuple[bool, FloatArray]:
        pr = problem(K)
        pr.jacobians = _linear_jacobians(lin.A, lin.B, Ts, pr.N)  # type: ignore[method-assign]
        pr.x_end = x_rest
        u0 = np.zeros((pr.N, 2))
        x = _linear_sim(lin.A, lin.B, Ts, u0, pr.x0)
        st = pr.lp_step(x, u0, K, 2 * saturation_v)
        if st is None:
            return False, u0
        return st[1] <= 1e-9, st[0]

    lo, hi = 1, 400
    ok_hi, _ = linear_feasible(hi)
    if not ok_hi:
        raise ValueError(f"minimum_time_settling: no admissible input within {hi * Ts} s")
    while hi - lo > 1:
        mid = (lo + hi) // 2
        if linear_feasible(mid)[0]:
            hi = mid
        else:
            lo = mid
    K_lin = hi
    # 2. nonlinear: SLP from the linear solution, K moved down while feasible
    iters = 0
    _, u_lin = linear_feasible(K_lin)
    pr = problem(K_lin)
    ok, u, x, it = pr.solve(K_lin, u_lin)
    iters += it
    K = K_lin
    while not ok:  # the nonlinear plant needs longer than its linearization
        K += 1
        pr = problem(K)
        u_init = np.vstack([u, np.tile(pr.u_end, (pr.N - len(u), 1))])[: pr.N]
        ok, u, x, it = pr.solve(K, u_init)
        iters += it
        if K > 2 * K_lin + 50:
            raise ValueError("minimum_time_settling: the SLP found no admissible input")
    best = (K, u, x)
    infeasible_below = False
    while K > 1:
        pr = problem(K - 1)
        u_init = best[1][: pr.N]
        ok, u2, x2, it = pr.solve(K - 1, u_init)
        iters += it
        if not ok:
            infeasible_below = True
            break
        K -= 1
        best = (K, u2, x2)
    K, u, x = best
    pr = problem(K)
    return MinimumTime(
        axis=axis,
        step_rad=step,
        saturation_v=saturation_v,
        Ts=Ts,
        band=band,
        settling_time_s=K * Ts,
        infeasible_below=infeasible_below,
        linear_settling_time_s=K_lin * Ts,
        verified_settling_time_s=_settling_of(pr, u),
        t_s=np.arange(len(x), dtype=np.float64) * Ts,
        u=u,
        x=x,
        iterations=iters,
    )


def _linear_sim(
    A: FloatArray, B: FloatArray, Ts: float, u: FloatArray, x0: FloatArray
) -> FloatArray:
    from trms_hil.design.margins import sample_with_delay

    Ad, Bd, _ = sample_with_delay(A, B, Ts, 0.0)
    x = np.empty((len(u) + 1, len(x0)))
    x[0] = x0
    for k in range(len(u)):
        x[k + 1] = Ad @ x[k] + Bd @ u[k]
    return x


def _linear_jacobians(A: FloatArray, B: FloatArray, Ts: float, N: int) -> Any:
    from trms_hil.design.margins import sample_with_delay

    Ad, Bd, _ = sample_with_delay(A, B, Ts, 0.0)

    def jac(x: FloatArray, u: FloatArray, h: float = 0.0) -> tuple[FloatArray, FloatArray]:
        return np.broadcast_to(Ad, (N, *Ad.shape)), np.broadcast_to(Bd, (N, *Bd.shape))

    return jac


def _linear_rest(A: FloatArray, B: FloatArray, i_angle: int, value: float) -> FloatArray:
    """Rest state of the linear model with angle ``i_angle`` at ``value``: rates zero and
    the rotor states that balance the torques (``A x + B u = 0``), least squares."""
    n = A.shape[0]
    x = np.zeros(n)
    x[i_angle] = value
    free = [4, 5]  # rotor states; u follows
    M = np.hstack([A[:, free], B])
    z = np.linalg.lstsq(M, -A @ x, rcond=None)[0]
    x[free] = z[: len(free)]
    return x
