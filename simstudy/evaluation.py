"""Checks of what a trained policy does, beyond its return: does it push the way the user goes?"""

from __future__ import annotations

from typing import Any

import numpy as np

from tahsc.controller.algorithm1 import DIRECTIONS, auto_label
from tahsc.controller.episode import EpisodeConfig, EpisodeResult, Policy, TaskFn, run_episode
from tahsc.rig.sim import SimRig
from tahsc.vocabulary import Samples

PUSH_EPISODES_PER_DIRECTION = 10
"""Noise-free episodes per direction behind `push_along_path`. A policy's push varies from episode
to episode (the demo the simulated user follows, the camera scene), by up to 0.3-0.4 N (sd) for a
camera policy; with 10 episodes the standard error of the mean is about a third of that spread,
with 2 it is about 70%."""


def epoch_row(results: list[EpisodeResult]) -> dict[str, Any]:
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


def push_along_path(
    rig: SimRig,
    policy: Policy | None,
    config: EpisodeConfig,
    task: TaskFn | None = None,
    episodes_per_direction: int = PUSH_EPISODES_PER_DIRECTION,
) -> dict[str, Any]:
    """Mean component of the assistive force along the demonstrated path's direction (N), per
    direction, over noise-free episodes. Positive = the policy pushes the way the task goes.

    The path direction at each step is the tangent of the demo the simulated user follows, at the
    demo sample nearest to the haptic tip.

    Returns {"+1": mean, "-1": mean} (over every step of the direction's episodes) and, per
    direction, how the episodes spread: "episodes" (per direction), "se" (standard error of the
    per-episode means; None from one episode) and "episodes_positive" (the fraction of episodes
    whose own mean is > 0).
    """
    if episodes_per_direction < 1:
        raise ValueError(f"episodes_per_direction must be >= 1, got {episodes_per_direction}")
    out: dict[str, Any] = {"episodes": int(episodes_per_direction), "se": {}, "episodes_positive": {}}
    for direction in DIRECTIONS:
        comps = []
        for _ in range(episodes_per_direction):
            r = run_episode(rig, direction, policy, config, task=task)
            demo = rig.demos.of_direction(direction)[r.info["demo_index"]].haptic_mm
            tangent = np.gradient(demo, axis=0)
            tangent /= np.maximum(np.linalg.norm(tangent, axis=1, keepdims=True), 1e-12)
            pos, force = r.samples[:, Samples.HAPTIC_POS], r.samples[:, Samples.FORCE]
            d2 = ((pos[:, None, :] - demo[None, :, :]) ** 2).sum(-1)
            nearest = d2.argmin(axis=1)
            comps.append(np.einsum("ij,ij->i", force, tangent[nearest]))
        key = "+1" if direction == 1 else "-1"
        means = np.array([c.mean() for c in comps])
        out[key] = float(np.concatenate(comps).mean())
        out["se"][key] = float(means.std(ddof=1) / np.sqrt(len(means))) if len(means) > 1 else None
        out["episodes_positive"][key] = float((means > 0).mean())
    return out


def check_policy(
    rig: SimRig,
    policy: Policy,
    config: EpisodeConfig,
    task: TaskFn | None = None,
    epochs: int = 5,
    episodes_per_direction: int = PUSH_EPISODES_PER_DIRECTION,
) -> dict[str, Any]:
    """What a trained policy does on `rig`, without learning: `epochs` unassisted and `epochs`
    assisted testing epochs (no noise; one episode per direction each) of the same simulated user,
    then `push_along_path`. Returns the epoch times (s), the assisted time's reduction against the
    unassisted one, the timeouts, the assisted epoch return and the push (`push_along_path_n`)."""
    if epochs < 1:
        raise ValueError(f"epochs must be >= 1, got {epochs}")

    def epoch(pol: Policy | None) -> dict[str, Any]:
        return epoch_row([auto_label(run_episode(rig, d, pol, config, task=task)) for d in DIRECTIONS])

    unassisted = [epoch(None) for _ in range(epochs)]
    assisted = [epoch(policy) for _ in range(epochs)]
    t0 = float(np.mean([r["time_s"] for r in unassisted]))
    t1 = float(np.mean([r["time_s"] for r in assisted]))
    return {
        "epochs": int(epochs),
        "unassisted_epoch_time_s": t0,
        "assisted_epoch_time_s": t1,
        "reduction_vs_unassisted": 1.0 - t1 / t0,
        "unassisted_timeouts": int(sum(r["timeouts"] for r in unassisted)),
        "assisted_timeouts": int(sum(r["timeouts"] for r in assisted)),
        "assisted_epoch_reward": float(np.mean([r["reward"] for r in assisted])),
        "push_along_path_n": push_along_path(
            rig, policy, config, task=task, episodes_per_direction=episodes_per_direction
        ),
    }


__all__ = ["PUSH_EPISODES_PER_DIRECTION", "check_policy", "epoch_row", "push_along_path"]
