"""The task detector (paper fig. "HSC controller with camera input"): a frozen VGG16 base turns the
task image (the episode's first camera frame) into 512 features, computed once and held for the
whole episode; the dense layer that turns them into the task code is `controller.task_head`.

Extension the paper asks for: mode "first+current" appends the current frame's 512 features, for
tasks that the first frame cannot decide.
"""

from __future__ import annotations

import os
import warnings
from collections import OrderedDict
from collections.abc import Hashable
from pathlib import Path
from typing import Any, Literal, cast

import cv2
import numpy as np
import torch

from tahsc.controller.vgg16 import (
    CAFFE_MEAN_BGR,
    FEATURE_DIM,
    ConvBackend,
    InputConvention,
    VGG16Base,
    file_sha256,
    load_vgg16_weights,
)

TASK_IMAGE_SIZE_PX = 160
"""Side of the square image the VGG16 base takes (paper: input (None, 160, 160, 3))."""

WEIGHTS_ENV_VAR = "TAHSC_VGG16_WEIGHTS"
"""Environment variable naming the VGG16 weights file when no path is passed."""
BACKEND_ENV_VAR = "TAHSC_VGG16_BACKEND"
"""Environment variable overriding conv_backend="auto" (auto, nnpack, mkldnn or winograd)."""

DetectorMode = Literal["first", "first+current"]

HOW_TO_GET_WEIGHTS = (
    'To get the ImageNet weights, on a machine with internet run: python -c "import torch, '
    "torchvision; torch.save(torchvision.models.vgg16(weights='IMAGENET1K_V1').features.state_dict(), "
    "'vgg16_features_imagenet.pt')\" (58 MB), copy the file here and pass its path as weights_path "
    f"or set {WEIGHTS_ENV_VAR}; or convert Keras' vgg16_weights_tf_dim_ordering_tf_kernels_notop.h5 "
    "with `python -m tahsc.controller.vgg16 convert-keras IN.h5 OUT.pt`."
)


class RandomFeaturesWarning(UserWarning):
    """The task detector runs on random VGG16 weights: its features are not ImageNet features."""


def preprocess(frame_bgr: np.ndarray) -> torch.Tensor:
    """Camera frame (HxWx3 uint8 BGR) -> (1, 3, 160, 160) float32 network input.

    Resized to 160x160 (area interpolation when shrinking, as the webcam's 640x480 is; the aspect
    ratio is not kept, as Keras' `load_img(target_size=...)` does not), then Keras VGG16
    `preprocess_input` in "caffe" mode: BGR channel order, `CAFFE_MEAN_BGR` subtracted, no scaling.
    """
    frame = np.asarray(frame_bgr)
    if frame.ndim != 3 or frame.shape[2] != 3 or frame.dtype != np.uint8:
        raise ValueError(f"task image must be an HxWx3 uint8 BGR frame, got shape {frame.shape} dtype {frame.dtype}")
    size = (TASK_IMAGE_SIZE_PX, TASK_IMAGE_SIZE_PX)
    shrinking = frame.shape[0] >= size[1] and frame.shape[1] >= size[0]
    resized = cv2.resize(frame, size, interpolation=cv2.INTER_AREA if shrinking else cv2.INTER_LINEAR)
    x = resized.astype(np.float32) - np.asarray(CAFFE_MEAN_BGR, np.float32)
    return torch.from_numpy(np.ascontiguousarray(x.transpose(2, 0, 1)))[None]


