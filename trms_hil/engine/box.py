"""The parameter box: plants of a ±rel uncertainty box, its corners included.

One place for the plant sets of robustness work: the campaign (``trms-hil campaign``)
and the MOI search's evaluation plants both draw from a :class:`ParameterBox`.

- corners: every varied parameter at ``1 - rel`` or ``1 + rel``; all ``2**p`` of them
  when ``p`` is small (``corners("all")``, p <= :data:`MAX_ALL_CORNERS`), else a seeded
  sample of distinct corners that starts with the two named ones, "slow" (every parameter
  in the direction that makes the loop slower and weaker: more inertia, damping, gravity
  and coupling, less thrust and motor gain, slower motors) and "fast" (the opposite);
- interior plants: independent uniform factors in ``[1 - rel, 1 + rel]``, seeded.
"""

from __future__ import annotations

import dataclasses
import itertools
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from sim.model import TRMSParams
from trms_hil.core.errors import ConfigError

__all__ = ["MAX_ALL_CORNERS", "SLOW_DIRECTION", "BoxPlant", "ParameterBox"]

#: ``corners("all")`` enumerates at most 2**12 = 4096 corners
MAX_ALL_CORNERS = 12

#: +1: the factor 1 + rel makes the loop slower/weaker; -1: 1 - rel does
SLOW_DIRECTION: dict[str, int] = {
    "I1": +1, "I2": +1, "a1": -1, "b1": -1, "a2": -1, "b2": -1, "Mg": +1,
    "B1_theta": +1, "B2_theta": +1, "B1_phi": +1, "B2_phi": +1, "kgy": +1, "k1": -1,
    "k2": -1, "T11": +1, "T10": +1, "T21": +1, "T20": +1, "kc": +1, "T0": +1, "Tp": -1,
    "c_cf": +1,
}  # fmt: skip


@dataclass(frozen=True)
class BoxPlant:
    """One plant of a box.

    Attributes
    ----------
    kind : str
        ``"nominal"``, ``"corner"`` or ``"random"``.
    label : str
        ``"nominal"``, ``"corner:slow"``, ``"corner:fast"``, ``"corner:+-+..."`` (one sign
        per varied parameter, in :attr:`ParameterBox.names` order) or ``"random:7"``.
    factors : tuple of float
        The factor of each varied parameter.
    params : TRMSParams
    """

    kind: str
    label: str
    factors: tuple[float, ...]
    params: TRMSParams


@dataclass(frozen=True)
class ParameterBox:
    """The box ``center · [1 - relative, 1 + relative]`` over the parameters ``names``.

    Parameters
    ----------
    center : TRMSParams
        The box's centre (nominal by default, or a scenario's own plant).
    relative : float
        Half-width, 0 <= relative < 1 (0.1 = the paper's 10 %).
    names : tuple of str
        The varied parameters (default: every physical one, 22).
    """

    center: TRMSParams = field(default_factory=TRMSParams)
    relative: float = 0.1
    names: tuple[str, ...] = field(default_factory=TRMSParams.physical_fields)

    def __post_init__(self) -> None:
        if not (0.0 <= self.relative < 1.0):
            raise ConfigError(f"perturbation: must be in [0, 1), got {self.relative!r}")
        known = {f.name for f in dataclasses.fields(TRMSParams)}
        for n in self.names:
            if n not in known:
                raise ConfigError(f"box parameter {n!r} is not a TRMSParams field")
        if len(set(self.names)) != len(self.names) or not self.names:
            raise ConfigError("box parameters: a non-empty list without repetitions")

    @property
    def p(self) -> int:
        """Number of varied parameters."""
        return len(self.names)

    @property
    def n_corners(self) -> int:
        return 2**self.p

    def at(self, factors: Sequence[float] | NDArray[np.float64]) -> TRMSParams:
        """The plant with ``factors`` (one per varied parameter) applied to the centre."""
        c = self.center
        return c.replace(**{n: getattr(c, n) * float(k) for n, k in zip(self.names, factors)})

    def _plant(self, kind: str, label: str, factors: NDArray[np.float64]) -> BoxPlant:
        f = tuple(float(k) for k in factors)
        return BoxPlant(kind, label, f, self.at(f))

    def nominal(self) -> BoxPlant:
        return self._plant("nominal", "nominal", np.ones(self.p))

    def corner(self, signs: Sequence[int] | NDArray[np.int64] | NDArray[np.float64]) -> BoxPlant:
        """The corner with ``signs`` (+1/-1 per varied parameter)."""
        s = np.asarray(signs, dtype=float)
        label = "corner:" + "".join("+" if v > 0 else "-" for v in s)
        return self._plant("corner", label, 1.0 + self.relative * s)

    def named_corners(self) -> list[BoxPlant]:
        """The "slow" and "fast" corners (:data:`SLOW_DIRECTION`)."""
        s = np.array([SLOW_DIRECTION.get(n, +1) for n in self.names], dtype=float)
        return [
            dataclasses.replace(self.corner(s), label="corner:slow"),
            dataclasses.replace(self.corner(-s), label="corner:fast"),
        ]

    def corners(self, k: int | Literal["all"], seed: int = 0) -> list[BoxPlant]:
        """``k`` distinct corners, or all of them.

        ``"all"``: the ``2**p`` corners in binary order (p <= :data:`MAX_ALL_CORNERS`).
        A number: the slow and fast corners first, then distinct corners drawn with
        ``numpy.random.default_rng(seed)`` (all of them if ``k >= 2**p``).
        """
        if k == "all":
            if self.p > MAX_ALL_CORNERS:
                raise ConfigError(
                    f"--corners all: the box varies {self.p} parameters (2**{self.p} corners);"
                    f" give a number of corners or vary at most {MAX_ALL_CORNERS} parameters"
                )
            return [self.corner([1 if b else -1 for b in bits])
                    for bits in itertools.product((0, 1), repeat=self.p)]  # fmt: skip
        if isinstance(k, bool) or not isinstance(k, int) or k < 0:
            raise ConfigError(f"corners: a number >= 0 or 'all', got {k!r}")
        if self.p <= MAX_ALL_CORNERS and k >= self.n_corners:
            return self.corners("all")
        out = self.named_corners()[: min(k, 2)]
        seen = {c.label.split(":")[1] for c in out}
        seen |= {"".join("+" if v > 1 else "-" for v in c.factors) for c in out}
        rng = np.random.default_rng(seed)
        while len(out) < k:
            s = rng.integers(0, 2, size=self.p) * 2 - 1
            c = self.corner(s)
            key = c.label.split(":")[1]
            if key in seen:
                continue
            seen.add(key)
            out.append(c)
        return out

    def random(self, m: int, seed: int = 0) -> list[BoxPlant]:
        """``m`` interior plants, factors ``uniform(1 - rel, 1 + rel)`` from ``default_rng(seed)``."""
        if m < 0:
            raise ConfigError(f"plants: a number >= 0, got {m!r}")
        rng = np.random.default_rng(seed)
        f = rng.uniform(1.0 - self.relative, 1.0 + self.relative, size=(m, self.p))
        return [self._plant("random", f"random:{i}", f[i]) for i in range(m)]

    def sample(self, plants: int, corners: int | Literal["all"], seed: int = 0,
               nominal: bool = False) -> list[BoxPlant]:  # fmt: skip
        """The nominal plant (if asked), ``corners`` corners and ``plants`` interior plants."""
        head = [self.nominal()] if nominal else []
        return head + self.corners(corners, seed) + self.random(plants, seed + 1)
