"""The simulated population's user model (rig.sim, rig.demos): Subject 0 stays the paper's user
bit for bit, the new traits (stiffening against perpendicular force, a different way back) do
what docs/population.md says, and they react to forces only, never to a condition or a stage."""

from __future__ import annotations

import hashlib
import inspect
from dataclasses import fields, replace

import numpy as np
import pytest

from tahsc.controller.episode import EpisodeConfig, run_episode
from tahsc.rig.demos import DemoStyle, default_demos, generate_demos
from tahsc.rig.sim import SimConfig, SimRig
from tahsc.rig.simulated_subject import PracticedSimRig, SimulatedSubject, SubjectTraits
from tahsc.vocabulary import Samples

# Regression fixture: the sha256 of Subject 0's fixed-seed trace below, produced by the code
# BEFORE the population traits existed (commit c75a59a's rig/ and controller/, extracted with
# `git archive c75a59a rig controller` and run with the same function). It pins the paper's
# user bit for bit: `tahsc sim train` must give the same figures to the digit. Regenerate it
# only for a change that is meant to alter the paper's simulator, and say so in the commit.
SUBJECT0_TRACE_SHA256 = "1e860dd87d7d5e3da4f359167fd40b26e1a986a155acb7d7bb6a02decb419705"


def _subject0_trace(config: SimConfig) -> str:
    h = hashlib.sha256()
    rig = SimRig(default_demos(), seed=5, config=config)

    def push(o):
        return np.array([0.6 * np.sin(40 * o[3]), 0.5, -0.4 + o[5]])

    for d, pol in ((1, push), (-1, push), (1, None)):
        h.update(run_episode(rig, d, pol, EpisodeConfig()).samples.tobytes())
    for k in range(2):
        h.update(np.concatenate([x.haptic_mm for x in generate_demos(3, seed=k).demos]).tobytes())
    return h.hexdigest()


def test_subject_zero_with_the_default_simulator_is_bit_identical_to_the_papers_user() -> None:
    assert _subject0_trace(SimConfig()) == SUBJECT0_TRACE_SHA256
    # Subject 0 as a simulated subject has the default simulator exactly
    s0 = SimulatedSubject(SubjectTraits.draw(0))
    assert s0.sim == SimConfig()
    # and the trace can fail: a stiffening user (the population's trait) gives another one
    assert _subject0_trace(SimConfig(stiffening=1.0)) != SUBJECT0_TRACE_SHA256


def _one_step(config: SimConfig, force: np.ndarray):
    rig = SimRig(default_demos(), seed=3, config=config)
    setup = rig.begin_episode(1, demo_index=2)
    demo = rig.demos.of_direction(1)[2].haptic_mm
    p = setup.start_master_mm.copy()
    i = np.argmin(np.linalg.norm(demo - p, axis=1))
    target = demo[min(i + config.step, len(demo) - 1)]
    rig.master.command_force(force)
    rig.clock.tick()
    return rig.master.read().velocity_mm_s, p, target


def test_stiffening_divides_the_admittance_by_the_perpendicular_force_by_hand() -> None:
    c = SimConfig(stiffening=1.5, stiffening_time_s=0.05, effort_gain=0.0)
    _, p, target = _one_step(c, np.zeros(3))
    aim = (target - p) / np.linalg.norm(target - p)
    perp = np.cross(aim, [0.0, 1.0, 0.0])
    perp = 0.8 * perp / np.linalg.norm(perp)
    v, p, target = _one_step(c, perp)
    cocontraction = (c.dt_s / c.stiffening_time_s) * 0.8  # one step of the low-pass from 0
    k_s = c.k_s / (1.0 + c.stiffening * cocontraction)
    expected = k_s * (c.k_u * (target - p) / c.length_unit_mm + perp) * c.length_unit_mm
    np.testing.assert_allclose(v, expected)
    plain, _, _ = _one_step(replace(c, stiffening=0.0), perp)
    assert np.linalg.norm(v) < np.linalg.norm(plain)


