"""The simulated population (rig.simulated_subject.Population): the spread knob, twins at spread 0,
drawing around other subjects, and the traits' round trip through a table."""

from __future__ import annotations

import json
import math
from dataclasses import fields

import pytest

from tahsc.rig.demos import DemoStyle
from tahsc.rig.simulated_subject import DEFAULT_SPREAD, Population, SimulatedSubject, SubjectTraits


def _numbers(t: SubjectTraits) -> dict[str, float]:
    d = t.to_dict()
    out = {f"style.{k}": v for k, v in d.pop("style").items()}
    d.pop("index")
    return {**out, **d}


def _distance(a: SubjectTraits, b: SubjectTraits) -> dict[str, float]:
    na, nb = _numbers(a), _numbers(b)
    return {k: abs(na[k] - nb[k]) for k in na}


def test_spread_zero_makes_every_subject_subject_zeros_twin() -> None:
    s0 = SubjectTraits.draw(0)
    for i in range(1, 8):
        t = SubjectTraits.draw(i, population_seed=5, spread=0.0)
        assert t.index == i
        assert _numbers(t) == _numbers(s0)


def test_subject_zero_is_the_papers_user_whatever_the_spread() -> None:
    for spread in (0.0, 0.5, 1.0, 3.0):
        assert SubjectTraits.draw(0, population_seed=9, spread=spread) == SubjectTraits(0, DemoStyle())
        assert Population(9, spread).traits(0) == SubjectTraits(0, DemoStyle())


def test_default_spread_is_the_documented_population() -> None:
    assert DEFAULT_SPREAD == 1.0
    assert Population().spread == DEFAULT_SPREAD
    assert SubjectTraits.draw(4, 2) == SubjectTraits.draw(4, 2, DEFAULT_SPREAD)


def test_spread_scales_every_difference_monotonically() -> None:
    s0 = SubjectTraits.draw(0)
    for i in range(1, 6):
        prev = None
        for spread in (0.0, 0.25, 0.5, 1.0, 1.5):
            d = _distance(SubjectTraits.draw(i, 3, spread), s0)
            if prev is not None:
                for k in d:
                    assert d[k] >= prev[k] - 1e-12, (i, spread, k)
            prev = d
        assert sum(v > 0 for v in prev.values()) >= 8, prev  # the traits really differ


def test_additive_traits_scale_linearly_and_scale_traits_on_a_log_scale() -> None:
    full, half = SubjectTraits.draw(2, 1, 1.0), SubjectTraits.draw(2, 1, 0.5)
    assert half.style.side_mm == pytest.approx(0.5 * full.style.side_mm)
    assert half.style.height_mm == pytest.approx(0.5 * full.style.height_mm)
    assert half.k_u == pytest.approx(5.0 * math.sqrt(full.k_u / 5.0))
    assert half.style.duration_s == pytest.approx(6.5 * math.sqrt(full.style.duration_s / 6.5))


def test_drawing_around_a_subject_centres_the_differences_on_them() -> None:
    centre = SubjectTraits.draw(7, 11)
    assert SubjectTraits.draw(3, 0, 0.0, around=centre) == SubjectTraits.from_dict({**centre.to_dict(), "index": 3})
    assert SubjectTraits.draw(0, 0, 1.0, around=centre) == SubjectTraits.from_dict({**centre.to_dict(), "index": 0})
    # the same drawn difference, around another centre
    t, plain = SubjectTraits.draw(3, 0, 1.0, around=centre), SubjectTraits.draw(3, 0, 1.0)
    assert t.style.side_mm - centre.style.side_mm == pytest.approx(plain.style.side_mm)
    assert t.k_s / centre.k_s == pytest.approx(plain.k_s / 5.0)


def test_population_cycles_through_its_centres() -> None:
    a, b = SubjectTraits.draw(1, 20), SubjectTraits.draw(2, 20)
    pop = Population(seed=4, spread=0.0, around=(a, b))
    assert pop.traits(0) == SubjectTraits.draw(0)
    assert _numbers(pop.traits(1)) == _numbers(a) and _numbers(pop.traits(2)) == _numbers(b)
    assert _numbers(pop.traits(3)) == _numbers(a) and pop.traits(3).index == 3
    s = SimulatedSubject.from_index(2, population_seed=4, spread=0.0, around=(a, b))
    assert _numbers(s.traits) == _numbers(b)


@pytest.mark.parametrize("bad", [-0.1, float("nan"), float("inf"), "wide"])
def test_a_bad_spread_is_refused_saying_what_it_must_be(bad) -> None:
    with pytest.raises(ValueError, match="spread must be a number >= 0"):
        Population(0, bad)
    with pytest.raises(ValueError, match="spread must be a number >= 0"):
        SubjectTraits.draw(1, 0, bad)


def test_to_dict_from_dict_round_trips_every_field_through_json() -> None:
    for i in range(0, 6):
        t = SubjectTraits.draw(i, 13, 1.3)
        back = SubjectTraits.from_dict(json.loads(json.dumps(t.to_dict())))
        assert back == t
    names = {f.name for f in fields(SubjectTraits)}
    assert set(SubjectTraits.draw(1).to_dict()) == names
    assert set(SubjectTraits.draw(1).to_dict()["style"]) == {f.name for f in fields(DemoStyle)}


def test_from_dict_refuses_unknown_or_non_numeric_fields_naming_them() -> None:
    d = SubjectTraits.draw(2).to_dict()
    with pytest.raises(ValueError, match="unknown simulated subject trait.*vigor"):
        SubjectTraits.from_dict({**d, "vigor": 3.0})
    with pytest.raises(ValueError, match="unknown demonstration style field.*hieght_mm"):
        SubjectTraits.from_dict({**d, "style": {**d["style"], "hieght_mm": 3.0}})
    with pytest.raises(ValueError, match="'k_u' must be a finite number"):
        SubjectTraits.from_dict({**d, "k_u": "fast"})
