"""Algorithm 1, the TAHSC training loop: episodes with AR-p exploration, the terminal reward,
|T| minibatch updates after each episode, failed episodes discarded and repeated, and a testing
epoch (no noise, no learning) after every `test_every` training epochs."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, replace
from typing import Callable

import numpy as np

from tahsc.controller.ddpg import DDPG, DDPGConfig
from tahsc.controller.episode import EpisodeConfig, EpisodeResult, run_episode
from tahsc.controller.noise import ARProcess
from tahsc.rig.interface import Rig


@dataclass(frozen=True)
class TrainConfig:
    """A training run; defaults are the paper's simulation study."""

    epochs: int = 25
    """Training epochs (one epoch = two episodes, one per direction)."""
    test_every: int = 5
    """A testing epoch after every this many training epochs (the paper's figures: 5)."""
    ar_order: int = 3
    """AR-p order p."""
    ar_alpha: float = 0.8
    """AR-p root alpha (0.8 simulation, 0.9 real rig)."""
    max_repeats: int = 20
    """Give up an episode after this many consecutive failed repeats."""
    calibration_episodes: int = 4
    """Episodes with random forces used to calibrate x."""
    baseline_epochs: int = 5
    """Unassisted epochs measured with the same simulated user for the baseline."""
    task_source: str = "given"
    """'given': the task code is the direction (the paper's simulator); 'camera': decoded from the
    episode's first camera frame by the frozen VGG16 and a dense task head trained with DDPG."""
    task_dim: int = 1
    """Length of the task code the camera task head produces."""
    task_feature_norm: str = "per-feature"
    """Camera task source: how the VGG16 features are standardised before the task head, with
    statistics fixed from the unassisted episodes' first frames before training: 'per-feature'
    (each feature's mean and standard deviation, the deviation floored at a tenth of the median) or
    'global' (the mean and one scale for all features)."""
    task_head_prefit_steps: int = 3000
    """Camera task source with the auxiliary task loss on (DDPGConfig.task_aux_weight > 0): steps
    of that loss alone on the task head, over the calibration and baseline episodes, before
    training starts."""
    episode: EpisodeConfig = field(default_factory=EpisodeConfig)
    ddpg: DDPGConfig = field(default_factory=DDPGConfig)

    def to_dict(self) -> dict:
        return asdict(self)


class RLController:
    """The RL-controller: a DDPG agent, its AR-p exploration, and the episode settings.

    feature_dim > 0 (camera task source): observations end with that many camera features."""

    def __init__(self, config: TrainConfig, seed: int = 0, obs_dim: int = 7, feature_dim: int = 0):
        self.config = config
        self.seed = seed
        self.agent = DDPG(obs_dim, 3, config.ddpg, seed=seed, feature_dim=feature_dim, task_dim=config.task_dim)
        self.noise = ARProcess(config.ar_order, config.ar_alpha, 3, seed=seed + 10_000)

    def add_task_example(self, result: EpisodeResult) -> None:
        """An episode for the task head's auxiliary loss (camera task source): its first frame's
        features and the user's net displacement."""
        if self.agent.task_aux and result.steps > 1:
            p_h = result.samples[:, 1:4]
            self.agent.add_task_example(result.obs[0, 6:], (p_h[-1] - p_h[0]) / self.config.episode.omega_mm)

    def policy(self, obs: np.ndarray) -> np.ndarray:
        return self.agent.act(obs)

    def learn(self, result: EpisodeResult) -> int:
        """Add a labelled episode's transitions and run |T| minibatch updates (Algorithm 1).
        A failed episode adds nothing. Returns the number of transitions added."""
        if not result.labelled:
            raise RuntimeError("label the episode (successful / unsuccessful / failed) before learning from it")
        if result.outcome == "failed" or result.steps == 0:
            return 0
        self.agent.buffer.add_batch(result.obs, result.act, result.rew, result.next_obs, result.absorbing)
        self.add_task_example(result)
        self.agent.train(result.steps)
        return result.steps


def auto_label(result: EpisodeResult) -> EpisodeResult:
    """The simulator's labeller: reached the goal -> successful; time limit -> unsuccessful;
    a fault -> failed."""
    return result.label(result.outcome)


