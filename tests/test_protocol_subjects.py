"""Simulated subjects (rig.simulated_subject): seeded personal traits, a practice effect that
depends on the episodes done only, and demonstrations every one of which the simulated user
completes without assistance."""

from __future__ import annotations

from dataclasses import fields

import numpy as np
import pytest

from tahsc.controller.episode import EpisodeConfig, run_episode
from tahsc.rig.demos import DemoStyle
from tahsc.rig.sim import SimConfig
from tahsc.rig.simulated_subject import SimulatedSubject, SubjectTraits


def test_subject_zero_is_the_papers_simulated_user() -> None:
    t = SubjectTraits.draw(0, population_seed=123)
    sim = SimConfig()
    assert (t.style, t.k_u, t.k_s, t.tremor_mm_s) == (DemoStyle(), sim.k_u, sim.k_s, 0.0)


def test_traits_are_seeded_by_index_and_population_and_differ_between_subjects() -> None:
    a, b = SubjectTraits.draw(3, 7), SubjectTraits.draw(3, 7)
    assert a == b
    others = [SubjectTraits.draw(i, 7) for i in range(1, 9)]
    assert len({(t.k_u, t.k_s, t.style.duration_s) for t in others}) == 8
    assert SubjectTraits.draw(3, 8) != a
    for t in others:  # inside the documented ranges
        assert 3.5 <= t.k_u <= 7.0 and 3.5 <= t.k_s <= 7.0
        assert 5.0 <= t.style.duration_s <= 8.5 and -10 <= t.style.height_mm <= 20
        assert 0.0 <= t.tremor_mm_s <= 15.0 and 0.05 <= t.practice_gain <= 0.20


def test_no_trait_names_a_condition_stage_or_outcome() -> None:
    names = {f.name for f in fields(SubjectTraits)} | {f.name for f in fields(DemoStyle)}
    for word in ("condition", "stage", "policy", "outcome", "assist", "success"):
        assert not any(word in n for n in names), names


def test_practice_effect_grows_vigour_with_episodes_done_and_saturates() -> None:
    t = SubjectTraits.draw(2, 0)
    ks = [t.k_u_after(n) for n in range(0, 400, 10)]
    assert ks[0] == t.k_u
    assert all(b > a for a, b in zip(ks, ks[1:]))
    assert ks[-1] < t.k_u * (1 + t.practice_gain) and ks[-1] > t.k_u * (1 + 0.9 * t.practice_gain)


def test_practise_sets_the_simulated_users_gain() -> None:
    s = SimulatedSubject.from_index(4, population_seed=1)
    rig = s.make_rig(s.demonstrations(2), seed=0)
    k = s.practise(rig, 50)
    assert k == s.traits.k_u_after(50)
    assert rig.user.config.k_u == k and rig.config.k_u == k
    assert rig.user.config.k_s == s.traits.k_s and rig.user.config.tremor_mm_s == s.traits.tremor_mm_s


def test_demonstrations_are_seeded_and_follow_the_style() -> None:
    s = SimulatedSubject.from_index(5, population_seed=2, seed=11)
    d1, d2 = s.demonstrations(3), s.demonstrations(3)
    assert all(np.array_equal(a.haptic_mm, b.haptic_mm) for a, b in zip(d1.demos, d2.demos))
    assert d1.meta["traits"]["index"] == 5
    half = SimulatedSubject(s.traits, seed=11, duration_scale=0.5).demonstrations(3)
    mean_len = lambda d: np.mean([len(x.haptic_mm) for x in d.demos])  # noqa: E731
    assert mean_len(half) == pytest.approx(mean_len(d1) / 2, rel=0.15)


@pytest.mark.parametrize("index", range(0, 7))
def test_every_demo_terminates_unassisted(index: int) -> None:
    """docs/decisions.md, "Simulator", termination: a simulated user following any one demo reaches the goal."""
    s = SimulatedSubject.from_index(index, population_seed=0)
    demos = s.demonstrations(4)
    rig = s.make_rig(demos, seed=index)
    for direction in (1, -1):
        for k in range(len(demos.of_direction(direction))):
            r = run_episode(rig, direction, None, EpisodeConfig(), begin_kwargs={"demo_index": k})
            assert r.outcome == "successful" and not r.timeout, (index, direction, k, r.duration_s)
