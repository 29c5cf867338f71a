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

import itertools
import os
import warnings
from collections.abc import Callable, Hashable
from pathlib import Path
from typing import Any

import numpy as np

from tahsc.controller.episode import EpisodeResult, TaskFn
from tahsc.controller.task_detector import (
    TASK_IMAGE_SIZE_PX,
    WEIGHTS_ENV_VAR,
    RandomFeaturesWarning,
    TaskDetector,
)
from tahsc.controller.task_head import feature_statistics
from tahsc.controller.training import RLController
from tahsc.controller.vgg16 import ConvBackend
from tahsc.files import sha256_hex
from tahsc.protocol.context import EngineError, SessionContext
from tahsc.protocol.engine_state import CameraRecord, TaskExample
from tahsc.rig.camera.task_image import load_task_image, save_task_image
from tahsc.vocabulary import Outcome, Samples, TaskSource

_DETECTORS: dict[tuple[Any, ...], TaskDetector] = {}
"""Detectors built in this process (building one takes seconds), by seed, weights and backend."""


def detector_identity(detector: TaskDetector) -> dict[str, Any]:
    """What decides the features a detector gives (JSON-ready): mode, feature length, input size,
    and the VGG16 weights: `{"source": "random", "seed": s}` or `{"source": "file", "sha256": h}`
    (never the file's path, which differs between computers)."""
    info = detector.weights_info
    if info["source"] == "random":
        seed = info["seed"]
        assert isinstance(seed, int)  # random weights: the detector records the int seed it drew them with
        weights: dict[str, Any] = {"source": "random", "seed": int(seed)}
    else:
        weights = {"source": "file", "sha256": str(info["sha256"])}
    return {
        "mode": detector.mode,
        "feature_dim": int(detector.feature_dim),
        "input_px": TASK_IMAGE_SIZE_PX,
        "weights": weights,
        # provenance only (`same_features` ignores it): the kernel each convolution ran on;
        # kernels agree to ~1e-6 relative, so a policy is not refused over them
        "kernels": detector.base.layer_plan(TASK_IMAGE_SIZE_PX),
    }


def describe_identity(identity: dict[str, Any] | None) -> str:
    """One line for error messages."""
    if not identity:
        return "no recorded task detector"
    w = identity.get("weights") or {}
    weights = (
        f"random VGG16 weights (seed {w.get('seed')})"
        if w.get("source") == "random"
        else f"the VGG16 weights file with sha256 {str(w.get('sha256'))[:16]}..."
    )
    return (
        f"{weights}, mode {identity.get('mode')!r}, {identity.get('feature_dim')} features, "
        f"{identity.get('input_px')} px input"
    )


def same_features(a: dict[str, Any] | None, b: dict[str, Any] | None) -> bool:
    keys = ("mode", "feature_dim", "input_px", "weights")
    if not a or not b:
        return False
    return all(a.get(k) == b.get(k) for k in keys)


_CONV_BACKENDS: dict[str, ConvBackend] = {b: b for b in ("auto", "nnpack", "mkldnn", "winograd")}


def _conv_backend(name: str) -> ConvBackend:
    """A convolution backend's name (a session's recorded one) as `controller.vgg16.ConvBackend`."""
    try:
        return _CONV_BACKENDS[name]
    except KeyError:
        raise ValueError(f"conv_backend must be 'auto', 'nnpack', 'mkldnn' or 'winograd', got {name!r}") from None


class CameraSource:
    """The frozen task detector of a camera study, shared by every episode of the session.

    detector_seed: the protocol's `[task] detector_seed` (random weights when no weights file is
        configured by $TAHSC_VGG16_WEIGHTS).
    conv_backend: the detector's convolution backend (a resumed session passes the one it started
        with, so its features are computed by the same kernels)."""

    def __init__(self, detector_seed: int, conv_backend: str | None = None) -> None:
        env = os.environ.get(WEIGHTS_ENV_VAR, "").strip()
        key = (int(detector_seed), env, conv_backend or "auto")
        detector = _DETECTORS.get(key)
        if detector is None:
            with warnings.catch_warnings():
                # random weights are the norm here (no ImageNet file can be downloaded at run
                # time); the identity records it, and the policy metadata says so
                warnings.simplefilter("ignore", RandomFeaturesWarning)
                detector = TaskDetector(
                    seed=int(detector_seed),
                    conv_backend=_conv_backend(conv_backend or "auto"),
                    num_threads=None,
                )
            if detector.mode != "first":
                raise ValueError(
                    "the study engine's camera task source takes the first frame's "
                    f"features (mode 'first'), not {detector.mode!r}"
                )
            _DETECTORS[key] = detector
        self.detector = detector
        self.identity = detector_identity(detector)
        self.conv_backend = str(detector.base.conv_backend)
        self.feature_dim = int(detector.feature_dim)
        self._by_image: dict[str, np.ndarray] = {}

    @property
    def random_weights(self) -> bool:
        return self.identity["weights"]["source"] == "random"

    def episode_features(self, key: Hashable, frame: np.ndarray) -> np.ndarray:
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
        feats = self.detector.features(load_task_image(Path(data_dir) / image))
        self._by_image[image] = feats
        return feats.copy()


