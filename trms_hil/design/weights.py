"""Weighting functions of the 2-DOF H∞ model-matching design (the paper's Eqs. 29-38).

Every weight is a frozen dataclass with documented parameters and a ``to_ss()`` returning a
:class:`~trms_hil.design.lti.StateSpace`; a :class:`WeightSet` holds one per axis (pitch,
yaw) and the configurable disturbance model Gd. Validation raises ConfigError with the
offending field named.
"""

from __future__ import annotations

import functools
import math
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from trms_hil.core.errors import ConfigError
from trms_hil.design.lti import StateSpace

__all__ = [
    "ControlWeight",
    "DisturbanceModel",
    "NoiseWeight",
    "PerformanceWeight",
    "ReferenceModel",
    "WeightSet",
    "diag_ss",
]


def _pos(name: str, value: float, *, allow_zero: bool = False) -> None:
    if not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ConfigError(f"weight field '{name}': not a finite number ({value!r})")
    if value < 0 or (value == 0 and not allow_zero):
        raise ConfigError(
            f"weight field '{name}': must be {'>= 0' if allow_zero else '> 0'} (got {value})"
        )


@dataclass(frozen=True)
class PerformanceWeight:
    """Tracking-error weight ``Wp(s) = ((s/Ms^(1/k) + wb) / (s + wb·A^(1/k)))^k``.

    Parameters
    ----------
    Ms : float
        High-frequency gain bound is 1/Ms: the peak of the weighted error allowed above
        the bandwidth (typ. 1.5-2).
    wb_rad_s : float
        Desired closed-loop bandwidth (rad/s).
    A : float
        Allowed steady-state error (Wp(0) = 1/A; typ. 1e-3 .. 1e-2).
    order : int
        k >= 1; higher orders give a steeper slope around ``wb``.
    """

    Ms: float = 2.0
    wb_rad_s: float = 1.0
    A: float = 1e-3
    order: int = 1

    def __post_init__(self) -> None:
        _pos("Ms", self.Ms)
        _pos("wb_rad_s", self.wb_rad_s)
        _pos("A", self.A)
        if not isinstance(self.order, int) or not 1 <= self.order <= 4:
            raise ConfigError(f"weight field 'order': must be an integer 1..4 (got {self.order!r})")
        if self.A * self.Ms >= 1.0:
            raise ConfigError("weight fields 'A', 'Ms': need A·Ms < 1 (a low-pass weight)")

    def to_ss(self) -> StateSpace:
        k = self.order
        ms, a = self.Ms ** (1.0 / k), self.A ** (1.0 / k)
        # one section: (s/ms + wb)/(s + wb a) = 1/ms + (wb - wb a/ms)/(s + wb a)
        p = self.wb_rad_s * a
        sec = StateSpace(
            np.array([[-p]]), np.array([[1.0]]), np.array([[self.wb_rad_s - p / ms]]),
            np.array([[1.0 / ms]]),
        )  # fmt: skip
        out = sec
        for _ in range(k - 1):
            out = out.series(sec)
        return out

    def dc_gain(self) -> float:
        return 1.0 / self.A


@dataclass(frozen=True)
class _BiproperWeight:
    """``W(s) = ((hf^(1/k)·s + lf^(1/k)·wc) / (s + wc))^k``: ``lf`` at DC, ``hf`` above
    ``wc`` (k = ``order`` sections at the same corner: a steeper transition, e.g. a control
    weight rising with slope +2 above crossover); the constant ``hf`` when ``wc_rad_s = 0``
    or ``lf == hf``. Shared by Wu and Wn."""

    hf: float
    lf: float
    wc_rad_s: float
    order: int = 1

    def __post_init__(self) -> None:
        _pos("hf", self.hf)
        _pos("lf", self.lf, allow_zero=True)
        _pos("wc_rad_s", self.wc_rad_s, allow_zero=True)
        if not isinstance(self.order, int) or not 1 <= self.order <= 3:
            raise ConfigError(f"weight field 'order': must be an integer 1..3 (got {self.order!r})")

    def to_ss(self) -> StateSpace:
        if self.wc_rad_s == 0.0 or self.lf == self.hf:
            return StateSpace.gain([[self.hf]])
        wc = self.wc_rad_s
        k = self.order
        h, lo = self.hf ** (1.0 / k), self.lf ** (1.0 / k)
        sec = StateSpace(
            np.array([[-wc]]), np.array([[1.0]]), np.array([[(lo - h) * wc]]), np.array([[h]]),
        )  # fmt: skip
        out = sec
        for _ in range(k - 1):
            out = out.series(sec)
        return out


