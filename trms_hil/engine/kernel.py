"""The compiled closed-loop kernel of the batched engine (numba, ``nopython``, no fast-math).

One call advances N closed loops over a range of rig samples. Every formula mirrors, in the
same operation order, the single-run harness it replaces:

- plant: :func:`sim.model.rk4_step6` / :func:`sim.model.rk4_step7` themselves, compiled
  (the functions :meth:`sim.model.Plant.step` calls), the rig's sample-and-hold input (:class:`sim.faults.ActuatorModel`: saturation, then the
  disturbance voltage and torque of the interval's start);
- sensors: :meth:`sim.sensors.SensorModel.measure` (noise from the loop's own seeded
  ``numpy.random.Generator``, drawn here: numba's Generator gives numpy's stream, six
  normals per sample; quantization, delay) and the rig's wire-range clamp with its
  latched FAULT;
- loop: the safety checks of :class:`trms_hil.runtime.state.SafetyMonitor` and the latched
  FAILSAFE of :class:`trms_hil.runtime.loop.ServiceLoop`;
- controller: :meth:`trms_hil.control.controller.Controller.step` (state-space core in the
  observer anti-windup form, :class:`trms_hil.control.ndi.NDI` inversion with the
  singularity guard and the saturation-aware decoupling, the realized v).

What is common to all loops (which samples are delivered, the arming handshake, the
sensor-timeout failsafe, the rig's command timeout) comes from a schedule the caller
computes (:func:`trms_hil.engine.batch.schedule`). ``tests/engine`` checks the kernel
against the harness.
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

from sim.model import lowpass_step, rk4_step6, rk4_step7

# phase codes of the schedule
DISARMED = 0
START = 1
RUN = 2
TIMEOUT = 3
# loop state codes recorded (trms_hil.core.types.State)
S_DISARMED = 0
S_RUNNING = 2
S_FAILSAFE = 3
# failsafe reasons (trms_hil.core.types.FailsafeReason)
R_SENSOR_TIMEOUT = 1
R_NON_FINITE = 2
R_OUT_OF_RANGE = 3
R_ANGLE_LIMIT = 4
R_RIG_FAULT = 5

_jit = nb.njit(cache=True, nogil=True, error_model="numpy")


# the plant's own RK4 (sim.model), compiled: the same source, hence the same bits
_rk6 = _jit(rk4_step6)
_rk7 = _jit(rk4_step7)
# the actuator filter's step (sim.model.ActuatorPath), compiled likewise
_lp = _jit(lowpass_step)


# nominal NDI constants (packed by trms_hil.engine.batch.ndi_constants)
# 0 a1, 1 b1, 2 a2, 3 b2, 4 Mg, 5 kgy, 6 hc, 7 B1_phi, 8 I2, 9 kR, 10 k1, 11 k2,
# 12 T10, 13 T11, 14 T20, 15 T21, 16 eps1, 17 eps2, 18 1/omega1, 19 1/omega2


@_jit
def _ginv(d, eps):  # type: ignore[no-untyped-def]
    """trms_hil.control.ndi.guarded_inverse."""
    if d >= eps or d <= -eps:
        return 1.0 / d
    e2 = eps * eps
    return d * (2.0 * e2 - d * d) / (e2 * e2)


@_jit
def _ndi_terms(q, th, thd, phd, t1, t2, out):  # type: ignore[no-untyped-def]
    """trms_hil.control.ndi.NDI._terms: out = (eta1, eta2, d1, f1, dm1, dm2)."""
    a1, b1, a2, b2, Mg, kgy, hc, B1p, I2, kR = (
        q[0], q[1], q[2], q[3], q[4], q[5], q[6], q[7], q[8], q[9]
    )
    sn = math.sin(th)
    cs = math.cos(th)
    at1 = abs(t1)
    at2 = abs(t2)
    m1 = (a1 * at1 + b1) * t1
    m2 = (a2 * at2 + b2) * t2
    dm1 = 2.0 * a1 * at1 + b1
    dm2 = 2.0 * a2 * at2 + b2
    g = 1.0 - kgy * cs * phd
    s2 = 2.0 * sn * cs
    c2 = cs * cs - sn * sn
    phdd = (m2 - B1p * phd - kR * m1) / I2
    gdot = kgy * (sn * thd * phd - cs * phdd)
    out[0] = m1 * g - Mg * sn + hc * s2 * phd * phd
    out[1] = m2 - kR * m1
    out[2] = dm1 * g
    out[3] = m1 * gdot - Mg * cs * thd + 2.0 * hc * (c2 * thd * phd * phd + s2 * phd * phdd)
    out[4] = dm1
    out[5] = dm2


@_jit
def _ndi_realized(q, tm, t1, t2, u1, u2):  # type: ignore[no-untyped-def]
    """trms_hil.control.ndi.NDI.realized_v given the terms ``tm``."""
    b1, b2, kR, k1, k2, T10, T11, T20, T21 = (
        q[1], q[3], q[9], q[10], q[11], q[12], q[13], q[14], q[15]
    )
    eta1, eta2, d1, f1, dm1, dm2 = tm[0], tm[1], tm[2], tm[3], tm[4], tm[5]
    tau1_dot = (k1 * u1 - T10 * t1) / T11
    tau2_dot = (k2 * u2 - T20 * t2) / T21
    eta1_dot = d1 * tau1_dot + f1
    eta2_dot = dm2 * tau2_dot - kR * dm1 * tau1_dot
    v1 = (T11 * eta1_dot + T10 * eta1) / (b1 * k1)
    v2 = (T21 * eta2_dot + T20 * eta2) / (b2 * k2)
    return v1, v2


@_jit
def _clamp(v, lim):  # type: ignore[no-untyped-def]
    """sim.rig._clamp: (value, out of range)."""
    if v != v:
        return 0.0, True
    if v > lim:
        return lim, True
    if v < -lim:
        return -lim, True
    return v, False


@_jit
def run_loops(
    k_from, k_to, resume, stop_at_loop,
    # schedule over rig samples (common to all loops)
    cyc, phase, enabled, dt, dist_v, dist_t, ref,
    # plants
    variant, substeps, pc, omega, rng, nstd, enc_res, delay,
    # actuator path (sim.model.ActuatorPath): command delay [samples], filter coefficients
    adelay, filt, fa, fm,
    # controllers
    cidx, AW, aw_off, CD, cd_off, nxc, nec, is_ndi, u0, q, sat, limits, wire,
    # per-loop state, updated in place
    x, xc, urig, fsr, fault, hist, meas, uhist, yf,
    # outputs per cycle
    o_y, o_u, o_ucmd, o_v, o_yt, o_state,
):  # type: ignore[no-untyped-def]
    """Advance every loop over rig samples ``k_from <= k < k_to`` (see the module docstring).

    ``resume``: the rig part of sample ``k_from`` was done by the previous call (its frame
    is in ``meas``; the caller has set the controllers' bumpless states). ``stop_at_loop``:
    stop after the rig part of sample ``k_to - 1`` (its frame left in ``meas``). ``rng``
    is the sensor-noise generator of the loops (the caller passes one loop at a time).
    Actuator path: the command over ``[t_{k-1}, t_k)`` is the loop's from sample
    ``k - 1 - adelay`` (``uhist`` keeps the last ``adelay + 1``; 0 V before any), gated by
    the rig, saturated, then (``filt``) filtered per RK4 step (``yf`` the filter's state)
    with the plant stepped one RK4 step at a time.
    """
    n = x.shape[0]
    nx = xc.shape[1]
    z = np.empty(nx + 8)
    tm = np.empty(6)
    vv = np.empty(2)
    xn = np.empty(max(nx, 1))
    nh = hist.shape[1]
    for i in range(n):
        ci = cidx[i]
        nci = nxc[ci]
        c = pc[i]
        xi = x[i]
        # this loop's controller matrices and the stacked vector [x; r; y; (rates;) v_real]
        ne = nec[ci]
        zc = z[: nci + ne + 2]
        ze = zc[: nci + ne]
        o0 = cd_off[ci]
        CDi = CD[o0 : o0 + 2 * (nci + ne)].reshape((2, nci + ne))
        o1 = aw_off[ci]
        AWi = AW[o1 : o1 + nci * (nci + ne + 2)].reshape((nci, nci + ne + 2))
        xo = xn[:nci]
        for k in range(k_from, k_to):
            if not (resume and k == k_from):
                # ---- rig: advance over [t_{k-1}, t_k] with the held input
                if k > 0:
                    ca = urig[i, 0]
                    cb = urig[i, 1]
                    if adelay > 0:  # ActuatorPath: the command from adelay samples before
                        nd = uhist.shape[1]
                        uhist[i, (k - 1) % nd, 0] = ca
                        uhist[i, (k - 1) % nd, 1] = cb
                        if k - 1 - adelay >= 0:
                            ca = uhist[i, (k - 1 - adelay) % nd, 0]
                            cb = uhist[i, (k - 1 - adelay) % nd, 1]
                        else:
                            ca = 0.0
                            cb = 0.0
                    if enabled[k - 1] and not fault[i]:
                        ua = ca
                        ub = cb
                    else:
                        ua = 0.0
                        ub = 0.0
                    # ActuatorModel.plant_input: saturate (NaN -> 0), then + disturbance
                    if ua != ua:
                        ua = 0.0
                    elif ua > sat:
                        ua = sat
                    elif ua < -sat:
                        ua = -sat
                    if ub != ub:
                        ub = 0.0
                    elif ub > sat:
                        ub = sat
                    elif ub < -sat:
                        ub = -sat
                    dq0 = dist_t[k - 1, 0]
                    dq1 = dist_t[k - 1, 1]
                    if filt:  # one RK4 step at a time, the filter's mean voltage over each
                        hs = dt[k] / substeps
                        for _s in range(substeps):
                            fa0, yf[i, 0] = _lp(yf[i, 0], ua, fa, fm)
                            fb0, yf[i, 1] = _lp(yf[i, 1], ub, fa, fm)
                            fa0 = fa0 + dist_v[k - 1, 0]
                            fb0 = fb0 + dist_v[k - 1, 1]
                            if variant == 6:
                                r6 = _rk6(c, xi[0], xi[1], xi[2], xi[3], xi[4], xi[5], fa0,
                                          fb0, hs, 1, dq0, dq1)  # fmt: skip
                                for j in range(6):
                                    xi[j] = r6[j]
                            else:
                                r7 = _rk7(c, xi[0], xi[1], xi[2], xi[3], xi[4], xi[5], xi[6],
                                          fa0, fb0, hs, 1, dq0, dq1)  # fmt: skip
                                for j in range(7):
                                    xi[j] = r7[j]
                    else:
                        ua = ua + dist_v[k - 1, 0]
                        ub = ub + dist_v[k - 1, 1]
                        if variant == 6:
                            r6 = _rk6(c, xi[0], xi[1], xi[2], xi[3], xi[4], xi[5], ua, ub,
                                      dt[k], substeps, dq0, dq1)  # fmt: skip
                            for j in range(6):
                                xi[j] = r6[j]
                        else:
                            r7 = _rk7(c, xi[0], xi[1], xi[2], xi[3], xi[4], xi[5], xi[6], ua,
                                      ub, dt[k], substeps, dq0, dq1)  # fmt: skip
                            for j in range(7):
                                xi[j] = r7[j]
                    finite = True
                    for j in range(variant):
                        if not math.isfinite(xi[j]):
                            finite = False
                    if not finite:  # RigCore.advance_to: latched fault, state reset
                        fault[i] = True
                        for j in range(variant):
                            xi[j] = 0.0
                # ---- rig: sensors (every sample, drop-out or not): SensorModel.measure
                nz0 = rng.standard_normal()
                nz1 = rng.standard_normal()
                nz2 = rng.standard_normal()
                nz3 = rng.standard_normal()
                nz4 = rng.standard_normal()
                nz5 = rng.standard_normal()
                slot = k % nh
                hist[i, slot, 0] = round((xi[0] + nstd[0] * nz0) / enc_res) * enc_res \
                    if enc_res > 0.0 else xi[0] + nstd[0] * nz0
                hist[i, slot, 1] = round((xi[2] + nstd[1] * nz1) / enc_res) * enc_res \
                    if enc_res > 0.0 else xi[2] + nstd[1] * nz1
                hist[i, slot, 2] = xi[1] + nstd[2] * nz2
                hist[i, slot, 3] = xi[3] + nstd[3] * nz3
                hist[i, slot, 4] = xi[4] * omega[i, 0] + nstd[4] * nz4
                hist[i, slot, 5] = xi[5] * omega[i, 1] + nstd[5] * nz5
                if cyc[k] < 0:
                    continue  # withheld by a drop-out: the rig advances by itself
                src = (k - delay) % nh if k >= delay else 0
                bad = False
                for j in range(6):
                    v, out = _clamp(hist[i, src, j], wire[j])
                    meas[i, j] = v
                    bad = bad or out
                if bad:
                    fault[i] = True
                if stop_at_loop and k == k_to - 1:
                    break
            # ---- the loop's cycle on this frame
            kc = cyc[k]
            th = meas[i, 0]
            ph = meas[i, 1]
            thd = meas[i, 2]
            phd = meas[i, 3]
            r1 = ref[k, 0]
            r2 = ref[k, 1]
            ph_k = phase[k]
            st = S_DISARMED
            u1c = 0.0
            u2c = 0.0
            u1 = 0.0
            u2 = 0.0
            v1 = 0.0
            v2 = 0.0
            if ph_k == TIMEOUT and fsr[i] == 0:
                fsr[i] = R_SENSOR_TIMEOUT
            if ph_k == RUN and fsr[i] == 0:
                # SafetyMonitor.check, then the rig's status bits
                if not (math.isfinite(th) and math.isfinite(ph) and math.isfinite(thd)
                        and math.isfinite(phd) and math.isfinite(meas[i, 4])
                        and math.isfinite(meas[i, 5])):  # fmt: skip
                    fsr[i] = R_NON_FINITE
                elif abs(thd) > limits[2] or abs(phd) > limits[2]:
                    fsr[i] = R_OUT_OF_RANGE
                elif abs(meas[i, 4]) > limits[3] or abs(meas[i, 5]) > limits[3]:
                    fsr[i] = R_OUT_OF_RANGE
                elif abs(th) > limits[0] or abs(ph) > limits[1]:
                    fsr[i] = R_ANGLE_LIMIT
                elif fault[i]:
                    fsr[i] = R_RIG_FAULT
            if ph_k >= START and fsr[i] != 0:
                st = S_FAILSAFE
            elif ph_k == START or ph_k == RUN:
                st = S_RUNNING
                # ---- Controller.step
                w1 = meas[i, 4]
                w2 = meas[i, 5]
                t1 = w1 * q[18]
                t2 = w2 * q[19]
                # DiscreteStateSpace.output / update: one BLAS dgemv each on the very
                # matrices the runtime uses (the same rounding as the harness)
                for j in range(nci):
                    zc[j] = xc[i, j]
                zc[nci] = r1
                zc[nci + 1] = r2
                zc[nci + 2] = th
                zc[nci + 3] = ph
                if ne == 6:  # rate feedback: the measured rates follow the angles
                    zc[nci + 4] = thd
                    zc[nci + 5] = phd
                np.dot(CDi, ze, vv)
                v1 = vv[0]
                v2 = vv[1]
                guarded = False
                if is_ndi[ci]:
                    _ndi_terms(q, th, thd, phd, t1, t2, tm)
                    eta1, eta2, d1, f1, dm1, dm2 = tm[0], tm[1], tm[2], tm[3], tm[4], tm[5]
                    eta1_dot = (q[1] * q[10] * v1 - q[12] * eta1) / q[13]
                    eta2_dot = (q[3] * q[11] * v2 - q[14] * eta2) / q[15]
                    i1 = _ginv(d1, q[16])
                    tau1_dot = (eta1_dot - f1) * i1
                    u1c = (q[13] * tau1_dot + q[12] * t1) / q[10]
                    if not (-sat <= u1c <= sat):
                        u1s = sat if u1c > 0 else (-sat if u1c < 0 else 0.0)
                        tau1_dot = (q[10] * u1s - q[12] * t1) / q[13]
                    i2 = _ginv(dm2, q[17])
                    tau2_dot = (eta2_dot + q[9] * dm1 * tau1_dot) * i2
                    u2c = (q[15] * tau2_dot + q[14] * t2) / q[11]
                    g1 = not (d1 >= q[16] or d1 <= -q[16])
                    g2 = not (dm2 >= q[17] or dm2 <= -q[17])
                    guarded = g1 or g2
                else:
                    u1c = v1 + u0[ci, 0]
                    u2c = v2 + u0[ci, 1]
                s1 = not (-sat <= u1c <= sat)
                s2 = not (-sat <= u2c <= sat)
                u1 = (0.0 if u1c != u1c else (sat if u1c > 0 else -sat)) if s1 else u1c
                u2 = (0.0 if u2c != u2c else (sat if u2c > 0 else -sat)) if s2 else u2c
                if s1 or s2 or guarded:
                    if is_ndi[ci]:
                        vr1, vr2 = _ndi_realized(q, tm, t1, t2, u1, u2)
                    else:
                        vr1 = u1 - u0[ci, 0]
                        vr2 = u2 - u0[ci, 1]
                else:
                    vr1 = v1
                    vr2 = v2
                zc[nci + ne] = vr1
                zc[nci + ne + 1] = vr2
                if nci > 0:
                    np.dot(AWi, zc, xo)
                    for r in range(nci):
                        xc[i, r] = xo[r]
                if not (math.isfinite(u1) and math.isfinite(u2)):
                    fsr[i] = R_NON_FINITE
                    st = S_FAILSAFE
                    u1c = u2c = u1 = u2 = v1 = v2 = 0.0
            if st == S_FAILSAFE:
                u1c = u2c = u1 = u2 = v1 = v2 = 0.0
            # ---- the rig takes the actuator frame (RigCore.on_actuator)
            urig[i, 0] = u1
            urig[i, 1] = u2
            o_y[i, kc, 0] = th
            o_y[i, kc, 1] = ph
            o_u[i, kc, 0] = u1
            o_u[i, kc, 1] = u2
            o_ucmd[i, kc, 0] = u1c
            o_ucmd[i, kc, 1] = u2c
            o_v[i, kc, 0] = v1
            o_v[i, kc, 1] = v2
            o_yt[i, kc, 0] = xi[0]
            o_yt[i, kc, 1] = xi[2]
            o_state[i, kc] = st