_TASK_KEYS = itertools.count(1)
"""Detector cache keys of the engine's episodes: a new one every episode (the detector, and its
cache, are shared by the process)."""


def task_example(data_dir: Path, image: str, r: EpisodeResult, source: str) -> TaskExample:
    """An unassisted episode for the camera task source: its stored task image (relative path,
    sha256) and the user's net displacement over it (where the stylus went, mm)."""
    p_h = r.samples[:, Samples.HAPTIC_POS]
    dx, dy, dz = (float(v) for v in p_h[-1] - p_h[0])
    return TaskExample(image, sha256_hex((Path(data_dir) / image).read_bytes()), source, (dx, dy, dz))


class EngineCamera:
    """The camera task source of one subject's session: the detector (the one the session
    started with, when resuming), each episode's task image and features, the stored task images,
    and the camera side of the RL-controller (feature statistics, the task head's examples)."""

    def __init__(self, ctx: SessionContext) -> None:
        self.ctx = ctx
        self.source: CameraSource | None = None
        self.task_frame: tuple[np.ndarray, np.ndarray] | None = None
        """The last episode's task image and its features (taken by `task`)."""
        self._calibration_episodes = 0  # numbers the calibration's task images

    @property
    def on(self) -> bool:
        """A camera study, its detector open."""
        return self.source is not None

    def open(self, recorded: CameraRecord | None) -> None:
        """A camera study: the frozen task detector (the one the session started with, when
        resuming: same weights, same kernels), refused if it is not the detector the session
        recorded, or if the participant's rig has no camera. Nothing is written before."""
        ctx = self.ctx
        if ctx.task_source != TaskSource.CAMERA:
            return
        if not ctx.participant.has_camera:
            raise EngineError(
                f"the study {ctx.study!r} takes its task code from the camera ([task] source = "
                f'"camera") but {ctx.subject}\'s {ctx.participant.rig_name} rig has no camera '
                "(the real rig: set $TAHSC_CAMERA to the scene camera)"
            )
        if self.source is None:
            backend = None if recorded is None else recorded.conv_backend
            try:
                self.source = CameraSource(ctx.protocol.task.detector_seed, backend)
            except (RuntimeError, ValueError):  # that kernel is not available on this computer
                self.source = CameraSource(ctx.protocol.task.detector_seed)
        if recorded is not None and not same_features(recorded.detector, self.source.identity):
            raise EngineError(
                f"the running session of {ctx.subject} started with the task detector on {describe_identity(recorded.detector)}; this computer's "
                f"detector runs on {describe_identity(self.source.identity)}. Its policy and "
                "feature statistics fit the first only: set $TAHSC_VGG16_WEIGHTS as when the "
                "session started, or abort the session and start over"
            )

    def record(self) -> CameraRecord | None:
        """The new session's camera record (None: not a camera study)."""
        if self.source is None:
            return None
        return CameraRecord(self.source.identity, self.source.conv_backend, None, ())

    def task(self) -> TaskFn | None:
        """The camera task source for `run_episode`: the episode's first frame (the real rig's
        `setup.info["first_frame"]`, else the rig camera's frame) through the detector, once;
        the frame and features are kept for the episode's record. None: the given task code."""
        source = self.source
        if source is None:
            return None
        self.task_frame = None

        def task(info: dict) -> np.ndarray:  # called once per episode, at its start
            frame = info.get("first_frame")
            if frame is None:
                camera = self.ctx.rig.camera
                if camera is None:  # open() refuses a camera study on a rig without one
                    raise EngineError(
                        f"{self.ctx.subject}: the camera task source needs the episode's first "
                        f"frame, and the {self.ctx.participant.rig_name} rig has no camera"
                    )
                frame = camera.frame()
            feats = source.episode_features(("engine-episode", next(_TASK_KEYS)), frame)
            self.task_frame = (np.asarray(frame), feats)
            return np.asarray(feats, dtype=np.float64)

        return task

    def take_frame(self) -> tuple[np.ndarray | None, np.ndarray | None]:
        """The last episode's (task image, features), or (None, None)."""
        return self.task_frame or (None, None)

    def save_task_image(self, name: str, frame: np.ndarray | None, features: np.ndarray | None) -> str | None:
        """Store a task image under the data dir (PNG, atomic); returns its path relative to
        the data dir, as the episodes table's `first_frame_path` holds it."""
        if frame is None:
            return None
        ctx = self.ctx
        rel = f"frames/{ctx.subject}/session-{ctx.sid:05d}/{name}.png"
        save_task_image(frame, ctx.store.data_dir / rel)
        if features is not None and self.source is not None:
            self.source.remember(rel, features)
        return rel

    def calibration_recorder(self, attempt: int, examples: list[TaskExample]) -> Callable[[EpisodeResult], None] | None:
        """`calibrate_x`'s `on_episode` in a camera study: each calibration episode's task image
        is stored, and (if it ran) it becomes an example for the feature statistics and the task
        head's auxiliary loss. None: not a camera study."""
        if self.source is None:
            return None

        def record(r: EpisodeResult) -> None:
            frame, feats = self.take_frame()
            self.task_frame = None
            self._calibration_episodes += 1
            rel = self.save_task_image(f"calibration-{attempt:02d}-{self._calibration_episodes:03d}", frame, feats)
            if rel is not None and r.outcome != Outcome.FAILED and r.steps > 1:
                examples.append(task_example(self.ctx.store.data_dir, rel, r, "calibration"))

        return record

    def task_examples(self) -> list[TaskExample]:
        """The unassisted episodes before training that fix the feature statistics and are the
        auxiliary loss's first examples: the calibration of x, then familiarization."""
        cam = self.ctx.s.camera
        return [] if cam is None else cam.task_examples

    def example_features(self, examples: list[TaskExample]) -> np.ndarray:
        assert self.source is not None
        data_dir = self.ctx.store.data_dir
        rows = []
        for e in examples:
            path = data_dir / e.image
            data = path.read_bytes() if path.exists() else b""
            if sha256_hex(data) != e.sha256:
                raise EngineError(
                    f"task image {path} of {self.ctx.subject} is missing or does not "
                    "match its recorded sha256; restore it from a backup"
                )
            rows.append(self.source.image_features(data_dir, e.image))
        return np.array(rows, dtype=np.float64)

    def prepare_controller(self, ctrl: RLController, from_policy_zero: bool) -> None:
        """Before training (no checkpoint yet): fix the feature statistics from the unassisted
        episodes' first frames (a fine-tuned policy-zero keeps its own, which its actor was
        trained on), add those episodes as the task head's auxiliary examples, and prefit the
        head on them, as `tahsc.simstudy.training.train_run` does with its calibration and
        baseline episodes."""
        examples = self.task_examples()
        feats = self.example_features(examples)
        agent, config = ctrl.agent, ctrl.config
        if from_policy_zero:
            ti = agent.actor.task_input
            assert ti is not None  # a camera study's controller has a task input (feature_dim > 0)
            agent.set_feature_statistics(ti.feat_mean.numpy(), ti.feat_std.numpy())
            for net in (agent.critic, agent.critic_target):
                assert net.task_input is not None  # as the actor's
                net.task_input.head.load_state_dict(ti.head.state_dict())
        else:
            if len(feats) < 2:
                raise EngineError(
                    f"{self.ctx.subject}: the camera task source needs the first frames "
                    f"of at least 2 unassisted episodes before training, got {len(feats)}"
                )
            agent.set_feature_statistics(*feature_statistics(feats, config.task_feature_norm))
        omega = config.episode.omega_mm
        for f, e in zip(feats, examples):
            agent.add_task_example(f, np.asarray(e.displacement_mm, dtype=np.float64) / omega)
        agent.fit_task_head(config.task_head_prefit_steps)

    def policy_metadata(self) -> dict[str, Any]:
        """What a policy trained through this detector records about it."""
        assert self.source is not None
        return {
            "task_detector": self.source.identity,
            "feature_statistics": {
                "tensors": ["task_input.feat_mean", "task_input.feat_std"],
                "mode": self.ctx.base_config.task_feature_norm,
                "frames": len(self.task_examples()),
                "from": "the first frames of the calibration and familiarization episodes",
            },
            "random_vgg_weights": self.source.random_weights,
        }


__all__ = ["CameraSource", "EngineCamera", "describe_identity", "detector_identity", "same_features", "task_example"]
