"""The paper's simulator: determinism, termination of every shipped demo, the demo file format."""

import numpy as np
import pytest

from tahsc.controller.episode import EpisodeConfig, run_episode
from tahsc.rig.demos import DemoSet, DemoStyle, default_demo_path, default_demos, generate_demos
from tahsc.rig.interface import MasterSide, Rig, SlaveSide
from tahsc.rig.sim import SimConfig, SimRig


def test_shipped_default_dataset_exists_and_matches_generator():
    assert default_demo_path().exists(), "the default dataset must be shipped with the package"
    shipped, fresh = default_demos(), generate_demos()
    assert len(shipped.demos) == len(fresh.demos) == 20
    for a, b in zip(shipped.demos, fresh.demos):
        np.testing.assert_allclose(a.haptic_mm, b.haptic_mm)


def test_sim_implements_rig_interface():
    rig = SimRig()
    assert isinstance(rig, Rig) and isinstance(rig.master, MasterSide) and isinstance(rig.slave, SlaveSide)


@pytest.mark.parametrize("direction", [1, -1])
def test_every_shipped_demo_terminates_unassisted(direction):
    rig = SimRig(default_demos(), seed=0)
    n = len(rig.demos.of_direction(direction))
    for k in range(n):
        r = run_episode(rig, direction, None, EpisodeConfig(), begin_kwargs={"demo_index": k})
        assert r.outcome == "successful" and not r.timeout, f"demo {k} dir {direction:+d} did not reach the goal"
        assert 1.0 < r.duration_s < 4.0


def test_episode_follows_the_paper_user_model_by_hand():
    # one Euler step of eqs. 12-16 by hand, from the episode start
    rig = SimRig(default_demos(), seed=3)
    setup = rig.begin_episode(1, demo_index=2)
    demo = rig.demos.of_direction(1)[2].haptic_mm
    p = setup.start_master_mm.copy()
    c = rig.config
    i = np.argmin(np.linalg.norm(demo - p, axis=1))
    target = demo[min(i + c.step, len(demo) - 1)]
    f_h = np.array([0.2, -0.1, 0.3])
    v = c.k_s * (c.k_u * (target - p) / c.length_unit_mm + f_h) * c.length_unit_mm
    rig.master.command_force(f_h)
    rig.clock.tick()
    m = rig.master.read()
    np.testing.assert_allclose(m.velocity_mm_s, v)
    np.testing.assert_allclose(m.position_mm, p + v * c.dt_s)


def test_slave_integrates_velocity_and_rejects_non_finite():
    rig = SimRig()
    rig.begin_episode(1)
    p0 = rig.slave.read().position_mm
    rig.slave.command_velocity(np.array([100.0, 0, -50]))
    rig.clock.tick()
    np.testing.assert_allclose(rig.slave.read().position_mm, p0 + np.array([1.0, 0, -0.5]))
    rig.slave.command_velocity(np.array([np.nan, 0, 0]))
    rig.clock.tick()
    np.testing.assert_allclose(rig.slave.read().position_mm, p0 + np.array([1.0, 0, -0.5]))


def test_master_force_is_limited_at_the_lowest_layer():
    rig = SimRig(config=SimConfig(f_max_n=1.0))
    rig.begin_episode(1)
    rig.master.command_force(np.array([50.0, 0, 0]))
    assert np.linalg.norm(rig.master._f) == pytest.approx(1.0)
    rig.master.command_force(np.array([np.inf, 0, 0]))
    assert np.all(rig.master._f == 0)


def _run(seed):
    rig = SimRig(default_demos(), seed=seed, config=SimConfig(tremor_mm_s=5.0))
    out = []
    for d in (1, -1, 1):
        out.append(run_episode(rig, d, lambda o: np.array([0.3, 0.0, 0.1]), EpisodeConfig()))
    return out


def test_simulator_is_deterministic_under_a_seed():
    a, b, c = _run(7), _run(7), _run(8)
    for ra, rb in zip(a, b):
        np.testing.assert_array_equal(ra.samples, rb.samples)
    assert any(not np.array_equal(ra.samples, rc.samples) for ra, rc in zip(a, c))


def test_opposing_force_stalls_the_paper_user_and_times_out_as_unsuccessful():
    rig = SimRig(seed=0, config=SimConfig(effort_gain=0.0))

    def against(obs):  # push back towards the start: +1 goes to +x
        return np.array([-1.0, 0.0, -1.0])

    r = run_episode(rig, 1, against, EpisodeConfig(time_limit_s=3.0))
    assert r.timeout and r.outcome == "unsuccessful"
    assert r.duration_s == pytest.approx(3.0)


def test_effort_extension_escapes_the_stall():
    rig = SimRig(seed=0, config=SimConfig(effort_gain=3.0))
    r = run_episode(rig, 1, lambda o: np.array([-1.0, 0.0, -1.0]), EpisodeConfig(time_limit_s=8.0))
    assert r.outcome == "successful"


def test_demo_file_round_trip(tmp_path):
    ds = generate_demos(3, seed=4, style=DemoStyle(height_mm=10, side_mm=-5))
    p = ds.save(tmp_path / "d.npz")
    back = DemoSet.load(p)
    assert back.meta["format"] == "tahsc-demos/1" and back.meta["style"]["side_mm"] == -5
    assert [d.direction for d in back.demos] == [1, 1, 1, -1, -1, -1]
    for a, b in zip(ds.demos, back.demos):
        np.testing.assert_array_equal(a.haptic_mm, b.haptic_mm)
        np.testing.assert_array_equal(a.manip_mm, b.manip_mm)


def test_bad_demo_files_are_refused_with_the_reason(tmp_path):
    p = tmp_path / "bad.npz"
    np.savez(p, haptic_mm=np.zeros((5, 2)))
    with pytest.raises(ValueError, match="lacks the arrays"):
        DemoSet.load(p)
    ds = generate_demos(1)
    good = ds.save(tmp_path / "g.npz")
    z = dict(np.load(good))
    z["haptic_mm"] = z["haptic_mm"].copy()
    z["haptic_mm"][3, 0] = np.nan
    np.savez(tmp_path / "nan.npz", **z)
    with pytest.raises(ValueError, match="non-finite"):
        DemoSet.load(tmp_path / "nan.npz")
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    with pytest.raises(ValueError, match="not a demo file"):
        DemoSet.load(tmp_path / "junk.npz")


def test_demos_of_a_style_terminate_unassisted():
    ds = generate_demos(4, seed=11, style=DemoStyle(height_mm=15, side_mm=12, duration_s=5.5, speed_floor=0.3))
    rig = SimRig(ds, seed=0)
    for d in (1, -1):
        for k in range(4):
            assert run_episode(rig, d, None, EpisodeConfig(), begin_kwargs={"demo_index": k}).outcome == "successful"
