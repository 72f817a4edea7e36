"""Linear robust performance over the parameter box: the step responses of the runtime
loop (:mod:`trms_hil.design.margins`: NDI linearized + discrete controller + plant sampled
with the loop delay) for many plants at once.

This is the cheap screen of the box-performance requirement (every plant of the ±10 %
box settles within 2.0/2.5 s with ≤ 2 % overshoot): one batch of linear closed loops,
no saturation, no quantization, no Coulomb friction, no thrust nonlinearity. The
nonlinear campaign on the engine (:mod:`trms_hil.engine.campaign`) is the verdict.

- :class:`BoxSet`: the plants of a :class:`~trms_hil.engine.box.ParameterBox` (nominal,
  corners, interior; the same sets the campaign and the MOI search draw), sampled once
  (ZOH with the loop delay), reusable for every candidate;
- :func:`box_steps`: per plant the closed-loop spectral radius and, for a pitch and a yaw
  reference step, the settling time (first time after which the angle stays inside the
  ±band of the step), overshoot, peak applied voltage of the axis's motor and the peak
  deviation of the other axis.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from trms_hil.design.margins import _parts, close_batch, sample_batch

__all__ = ["BoxSet", "BoxSteps", "box_steps"]

FloatArray = NDArray[np.float64]
STEP_RAD = (0.2, 0.4)
AXES = ("pitch", "yaw")


@dataclass(frozen=True, eq=False)
class BoxSet:
    """Plants of the box, sampled once.

    Attributes
    ----------
    labels, kinds : tuple of str
        As :class:`trms_hil.engine.box.BoxPlant` (``nominal``, ``corner:slow``, ...).
    params : tuple of TRMSParams
    variant : int
        6 or 7 (7: the reaction-torque lead-lag; Coulomb friction is not linear).
    Ts, delay_s : float
        Loop period and loop delay [s].
    Ad, Bd : arrays
        The sampled plants ``(K, N, N)``, ``(K, N, 2)`` (:func:`margins.sample_batch`).
    """

    labels: tuple[str, ...]
    kinds: tuple[str, ...]
    params: tuple[Any, ...]
    variant: int
    Ts: float
    delay_s: float
    Ad: FloatArray = field(repr=False)
    Bd: FloatArray = field(repr=False)

    @staticmethod
    def from_plants(
        plants: Sequence[Any], variant: int = 6, Ts: float = 0.01, delay_s: float = 0.0
    ) -> BoxSet:
        """From :class:`~trms_hil.engine.box.BoxPlant` objects (or bare ``TRMSParams``)."""
        params = tuple(getattr(p, "params", p) for p in plants)
        labels = tuple(getattr(p, "label", f"plant:{i}") for i, p in enumerate(plants))
        kinds = tuple(getattr(p, "kind", "plant") for p in plants)
        Ad, Bd = sample_batch(params, variant, Ts, delay_s)
        return BoxSet(labels, kinds, params, variant, Ts, float(delay_s), Ad, Bd)

    @staticmethod
    def from_box(
        corners: int,
        interior: int,
        *,
        rel: float = 0.1,
        seed: int = 0,
        variant: int = 6,
        Ts: float = 0.01,
        delay_s: float = 0.0,
        center: Any = None,
        names: Sequence[str] | None = None,
    ) -> BoxSet:
        """The nominal plant, ``corners`` corners (slow and fast first) and ``interior``
        uniform plants of ``ParameterBox(center, rel, names)`` (``ParameterBox.sample``)."""
        from sim.model import TRMSParams
        from trms_hil.engine.box import ParameterBox

        kw: dict[str, Any] = {"center": center if center is not None else TRMSParams(),
                              "relative": rel}  # fmt: skip
        if names is not None:
            kw["names"] = tuple(names)
        box = ParameterBox(**kw)
        plants = box.sample(interior, corners, seed, nominal=True)
        return BoxSet.from_plants(plants, variant, Ts, delay_s)

    def __len__(self) -> int:
        return len(self.params)


@dataclass(frozen=True, eq=False)
class BoxSteps:
    """Linear step figures of one controller over a :class:`BoxSet`.

    Attributes
    ----------
    radius : (K,) array
        Closed-loop spectral radius (>= 1: unstable).
    settling_s : (K, 2) array
        Settling time of the pitch and the yaw step [s]; inf if unstable or still outside
        the band at the end of the response.
    overshoot_pct : (K, 2) array
    u_peak_v : (K, 2) array
        Peak applied voltage of the stepping axis's motor (u1 for pitch, u2 for yaw).
    coupling_rad : (K, 2) array
        Peak deviation of the other axis during each step.
    steps_rad : (float, float)
        Step sizes (pitch, yaw).
    """

    boxset: BoxSet
    radius: FloatArray
    settling_s: FloatArray
    overshoot_pct: FloatArray
    u_peak_v: FloatArray
    coupling_rad: FloatArray
    steps_rad: tuple[float, float]

    def meets(
        self, settling_s: Sequence[float] = (2.0, 2.5), overshoot_pct: Sequence[float] = (2.0, 2.0)
    ) -> NDArray[np.bool_]:
        """Per plant: stable and both steps within the settling and overshoot bounds."""
        ok = self.radius < 1.0
        for i in range(2):
            ok &= (self.settling_s[:, i] <= settling_s[i]) & (self.overshoot_pct[:, i] <= overshoot_pct[i])
        return np.asarray(ok)

    def violation(
        self, settling_s: Sequence[float] = (2.0, 2.5), overshoot_pct: Sequence[float] = (2.0, 2.0)
    ) -> FloatArray:
        """Per plant the worst ratio figure/bound over both steps (inf if unstable)."""
        r = np.maximum(self.settling_s / np.asarray(settling_s),
                       self.overshoot_pct / np.asarray(overshoot_pct)).max(axis=1)  # fmt: skip
        r[self.radius >= 1.0] = np.inf
        return np.asarray(r)

    def summary(
        self, settling_s: Sequence[float] = (2.0, 2.5), overshoot_pct: Sequence[float] = (2.0, 2.0)
    ) -> dict[str, Any]:
        """Fractions meeting the spec (all, corners, interior), unstable count, worst figures."""
        ok = self.meets(settling_s, overshoot_pct)
        kinds = np.asarray(self.boxset.kinds)
        out: dict[str, Any] = {
            "n_plants": int(len(ok)),
            "n_unstable": int(np.count_nonzero(self.radius >= 1.0)),
            "fraction_meeting_spec": float(ok.mean()) if len(ok) else math.nan,
            "worst_radius": float(np.max(self.radius)),
        }
        for kind in ("corner", "random"):
            sel = kinds == kind
            if sel.any():
                out[f"fraction_meeting_spec_{kind}"] = float(ok[sel].mean())
        for i, ax in enumerate(AXES):
            out[f"{ax}.settling_time_s"] = _j(float(np.max(self.settling_s[:, i])))
            out[f"{ax}.overshoot_pct"] = _j(float(np.max(self.overshoot_pct[:, i])))
            out[f"{ax}.u_peak_v"] = _j(float(np.max(self.u_peak_v[:, i])))
            out[f"{ax}.coupling_peak_rad"] = _j(float(np.max(self.coupling_rad[:, i])))
        return out


def _j(x: float) -> float | None:
    return x if math.isfinite(x) else None


def box_steps(
    artifact: Any,
    boxset: BoxSet,
    duration_s: float = 5.0,
    band: float = 0.02,
    steps_rad: tuple[float, float] = STEP_RAD,
) -> BoxSteps:
    """Step responses of the runtime loop on every plant of ``boxset`` (batched numpy).

    Parameters
    ----------
    artifact : ControllerArtifact
    boxset : BoxSet
        Sampled with the artifact's ``Ts``.
    duration_s : float
        Length of each response; a step still outside the band at its end has settling
        time inf.
    band : float
        Settling band, relative to the step (0.02: 2 %).
    steps_rad : (float, float)
        Pitch and yaw step sizes (linear loop: they scale ``u_peak_v`` and the coupling).
    """
    if abs(artifact.Ts - boxset.Ts) > 1e-12:
        raise ValueError(f"box set sampled at {boxset.Ts} s, artifact Ts {artifact.Ts} s")
    parts = _parts(artifact)
    A, Br, Cy, Cu, Dur = close_batch(parts, boxset.Ad, boxset.Bd, boxset.variant)
    K = A.shape[0]
    radius = np.max(np.abs(np.linalg.eigvals(A)), axis=1) if K else np.zeros(0)
    n = round(duration_s / boxset.Ts)
    ts = np.full((K, 2), np.inf)
    os_ = np.full((K, 2), np.inf)
    upk = np.full((K, 2), np.inf)
    cpl = np.full((K, 2), np.inf)
    stable = radius < 1.0
    At = np.ascontiguousarray(np.transpose(A[stable], (0, 2, 1)))
    Cut = np.ascontiguousarray(np.transpose(Cu[stable], (0, 2, 1)))
    for ax in (0, 1):
        amp = steps_rad[ax]
        b = Br[stable, :, ax] * amp
        x = np.zeros_like(b)
        y = np.empty((b.shape[0], n, 2))
        u = np.empty((b.shape[0], n))
        du = Dur[ax, ax] * amp
        for k in range(n):
            y[:, k] = x @ Cy.T
            u[:, k] = np.einsum("ki,ki->k", x, Cut[:, :, ax]) + du
            x = np.einsum("ki,kij->kj", x, At) + b
        z = y[:, :, ax] / amp
        outside = ~(np.abs(z - 1.0) < band)
        last = np.where(outside.any(axis=1), n - 1 - np.argmax(outside[:, ::-1], axis=1), -1)
        settle = np.where(last + 1 < n, (last + 1) * boxset.Ts, np.inf)
        ts[stable, ax] = settle
        os_[stable, ax] = np.maximum(0.0, (np.max(z, axis=1) - 1.0) * 100.0)
        upk[stable, ax] = np.max(np.abs(u), axis=1)
        cpl[stable, ax] = np.max(np.abs(y[:, :, 1 - ax]), axis=1)
    return BoxSteps(boxset, radius, ts, os_, upk, cpl, steps_rad)