class CalibrationStopped(Exception):
    """`calibrate_x` was stopped by its `should_stop` (the app's pause): no x was measured."""


def calibrate_x(rig: Rig, config: TrainConfig, seed: int = 0, task=None,
                on_episode: Callable[[EpisodeResult], None] | None = None,
                should_stop: Callable[[], bool] | None = None,
                on_step: Callable[[int, np.ndarray], None] | None = None) -> float:
    """x = the largest user speed observed while random forces are applied (full-scale AR-p
    forces, no policy), over `calibration_episodes` episodes alternating directions (each passed
    to `on_episode` when given). `should_stop` and `on_step` go to every episode (the app's pause
    and live view); a stop raises `CalibrationStopped`."""
    noise = ARProcess(config.ar_order, config.ar_alpha, 3, seed=seed + 20_000)
    ep = replace(config.episode, sigma=1.0)
    top = 0.0
    for i in range(config.calibration_episodes):
        if should_stop is not None and should_stop():
            raise CalibrationStopped(f"the calibration of x was stopped before its episode {i + 1}")
        r = run_episode(rig, 1 if i % 2 == 0 else -1, lambda o: np.zeros(3), ep, noise=noise, task=task,
                        should_stop=should_stop, on_step=on_step)
        if should_stop is not None and should_stop():
            raise CalibrationStopped(f"the calibration of x was stopped during its episode {i + 1}")
        if on_episode is not None:
            on_episode(r)
        if r.steps:
            top = max(top, float(np.linalg.norm(r.samples[:, 4:7], axis=1).max()))
    if top <= 0.0:
        raise RuntimeError("calibration of x saw no motion: check the rig")
    return top


def epoch_row(results: list[EpisodeResult]) -> dict:
    """The epoch's figures: return, time (both episodes), mean speed and force, timeouts."""
    steps = sum(r.steps for r in results)
    speed = sum(r.mean_speed_mm_s * r.steps for r in results) / max(steps, 1)
    force = sum(r.mean_force_n * r.steps for r in results) / max(steps, 1)
    return {
        "reward": float(sum(r.episode_return for r in results)),
        "time_s": float(sum(r.duration_s for r in results)),
        "mean_speed": float(speed),
        "mean_force": float(force),
        "timeouts": int(sum(r.timeout for r in results)),
    }


def run_epoch(
    rig: Rig,
    ctrl: RLController | None,
    episode_config: EpisodeConfig,
    *,
    train: bool,
    labeller: Callable[[EpisodeResult], EpisodeResult] = auto_label,
    max_repeats: int = 20,
    on_episode: Callable[[EpisodeResult], None] | None = None,
    task=None,
) -> list[EpisodeResult]:
    """One epoch: an episode in each direction. Failed episodes are discarded and repeated."""
    out = []
    for direction in (1, -1):
        for _ in range(max_repeats):
            policy = ctrl.policy if ctrl is not None else None
            noise = ctrl.noise if (train and ctrl is not None) else None
            r = labeller(run_episode(rig, direction, policy, episode_config, noise=noise, task=task))
            if on_episode is not None:
                on_episode(r)
            if r.outcome == "failed":
                continue
            if train and ctrl is not None:
                ctrl.learn(r)
            out.append(r)
            break
        else:
            raise RuntimeError(f"{max_repeats} consecutive failed episodes in direction {direction:+d}: check the rig")
    return out


class CameraTask:
    """The camera task source for `run_episode`: the rig camera's first frame of each episode goes
    through the frozen VGG16 task detector; the features are held for the whole episode. The frames
    are saved under `frame_dir` (PNG) when given."""

    def __init__(self, rig: Rig, frame_dir=None, seed: int = 0):
        import warnings

        from tahsc.controller.task_detector import RandomFeaturesWarning, TaskDetector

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
            from tahsc.rig.camera import save_task_image

            save_task_image(frame, f"{self.frame_dir}/episode-{self.episodes:04d}.png")
        info["task_frame"] = self.episodes
        self.seen.append(feats)
        return np.asarray(feats, dtype=np.float64)

    def statistics(self, mode: str = "per-feature") -> tuple[np.ndarray, np.ndarray]:
        """`feature_statistics` of the first frames seen so far (calibration and baseline episodes,
        both directions): fixed before training starts."""
        return feature_statistics(np.array(self.seen), mode)


