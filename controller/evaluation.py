"""Checks of what a trained policy does, beyond its return: does it push the way the user goes?"""

from __future__ import annotations

import numpy as np

from tahsc.controller.episode import EpisodeConfig, run_episode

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


def check_policy(rig, policy, config: EpisodeConfig, task=None, epochs: int = 5,
                 episodes_per_direction: int = PUSH_EPISODES_PER_DIRECTION) -> dict:
    """What a trained policy does on `rig`, without learning: `epochs` unassisted and `epochs`
    assisted testing epochs (no noise; one episode per direction each) of the same simulated user,
    then `push_along_path`. Returns the epoch times (s), the assisted time's reduction against the
    unassisted one, the timeouts, the assisted epoch return and the push (`push_along_path_n`)."""
    from tahsc.controller.training import auto_label, epoch_row

    if epochs < 1:
        raise ValueError(f"epochs must be >= 1, got {epochs}")

    def epoch(pol) -> dict:
        return epoch_row([auto_label(run_episode(rig, d, pol, config, task=task)) for d in (1, -1)])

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
        "push_along_path_n": push_along_path(rig, policy, config, task=task,
                                             episodes_per_direction=episodes_per_direction),
    }
