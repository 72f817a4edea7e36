"""Nonlinear dynamic inversion (NDI) and decoupling of the TRMS with the nominal model.

The controller's virtual inputs ``v = (v1, v2)`` [V] become motor voltages ``u`` such that
the nominal nonlinear plant behaves exactly like the linear *design model*
(:func:`ndi_design_model`): two decoupled channels, each a motor lag into a damped
double integrator::

    I1 θ̈ = b1 ξ1 - B1θ θ̇          T11 ξ̇1 = -T10 ξ1 + k1 v1
    I2 φ̈ = b2 ξ2 - B1φ φ̇          T21 ξ̇2 = -T20 ξ2 + k2 v2

The virtual rotor states are the compensated moments ``ξ1 = η1/b1``, ``ξ2 = η2/b2`` with::

    η1 = M1·g - Mg·sin θ + (c/2)·sin 2θ·φ̇²     g = 1 - kgy·cos θ·φ̇  (gyroscopic factor)
    η2 = M2 - kR·M1                             kR = kc·T0/Tp = 1.75·kc (reaction torque)

so gravity, the centrifugal term and the reaction torque are cancelled, and the gyroscopic
factor is divided out. Because the rotor states are behind first-order motor lags, the
inversion acts on their rates: from the plant's equations
``η̇1 = d1·τ̇1 + f1(x)`` with ``d1 = M1'(τ1)·g``, ``M1' = 2 a1 |τ1| + b1`` the slope of the
``τ·|τ|`` thrust map, and ``η̇2 = M2'(τ2)·τ̇2 - kR·M1'·τ̇1``. Requiring the design model's
``η̇`` gives ``τ̇1``, ``τ̇2`` and then ``u = (T τ̇ + T0 τ)/k`` per rotor. This is exact
input-output linearization (relative degree 3 per axis), checked in the tests by
comparing the compensated plant's derivative with the design model at random states.

Inputs it needs: θ, θ̇, φ̇ (measured) and the rotor states τ1, τ2: from the measured rotor
speeds (``ω/omega_per_tau``) where the rig reports them, otherwise from the NDI's own
motor model driven by the applied (saturated) voltage (:meth:`NDI.predict_rotors`).

Singularity guard (in the spirit of the paper's Eq. 28, a scaling factor that keeps the
inversion bounded as the tracking divisor approaches zero): every division by a slope
``d`` (``d1 = M1'·g`` and ``M2'``) uses

    inv(d) = 1/d                          for |d| >= ε
    inv(d) = d (2ε² - d²) / ε⁴            for |d| <  ε

which is odd, C¹ at ``|d| = ε``, passes through zero at ``d = 0`` (no command through a
channel that has lost authority) and is bounded by ``1.09/ε``. The equivalent scaling
factor ``σ = d·inv(d)`` is 1 away from the singularity (so the inversion is exact there)
and falls smoothly to 0. ``ε = guard_fraction·(b + a)`` (default 0.25; ``b + a`` is the
thrust-map slope at ``|τ| = 0.5``): on the nominal TRMS ``M1' >= b1``, so the guard engages
only when ``|g| < 0.29``, i.e. ``kgy·cos θ·φ̇ > 0.71`` (φ̇ > 14 rad/s), or when a thrust-map
slope is near zero (``b`` ≈ 0, the paper's ``τ²`` map, at τ ≈ 0).

Saturation-aware decoupling: ``u2`` compensates the reaction torque of the *saturated*
``u1`` (``limit`` argument), so pitch saturation does not leak into yaw. The saturated
voltages map back to the virtual input the plant actually received with the forward map
:meth:`NDI.realized_v` (no division), which the anti-windup uses.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from sim.model import TRMSParams

__all__ = [
    "NDI",
    "LinearModel",
    "NDIOutput",
    "design_coordinates",
    "guarded_inverse",
    "linear_design_model",
    "ndi_design_model",
]

FloatArray = NDArray[np.float64]


@dataclass(frozen=True, eq=False)
class LinearModel:
    """Continuous LTI model ``ẋ = A x + B v``, ``y = C x + D v`` (y = [θ, φ]).

    ``u0`` is the input offset of the plain-linearization route (``u = v + u0``); zero
    for the NDI design model.
    """

    A: FloatArray
    B: FloatArray
    C: FloatArray
    D: FloatArray
    u0: FloatArray


def guarded_inverse(d: float, eps: float) -> float:
    """``1/d`` away from zero, a smooth odd bounded blend through 0 for ``|d| < eps``."""
    if d >= eps or d <= -eps:
        return 1.0 / d
    e2 = eps * eps
    return d * (2.0 * e2 - d * d) / (e2 * e2)


def _guarded_inverse_array(d: FloatArray, eps: float | FloatArray) -> FloatArray:
    e2 = eps * eps
    inside = np.abs(d) < eps
    safe = np.where(inside, 1.0, d)
    return np.where(inside, d * (2.0 * e2 - d * d) / (e2 * e2), 1.0 / safe)


def ndi_design_model(params: TRMSParams | None = None) -> LinearModel:
    """The linear model from ``v`` to ``y = [θ, φ]`` that the NDI-compensated plant presents.

    State ``[θ, θ̇, φ, φ̇, ξ1, ξ2]`` (see the module docstring). Equal to the linearization
    at the origin with the gravity spring ``A[1, 0]`` and the reaction-torque coupling
    ``A[3, 4]`` removed: two decoupled channels with the motor lags.
    """
    p = params if params is not None else TRMSParams()
    A = np.zeros((6, 6))
    A[0, 1] = 1.0
    A[1, 1] = -p.B1_theta / p.I1
    A[1, 4] = p.b1 / p.I1
    A[2, 3] = 1.0
    A[3, 3] = -p.B1_phi / p.I2
    A[3, 5] = p.b2 / p.I2
    A[4, 4] = -p.T10 / p.T11
    A[5, 5] = -p.T20 / p.T21
    B = np.zeros((6, 2))
    B[4, 0] = p.k1 / p.T11
    B[5, 1] = p.k2 / p.T21
    C = np.zeros((2, 6))
    C[0, 0] = 1.0
    C[1, 2] = 1.0
    return LinearModel(A=A, B=B, C=C, D=np.zeros((2, 2)), u0=np.zeros(2))


def linear_design_model(params: TRMSParams | None = None, variant: int = 6) -> LinearModel:
    """The plain route without NDI: ``sim.model.linearize`` at the origin, ``u = v + u0``."""
    from sim.model import linearize

    lin = linearize(params, 0.0, 0.0, variant)
    return LinearModel(A=lin.A, B=lin.B, C=lin.C, D=lin.D, u0=np.asarray(lin.u0, dtype=float))


def design_coordinates(params: TRMSParams, x: Any) -> FloatArray:
    """Map a plant state ``[θ, θ̇, φ, φ̇, τ1, τ2, ...]`` to design-model coordinates.

    Returns ``[θ, θ̇, φ, φ̇, η1/b1, η2/b2]`` with the nominal reaction gain (variant 6).
    """
    p = params
    th, thd, ph, phd, t1, t2 = (float(x[i]) for i in range(6))
    m1 = p.a1 * t1 * abs(t1) + p.b1 * t1
    m2 = p.a2 * t2 * abs(t2) + p.b2 * t2
    g = 1.0 - p.kgy * math.cos(th) * phd
    eta1 = m1 * g - p.Mg * math.sin(th) + 0.5 * p.c_cf * math.sin(2.0 * th) * phd * phd
    eta2 = m2 - p.kc * p.reaction_gain * m1
    return np.array([th, thd, ph, phd, eta1 / p.b1, eta2 / p.b2])


@dataclass(frozen=True, slots=True)
class NDIOutput:
    """Result of :meth:`NDI.voltages`.

    Attributes
    ----------
    u1, u2 : float
        Motor voltages [V] before saturation.
    scale1, scale2 : float
        Guard scaling factors ``σ = d·inv(d)`` of the two divisions (1 = exact inversion).
    guarded : bool
        True if a guard engaged (σ != 1).
    """

    u1: float
    u2: float
    scale1: float
    scale2: float
    guarded: bool


class NDI:
    """NDI/decoupling with the nominal model (parameters only; no state).

    Parameters
    ----------
    params : TRMSParams
        Nominal parameters (the model the controller was designed with).
    guard_fraction : float
        Guard threshold as a fraction of the thrust-map slope ``b + a`` (> 0).
    """

    def __init__(self, params: TRMSParams | None = None, guard_fraction: float = 0.25) -> None:
        if not (guard_fraction > 0 and math.isfinite(guard_fraction)):
            raise ValueError(f"NDI guard_fraction must be > 0, got {guard_fraction!r}")
        p = params if params is not None else TRMSParams()
        self.params = p
        self.guard_fraction = guard_fraction
        self.eps1 = guard_fraction * (p.b1 + p.a1)  # slope of the thrust map at |tau| = 0.5
        self.eps2 = guard_fraction * (p.b2 + p.a2)
        self.kR = p.kc * p.reaction_gain
        self._lag1 = math.exp(-p.T10 / p.T11)  # per second; raised to Ts in predict_rotors
        self._lag2 = math.exp(-p.T20 / p.T21)

    # ------------------------------------------------------------ shared terms
    def _terms(
        self, th: float, thd: float, phd: float, t1: float, t2: float
    ) -> tuple[float, float, float, float, float, float, float]:
        """``(η1, η2, d1, f1, M1', M2', g)`` at the state."""
        p = self.params
        sn = math.sin(th)
        cs = math.cos(th)
        at1 = abs(t1)
        at2 = abs(t2)
        m1 = (p.a1 * at1 + p.b1) * t1
        m2 = (p.a2 * at2 + p.b2) * t2
        dm1 = 2.0 * p.a1 * at1 + p.b1
        dm2 = 2.0 * p.a2 * at2 + p.b2
        g = 1.0 - p.kgy * cs * phd
        s2 = 2.0 * sn * cs
        c2 = cs * cs - sn * sn
        hc = 0.5 * p.c_cf
        phdd = (m2 - p.B1_phi * phd - self.kR * m1) / p.I2
        gdot = p.kgy * (sn * thd * phd - cs * phdd)
        eta1 = m1 * g - p.Mg * sn + hc * s2 * phd * phd
        eta2 = m2 - self.kR * m1
        f1 = m1 * gdot - p.Mg * cs * thd + 2.0 * hc * (c2 * thd * phd * phd + s2 * phd * phdd)
        return eta1, eta2, dm1 * g, f1, dm1, dm2, g

    # ------------------------------------------------------------ inversion
    def voltages(
        self,
        th: float,
        thd: float,
        phd: float,
        t1: float,
        t2: float,
        v1: float,
        v2: float,
        limit: float = math.inf,
    ) -> NDIOutput:
        """Motor voltages that make the nominal plant follow the design model.

        Saturation-aware decoupling: the tail-rotor voltage compensates the reaction
        torque of the main rotor as it will really be driven, i.e. with ``u1`` clipped to
        ``±limit``. Without this, a saturated pitch command would be over-compensated on
        yaw and the yaw channel would see a disturbance at every large pitch step
        (measured 0.033 rad with the shipped H∞ controller on a 0.2 rad pitch step).

        Parameters
        ----------
        th, thd : float
            Pitch [rad] and pitch rate [rad/s].
        phd : float
            Yaw rate [rad/s].
        t1, t2 : float
            Rotor states (measured ``ω/omega_per_tau`` or estimated).
        v1, v2 : float
            Virtual inputs [V] (controller output).
        limit : float
            Main-rotor voltage limit [V] the actuator will apply (default: none).

        Returns
        -------
        NDIOutput
            ``u1`` before saturation, ``u2`` for the saturated ``u1``.
        """
        p = self.params
        eta1, eta2, d1, f1, dm1, dm2, _g = self._terms(th, thd, phd, t1, t2)
        eta1_dot = (p.b1 * p.k1 * v1 - p.T10 * eta1) / p.T11
        eta2_dot = (p.b2 * p.k2 * v2 - p.T20 * eta2) / p.T21
        i1 = guarded_inverse(d1, self.eps1)
        tau1_dot = (eta1_dot - f1) * i1
        u1 = (p.T11 * tau1_dot + p.T10 * t1) / p.k1
        if not (-limit <= u1 <= limit):
            u1s = limit if u1 > 0 else (-limit if u1 < 0 else 0.0)
            tau1_dot = (p.k1 * u1s - p.T10 * t1) / p.T11
        i2 = guarded_inverse(dm2, self.eps2)
        tau2_dot = (eta2_dot + self.kR * dm1 * tau1_dot) * i2
        u2 = (p.T21 * tau2_dot + p.T20 * t2) / p.k2
        g1 = not (d1 >= self.eps1 or d1 <= -self.eps1)
        g2 = not (dm2 >= self.eps2 or dm2 <= -self.eps2)
        s1 = d1 * i1 if g1 else 1.0
        s2 = dm2 * i2 if g2 else 1.0
        return NDIOutput(u1, u2, s1, s2, g1 or g2)

    def realized_v(
        self, th: float, thd: float, phd: float, t1: float, t2: float, u1: float, u2: float
    ) -> tuple[float, float]:
        """The virtual input the nominal plant actually receives from voltages ``u``.

        The forward map (no division by state-dependent terms); the exact inverse of
        :meth:`voltages` wherever the guard is not engaged. Used for anti-windup: the
        controller state is driven by the realized ``v`` of the saturated ``u``.
        """
        p = self.params
        eta1, eta2, d1, f1, dm1, dm2, _g = self._terms(th, thd, phd, t1, t2)
        tau1_dot = (p.k1 * u1 - p.T10 * t1) / p.T11
        tau2_dot = (p.k2 * u2 - p.T20 * t2) / p.T21
        eta1_dot = d1 * tau1_dot + f1
        eta2_dot = dm2 * tau2_dot - self.kR * dm1 * tau1_dot
        v1 = (p.T11 * eta1_dot + p.T10 * eta1) / (p.b1 * p.k1)
        v2 = (p.T21 * eta2_dot + p.T20 * eta2) / (p.b2 * p.k2)
        return v1, v2

    def hold_v(
        self, th: float, thd: float, phd: float, t1: float, t2: float
    ) -> tuple[float, float]:
        """The virtual input that holds the rotor states constant (``u = T0·τ/k``).

        Used for the bumpless start: from rest this is the voltage already applied.
        """
        p = self.params
        return self.realized_v(th, thd, phd, t1, t2, p.T10 * t1 / p.k1, p.T20 * t2 / p.k2)

    def predict_rotors(
        self, t1: float, t2: float, u1: float, u2: float, dt_s: float
    ) -> tuple[float, float]:
        """Nominal motor model: rotor states after ``dt_s`` with ``u`` held (exact ZOH)."""
        p = self.params
        e1 = self._lag1**dt_s
        e2 = self._lag2**dt_s
        return (
            e1 * t1 + (1.0 - e1) * p.k1 * u1 / p.T10,
            e2 * t2 + (1.0 - e2) * p.k2 * u2 / p.T20,
        )

    # ------------------------------------------------------------ batched form
    def _terms_batch(
        self, th: FloatArray, thd: FloatArray, phd: FloatArray, t1: FloatArray, t2: FloatArray
    ) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, FloatArray, FloatArray]:
        """The state-dependent terms of the inversion on arrays: thrust-map slopes dm1,
        dm2, gyroscopic factor g, outputs eta1, eta2 and the drift f1 of eta1_dot."""
        p = self.params
        sn, cs = np.sin(th), np.cos(th)
        at1, at2 = np.abs(t1), np.abs(t2)
        m1 = (p.a1 * at1 + p.b1) * t1
        m2 = (p.a2 * at2 + p.b2) * t2
        dm1 = 2.0 * p.a1 * at1 + p.b1
        dm2 = 2.0 * p.a2 * at2 + p.b2
        g = 1.0 - p.kgy * cs * phd
        s2 = 2.0 * sn * cs
        c2 = cs * cs - sn * sn
        hc = 0.5 * p.c_cf
        phdd = (m2 - p.B1_phi * phd - self.kR * m1) / p.I2
        gdot = p.kgy * (sn * thd * phd - cs * phdd)
        eta1 = m1 * g - p.Mg * sn + hc * s2 * phd * phd
        eta2 = m2 - self.kR * m1
        f1 = m1 * gdot - p.Mg * cs * thd + 2.0 * hc * (c2 * thd * phd * phd + s2 * phd * phdd)
        return dm1, dm2, g, eta1, eta2, f1

    def voltages_batch(
        self,
        th: FloatArray,
        thd: FloatArray,
        phd: FloatArray,
        t1: FloatArray,
        t2: FloatArray,
        v1: FloatArray,
        v2: FloatArray,
        limit: float = math.inf,
    ) -> tuple[FloatArray, FloatArray]:
        """:meth:`voltages` on arrays (same equations, numpy), returns ``(u1, u2)``."""
        p = self.params
        dm1, dm2, g, eta1, eta2, f1 = self._terms_batch(th, thd, phd, t1, t2)
        eta1_dot = (p.b1 * p.k1 * v1 - p.T10 * eta1) / p.T11
        eta2_dot = (p.b2 * p.k2 * v2 - p.T20 * eta2) / p.T21
        tau1_dot = (eta1_dot - f1) * _guarded_inverse_array(dm1 * g, self.eps1)
        u1 = (p.T11 * tau1_dot + p.T10 * t1) / p.k1
        tau1_dot = (p.k1 * np.clip(u1, -limit, limit) - p.T10 * t1) / p.T11
        tau2_dot = (eta2_dot + self.kR * dm1 * tau1_dot) * _guarded_inverse_array(dm2, self.eps2)
        return u1, (p.T21 * tau2_dot + p.T20 * t2) / p.k2

    def realized_v_batch(
        self,
        th: FloatArray,
        thd: FloatArray,
        phd: FloatArray,
        t1: FloatArray,
        t2: FloatArray,
        u1: FloatArray,
        u2: FloatArray,
    ) -> tuple[FloatArray, FloatArray]:
        """:meth:`realized_v` on arrays."""
        p = self.params
        dm1, dm2, g, eta1, eta2, f1 = self._terms_batch(th, thd, phd, t1, t2)
        tau1_dot = (p.k1 * u1 - p.T10 * t1) / p.T11
        tau2_dot = (p.k2 * u2 - p.T20 * t2) / p.T21
        eta1_dot = dm1 * g * tau1_dot + f1
        eta2_dot = dm2 * tau2_dot - self.kR * dm1 * tau1_dot
        return (
            (p.T11 * eta1_dot + p.T10 * eta1) / (p.b1 * p.k1),
            (p.T21 * eta2_dot + p.T20 * eta2) / (p.b2 * p.k2),
        )
