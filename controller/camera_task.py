"""The camera task source of a rig with a camera (the simulator's synthetic camera, the real
rig's scene camera): each episode's first frame goes through the frozen VGG16 task detector, and
its features are the task code for the whole episode (docs/camera.md)."""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np

from tahsc.controller.task_detector import RandomFeaturesWarning, TaskDetector
from tahsc.controller.task_head import feature_statistics
from tahsc.rig.camera.task_image import save_task_image
from tahsc.rig.interface import Rig


class CameraTask:
    """The camera task source for `run_episode`: the rig camera's first frame of each episode goes
    through the frozen VGG16 task detector; the features are held for the whole episode. The frames
    are saved under `frame_dir` (PNG) when given."""

    def __init__(self, rig: Rig, frame_dir: str | Path | None = None, seed: int = 0):
        if rig.camera is None:
            raise ValueError("task_source 'camera' needs a rig with a camera (SimRig(camera=SyntheticCamera(seed)))")
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always", RandomFeaturesWarning)
            self.detector = TaskDetector(seed=seed)
        self.random_weights = any(issubclass(w.category, RandomFeaturesWarning) for w in caught)
        if self.random_weights:
            warnings.warn(str(caught[0].message), RandomFeaturesWarning, stacklevel=2)
        self.rig, self.frame_dir, self.episodes = rig, frame_dir, 0
        self.feature_dim = self.detector.feature_dim
        self.seen: list[np.ndarray] = []

    def __call__(self, info: dict) -> np.ndarray:
        # the real rig grabs the task image once the arm is at the start (setup.info["first_frame"])
        frame = info["first_frame"] if info.get("first_frame") is not None else self.rig.camera.frame()
        self.episodes += 1
        feats = self.detector.episode_features(self.episodes, frame)
        if self.frame_dir is not None:
            save_task_image(frame, f"{self.frame_dir}/episode-{self.episodes:04d}.png")
        info["task_frame"] = self.episodes
        self.seen.append(feats)
        return np.asarray(feats, dtype=np.float64)

    def statistics(self, mode: str = "per-feature") -> tuple[np.ndarray, np.ndarray]:
        """`feature_statistics` of the first frames seen so far (calibration and baseline episodes,
        both directions): fixed before training starts."""
        return feature_statistics(np.array(self.seen), mode)


__all__ = ["CameraTask"]
