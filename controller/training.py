"""The RL-controller of Algorithm 1 and what its training needs: the training settings
(`TrainConfig`), the controller (a DDPG agent with its AR-p exploration, learning from each
labelled episode), the calibration of the reward's speed threshold x, and the camera features'
statistics. The schedule of epochs is `controller.algorithm1`; the simulation study's runs are
`tahsc.simstudy` (docs/simulation.md)."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from typing import Any

import numpy as np

from tahsc.controller.ddpg import DDPG, DDPGConfig
from tahsc.controller.episode import EpisodeConfig, EpisodeResult, TaskFn, run_episode
from tahsc.controller.noise import ARProcess
from tahsc.rig.interface import Rig
from tahsc.vocabulary import Outcome, Samples, TaskSource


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
    task_source: str = TaskSource.GIVEN.value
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

    def to_dict(self) -> dict[str, Any]:
        """The settings as a nested dict (the episode and DDPG settings as dicts of their own)."""
        return asdict(self)


class RLController:
    """The RL-controller: a DDPG agent, its AR-p exploration, and the episode settings.

    feature_dim > 0 (camera task source): observations end with that many camera features."""

    def __init__(self, config: TrainConfig, seed: int = 0, obs_dim: int = 7, feature_dim: int = 0) -> None:
        self.config = config
        self.seed = seed
        self.agent = DDPG(obs_dim, 3, config.ddpg, seed=seed, feature_dim=feature_dim, task_dim=config.task_dim)
        self.noise = ARProcess(config.ar_order, config.ar_alpha, 3, seed=seed + 10_000)

    def add_task_example(self, result: EpisodeResult) -> None:
        """An episode for the task head's auxiliary loss (camera task source): its first frame's
        features and the user's net displacement."""
        if self.agent.task_aux and result.steps > 1:
            p_h = result.samples[:, Samples.HAPTIC_POS]
            self.agent.add_task_example(result.obs[0, 6:], (p_h[-1] - p_h[0]) / self.config.episode.omega_mm)

    def policy(self, obs: np.ndarray) -> np.ndarray:
        """mu(s), the agent's action for one observation (no exploration noise)."""
        return self.agent.act(obs)

    def learn(self, result: EpisodeResult) -> int:
        """Add a labelled episode's transitions and run |T| minibatch updates (Algorithm 1).
        A failed episode adds nothing. Returns the number of transitions added."""
        if not result.labelled:
            raise RuntimeError("label the episode (successful / unsuccessful / failed) before learning from it")
        if result.outcome == Outcome.FAILED or result.steps == 0:
            return 0
        self.agent.buffer.add_batch(result.obs, result.act, result.rew, result.next_obs, result.absorbing)
        self.add_task_example(result)
        self.agent.train(result.steps)
        return result.steps


class CalibrationStopped(Exception):
    """`calibrate_x` was stopped by its `should_stop` (the app's pause): no x was measured."""


def calibrate_x(
    rig: Rig,
    config: TrainConfig,
    seed: int = 0,
    task: TaskFn | None = None,
    on_episode: Callable[[EpisodeResult], None] | None = None,
    should_stop: Callable[[], bool] | None = None,
    on_step: Callable[[int, np.ndarray], None] | None = None,
) -> float:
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
        r = run_episode(
            rig,
            1 if i % 2 == 0 else -1,
            lambda o: np.zeros(3),
            ep,
            noise=noise,
            task=task,
            should_stop=should_stop,
            on_step=on_step,
        )
        if should_stop is not None and should_stop():
            raise CalibrationStopped(f"the calibration of x was stopped during its episode {i + 1}")
        if on_episode is not None:
            on_episode(r)
        if r.steps:
            top = max(top, float(np.linalg.norm(r.samples[:, Samples.HAPTIC_VEL], axis=1).max()))
    if top <= 0.0:
        raise RuntimeError("calibration of x saw no motion: check the rig")
    return top