def feature_statistics(features: np.ndarray, mode: str = "per-feature") -> tuple[np.ndarray, np.ndarray]:
    """Mean and standard deviation to standardise task features (rows = frames) with.
    'per-feature': each feature's own, the deviation floored at a tenth of the median deviation (so
    a ReLU feature that happened to be almost constant on these few frames is not blown up);
    'global': one scale for every feature, the RMS distance of a frame's features from the mean."""
    f = np.asarray(features, dtype=np.float64)
    if f.ndim != 2 or len(f) < 2:
        raise ValueError(f"need the features of at least 2 frames as rows, got shape {f.shape}")
    mean = f.mean(axis=0)
    if mode == "per-feature":
        sd = f.std(axis=0)
        return mean, np.maximum(sd, 0.1 * float(np.median(sd)) + 1e-6)
    if mode == "global":
        scale = float(np.sqrt(((f - mean) ** 2).sum(axis=1).mean())) + 1e-6
        return mean, np.full(f.shape[1], scale)
    raise ValueError(f"task_feature_norm must be 'per-feature' or 'global', not {mode!r}")


def train_run(
    rig: Rig,
    config: TrainConfig,
    seed: int = 0,
    progress: Callable[[str, int], None] | None = None,
    frame_dir=None,
) -> tuple[list[dict], dict, RLController]:
    """A whole reproduction run for one seed: calibrate x, measure the unassisted baseline with
    the same simulated user, then Algorithm 1 with testing epochs. Returns the curve rows, a
    summary and the trained RL-controller."""
    task = camera_task = None
    if config.task_source == "camera":
        camera_task = CameraTask(rig, frame_dir, seed)
        task = camera_task
    elif config.task_source != "given":
        raise ValueError(f"task_source must be 'given' or 'camera', not {config.task_source!r}")
    calibration: list[EpisodeResult] = []
    x = calibrate_x(rig, config, seed, task=task, on_episode=calibration.append)
    ep = replace(config.episode, x_mm_s=x)
    baseline_results = [run_epoch(rig, None, ep, train=False, task=task) for _ in range(config.baseline_epochs)]
    baseline = [epoch_row(r) for r in baseline_results]
    if camera_task is not None:
        ctrl = RLController(config, seed, obs_dim=6 + camera_task.feature_dim, feature_dim=camera_task.feature_dim)
        ctrl.agent.set_feature_statistics(*camera_task.statistics(config.task_feature_norm))
        for r in calibration + [r for res in baseline_results for r in res]:
            ctrl.add_task_example(r)
        ctrl.agent.fit_task_head(config.task_head_prefit_steps)
    else:
        ctrl = RLController(config, seed)
    ctrl.camera_task = camera_task
    rows = []
    for epoch in range(1, config.epochs + 1):
        rows.append({"seed": seed, "epoch": epoch, "phase": "train",
                     **epoch_row(run_epoch(rig, ctrl, ep, train=True, max_repeats=config.max_repeats, task=task))})
        if epoch % config.test_every == 0:
            rows.append({"seed": seed, "epoch": epoch, "phase": "test",
                         **epoch_row(run_epoch(rig, ctrl, ep, train=False, max_repeats=config.max_repeats, task=task))})
        if progress is not None:
            progress("epoch", epoch)
    from tahsc.controller.evaluation import push_along_path

    summary = {
        "push_along_path_n": push_along_path(rig, ctrl.policy, ep, task=task),
        "seed": seed,
        "x_mm_s": x,
        "unassisted_epoch_time_s": float(np.mean([b["time_s"] for b in baseline])),
        "unassisted_epoch_reward": float(np.mean([b["reward"] for b in baseline])),
        "updates": ctrl.agent.updates,
        "task_source": config.task_source,
    }
    if camera_task is not None:
        summary["random_vgg_weights"] = camera_task.random_weights
        summary["task_frames"] = camera_task.episodes
        summary["task_detector_kernels"] = camera_task.detector.base.layer_plan()
    return rows, summary, ctrl
