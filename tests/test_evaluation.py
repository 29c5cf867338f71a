"""`push_along_path`: the check that a trained policy pushes the way the user goes, and how its
episodes spread."""

import numpy as np
import pytest

from tahsc.controller.episode import EpisodeConfig
from tahsc.rig.sim import SimRig
from tahsc.simstudy.evaluation import push_along_path


def test_push_along_path_signs_and_spread():
    cfg = EpisodeConfig()
    # direction +1 runs towards +x (and -1 back): a constant +x push helps +1 and opposes -1
    towards_x = push_along_path(SimRig(seed=3), lambda obs: np.array([0.5, 0.0, 0.0]), cfg, episodes_per_direction=4)
    assert 0.0 < towards_x["+1"] <= 0.5 and -0.5 <= towards_x["-1"] < 0.0
    assert towards_x["episodes"] == 4
    assert towards_x["episodes_positive"] == {"+1": 1.0, "-1": 0.0}
    assert all(v is not None and v >= 0.0 for v in towards_x["se"].values())

    # the task code is the last observation entry (given task source): pushing along it helps both ways
    along_task = push_along_path(
        SimRig(seed=3), lambda obs: np.array([0.5 * obs[6], 0.0, 0.0]), cfg, episodes_per_direction=3
    )
    assert along_task["+1"] > 0.0 and along_task["-1"] > 0.0
    assert along_task["+1"] == pytest.approx(towards_x["+1"], abs=0.1)  # the same push in direction +1

    # no force: no push, no spread, no episode positive
    none = push_along_path(SimRig(seed=3), lambda obs: np.zeros(3), cfg, episodes_per_direction=2)
    assert none["+1"] == none["-1"] == 0.0 and none["se"] == {"+1": 0.0, "-1": 0.0}
    assert none["episodes_positive"] == {"+1": 0.0, "-1": 0.0}


def test_push_along_path_one_episode_has_no_standard_error_and_zero_is_refused():
    out = push_along_path(SimRig(seed=1), lambda obs: np.zeros(3), EpisodeConfig(), episodes_per_direction=1)
    assert out["se"] == {"+1": None, "-1": None} and out["episodes"] == 1
    with pytest.raises(ValueError, match="episodes_per_direction must be >= 1"):
        push_along_path(SimRig(seed=1), lambda obs: np.zeros(3), EpisodeConfig(), episodes_per_direction=0)
