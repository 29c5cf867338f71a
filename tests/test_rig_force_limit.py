"""The one force-limit rule: an episode's largest force is min(protocol f_max, the device's
continuous limit); the reward and the force samples are the force the device rendered."""

from dataclasses import replace

import numpy as np
import pytest

from tahsc.controller.episode import EpisodeConfig, run_episode
from tahsc.controller.reward import assistive_reward
from tahsc.rig.demos import default_demos
from tahsc.rig.interface import ForceLimits, effective_force_limit
from tahsc.rig.sim import SimConfig, SimRig
from tahsc.vocabulary import Samples


def test_the_rule():
    assert effective_force_limit(1.0, ForceLimits(3.3, 0.88)) == 0.88  # the Touch
    assert effective_force_limit(0.5, ForceLimits(3.3, 0.88)) == 0.5
    assert effective_force_limit(1.0, ForceLimits(1.0, 1.0)) == 1.0  # the simulator: f_max itself
    assert effective_force_limit(1.0, ForceLimits(1.0, float("nan"))) == 1.0  # no limit known


def push(obs):
    return np.array([0.0, 0.0, 5.0])  # beyond the unit ball: limited to |a| = 1


def test_a_device_weaker_than_the_protocol_caps_the_episode_and_the_reward_uses_it():
    rig = SimRig(default_demos(), SimConfig(f_max_n=0.5), seed=0)
    res = run_episode(rig, 1, push, EpisodeConfig(f_max_n=1.0, time_limit_s=0.5))
    assert res.info["f_max_effective_n"] == 0.5
    force = res.samples[:, Samples.FORCE]
    assert np.allclose(np.linalg.norm(force, axis=1), 0.5)  # a = 1 is 0.5 N, not 1 N
    # the reward is computed on that force with c = the effective limit
    m = res.samples
    r0 = assistive_reward(force[0], m[0, Samples.HAPTIC_VEL], x=EpisodeConfig().x_mm_s, f_max=0.5)
    assert res.rew[0] == pytest.approx(r0)


def test_the_simulator_within_f_max_is_unchanged():
    cfg = EpisodeConfig(time_limit_s=0.5)
    res = run_episode(SimRig(default_demos(), seed=0), 1, push, cfg)
    assert "f_max_effective_n" not in res.info
    assert np.allclose(np.linalg.norm(res.samples[:, Samples.FORCE], axis=1), cfg.f_max_n)
    again = run_episode(SimRig(default_demos(), seed=0), 1, push, replace(cfg))
    np.testing.assert_array_equal(res.samples, again.samples)