@dataclass(frozen=True)
class ControlWeight(_BiproperWeight):
    """Control-effort weight, bi-proper: constant, high-pass (``hf > lf``) or low-pass
    (``hf < lf``; the shipped MOI's Wu is nearly flat with lf slightly above hf).

    ``Wu(s) = (hf·s + lf·wc) / (s + wc)``: ``lf`` at DC, ``hf`` above ``wc``. With
    ``wc_rad_s = 0`` (or ``lf == hf``) the weight is the constant ``hf``.

    Parameters
    ----------
    hf : float
        High-frequency gain (> 0: keeps D12 full rank).
    lf : float
        Low-frequency gain (>= 0).
    wc_rad_s : float
        Corner frequency (rad/s); 0 for a constant weight.
    order : int
        Sections at the corner (1..3): ``Wu = lf·((s/w1 + 1)/(s/wc + 1))^k`` with
        ``w1 = wc·(lf/hf)^(1/k)``.
    """

    hf: float = 0.1
    lf: float = 0.1
    wc_rad_s: float = 0.0
    order: int = 1


@dataclass(frozen=True)
class NoiseWeight(_BiproperWeight):
    """Sensor-noise shaping filter ``Wn(s) = (hf·s + lf·wc) / (s + wc)`` (high-pass).

    A constant Wn caps γ at Wp(0)·Wn(0) (integral action passes DC noise fully), so the
    DC gain ``lf`` must stay below the performance weight's A for γ < 1.

    Parameters
    ----------
    hf : float
        High-frequency noise level (rad; > 0 keeps D21 full rank).
    lf : float
        DC noise level (rad).
    wc_rad_s : float
        Corner frequency (rad/s).
    order : int
        Sections at the corner (1..3).
    """

    hf: float = 0.01
    lf: float = 1e-5
    wc_rad_s: float = 10.0
    order: int = 1


@dataclass(frozen=True)
class ReferenceModel:
    """Desired closed-loop response M of one axis, unit DC gain.

    ``shape = "standard"``: ``order = 1``: ``1/(T s + 1)``; ``order = 2``:
    ``wn²/(s² + 2ζ wn s + wn²)`` with ``wn = 1/T``. A critically damped second order
    (ζ = 1) settles (2 %) in about 5.8 T.

    ``shape = "bessel"``: the Bessel (maximally flat group delay) low-pass of ``order``
    1..6 with group delay ``T_s`` at DC, ``M(s) = θ_n(0)/θ_n(T s)`` (reverse Bessel
    polynomial θ_n), realized as a chain whose states are y, y', …, y^(n-1): the smoothest
    fast step (overshoot below 1 %, no ringing), and with n above the plant's relative
    degree (3) its derivatives feed an exact model-inverse feedforward (``two_dof =
    "feedforward"``). Order 5, T = 0.78 s settles (2 %) in 1.33 s with a 2.5 V peak on the
    nominal pitch (0.2 rad step), T = 0.88 s in 1.51 s on yaw (0.4 rad). Its step overshoots
    by 0.77 % (order 5): on the 0.2 rad pitch step one encoder count, half of the 2 % budget.

    ``shape = "binomial"``: ``M(s) = 1/(T s + 1)^order`` (all poles at -1/T), the same
    chain realization (it feeds the feedforward likewise, order >= 3): the Erlang step,
    monotone, no overshoot; order 5 settles (2 %) in 10.5 T. Slower than the Bessel for
    the same peak voltage, so the shipped MOI uses it on yaw only (T = 0.17 s: 1.8 s).

    Parameters
    ----------
    T_s : float
        Time constant / group delay (s).
    order : int
        1 or 2 (standard), 1..6 (bessel, binomial).
    zeta : float
        Damping ratio of the standard second-order model.
    shape : str
        ``"standard"``, ``"bessel"`` or ``"binomial"``.
    """

    T_s: float = 0.4
    order: int = 2
    zeta: float = 1.0
    shape: str = "standard"

    def __post_init__(self) -> None:
        _pos("T_s", self.T_s)
        _pos("zeta", self.zeta)
        if self.shape not in ("standard", "bessel", "binomial"):
            raise ConfigError(
                f"weight field 'shape': 'standard', 'bessel' or 'binomial' (got {self.shape!r})"
            )
        top = 2 if self.shape == "standard" else 6
        if not isinstance(self.order, int) or not 1 <= self.order <= top:
            raise ConfigError(
                f"weight field 'order': reference model order must be 1..{top} for shape "
                f"{self.shape!r} (got {self.order!r})"
            )

    def denominator(self) -> np.ndarray:
        """Monic denominator (highest power first); the numerator is its last coefficient."""
        if self.shape == "bessel":
            b = np.array(_bessel_delay_prototype(self.order))
            d = b * self.T_s ** np.arange(self.order, -1, -1)
            return np.asarray(d / d[0])
        if self.shape == "binomial":  # (s + 1/T)^n
            return np.asarray(np.poly(np.full(self.order, -1.0 / self.T_s)), dtype=float)
        if self.order == 1:
            return np.array([1.0, 1.0 / self.T_s])
        wn = 1.0 / self.T_s
        return np.array([1.0, 2.0 * self.zeta * wn, wn * wn])

    def to_ss(self) -> StateSpace:
        if self.shape in ("bessel", "binomial"):
            d = self.denominator()
            n = self.order
            A = np.zeros((n, n))
            A[:-1, 1:] = np.eye(n - 1)
            A[-1] = -d[::-1][:-1]
            B = np.zeros((n, 1))
            B[-1, 0] = d[-1]
            C = np.zeros((1, n))
            C[0, 0] = 1.0
            return StateSpace(A, B, C, np.zeros((1, 1)))
        if self.order == 1:
            a = 1.0 / self.T_s
            return StateSpace(np.array([[-a]]), np.array([[a]]), np.array([[1.0]]),
                              np.array([[0.0]]))  # fmt: skip
        wn = 1.0 / self.T_s
        return StateSpace(
            np.array([[0.0, 1.0], [-wn * wn, -2.0 * self.zeta * wn]]),
            np.array([[0.0], [wn * wn]]),
            np.array([[1.0, 0.0]]),
            np.array([[0.0]]),
        )


