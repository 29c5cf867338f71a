"""On the real-time rig the task image is the camera's first frame of each episode, grabbed once the
arm is at the start, and it goes through the same detector as in simulation (`CameraTask`): here
the emulated rig (RealRig's code, the Dobot emulator on a pty) with the synthetic camera."""

from __future__ import annotations

import warnings

import cv2
import numpy as np
import pytest
import torch

from tahsc.controller.camera_task import CameraTask
from tahsc.controller.episode import EpisodeConfig, run_episode
from tahsc.rig.emulated import EmulatedRig
from tahsc.rig.synthetic_camera import SyntheticCamera


@pytest.fixture(scope="module")
def rig():
    torch.set_num_threads(1)
    r = EmulatedRig("simulated", seed=3, camera=SyntheticCamera(11, width=320, height=240))
    yield r
    r.close()


def test_each_episode_first_frame_goes_through_the_detector_once(rig, tmp_path):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # random VGG16 weights here
        task = CameraTask(rig, frame_dir=tmp_path)
    short = EpisodeConfig(time_limit_s=0.3)
    results = [run_episode(rig, d, lambda obs: np.zeros(3), short, task=task) for d in (1, -1)]
    assert task.detector.forward_passes == 2  # one first frame per episode, held for its steps
    for i, res in enumerate(results, start=1):
        assert res.steps > 5 and res.obs.shape[1] == 6 + 512
        feats = res.obs[:, 6:]
        assert np.all(feats == feats[0])  # the first frame's features for the whole episode
        frame = cv2.imread(str(tmp_path / f"episode-{i:04d}.png"))  # the stored task image (PNG)
        np.testing.assert_allclose(feats[0], task.detector.features(frame), rtol=1e-5, atol=1e-5)
        assert res.info["task_frame"] == i and "first_frame" not in res.info
    # the two directions' scenes differ, so do their features
    assert not np.allclose(results[0].obs[0, 6:], results[1].obs[0, 6:])
