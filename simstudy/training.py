"""One seed of the simulation study: calibrate x, measure the unassisted baseline with the same
simulated user, then Algorithm 1 (`controller.algorithm1`) with its testing epochs, and the push
along the path of the trained policy (docs/simulation.md)."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from tahsc.controller.algorithm1 import Phase, run_epoch, schedule
from tahsc.controller.camera_task import CameraTask
from tahsc.controller.episode import EpisodeResult
from tahsc.controller.training import RLController, calibrate_x
from tahsc.rig.sim import SimRig
from tahsc.simstudy.config import RunConfig
from tahsc.simstudy.evaluation import epoch_row, push_along_path
from tahsc.vocabulary import TaskSource


@dataclass
class TrainRun:
    """What one seed's run produced."""

    rows: list[dict[str, Any]]
    """The learning curve: one row per training and testing epoch (`CURVE_COLUMNS`)."""
    summary: dict[str, Any]
    ctrl: RLController
    """The trained RL-controller."""
    camera_task: CameraTask | None
    """The camera task source it trained with (None: the given task code)."""


def train_run(
    rig: SimRig,
    config: RunConfig,
    seed: int = 0,
    progress: Callable[[str, int], None] | None = None,
    frame_dir: str | Path | None = None,
) -> TrainRun:
    """A whole reproduction run for one seed: calibrate x, measure the unassisted baseline with
    the same simulated user, then Algorithm 1 with testing epochs."""
    train = config.train
    try:
        source = TaskSource(train.task_source)
    except ValueError:
        raise ValueError(f"task_source must be 'given' or 'camera', not {train.task_source!r}") from None
    camera_task = CameraTask(rig, frame_dir, seed) if source == TaskSource.CAMERA else None
    task = camera_task
    calibration: list[EpisodeResult] = []
    x = calibrate_x(rig, train, seed, task=task, on_episode=calibration.append)
    ep = replace(train.episode, x_mm_s=x)
    baseline_results = [run_epoch(rig, None, ep, train=False, task=task) for _ in range(config.baseline_epochs)]
    baseline = [epoch_row(r) for r in baseline_results]
    if camera_task is not None:
        ctrl = RLController(train, seed, obs_dim=6 + camera_task.feature_dim, feature_dim=camera_task.feature_dim)
        ctrl.agent.set_feature_statistics(*camera_task.statistics(train.task_feature_norm))
        for r in calibration + [r for res in baseline_results for r in res]:
            ctrl.add_task_example(r)
        ctrl.agent.fit_task_head(train.task_head_prefit_steps)
    else:
        ctrl = RLController(train, seed)
    rows = []
    epochs = schedule(train.epochs, train.test_every)
    for i, (epoch, phase) in enumerate(epochs):
        results = run_epoch(rig, ctrl, ep, train=phase == Phase.TRAIN, max_repeats=train.max_repeats, task=task)
        rows.append({"seed": seed, "epoch": epoch, "phase": phase.value, **epoch_row(results)})
        if progress is not None and (i + 1 == len(epochs) or epochs[i + 1][0] != epoch):
            progress("epoch", epoch)  # the epoch is done (its testing epoch too)
    summary = {
        "push_along_path_n": push_along_path(rig, ctrl.policy, ep, task=task),
        "seed": seed,
        "x_mm_s": x,
        "unassisted_epoch_time_s": float(np.mean([b["time_s"] for b in baseline])),
        "unassisted_epoch_reward": float(np.mean([b["reward"] for b in baseline])),
        "updates": ctrl.agent.updates,
        "task_source": train.task_source,
    }
    if camera_task is not None:
        summary["random_vgg_weights"] = camera_task.random_weights
        summary["task_frames"] = camera_task.episodes
        summary["task_detector_kernels"] = camera_task.detector.base.layer_plan()
    return TrainRun(rows, summary, ctrl, camera_task)


__all__ = ["TrainRun", "train_run"]