@dataclass(frozen=True)
class DisturbanceModel:
    """How the exogenous disturbance d enters the plant.

    ``input``: y = G(u + g·d) (input disturbance: weighs S·G, and keeps the plant's
    integrators excited, as the rank condition of the problem requires);
    ``output``: y = G u + g_out·d (weighs the sensitivity S directly; alone it leaves the
    plant's integrators unexcited and violates that rank condition);
    ``both``: y = G(u + g·d) + g_out·d, both effects.

    Parameters
    ----------
    kind : str
        ``"input"``, ``"output"`` or ``"both"``.
    gain : tuple of float
        Per-axis input-disturbance gain g (pitch, yaw).
    output_gain : tuple of float
        Per-axis output-disturbance gain g_out (``output`` and ``both``).
    """

    kind: str = "input"
    gain: tuple[float, float] = (1.0, 1.0)
    output_gain: tuple[float, float] = (1.0, 1.0)

    def __post_init__(self) -> None:
        if self.kind not in ("input", "output", "both"):
            raise ConfigError(
                f"weight field 'Gd.kind': must be 'input', 'output' or 'both' (got {self.kind!r})"
            )
        for name in ("gain", "output_gain"):
            v = getattr(self, name)
            if len(v) != 2:
                raise ConfigError(f"weight field 'Gd.{name}': needs two values (pitch, yaw)")
            for g in v:
                _pos(f"Gd.{name}", float(g), allow_zero=True)
            object.__setattr__(self, name, (float(v[0]), float(v[1])))


def diag_ss(parts: list[StateSpace]) -> StateSpace:
    """Block-diagonal combination of SISO (or MIMO) systems (one allocation per matrix;
    the same system as chaining :meth:`StateSpace.append`)."""
    n = sum(p.nstates for p in parts)
    m = sum(p.ninputs for p in parts)
    q = sum(p.noutputs for p in parts)
    A, B = np.zeros((n, n)), np.zeros((n, m))
    C, D = np.zeros((q, n)), np.zeros((q, m))
    i = j = k = 0
    for p in parts:
        a, b, c = p.nstates, p.ninputs, p.noutputs
        A[i : i + a, i : i + a] = p.A
        B[i : i + a, j : j + b] = p.B
        C[k : k + c, i : i + a] = p.C
        D[k : k + c, j : j + b] = p.D
        i, j, k = i + a, j + b, k + c
    return StateSpace(A, B, C, D, parts[0].dt)


def _rate_noise_weights(v: Any) -> tuple[NoiseWeight, NoiseWeight]:
    """``weights.Wn_rate``: per axis (pitch, yaw) a number, the constant rate-noise level
    [rad/s per unit of noise] (> 0), or a NoiseWeight table (``hf``, ``lf`` [rad/s],
    ``wc_rad_s``, ``order``); one value or table for both axes, or a list of two."""
    where = "weights.Wn_rate"
    items = v if isinstance(v, (list, tuple)) else [v, v]
    if len(items) != 2:
        raise ConfigError(f"{where}: needs one value per axis (pitch, yaw), got {len(items)}")
    out = []
    for axis, x in zip(("pitch", "yaw"), items):
        if isinstance(x, dict):
            try:
                out.append(NoiseWeight(**x))
            except TypeError as exc:
                raise ConfigError(f"{where} ({axis}): {exc}") from None
            except ConfigError as exc:
                raise ConfigError(f"{where} ({axis}): {exc}") from None
            continue
        if isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x) or x <= 0:
            raise ConfigError(
                f"{where} ({axis}): must be a finite number > 0 [rad/s] or a noise-weight "
                f"table (got {x!r})"
            )
        out.append(NoiseWeight(hf=float(x), lf=float(x), wc_rad_s=0.0))
    return (out[0], out[1])


