"""Cross-coupling of a run, and the effect of NDI on it (single runs on the harness).

:func:`coupling_peaks` measures how far one axis moves while the other steps;
:func:`compare_ndi_coupling` runs the same controller matrices with and without NDI
through the single-run harness (the service loop on the inproc link).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from sim.model import TRMSParams
from sim.scenario import Scenario
from trms_hil.control.artifact import ControllerArtifact
from trms_hil.engine.harness import run_harness

__all__ = ["CouplingPeaks", "NDIComparison", "compare_ndi_coupling", "coupling_peaks"]

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class CouplingPeaks:
    """Cross-coupling of a run [rad].

    Attributes
    ----------
    pitch_during_yaw_rad : float
        Largest |pitch - pitch at the step instant| while a yaw step is settling (until
        the next reference change of either axis), over all yaw steps.
    yaw_during_pitch_rad : float
        The same for yaw during pitch steps.
    pitch_per_step_rad, yaw_per_step_rad : tuple of float
        Per yaw step and per pitch step.
    """

    pitch_during_yaw_rad: float
    yaw_during_pitch_rad: float
    pitch_per_step_rad: tuple[float, ...]
    yaw_per_step_rad: tuple[float, ...]


def coupling_peaks(t_s: FloatArray, ref: FloatArray, y: FloatArray) -> CouplingPeaks:
    """Coupling peaks from time series (``ref``, ``y`` of shape (N, 2)).

    A step of one axis is an instant where its reference changes and the other's does not;
    the window runs to the next reference change of either axis or the end.
    """
    dr = np.abs(np.diff(ref, axis=0)) > 0
    change = np.flatnonzero(dr.any(axis=1)) + 1
    per: dict[int, list[float]] = {0: [], 1: []}  # axis that stepped -> peaks of the other axis
    bounds = [*change.tolist(), len(t_s)]
    for i, k in enumerate(change.tolist()):
        moved = dr[k - 1]
        if moved[0] == moved[1]:
            continue
        axis = 0 if moved[0] else 1
        other = 1 - axis
        end = bounds[i + 1]
        seg = y[k:end, other]
        if seg.size == 0:
            continue
        base = y[k - 1, other]
        per[axis].append(float(np.max(np.abs(seg - base))))
    yaw_during_pitch = tuple(per[0])
    pitch_during_yaw = tuple(per[1])
    return CouplingPeaks(
        pitch_during_yaw_rad=max(pitch_during_yaw, default=0.0),
        yaw_during_pitch_rad=max(yaw_during_pitch, default=0.0),
        pitch_per_step_rad=pitch_during_yaw,
        yaw_per_step_rad=yaw_during_pitch,
    )


@dataclass(frozen=True)
class NDIComparison:
    """Coupling of the same linear controller with and without NDI on the nonlinear plant."""

    with_ndi: CouplingPeaks
    without_ndi: CouplingPeaks
    diverged_with: bool
    diverged_without: bool


def compare_ndi_coupling(
    artifact: ControllerArtifact,
    scenario: Scenario,
    params: TRMSParams | None = None,
    variant: int | None = None,
    *,
    nominal: TRMSParams | None = None,
    u0: tuple[float, float] = (0.0, 0.0),
) -> NDIComparison:
    """Run the same controller matrices through NDI and through ``u = v + u0``.

    Parameters
    ----------
    artifact : ControllerArtifact
        The linear controller (its ``structure`` is overridden).
    scenario : Scenario
        Should have steps of one axis at a time (the default scenario does).
    params : TRMSParams, optional
        The plant (default: the scenario's own).
    variant : {6, 7}, optional
        Plant variant (default: the scenario's).
    nominal : TRMSParams, optional
        NDI model (default nominal).
    u0 : (float, float)
        Offset of the route without NDI (the trim at the origin is zero).
    """
    import dataclasses

    sc = scenario if variant is None else dataclasses.replace(scenario, plant_variant=variant)
    out = {}
    for structure in ("ndi", "linear"):
        art = artifact.replace(structure=structure, u0=u0)
        res = run_harness(art, sc, params, nominal=nominal)
        run = res.state == 2
        out[structure] = (coupling_peaks(res.t_s[run], res.ref[run], res.y_true[run]),
                          res.failsafe_reason != "NONE")  # fmt: skip
    return NDIComparison(
        with_ndi=out["ndi"][0],
        without_ndi=out["linear"][0],
        diverged_with=out["ndi"][1],
        diverged_without=out["linear"][1],
    )
