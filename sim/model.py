"""Nonlinear model of the twin rotor MIMO system (TRMS).

State, input and output (SI units, radians)::

    x = [theta, theta_dot, phi, phi_dot, tau1, tau2]          (variant 6)
    x = [theta, theta_dot, phi, phi_dot, tau1, tau2, z]       (variant 7, "truth")
    u = [u1, u2]   motor voltages [V]
    y = [theta, phi]

Equations (the paper's Eqs. 1-13 with the corrections of ``docs/model.md``)::

    M1       = a1*tau1*|tau1| + b1*tau1                       main rotor thrust moment
    M2       = a2*tau2*|tau2| + b2*tau2                       tail rotor thrust moment
    I1*th''  = M1 - Mg*sin(th) + (c_cf/2)*sin(2 th)*phi'^2 - B1th*th' - kgy*cos(th)*phi'*M1
    I2*phi'' = M2 - B1phi*phi' - M_R
    T11*tau1' = -T10*tau1 + k1*u1
    T21*tau2' = -T20*tau2 + k2*u2

Variant 6 keeps only the high-frequency gain of the reaction torque, ``M_R = (T0/Tp)*kc*M1``.
Variant 7 keeps the lead-lag of Eq. 9, ``M_R = kc*(T0 s + 1)/(Tp s + 1) M1``, realised as
``Tp*z' = M1 - z``, ``M_R = kc*((T0/Tp)*M1 + (1 - T0/Tp)*z)``, and adds Coulomb friction
``B2th*sign(th')`` and ``B2phi*sign(phi')``, regularised as ``B2*tanh(rate/width)`` with
``width = coulomb_width_rad_s`` (0.01 rad/s) so that fixed-step RK4 does not chatter
(:func:`coulomb_tanh`).

The single-trajectory RK4 works on plain Python floats (faster than numpy for 6 states,
see ``tools/bench_sim.py``); :class:`BatchPlant` steps N parameter sets at once with numpy.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from sim.errors import ConfigError
from sim.tomlfile import read_toml
from sim.validate import FieldSpec

_NUMBER = FieldSpec("float")

__all__ = [
    "ActuatorPath",
    "BatchPlant",
    "Linearization",
    "Plant",
    "TRMSParams",
    "Trim",
    "inverse_thrust",
    "jacobians",
    "linearize",
    "load_params",
    "lowpass_coefficients",
    "lowpass_step",
    "save_params",
    "thrust_moment",
    "trim",
]

VARIANTS = (6, 7)


def _p(value: float, unit: str, source: str, note: str = "", physical: bool = True) -> Any:
    """A parameter field: its default value plus unit, source and correction note."""
    return field(
        default=value,
        metadata={"unit": unit, "source": source, "note": note, "physical": physical},
    )


@dataclass(frozen=True)
class TRMSParams:
    """Physical parameters of the TRMS.

    Every field is a float; ``dataclasses.fields(TRMSParams)[i].metadata`` carries its
    ``unit``, ``source`` and, where the paper's Table 2 is wrong, the correction ``note``.
    ``physical`` marks the fields that parameter perturbation varies.
    """

    I1: float = _p(6.8e-2, "kg·m²", "Table 2")
    I2: float = _p(2e-2, "kg·m²", "Table 2")
    a1: float = _p(0.0135, "N·m", "Table 2")
    b1: float = _p(0.0924, "N·m", "Table 2")
    a2: float = _p(0.02, "N·m", "Table 2")
    b2: float = _p(
        0.09,
        "N·m",
        "Eq. 25",
        "Table 2 prints 0.9; the observability matrix entry 4.5 = b2/I2 gives 0.09",
    )
    Mg: float = _p(0.32, "N·m", "Table 2")
    B1_theta: float = _p(6e-3, "N·m·s/rad", "Table 2")
    B2_theta: float = _p(1e-3, "N·m", "Table 2", "Coulomb friction, used by variant 7 only")
    B1_phi: float = _p(1e-1, "N·m·s/rad", "Table 2")
    B2_phi: float = _p(1e-2, "N·m", "Table 2", "Coulomb friction, used by variant 7 only")
    kgy: float = _p(0.05, "s/rad", "Table 2", "Eq. 5: M_G = kgy*M1*phi_dot*cos(theta), no B2θ factor")
    k1: float = _p(1.1, "1/V", "Table 2")
    k2: float = _p(0.8, "1/V", "Table 2")
    T11: float = _p(
        1.1,
        "s",
        "Eq. 23/25",
        "Table 2 prints 1; entries 0.909 = T10/T11 and k1/T11 = 1 give 1.1",
    )
    T10: float = _p(1.0, "1", "Table 2", "Eqs. 12-13 need a minus sign on the tau terms")
    T21: float = _p(1.0, "s", "Table 2")
    T20: float = _p(1.0, "1", "Table 2")
    kc: float = _p(
        -0.2,
        "1",
        "Eq. 25",
        "Table 2 prints 2; entry 1.6170 = -1.75*kc*b1/I2 gives -0.2",
    )
    T0: float = _p(3.5, "s", "Eq. 9", "lead of the reaction-torque lead-lag (not in Table 2)")
    Tp: float = _p(2.0, "s", "Eq. 9", "lag of the reaction-torque lead-lag (not in Table 2)")
    c_cf: float = _p(0.0326, "kg·m²", "Eq. 10", "centrifugal term (c_cf/2)*sin(2θ)*phi_dot²")
    coulomb_width_rad_s: float = _p(
        0.01,
        "rad/s",
        "assumed",
        "Coulomb friction B2*sign(rate) is regularised as B2*tanh(rate/width) so that RK4 "
        "does not chatter at rest; variant 7 only",
        physical=False,
    )
    omega1_per_tau: float = _p(
        100.0,
        "rad/s",
        "assumed",
        "main rotor speed per unit of tau1; not in the paper, sets the rotor-speed sensor scale",
        physical=False,
    )
    omega2_per_tau: float = _p(
        100.0,
        "rad/s",
        "assumed",
        "tail rotor speed per unit of tau2; not in the paper, sets the rotor-speed sensor scale",
        physical=False,
    )

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            # the one validation layer (sim.validate): a number, finite (a huge int too)
            v = _NUMBER.check(getattr(self, f.name), f"field {f.name!r}")
            object.__setattr__(self, f.name, float(v))
        for name in ("I1", "I2", "T11", "T10", "T21", "T20", "Tp", "k1", "k2", "coulomb_width_rad_s"):
            if getattr(self, name) <= 0.0:
                raise ConfigError(f"field {name!r}: must be > 0, got {getattr(self, name)!r}")
        for name in ("a1", "b1", "a2", "b2"):
            if getattr(self, name) < 0.0:
                raise ConfigError(f"field {name!r}: must be >= 0, got {getattr(self, name)!r}")
        if self.b1 <= 0.0 or self.b2 <= 0.0:
            raise ConfigError("fields 'b1' and 'b2' must be > 0 (thrust maps must be invertible)")

    # ---------------------------------------------------------------- helpers
    def as_dict(self) -> dict[str, float]:
        """Field name -> value."""
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}

    def replace(self, **changes: float) -> TRMSParams:
        """A copy with ``changes`` applied (validated)."""
        return dataclasses.replace(self, **changes)

    def hash(self) -> str:
        """SHA-256 of the canonical JSON of the values (for artifacts and archives)."""
        text = json.dumps(self.as_dict(), sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(text.encode()).hexdigest()

    @staticmethod
    def physical_fields() -> tuple[str, ...]:
        """Names of the fields that describe the physics (varied by :meth:`perturbed`)."""
        return tuple(f.name for f in dataclasses.fields(TRMSParams) if f.metadata["physical"])

    def perturbed(self, rng: np.random.Generator, rel: float = 0.1) -> TRMSParams:
        """Every physical parameter scaled by an independent uniform factor in [1-rel, 1+rel].

        Parameters
        ----------
        rng : numpy.random.Generator
            Explicit, seeded generator (draws in the order of :meth:`physical_fields`).
        rel : float
            Relative half-width, 0 <= rel < 1.
        """
        if not 0.0 <= rel < 1.0:
            raise ConfigError(f"perturbation 'relative' must be in [0, 1), got {rel!r}")
        names = self.physical_fields()
        factors = rng.uniform(1.0 - rel, 1.0 + rel, size=len(names))
        return self.replace(**{n: getattr(self, n) * float(k) for n, k in zip(names, factors)})

    @property
    def reaction_gain(self) -> float:
        """High-frequency gain T0/Tp of the reaction-torque lead-lag (1.75 nominal)."""
        return self.T0 / self.Tp


def load_params(path: str | Path) -> TRMSParams:
    """Load parameters from a TOML file with a ``[params]`` table.

    Every field must be present, known and finite; otherwise :class:`ConfigError` with a
    one-line message naming the field.
    """
    path = Path(path)
    data = read_toml(path, "parameter file")
    table = data.get("params")
    if not isinstance(table, dict):
        raise ConfigError(f"{path}: missing table [params]")
    names = [f.name for f in dataclasses.fields(TRMSParams)]
    for key in table:
        if key not in names:
            raise ConfigError(f"{path}: unknown field {key!r} in [params]")
    for name in names:
        if name not in table:
            raise ConfigError(f"{path}: missing field {name!r} in [params]")
    try:
        return TRMSParams(**table)
    except ConfigError as exc:
        raise ConfigError(f"{path}: {exc}") from None


def save_params(params: TRMSParams, path: str | Path) -> None:
    """Write ``params`` as TOML (values with their unit, source and note as comments)."""
    lines = [
        "# TRMS physical parameters (SI units). Generated by sim.model.save_params.",
        "[params]",
    ]
    for f in dataclasses.fields(params):
        comment = f"{f.metadata['unit']}; {f.metadata['source']}"
        if f.metadata["note"]:
            comment += f"; {f.metadata['note']}"
        lines.append(f"{f.name} = {getattr(params, f.name)!r}  # {comment}")
    Path(path).write_text("\n".join(lines) + "\n")


# ------------------------------------------------------------------ thrust maps
def thrust_moment(a: float, b: float, tau: float) -> float:
    """Rotor thrust moment ``a*tau*|tau| + b*tau`` [N·m]."""
    return a * tau * abs(tau) + b * tau


def inverse_thrust(a: float, b: float, moment: float) -> float:
    """The rotor state ``tau`` whose thrust moment is ``moment`` (odd, monotone inverse)."""
    m = abs(moment)
    if a == 0.0:
        tau = m / b
    else:
        tau = 2.0 * m / (b + math.sqrt(b * b + 4.0 * a * m))  # stable form of (-b+sqrt)/2a
    return tau if moment >= 0.0 else -tau


def coulomb_tanh(x: float) -> float:
    """``tanh(x)`` of the regularised Coulomb friction, as ``1 - 2/(exp(2x) + 1)``.

    Within 3e-16 of ``math.tanh`` (absolute) and about twice as fast in compiled code,
    where it is the RK4's costliest term; ±1 exactly for ``|x| >= 20`` (where tanh rounds
    to ±1). The batched engine's kernel evaluates the same expression.
    """
    if x >= 20.0:
        return 1.0
    if x <= -20.0:
        return -1.0
    return 1.0 - 2.0 / (math.exp(2.0 * x) + 1.0)


def rk4_step6(
    c: Sequence[float], th: float, thd: float, ph: float, phd: float, t1: float, t2: float,
    u1: float, u2: float, dt_s: float, substeps: int, dp: float, dy: float,
) -> tuple[float, float, float, float, float, float]:
    """RK4 of variant 6 over ``dt_s``, fully inlined on plain floats (the hot path;
    ``c``: :attr:`Plant._c`). Compiled as it is by the batched engine, like
    :func:`rk4_step7`."""
    a1, b1, a2, b2, iI1, iI2, Mg, hc = c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7]
    B1t, B1p, kgy, r1, g1, r2, g2, kr = c[8], c[9], c[10], c[11], c[12], c[13], c[14], c[15]
    h = dt_s / substeps
    h2 = 0.5 * h
    h6 = h / 6.0
    # The rotor-state equations are linear in tau and decoupled from the rest;
    # their inputs are constant over the step, so their RK4 stages are cheap.
    e1 = g1 * u1
    e2 = g2 * u2
    for _ in range(substeps):
        # stage 1
        m1 = a1 * t1 * abs(t1) + b1 * t1
        k1a = thd
        sn = math.sin(th)
        cs = math.cos(th)
        k1b = (m1 - Mg * sn + 2.0 * hc * sn * cs * phd * phd - B1t * thd
               - kgy * cs * phd * m1 + dp) * iI1  # fmt: skip
        k1c = phd
        k1d = (a2 * t2 * abs(t2) + b2 * t2 - B1p * phd - kr * m1 + dy) * iI2
        k1e = e1 - r1 * t1
        k1f = e2 - r2 * t2
        # stage 2
        sth = th + h2 * k1a
        sthd = thd + h2 * k1b
        sphd = phd + h2 * k1d
        st1 = t1 + h2 * k1e
        st2 = t2 + h2 * k1f
        m1 = a1 * st1 * abs(st1) + b1 * st1
        sn = math.sin(sth)
        cs = math.cos(sth)
        k2a = sthd
        k2b = (m1 - Mg * sn + 2.0 * hc * sn * cs * sphd * sphd - B1t * sthd
               - kgy * cs * sphd * m1 + dp) * iI1  # fmt: skip
        k2c = sphd
        k2d = (a2 * st2 * abs(st2) + b2 * st2 - B1p * sphd - kr * m1 + dy) * iI2
        k2e = e1 - r1 * st1
        k2f = e2 - r2 * st2
        # stage 3
        sth = th + h2 * k2a
        sthd = thd + h2 * k2b
        sphd = phd + h2 * k2d
        st1 = t1 + h2 * k2e
        st2 = t2 + h2 * k2f
        m1 = a1 * st1 * abs(st1) + b1 * st1
        sn = math.sin(sth)
        cs = math.cos(sth)
        k3a = sthd
        k3b = (m1 - Mg * sn + 2.0 * hc * sn * cs * sphd * sphd - B1t * sthd
               - kgy * cs * sphd * m1 + dp) * iI1  # fmt: skip
        k3c = sphd
        k3d = (a2 * st2 * abs(st2) + b2 * st2 - B1p * sphd - kr * m1 + dy) * iI2
        k3e = e1 - r1 * st1
        k3f = e2 - r2 * st2
        # stage 4
        sth = th + h * k3a
        sthd = thd + h * k3b
        sphd = phd + h * k3d
        st1 = t1 + h * k3e
        st2 = t2 + h * k3f
        m1 = a1 * st1 * abs(st1) + b1 * st1
        sn = math.sin(sth)
        cs = math.cos(sth)
        k4a = sthd
        k4b = (m1 - Mg * sn + 2.0 * hc * sn * cs * sphd * sphd - B1t * sthd
               - kgy * cs * sphd * m1 + dp) * iI1  # fmt: skip
        k4c = sphd
        k4d = (a2 * st2 * abs(st2) + b2 * st2 - B1p * sphd - kr * m1 + dy) * iI2
        k4e = e1 - r1 * st1
        k4f = e2 - r2 * st2
        th += h6 * (k1a + 2.0 * (k2a + k3a) + k4a)
        thd += h6 * (k1b + 2.0 * (k2b + k3b) + k4b)
        ph += h6 * (k1c + 2.0 * (k2c + k3c) + k4c)
        phd += h6 * (k1d + 2.0 * (k2d + k3d) + k4d)
        t1 += h6 * (k1e + 2.0 * (k2e + k3e) + k4e)
        t2 += h6 * (k1f + 2.0 * (k2f + k3f) + k4f)
    return th, thd, ph, phd, t1, t2


def rk4_step7(
    c: Sequence[float], th: float, thd: float, ph: float, phd: float, t1: float, t2: float,
    z: float, u1: float, u2: float, dt_s: float, substeps: int, dp: float, dy: float,
) -> tuple[float, float, float, float, float, float, float]:
    """RK4 of variant 7 over ``dt_s`` on plain floats (``c``: :attr:`Plant._c`).

    Plain arithmetic and ``math`` only, so that the batched engine compiles this very
    function with numba (``trms_hil.engine.kernel``): one source, the same bits. The
    Coulomb tanh is :func:`coulomb_tanh`, written out (a compiled function cannot call a
    plain one).
    """
    a1, b1, a2, b2, iI1, iI2, Mg, hc = c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7]
    B1t, B1p, kgy, r1, g1, r2, g2 = c[8], c[9], c[10], c[11], c[12], c[13], c[14]
    kr, kz, iTp, B2t, B2p, iw = c[15], c[16], c[17], c[18], c[19], c[20]
    h = dt_s / substeps
    h2 = 0.5 * h
    h6 = h / 6.0
    e1 = g1 * u1
    e2 = g2 * u2
    for _ in range(substeps):
        # stage 1
        m1 = a1 * t1 * abs(t1) + b1 * t1
        sn = math.sin(th)
        cs = math.cos(th)
        k1a = thd
        k1b = (m1 - Mg * sn + 2.0 * hc * sn * cs * phd * phd - B1t * thd
               - kgy * cs * phd * m1 - B2t * (1.0 if thd * iw >= 20.0 else (-1.0 if thd * iw <= -20.0 else 1.0 - 2.0 / (math.exp(2.0 * thd * iw) + 1.0))) + dp) * iI1  # fmt: skip
        k1c = phd
        k1d = (a2 * t2 * abs(t2) + b2 * t2 - B1p * phd - kr * m1 - kz * z
               - B2p * (1.0 if phd * iw >= 20.0 else (-1.0 if phd * iw <= -20.0 else 1.0 - 2.0 / (math.exp(2.0 * phd * iw) + 1.0))) + dy) * iI2  # fmt: skip
        k1e = e1 - r1 * t1
        k1f = e2 - r2 * t2
        k1g = (m1 - z) * iTp
        # stage 2
        sth = th + h2 * k1a
        sthd = thd + h2 * k1b
        sphd = phd + h2 * k1d
        st1 = t1 + h2 * k1e
        st2 = t2 + h2 * k1f
        sz = z + h2 * k1g
        m1 = a1 * st1 * abs(st1) + b1 * st1
        sn = math.sin(sth)
        cs = math.cos(sth)
        k2a = sthd
        k2b = (m1 - Mg * sn + 2.0 * hc * sn * cs * sphd * sphd - B1t * sthd
               - kgy * cs * sphd * m1 - B2t * (1.0 if sthd * iw >= 20.0 else (-1.0 if sthd * iw <= -20.0 else 1.0 - 2.0 / (math.exp(2.0 * sthd * iw) + 1.0))) + dp) * iI1  # fmt: skip
        k2c = sphd
        k2d = (a2 * st2 * abs(st2) + b2 * st2 - B1p * sphd - kr * m1 - kz * sz
               - B2p * (1.0 if sphd * iw >= 20.0 else (-1.0 if sphd * iw <= -20.0 else 1.0 - 2.0 / (math.exp(2.0 * sphd * iw) + 1.0))) + dy) * iI2  # fmt: skip
        k2e = e1 - r1 * st1
        k2f = e2 - r2 * st2
        k2g = (m1 - sz) * iTp
        # stage 3
        sth = th + h2 * k2a
        sthd = thd + h2 * k2b
        sphd = phd + h2 * k2d
        st1 = t1 + h2 * k2e
        st2 = t2 + h2 * k2f
        sz = z + h2 * k2g
        m1 = a1 * st1 * abs(st1) + b1 * st1
        sn = math.sin(sth)
        cs = math.cos(sth)
        k3a = sthd
        k3b = (m1 - Mg * sn + 2.0 * hc * sn * cs * sphd * sphd - B1t * sthd
               - kgy * cs * sphd * m1 - B2t * (1.0 if sthd * iw >= 20.0 else (-1.0 if sthd * iw <= -20.0 else 1.0 - 2.0 / (math.exp(2.0 * sthd * iw) + 1.0))) + dp) * iI1  # fmt: skip
        k3c = sphd
        k3d = (a2 * st2 * abs(st2) + b2 * st2 - B1p * sphd - kr * m1 - kz * sz
               - B2p * (1.0 if sphd * iw >= 20.0 else (-1.0 if sphd * iw <= -20.0 else 1.0 - 2.0 / (math.exp(2.0 * sphd * iw) + 1.0))) + dy) * iI2  # fmt: skip
        k3e = e1 - r1 * st1
        k3f = e2 - r2 * st2
        k3g = (m1 - sz) * iTp
        # stage 4
        sth = th + h * k3a
        sthd = thd + h * k3b
        sphd = phd + h * k3d
        st1 = t1 + h * k3e
        st2 = t2 + h * k3f
        sz = z + h * k3g
        m1 = a1 * st1 * abs(st1) + b1 * st1
        sn = math.sin(sth)
        cs = math.cos(sth)
        k4a = sthd
        k4b = (m1 - Mg * sn + 2.0 * hc * sn * cs * sphd * sphd - B1t * sthd
               - kgy * cs * sphd * m1 - B2t * (1.0 if sthd * iw >= 20.0 else (-1.0 if sthd * iw <= -20.0 else 1.0 - 2.0 / (math.exp(2.0 * sthd * iw) + 1.0))) + dp) * iI1  # fmt: skip
        k4c = sphd
        k4d = (a2 * st2 * abs(st2) + b2 * st2 - B1p * sphd - kr * m1 - kz * sz
               - B2p * (1.0 if sphd * iw >= 20.0 else (-1.0 if sphd * iw <= -20.0 else 1.0 - 2.0 / (math.exp(2.0 * sphd * iw) + 1.0))) + dy) * iI2  # fmt: skip
        k4e = e1 - r1 * st1
        k4f = e2 - r2 * st2
        k4g = (m1 - sz) * iTp
        th += h6 * (k1a + 2.0 * (k2a + k3a) + k4a)
        thd += h6 * (k1b + 2.0 * (k2b + k3b) + k4b)
        ph += h6 * (k1c + 2.0 * (k2c + k3c) + k4c)
        phd += h6 * (k1d + 2.0 * (k2d + k3d) + k4d)
        t1 += h6 * (k1e + 2.0 * (k2e + k3e) + k4e)
        t2 += h6 * (k1f + 2.0 * (k2f + k3f) + k4f)
        z += h6 * (k1g + 2.0 * (k2g + k3g) + k4g)
    return th, thd, ph, phd, t1, t2, z


# ------------------------------------------------------------------ actuator path
def lowpass_coefficients(cutoff_hz: float, h_s: float) -> tuple[float, float]:
    """The first-order low-pass ``ω/(s + ω)``, ``ω = 2π·cutoff_hz`` (the first-order
    Butterworth filter), solved exactly over one integration step ``h_s`` with its input
    held: ``y(t_j + s) = u + (y_j − u)·exp(−ω s)``.

    Returns ``(a, m)``: ``a = exp(−ω h)`` carries the state over the step and
    ``m = (1 − a)/(ω h)`` gives the output's mean over it (:func:`lowpass_step`).
    ``cutoff_hz = 0`` is no filter: ``(0, 0)`` (output = input).
    """
    if cutoff_hz <= 0.0:
        return 0.0, 0.0
    wh = 2.0 * math.pi * cutoff_hz * h_s
    a = math.exp(-wh)
    return a, -math.expm1(-wh) / wh


def lowpass_step(y: float, u: float, a: float, m: float) -> tuple[float, float]:
    """One integration step of the actuator filter (:func:`lowpass_coefficients`):
    ``(mean output over the step, state at its end)`` for input ``u`` held.

    The plant receives the mean (held over the step), so that its input's integral over
    every step is the filter's exact one. Plain floats: the engine's kernel compiles this
    function (the same bits as :class:`sim.rig.RigCore`).
    """
    d = y - u
    return u + d * m, u + d * a


class ActuatorPath:
    """The rig's actuator path after the firmware: a transport delay of the commands and
    a first-order low-pass filter on the motor voltages (``[actuators]`` of a scenario:
    ``delay_s``, ``filter_cutoff_hz``; both off by default).

    Order: the firmware's command ``u_cmd`` (what it accepted, when) reaches the motors
    ``delay_periods`` control periods later; the rig's own gating (disarmed, motors cut,
    fault) acts at once on what arrives; then the drive saturates; then the filter, solved
    exactly over every RK4 step of the integration (:func:`lowpass_step`); then the
    scenario's input-voltage disturbance is added at the motor. The filter's state is the
    two motors' filtered voltages, from 0.

    Parameters
    ----------
    delay_s : float
        Transport delay, rounded to whole periods (as the sensor delay is).
    cutoff_hz : float
        Filter cutoff (0: no filter).
    period_s : float
        The rig's sample period.
    h_s : float
        The RK4 step of one period (``period_s / substeps``).
    """

    def __init__(self, delay_s: float, cutoff_hz: float, period_s: float, h_s: float) -> None:
        self.delay_periods = round(delay_s / period_s) if period_s > 0 else 0
        self.delay_s = self.delay_periods * period_s
        self.cutoff_hz = float(cutoff_hz)
        self.a, self.m = lowpass_coefficients(self.cutoff_hz, h_s)
        self.h_s = h_s
        self.y = [0.0, 0.0]
        self._hist: list[tuple[float, tuple[float, float]]] = []  # (from time, command)

    @property
    def active(self) -> bool:
        """Whether it does anything (a delay or a filter)."""
        return self.delay_periods > 0 or self.cutoff_hz > 0.0

    @property
    def filtered(self) -> bool:
        return self.cutoff_hz > 0.0

    def record(self, t_s: float, u_cmd: tuple[float, float]) -> None:
        """The firmware's command is ``u_cmd`` from ``t_s`` on (call at every interval's
        start; history older than the delay is dropped)."""
        if not self._hist or self._hist[-1][1] != u_cmd:
            self._hist.append((t_s, u_cmd))
        cut = t_s - self.delay_s
        while len(self._hist) > 1 and self._hist[1][0] <= cut + 1e-9:
            self._hist.pop(0)

    def arriving(self, t0_s: float, t1_s: float) -> list[tuple[float, float, tuple[float, float]]]:
        """``(start, end, command)`` pieces of ``[t0_s, t1_s)`` over which the command at the
        motors (the firmware's, ``delay_s`` earlier; 0 V before the first) is constant."""
        d = self.delay_s
        cmd = (0.0, 0.0)
        cuts: list[tuple[float, tuple[float, float]]] = []
        for ts, u in self._hist:
            ta = ts + d
            if ta <= t0_s + 1e-9:
                cmd = u
            elif ta < t1_s - 1e-9:
                cuts.append((ta, u))
        out = []
        start = t0_s
        for ta, u in cuts:
            out.append((start, ta, cmd))
            start, cmd = ta, u
        out.append((start, t1_s, cmd))
        return out

    def filter_step(self, u1: float, u2: float) -> tuple[float, float]:
        """One RK4 step of the filter: the mean voltages over the step (the state moves)."""
        o1, self.y[0] = lowpass_step(self.y[0], u1, self.a, self.m)
        o2, self.y[1] = lowpass_step(self.y[1], u2, self.a, self.m)
        return o1, o2


# ------------------------------------------------------------------ single plant
class Plant:
    """The nonlinear TRMS for one parameter set, stepped with fixed-step RK4.

    Parameters
    ----------
    params : TRMSParams
    variant : {6, 7}
        6: the paper's 6-state model; 7: the truth variant with the reaction-torque
        lead-lag state and Coulomb friction.

    Notes
    -----
    The state is passed in and returned; the object holds only parameters.
    """

    def __init__(self, params: TRMSParams | None = None, variant: int = 6) -> None:
        if variant not in VARIANTS:
            raise ConfigError(f"plant variant must be 6 or 7, got {variant!r}")
        self.params = params if params is not None else TRMSParams()
        self.variant = variant
        self.n_states = variant
        p = self.params
        # Precomputed coefficients (plain floats) for the hot path.
        self._c = (
            p.a1,
            p.b1,
            p.a2,
            p.b2,
            1.0 / p.I1,
            1.0 / p.I2,
            p.Mg,
            0.5 * p.c_cf,
            p.B1_theta,
            p.B1_phi,
            p.kgy,
            p.T10 / p.T11,
            p.k1 / p.T11,
            p.T20 / p.T21,
            p.k2 / p.T21,
            p.kc * p.reaction_gain,
            p.kc * (1.0 - p.reaction_gain),
            1.0 / p.Tp,
            p.B2_theta,
            p.B2_phi,
            1.0 / p.coulomb_width_rad_s,
        )

    def x0(self) -> list[float]:
        """The rest state (all zeros)."""
        return [0.0] * self.n_states

    def rotor_speeds_rad_s(self, x: Sequence[float]) -> tuple[float, float]:
        """Main and tail rotor speeds [rad/s] from the rotor states."""
        return (x[4] * self.params.omega1_per_tau, x[5] * self.params.omega2_per_tau)

    def deriv(
        self,
        x: Sequence[float],
        u: Sequence[float],
        dist_torque: Sequence[float] = (0.0, 0.0),
    ) -> list[float]:
        """State derivative ``f(x, u)``; ``dist_torque`` adds (pitch, yaw) torques [N·m]."""
        (a1, b1, a2, b2, iI1, iI2, Mg, hc, B1t, B1p, kgy, r1, g1, r2, g2, kr, kz, iTp, B2t,
         B2p, iw) = self._c  # fmt: skip
        th, thd, _ph, phd, t1, t2 = x[0], x[1], x[2], x[3], x[4], x[5]
        m1 = a1 * t1 * abs(t1) + b1 * t1
        m2 = a2 * t2 * abs(t2) + b2 * t2
        mp = m1 - Mg * math.sin(th) + hc * math.sin(2.0 * th) * phd * phd - B1t * thd
        mp -= kgy * math.cos(th) * phd * m1
        my = m2 - B1p * phd
        if self.variant == 6:
            my -= kr * m1
            out = [thd, (mp + dist_torque[0]) * iI1, phd, (my + dist_torque[1]) * iI2,
                   -r1 * t1 + g1 * u[0], -r2 * t2 + g2 * u[1]]  # fmt: skip
            return out
        z = x[6]
        my -= kr * m1 + kz * z
        mp -= B2t * coulomb_tanh(thd * iw)
        my -= B2p * coulomb_tanh(phd * iw)
        return [thd, (mp + dist_torque[0]) * iI1, phd, (my + dist_torque[1]) * iI2,
                -r1 * t1 + g1 * u[0], -r2 * t2 + g2 * u[1], (m1 - z) * iTp]  # fmt: skip

    def step(
        self,
        x: Sequence[float],
        u: Sequence[float],
        dt_s: float,
        substeps: int = 1,
        dist_torque: Sequence[float] = (0.0, 0.0),
    ) -> list[float]:
        """Advance ``x`` by ``dt_s`` with ``u`` held, using ``substeps`` RK4 steps.

        Parameters
        ----------
        x : sequence of float
            State (length :attr:`n_states`).
        u : (u1, u2)
            Motor voltages [V], held over the interval (sample-and-hold).
        dt_s : float
            Interval [s].
        substeps : int
            Number of RK4 steps of ``dt_s / substeps`` each.
        dist_torque : (pitch, yaw)
            Input-torque disturbance [N·m], held over the interval.

        Returns
        -------
        list of float
            The state at the end of the interval.
        """
        if self.variant == 6:
            return self._step6(x, u[0], u[1], dt_s, substeps, dist_torque[0], dist_torque[1])
        return self._step7(x, u[0], u[1], dt_s, substeps, dist_torque[0], dist_torque[1])

    def _step7(
        self,
        x: Sequence[float],
        u1: float,
        u2: float,
        dt_s: float,
        substeps: int,
        dp: float,
        dy: float,
    ) -> list[float]:
        """RK4 for variant 7 (:func:`rk4_step7`)."""
        return list(rk4_step7(self._c, x[0], x[1], x[2], x[3], x[4], x[5], x[6], u1, u2,
                              dt_s, substeps, dp, dy))  # fmt: skip

    def _step6(
        self,
        x: Sequence[float],
        u1: float,
        u2: float,
        dt_s: float,
        substeps: int,
        dp: float,
        dy: float,
    ) -> list[float]:
        """RK4 for variant 6 (:func:`rk4_step6`)."""
        return list(rk4_step6(self._c, x[0], x[1], x[2], x[3], x[4], x[5], u1, u2, dt_s,
                              substeps, dp, dy))  # fmt: skip


# ------------------------------------------------------------------ batched plant
_BATCH_FIELDS = (
    "a1", "b1", "a2", "b2", "I1", "I2", "Mg", "c_cf", "B1_theta", "B1_phi", "kgy",
    "T10", "T11", "T20", "T21", "k1", "k2", "kc", "T0", "Tp", "B2_theta", "B2_phi",
    "coulomb_width_rad_s",
)  # fmt: skip


class BatchPlant:
    """N parameter sets of the TRMS stepped at once with numpy (arrays of shape (N, n)).

    Parameters
    ----------
    params : sequence of TRMSParams
        One parameter set per row.
    variant : {6, 7}

    Notes
    -----
    Uses the same equations as :class:`Plant`; ``BatchPlant([p]).step`` equals
    ``Plant(p).step`` to rounding (tested).
    """

    def __init__(self, params: Sequence[TRMSParams], variant: int = 6) -> None:
        if variant not in VARIANTS:
            raise ConfigError(f"plant variant must be 6 or 7, got {variant!r}")
        if len(params) == 0:
            raise ConfigError("BatchPlant needs at least one parameter set")
        self.params = tuple(params)
        self.variant = variant
        self.n_states = variant
        self.n = len(params)
        col = {name: np.array([getattr(p, name) for p in params]) for name in _BATCH_FIELDS}
        self._a1, self._b1 = col["a1"], col["b1"]
        self._a2, self._b2 = col["a2"], col["b2"]
        self._iI1, self._iI2 = 1.0 / col["I1"], 1.0 / col["I2"]
        self._Mg, self._hc = col["Mg"], 0.5 * col["c_cf"]
        self._B1t, self._B1p, self._kgy = col["B1_theta"], col["B1_phi"], col["kgy"]
        self._r1, self._g1 = col["T10"] / col["T11"], col["k1"] / col["T11"]
        self._r2, self._g2 = col["T20"] / col["T21"], col["k2"] / col["T21"]
        rg = col["T0"] / col["Tp"]
        self._kr, self._kz = col["kc"] * rg, col["kc"] * (1.0 - rg)
        self._iTp = 1.0 / col["Tp"]
        self._B2t, self._B2p = col["B2_theta"], col["B2_phi"]
        self._iw = 1.0 / col["coulomb_width_rad_s"]

    def deriv(
        self,
        X: NDArray[np.float64],
        U: NDArray[np.float64],
        dist_torque: NDArray[np.float64] | None = None,
    ) -> NDArray[np.float64]:
        """State derivatives for state rows ``X`` (n, N) and inputs ``U`` (2, N), transposed
        layout (one row per state) for contiguous vector operations."""
        th, thd, phd, t1, t2 = X[0], X[1], X[3], X[4], X[5]
        m1 = self._a1 * t1 * np.abs(t1) + self._b1 * t1
        m2 = self._a2 * t2 * np.abs(t2) + self._b2 * t2
        sn = np.sin(th)
        cs = np.cos(th)
        mp = (m1 - self._Mg * sn + (2.0 * self._hc) * sn * cs * phd * phd
              - self._B1t * thd - self._kgy * cs * phd * m1)  # fmt: skip
        my = m2 - self._B1p * phd - self._kr * m1
        out = np.empty_like(X)
        if self.variant == 7:
            my -= self._kz * X[6] + self._B2p * np.tanh(phd * self._iw)
            mp -= self._B2t * np.tanh(thd * self._iw)
            out[6] = (m1 - X[6]) * self._iTp
        if dist_torque is not None:
            mp = mp + dist_torque[0]
            my = my + dist_torque[1]
        out[0] = thd
        out[1] = mp * self._iI1
        out[2] = phd
        out[3] = my * self._iI2
        out[4] = self._g1 * U[0] - self._r1 * t1
        out[5] = self._g2 * U[1] - self._r2 * t2
        return out

    def step(
        self,
        X: NDArray[np.float64],
        U: NDArray[np.float64],
        dt_s: float,
        substeps: int = 1,
        dist_torque: NDArray[np.float64] | None = None,
    ) -> NDArray[np.float64]:
        """Advance states ``X`` (N, n) by ``dt_s`` with inputs ``U`` (N, 2) held.

        ``dist_torque`` is None or an (N, 2) array of (pitch, yaw) torques [N·m].
        Returns a new (N, n) array.
        """
        X = np.asarray(X, dtype=float)
        U = np.asarray(U, dtype=float)
        if X.shape != (self.n, self.n_states) or U.shape != (self.n, 2):
            raise ValueError(
                f"BatchPlant.step: expected X {(self.n, self.n_states)} and U {(self.n, 2)}, "
                f"got {X.shape} and {U.shape}"
            )
        xt = np.ascontiguousarray(X.T)
        ut = np.ascontiguousarray(U.T)
        dt = None if dist_torque is None else np.ascontiguousarray(np.asarray(dist_torque).T)
        h = dt_s / substeps
        f = self.deriv
        for _ in range(substeps):
            k1 = f(xt, ut, dt)
            k2 = f(xt + (0.5 * h) * k1, ut, dt)
            k3 = f(xt + (0.5 * h) * k2, ut, dt)
            k4 = f(xt + h * k3, ut, dt)
            k2 += k3
            k2 *= 2.0
            k1 += k2
            k1 += k4
            k1 *= h / 6.0
            xt = xt + k1
        return np.ascontiguousarray(xt.T)


# ------------------------------------------------------------------ trim, Jacobian
@dataclass(frozen=True)
class Trim:
    """An equilibrium: state ``x0`` (zero rates) and input ``u0`` [V]."""

    x0: NDArray[np.float64]
    u0: NDArray[np.float64]


@dataclass(frozen=True)
class Linearization:
    """Linear model ``dx = A dx + B du``, ``dy = C dx + D du`` about ``(x0, u0)``."""

    A: NDArray[np.float64]
    B: NDArray[np.float64]
    C: NDArray[np.float64]
    D: NDArray[np.float64]
    x0: NDArray[np.float64]
    u0: NDArray[np.float64]
    variant: int

    def as_json(self) -> dict[str, list[Any]]:
        """JSON-ready dict with exactly the keys A, B, C, D, x0, u0."""
        return {k: getattr(self, k).tolist() for k in ("A", "B", "C", "D", "x0", "u0")}


def trim(params: TRMSParams, theta0: float, phi0: float = 0.0, variant: int = 6) -> Trim:
    """Equilibrium of the TRMS at pitch ``theta0`` and yaw ``phi0`` with zero rates.

    The main rotor holds gravity, ``M1 = Mg*sin(theta0)``; the tail rotor balances the
    reaction torque at steady state (``(T0/Tp)*kc*M1`` for variant 6, ``kc*M1`` for
    variant 7, whose lead-lag has unit DC gain).
    """
    if variant not in VARIANTS:
        raise ConfigError(f"plant variant must be 6 or 7, got {variant!r}")
    if not (math.isfinite(theta0) and math.isfinite(phi0)):
        raise ConfigError(f"operating point must be finite, got ({theta0!r}, {phi0!r})")
    if abs(theta0) >= math.pi / 2:
        raise ConfigError(f"operating point theta0={theta0!r} rad is outside (-pi/2, pi/2)")
    p = params
    m1 = p.Mg * math.sin(theta0)
    tau1 = inverse_thrust(p.a1, p.b1, m1)
    reaction = p.kc * (p.reaction_gain if variant == 6 else 1.0) * m1
    tau2 = inverse_thrust(p.a2, p.b2, reaction)
    u0 = np.array([p.T10 * tau1 / p.k1, p.T20 * tau2 / p.k2])
    x0 = [theta0, 0.0, phi0, 0.0, tau1, tau2] + ([m1] if variant == 7 else [])
    return Trim(x0=np.array(x0), u0=u0)


def jacobians(
    params: TRMSParams, x: Sequence[float], u: Sequence[float], variant: int = 6
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Analytic Jacobians ``(df/dx, df/du)`` of :meth:`Plant.deriv` at ``(x, u)``.

    Variant 7 includes the derivative of the regularised Coulomb friction
    ``B2*tanh(rate/width)``, which near zero rate acts as a large viscous damping.
    """
    p = params
    n = variant
    th, thd, phd, t1, t2 = x[0], x[1], x[3], x[4], x[5]
    m1 = thrust_moment(p.a1, p.b1, t1)
    dm1 = 2.0 * p.a1 * abs(t1) + p.b1
    dm2 = 2.0 * p.a2 * abs(t2) + p.b2
    s, c = math.sin(th), math.cos(th)
    A = np.zeros((n, n))
    A[0, 1] = 1.0
    A[1, 0] = (-p.Mg * c + p.c_cf * math.cos(2 * th) * phd**2 + p.kgy * s * phd * m1) / p.I1
    A[1, 1] = -p.B1_theta / p.I1
    A[1, 3] = (p.c_cf * math.sin(2 * th) * phd - p.kgy * c * m1) / p.I1
    A[1, 4] = (1.0 - p.kgy * c * phd) * dm1 / p.I1
    A[2, 3] = 1.0
    A[3, 3] = -p.B1_phi / p.I2
    A[3, 5] = dm2 / p.I2
    A[4, 4] = -p.T10 / p.T11
    A[5, 5] = -p.T20 / p.T21
    A[3, 4] = -p.kc * p.reaction_gain * dm1 / p.I2
    if variant == 7:
        A[3, 6] = -p.kc * (1.0 - p.reaction_gain) / p.I2
        A[6, 4] = dm1 / p.Tp
        A[6, 6] = -1.0 / p.Tp
        iw = 1.0 / p.coulomb_width_rad_s
        A[1, 1] -= p.B2_theta * iw / math.cosh(thd * iw) ** 2 / p.I1
        A[3, 3] -= p.B2_phi * iw / math.cosh(phd * iw) ** 2 / p.I2
    B = np.zeros((n, 2))
    B[4, 0] = p.k1 / p.T11
    B[5, 1] = p.k2 / p.T21
    return A, B


def linearize(
    params: TRMSParams | None = None,
    theta0: float = 0.0,
    phi0: float = 0.0,
    variant: int = 6,
) -> Linearization:
    """Trim at ``(theta0, phi0)`` and linearize with the analytic Jacobian.

    Returns
    -------
    Linearization
        ``A`` (n, n), ``B`` (n, 2), ``C`` (2, n) picking theta and phi, ``D`` (2, 2) zero,
        and the trim point ``x0``, ``u0``.
    """
    params = params if params is not None else TRMSParams()
    tr = trim(params, theta0, phi0, variant)
    A, B = jacobians(params, tr.x0.tolist(), tr.u0.tolist(), variant)
    C = np.zeros((2, variant))
    C[0, 0] = 1.0
    C[1, 2] = 1.0
    return Linearization(A=A, B=B, C=C, D=np.zeros((2, 2)), x0=tr.x0, u0=tr.u0, variant=variant)
