"""The study engine's camera task source (protocol `[task] source = "camera"`, docs/decisions.md, "Task detection").

Each episode's first camera frame of the participant's rig (the real rig's
`setup.info["first_frame"]`, else `rig.camera.frame()`: the simulator's synthetic camera) goes
through the frozen VGG16 task detector once; its features are held for the whole episode and the
frame is kept as the episode's task image. The dense task head that turns the features into the
task code belongs to the RL-controller (`controller.task_head`, trained with the DDPG losses).

The detector's identity (`detector_identity`: its mode, feature length, input size and where the
VGG16 weights came from, random with a seed or a file by its sha256) is recorded with the session
and in every policy trained through it; a policy trained on other features is refused.
"""

from __future__ import annotations

import os
import warnings
from pathlib import Path
from typing import Any

import numpy as np

from tahsc.controller.task_detector import (
    TASK_IMAGE_SIZE_PX,
    WEIGHTS_ENV_VAR,
    RandomFeaturesWarning,
    TaskDetector,
)

_DETECTORS: dict[tuple[Any, ...], TaskDetector] = {}
"""Detectors built in this process (building one takes seconds), by seed, weights and backend."""


def detector_identity(detector: TaskDetector) -> dict[str, Any]:
    """What decides the features a detector gives (JSON-ready): mode, feature length, input size,
    and the VGG16 weights: `{"source": "random", "seed": s}` or `{"source": "file", "sha256": h}`
    (never the file's path, which differs between computers)."""
    info = detector.weights_info
    weights = ({"source": "random", "seed": int(info["seed"])} if info["source"] == "random"
               else {"source": "file", "sha256": str(info["sha256"])})
    return {"mode": detector.mode, "feature_dim": int(detector.feature_dim),
            "input_px": TASK_IMAGE_SIZE_PX, "weights": weights,
            # provenance only (`same_features` ignores it): the kernel each convolution ran on;
            # kernels agree to ~1e-6 relative, so a policy is not refused over them
            "kernels": detector.base.layer_plan(TASK_IMAGE_SIZE_PX)}


def describe_identity(identity: dict[str, Any] | None) -> str:
    """One line for error messages."""
    if not identity:
        return "no recorded task detector"
    w = identity.get("weights") or {}
    weights = (f"random VGG16 weights (seed {w.get('seed')})" if w.get("source") == "random"
               else f"the VGG16 weights file with sha256 {str(w.get('sha256'))[:16]}...")
    return (f"{weights}, mode {identity.get('mode')!r}, {identity.get('feature_dim')} features, "
            f"{identity.get('input_px')} px input")


def same_features(a: dict[str, Any] | None, b: dict[str, Any] | None) -> bool:
    keys = ("mode", "feature_dim", "input_px", "weights")
    return bool(a) and bool(b) and all(a.get(k) == b.get(k) for k in keys)  # type: ignore[union-attr]


class CameraSource:
    """The frozen task detector of a camera study, shared by every episode of the session.

    detector_seed: the protocol's `[task] detector_seed` (random weights when no weights file is
        configured by $TAHSC_VGG16_WEIGHTS).
    conv_backend: the detector's convolution backend (a resumed session passes the one it started
        with, so its features are computed by the same kernels)."""

    def __init__(self, detector_seed: int, conv_backend: str | None = None):
        env = os.environ.get(WEIGHTS_ENV_VAR, "").strip()
        key = (int(detector_seed), env, conv_backend or "auto")
        detector = _DETECTORS.get(key)
        if detector is None:
            with warnings.catch_warnings():
                # random weights are the norm here (no ImageNet file can be downloaded at run
                # time); the identity records it, and the policy metadata says so
                warnings.simplefilter("ignore", RandomFeaturesWarning)
                detector = TaskDetector(seed=int(detector_seed), conv_backend=conv_backend or "auto",  # type: ignore[arg-type]
                                        num_threads=None)
            if detector.mode != "first":
                raise ValueError("the study engine's camera task source takes the first frame's "
                                 f"features (mode 'first'), not {detector.mode!r}")
            _DETECTORS[key] = detector
        self.detector = detector
        self.identity = detector_identity(detector)
        self.conv_backend = str(detector.base.conv_backend)
        self.feature_dim = int(detector.feature_dim)
        self._by_image: dict[str, np.ndarray] = {}

    @property
    def random_weights(self) -> bool:
        return self.identity["weights"]["source"] == "random"

    def episode_features(self, key: Any, frame: np.ndarray) -> np.ndarray:
        """The episode's task features (float32, computed once per `key`)."""
        return self.detector.episode_features(key, frame)

    def remember(self, image: str, features: np.ndarray) -> None:
        """The features of a stored task image (relative path), so `image_features` need not run
        the network again in this process."""
        self._by_image[image] = np.asarray(features, dtype=np.float32).copy()

    def image_features(self, data_dir: Path, image: str) -> np.ndarray:
        """The features of a stored task image (PNG, lossless: the same pixels as the frame, so
        the same features as when it was taken)."""
        hit = self._by_image.get(image)
        if hit is not None:
            return hit.copy()
        from tahsc.rig.camera import load_task_image

        feats = self.detector.features(load_task_image(Path(data_dir) / image))
        self._by_image[image] = feats
        return feats.copy()


__all__ = ["CameraSource", "describe_identity", "detector_identity", "same_features"]
