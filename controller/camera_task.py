"""The camera task source of a rig with a camera (the simulator's synthetic camera, the real
rig's scene camera): each episode's first frame goes through the frozen VGG16 task detector, and
its features are the task code for the whole episode (docs/camera.md)."""

from __future__ import annotations

import warnings
from pathlib import Path
from typing import Any

import numpy as np

from tahsc.controller.task_detector import RandomFeaturesWarning, TaskDetector
from tahsc.controller.task_head import feature_statistics
from tahsc.rig.camera.task_image import save_task_image
from tahsc.rig.interface import Camera, Rig

NO_CAMERA = (
    "the camera task source needs a rig with a camera; this rig has none (the simulator takes "
    "SimRig(camera=SyntheticCamera(seed)), the real rig its RigConfig.camera), or use the given task source"
)


class CameraTask:
    """The camera task source for `run_episode`: the rig camera's first frame of each episode goes
    through the frozen VGG16 task detector; the features are held for the whole episode. The frames
    are saved under `frame_dir` (PNG) when given."""

    def __init__(self, rig: Rig, frame_dir: str | Path | None = None, seed: int = 0) -> None:
        self.rig = rig
        self._camera()  # refuses a rig without a camera before the detector is built
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always", RandomFeaturesWarning)
            self.detector = TaskDetector(seed=seed)
        self.random_weights = any(issubclass(w.category, RandomFeaturesWarning) for w in caught)
        if self.random_weights:
            warnings.warn(str(caught[0].message), RandomFeaturesWarning, stacklevel=2)
        self.frame_dir, self.episodes = frame_dir, 0
        self.feature_dim = self.detector.feature_dim
        self.seen: list[np.ndarray] = []

    def _camera(self) -> Camera:
        camera = self.rig.camera
        if camera is None:
            raise ValueError(NO_CAMERA)
        return camera

    def __call__(self, info: dict[str, Any]) -> np.ndarray:
        """The task code of an episode: the features of its first frame (`info["first_frame"]`
        when the rig grabbed it, else the camera's frame now); marks `info["task_frame"]`."""
        # the real rig grabs the task image once the arm is at the start (setup.info["first_frame"])
        frame = info["first_frame"] if info.get("first_frame") is not None else self._camera().frame()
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
