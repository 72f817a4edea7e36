"""The parameter box: corners (all, or a seeded sample starting with slow and fast) and
interior plants, one machinery for campaigns and the MOI search."""

from __future__ import annotations

import numpy as np
import pytest

from sim.model import TRMSParams
from trms_hil.core.errors import ConfigError
from trms_hil.engine.box import SLOW_DIRECTION, ParameterBox


def test_all_corners_of_a_small_box():
    box = ParameterBox(relative=0.1, names=("k1", "k2", "I1"))
    cs = box.corners("all")
    assert len(cs) == 8 == box.n_corners
    assert len({c.label for c in cs}) == 8
    nominal = TRMSParams()
    for c in cs:
        for name, k in zip(box.names, c.factors):
            assert k in (pytest.approx(0.9), pytest.approx(1.1))
            assert getattr(c.params, name) == pytest.approx(getattr(nominal, name) * k)
        assert c.params.replace(k1=nominal.k1, k2=nominal.k2, I1=nominal.I1) == nominal
    assert box.corners(100) == cs  # asking for more than there are gives them all


def test_sampled_corners_start_with_slow_and_fast_and_are_distinct():
    box = ParameterBox(relative=0.1)  # 22 parameters: 4M corners
    assert box.p == len(TRMSParams.physical_fields()) == len(SLOW_DIRECTION)
    cs = box.corners(40, seed=3)
    assert [c.label for c in cs[:2]] == ["corner:slow", "corner:fast"]
    assert len({c.factors for c in cs}) == 40
    slow = dict(zip(box.names, cs[0].factors))
    assert slow["I1"] == pytest.approx(1.1) and slow["k1"] == pytest.approx(0.9)
    assert box.corners(40, seed=3) == cs and box.corners(40, seed=4) != cs
    with pytest.raises(ConfigError, match="--corners all"):
        box.corners("all")


def test_interior_plants_are_seeded_and_inside_the_box():
    box = ParameterBox(relative=0.05)
    a = box.random(50, seed=1)
    f = np.array([p.factors for p in a])
    assert np.all((f >= 0.95) & (f <= 1.05)) and f.std() > 0.02
    assert box.random(50, seed=1) == a
    s = box.sample(plants=3, corners=2, seed=7, nominal=True)
    assert [p.kind for p in s] == ["nominal", "corner", "corner", "random", "random", "random"]
    assert s[0].params == TRMSParams()


def test_box_centre_and_bad_names():
    centre = TRMSParams().replace(k1=1.3)
    assert ParameterBox(centre, 0.1, ("k1",)).corner([1]).params.k1 == pytest.approx(1.43)
    with pytest.raises(ConfigError, match="'kk'"):
        ParameterBox(names=("kk",))
    with pytest.raises(ConfigError, match="perturbation"):
        ParameterBox(relative=1.5)
