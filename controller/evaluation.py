"""Checks of what a trained policy does, beyond its return: does it push the way the user goes?"""

from __future__ import annotations

import numpy as np

from controller.episode import EpisodeConfig, run_episode

PUSH_EPISODES_PER_DIRECTION = 10
"""Noise-free episodes per direction behind `push_along_path`. A policy's push varies from episode
to episode (the demo the simulated user follows, the camera scene), by up to 0.3-0.4 N (sd) for a
camera policy; with 10 episodes the standard error of the mean is about a third of that spread,
with 2 it is about 70%."""


def push_along_path(rig, policy, config: EpisodeConfig, task=None,
                    episodes_per_direction: int = PUSH_EPISODES_PER_DIRECTION) -> dict:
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
    out: dict = {"episodes": int(episodes_per_direction), "se": {}, "episodes_positive": {}}
    for direction in (1, -1):
        comps = []
        for _ in range(episodes_per_direction):
            r = run_episode(rig, direction, policy, config, task=task)
            demo = rig.demos.of_direction(direction)[r.info["demo_index"]].haptic_mm
            tangent = np.gradient(demo, axis=0)
            tangent /= np.maximum(np.linalg.norm(tangent, axis=1, keepdims=True), 1e-12)
            pos, force = r.samples[:, 1:4], r.samples[:, 7:10]
            d2 = ((pos[:, None, :] - demo[None, :, :]) ** 2).sum(-1)
            nearest = d2.argmin(axis=1)
            comps.append(np.einsum("ij,ij->i", force, tangent[nearest]))
        key = "+1" if direction == 1 else "-1"
        means = np.array([c.mean() for c in comps])
        out[key] = float(np.concatenate(comps).mean())
        out["se"][key] = float(means.std(ddof=1) / np.sqrt(len(means))) if len(means) > 1 else None
        out["episodes_positive"][key] = float((means > 0).mean())
    return out