class TaskDetector:
    """Frozen VGG16 base + global average pooling over the task image, with a per-episode cache.

    weights_path: VGG16 weights file (see `controller.vgg16`); None: the file named by the
        `TAHSC_VGG16_WEIGHTS` environment variable; neither: seeded random weights, with a
        `RandomFeaturesWarning` (the pipeline runs, but the features are not ImageNet features).
    mode: "first": the first frame's 512 features (the paper); "first+current": 1024, the first
        frame's then the current frame's.
    cache_size: how many episodes' first-frame features are kept (least recently used dropped).
    seed: seed of the random weights when there is no weights file.
    input_convention: override what the weights file expects ("caffe" or "torchvision");
        None: taken from the file (see `controller.vgg16.load_vgg16_weights`).
    conv_backend: see `controller.vgg16.VGG16Base`; "auto" (the default) can be overridden for the
        whole process by the `TAHSC_VGG16_BACKEND` environment variable (a lab whose CPU runs
        another backend faster, as `make bench` shows).
    num_threads: torch's intra-op threads, set for the whole process (one: two threads stall on the
        2-core lab machines); None leaves torch's setting alone.
    """

    def __init__(
        self,
        weights_path: str | os.PathLike[str] | None = None,
        mode: DetectorMode = "first",
        *,
        cache_size: int = 16,
        seed: int = 0,
        input_convention: InputConvention | None = None,
        conv_backend: ConvBackend = "auto",
        num_threads: int | None = 1,
    ) -> None:
        if mode not in ("first", "first+current"):
            raise ValueError(f"mode must be 'first' or 'first+current', got {mode!r}")
        if cache_size < 1:
            raise ValueError(f"cache_size must be at least 1, got {cache_size}")
        if num_threads is not None:
            torch.set_num_threads(int(num_threads))
        self.mode: DetectorMode = mode
        self.cache_size = int(cache_size)
        env_backend = os.environ.get(BACKEND_ENV_VAR, "").strip()
        if conv_backend == "auto" and env_backend:
            if env_backend not in ("auto", "nnpack", "mkldnn", "winograd"):
                raise ValueError(
                    f"{BACKEND_ENV_VAR}={env_backend!r}: must be auto, nnpack, mkldnn or "
                    "winograd (`python -m bench.vision` shows which is fastest here), or unset"
                )
            conv_backend = cast(ConvBackend, env_backend)  # one of them: checked above
        self.base = VGG16Base(conv_backend=conv_backend, seed=seed)
        if weights_path is None:
            env = os.environ.get(WEIGHTS_ENV_VAR, "").strip()
            if env:
                weights_path = env
                if not Path(env).is_file():
                    raise FileNotFoundError(
                        f"{WEIGHTS_ENV_VAR}={env!r} names no file; fix the path or unset it. " + HOW_TO_GET_WEIGHTS
                    )
        if weights_path is None:
            warnings.warn(
                f"TaskDetector: no VGG16 weights file, so the features come from RANDOM weights "
                f"(seed {seed}), not ImageNet ones. " + HOW_TO_GET_WEIGHTS,
                RandomFeaturesWarning,
                stacklevel=2,
            )
            self.weights_info = {"source": "random", "seed": int(seed), "path": None, "sha256": None}
        else:
            self.base.load_vgg16_state_dict(load_vgg16_weights(weights_path, input_convention))
            self.weights_info = {
                "source": "file",
                "seed": None,
                "path": str(Path(weights_path).resolve()),
                "sha256": file_sha256(weights_path),
            }
        self._cache: OrderedDict[Hashable, np.ndarray] = OrderedDict()
        self.forward_passes = 0
        """How many frames went through the network (for tests and diagnostics)."""

    @property
    def feature_dim(self) -> int:
        """Length of `episode_features`: 512 in mode "first", 1024 in "first+current"."""
        return FEATURE_DIM if self.mode == "first" else 2 * FEATURE_DIM

    def features(self, frame_bgr: np.ndarray) -> np.ndarray:
        """One frame's (512,) float32 features. Always runs the network (no cache)."""
        x = preprocess(frame_bgr)
        with torch.inference_mode():
            out = self.base(x)
        self.forward_passes += 1
        features: np.ndarray = out[0].numpy().astype(np.float32, copy=True)
        return features

    def episode_features(
        self,
        episode_key: Hashable,
        first_frame: np.ndarray | None,
        current_frame: np.ndarray | None = None,
    ) -> np.ndarray:
        """The episode's task features, shape (`feature_dim`,) float32.

        episode_key: anything hashable that is unique to the episode (e.g. the store's episode id).
            The first frame's features are computed on the first call for a key and reused after.
        first_frame: the task image (only read on the first call for a key; may then be None).
        current_frame: the latest frame; needed in mode "first+current" (run through the network
            on every call, ~0.15 s on one core), ignored in mode "first".
        """
        first = self._cache.get(episode_key)
        if first is None:
            if first_frame is None:
                raise ValueError(f"no features cached for episode {episode_key!r}: pass its first_frame")
            first = self.features(first_frame)
            self._cache[episode_key] = first
            while len(self._cache) > self.cache_size:
                self._cache.popitem(last=False)
        else:
            self._cache.move_to_end(episode_key)
        if self.mode == "first":
            return first.copy()
        if current_frame is None:
            raise ValueError("mode 'first+current' needs current_frame (at the first step, pass the first frame)")
        return np.concatenate([first, self.features(current_frame)])

    def clear_cache(self) -> None:
        self._cache.clear()


def detector_seed_for_policy(meta: dict[str, Any], where: str) -> int:
    """The `seed` to rebuild, with `TaskDetector(seed=...)`, the detector a camera policy was trained
    on, from the policy's metadata (a study's `task_detector` identity or a `tahsc sim train`
    policy's `architecture.detector`): random VGG16 weights of that seed, refused while
    $TAHSC_VGG16_WEIGHTS names a file; or the file that variable names, whose sha256 must match when
    the policy recorded one. Only mode "first". `where` names the policy in the errors."""
    identity = meta.get("task_detector")  # a study's policy (protocol.camera.detector_identity)
    detector = meta.get("architecture", {}).get("detector")  # a `tahsc sim train` policy
    if identity:
        weights = identity.get("weights") or {}
        source, seed, sha, mode = (
            weights.get("source"),
            weights.get("seed"),
            weights.get("sha256"),
            identity.get("mode"),
        )
    elif detector:
        source, seed, sha, mode = detector.get("weights"), detector.get("seed"), None, detector.get("mode")
    else:
        raise ValueError(f"{where}: a camera policy without a recorded task detector; cannot rebuild its features")
    if mode not in (None, "first"):
        raise ValueError(f"{where}: trained with detector mode {mode!r}; the check runs mode 'first' only")
    env = os.environ.get(WEIGHTS_ENV_VAR, "").strip()
    if source == "random":
        if env:
            raise ValueError(
                f"{where}: trained on RANDOM VGG16 weights (seed {seed}), but ${WEIGHTS_ENV_VAR} names "
                f"a weights file ({env}): unset it to check this policy on the features it learned"
            )
        return int(seed or 0)
    if source == "file":
        if not env:
            raise ValueError(f"{where}: trained on a VGG16 weights file: set ${WEIGHTS_ENV_VAR} to that file")
        if not Path(env).is_file():
            raise FileNotFoundError(f"${WEIGHTS_ENV_VAR}={env!r} names no file")
        if sha and file_sha256(env) != sha:
            raise ValueError(
                f"{where}: trained on the VGG16 weights file with sha256 {sha[:16]}..., "
                f"but ${WEIGHTS_ENV_VAR} names another ({env})"
            )
        return int(seed or 0)
    raise ValueError(f"{where}: unknown VGG16 weights source {source!r} in its metadata")