@dataclass(frozen=True)
class WeightSet:
    """One weight of each kind per axis (index 0 pitch, 1 yaw) and the disturbance model.

    ``Wn_rate``: the noise weights of the two measured rates [rad/s] (pitch, yaw); set, the
    design measures ``[θ, φ, θ̇, φ̇]`` (rate feedback, a 6-input controller
    ``e = [r; y; θ̇, φ̇]``); None (default): angles only.
    """

    Wp: tuple[PerformanceWeight, PerformanceWeight] = (PerformanceWeight(), PerformanceWeight())
    Wu: tuple[ControlWeight, ControlWeight] = (ControlWeight(), ControlWeight())
    Wn: tuple[NoiseWeight, NoiseWeight] = (NoiseWeight(), NoiseWeight())
    M: tuple[ReferenceModel, ReferenceModel] = (ReferenceModel(), ReferenceModel())
    Gd: DisturbanceModel = field(default_factory=DisturbanceModel)
    Wn_rate: tuple[NoiseWeight, NoiseWeight] | None = None

    @property
    def rate_feedback(self) -> bool:
        """The design measures the rates too (``Wn_rate`` set)."""
        return self.Wn_rate is not None

    def ss(self, names: tuple[str, ...] = ("Wp", "Wu", "Wn", "M")) -> dict[str, StateSpace]:
        """The diagonal 2x2 systems ``names`` (default Wp, Wu, Wn and M; ``Wn_rate`` only
        with rate feedback)."""
        return {k: diag_ss([w.to_ss() for w in getattr(self, k)]) for k in names}

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready description (goes into the artifact); ``Wn_rate`` only when set, so
        an angle-only set gives the same dictionary as before the rate option."""
        d = asdict(self)
        if self.Wn_rate is None:
            del d["Wn_rate"]
        return d

    @staticmethod
    def from_dict(d: dict[str, Any]) -> WeightSet:
        """Inverse of :meth:`as_dict` (also accepts a TOML table)."""
        try:

            def pair(key: str, cls: type) -> tuple[Any, Any]:
                v = d.get(key)
                if v is None:
                    return (cls(), cls())
                if isinstance(v, dict):
                    v = [v, v]
                if len(v) != 2:
                    raise ConfigError(f"weights.{key}: need one table per axis (pitch, yaw)")
                return (cls(**v[0]), cls(**v[1]))

            gd = d.get("Gd", {})
            return WeightSet(
                Wp=pair("Wp", PerformanceWeight),
                Wu=pair("Wu", ControlWeight),
                Wn=pair("Wn", NoiseWeight),
                M=pair("M", ReferenceModel),
                Gd=DisturbanceModel(
                    kind=gd.get("kind", "input"),
                    gain=tuple(gd.get("gain", (1.0, 1.0))),
                    output_gain=tuple(gd.get("output_gain", (1.0, 1.0))),
                ),
                Wn_rate=None if d.get("Wn_rate") is None else _rate_noise_weights(d["Wn_rate"]),
            )
        except TypeError as exc:
            raise ConfigError(f"weights: {exc}") from None

    def gd_matrices(self) -> tuple[np.ndarray, np.ndarray]:
        """(input gain, output gain) diagonal matrices of the disturbance model."""
        gi = np.diag(self.Gd.gain) if self.Gd.kind in ("input", "both") else np.zeros((2, 2))
        go = (
            np.diag(self.Gd.output_gain) if self.Gd.kind in ("output", "both") else np.zeros((2, 2))
        )
        return gi, go


@functools.lru_cache(maxsize=8)
def _bessel_delay_prototype(order: int) -> tuple[float, ...]:
    """Denominator of the delay-normalized analog Bessel prototype of ``order`` (scipy's
    ``bessel(order, 1, analog=True, norm="delay")``), computed once per order: scipy
    finds its roots iteratively (~1.6 ms a call, a quarter of a candidate's synthesis)."""
    from scipy.signal import bessel

    return tuple(float(v) for v in bessel(order, 1.0, analog=True, norm="delay")[1])