def test_a_push_along_the_intended_motion_or_no_push_costs_a_stiff_user_nothing() -> None:
    stiff, loose = SimConfig(stiffening=2.0), SimConfig()
    _, p, target = _one_step(loose, np.zeros(3))
    along = 0.9 * (target - p) / np.linalg.norm(target - p)
    np.testing.assert_allclose(_one_step(stiff, along)[0], _one_step(loose, along)[0])
    # unassisted, a stiff user is the paper's user: whole episodes are the same
    a = run_episode(SimRig(default_demos(), seed=1, config=stiff), 1, None, EpisodeConfig())
    b = run_episode(SimRig(default_demos(), seed=1, config=loose), 1, None, EpisodeConfig())
    np.testing.assert_array_equal(a.samples, b.samples)


def test_a_sideways_push_slows_a_stiff_user_over_a_whole_episode() -> None:
    sideways = lambda o: np.array([0.0, 0.8, 0.0])  # noqa: E731
    times = [
        run_episode(
            SimRig(default_demos(), seed=2, config=SimConfig(stiffening=k)), 1, sideways, EpisodeConfig()
        ).duration_s
        for k in (0.0, 1.0, 2.0)
    ]
    assert times[0] < times[1] < times[2]


def test_the_way_back_can_differ_from_the_way_out() -> None:
    out_back = DemoStyle(side_mm=25.0, back_side_mm=-50.0, back_height_mm=8.0, variability_mm=0.5)
    ds = generate_demos(4, seed=2, style=out_back)
    mid = lambda d: d.haptic_mm[len(d.haptic_mm) // 2]  # noqa: E731
    y_out = np.mean([mid(d)[1] for d in ds.of_direction(1)])
    y_back = np.mean([mid(d)[1] for d in ds.of_direction(-1)])
    assert y_out == pytest.approx(25.0, abs=3.0) and y_back == pytest.approx(-25.0, abs=3.0)
    z_out = np.max([d.haptic_mm[:, 2].max() for d in ds.of_direction(1)])
    z_back = np.max([d.haptic_mm[:, 2].max() for d in ds.of_direction(-1)])
    assert z_back - z_out == pytest.approx(8.0, abs=3.0)
    # the simulated user completes both ways unassisted
    rig = SimRig(ds, seed=0)
    for d in (1, -1):
        assert run_episode(rig, d, None, EpisodeConfig()).outcome == "successful"


def test_the_rig_never_sees_a_condition_or_a_stage() -> None:
    """The traits act through the forces the rig is given: the rig's API takes a direction (and
    a demo index), never a condition, stage or policy, and no simulator setting names one."""
    for fn in (
        SimRig.begin_episode,
        PracticedSimRig.begin_episode,
        SimulatedSubject.make_rig,
        SimulatedSubject.practise,
    ):
        names = set(inspect.signature(fn).parameters)
        assert not names & {"condition", "stage", "policy", "phase", "block"}, (fn, names)
    words = ("condition", "stage", "policy", "assist", "outcome")
    for dc in (SimConfig, DemoStyle, SubjectTraits):
        for f in fields(dc):
            assert not any(w in f.name for w in words), (dc.__name__, f.name)


def test_the_same_forces_give_the_same_episode_whatever_produced_them() -> None:
    """Replaying the forces of one assisted episode as a fixed sequence reproduces it exactly:
    the simulated person reacts to the force, not to where it came from."""
    t = SubjectTraits.draw(3, 1)
    s = SimulatedSubject(t, seed=4)
    demos = s.demonstrations(3)
    field = lambda o: np.array([0.5, 0.3 * np.cos(30 * o[3]), 0.4])  # noqa: E731
    first = run_episode(s.make_rig(demos, seed=9), 1, field, EpisodeConfig())
    forces = iter(first.samples[:, Samples.FORCE])
    replay = run_episode(s.make_rig(demos, seed=9), 1, lambda o: next(forces), EpisodeConfig())
    np.testing.assert_array_equal(first.samples, replay.samples)
