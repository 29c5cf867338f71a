"""The episode loop's stop request: `should_stop` may name why the episode was stopped."""

import numpy as np
import pytest

from tahsc.controller.episode import EpisodeConfig, run_episode
from tahsc.rig.demos import default_demos
from tahsc.rig.sim import SimRig


def _stop_after(n: int, value):
    calls = {"n": 0}

    def should_stop():
        calls["n"] += 1
        return value if calls["n"] > n else None

    return should_stop


@pytest.mark.parametrize("reason", ["pause", "e-stop"])
def test_a_stop_reason_is_recorded_as_given_and_the_episode_fails(reason):
    rig = SimRig(default_demos(), seed=0)
    r = run_episode(rig, 1, None, EpisodeConfig(), should_stop=_stop_after(5, reason))
    assert r.outcome == "failed" and not r.timeout
    assert r.info["stopped"] == reason
    assert r.steps == 5  # stopped before the sixth step's command


def test_true_keeps_the_operator_reason():
    rig = SimRig(default_demos(), seed=0)
    r = run_episode(rig, 1, None, EpisodeConfig(), should_stop=_stop_after(3, True))
    assert r.outcome == "failed" and r.info["stopped"] == "operator" and r.steps == 3


@pytest.mark.parametrize("falsy", [None, False, ""])
def test_a_falsy_answer_lets_the_episode_run_unchanged(falsy):
    a = run_episode(SimRig(default_demos(), seed=0), 1, None, EpisodeConfig(), should_stop=lambda: falsy)
    b = run_episode(SimRig(default_demos(), seed=0), 1, None, EpisodeConfig())
    assert a.outcome == b.outcome == "successful" and "stopped" not in a.info
    np.testing.assert_array_equal(a.samples, b.samples)
