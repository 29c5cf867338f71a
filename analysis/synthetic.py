"""Synthetic tidy tables (episodes, samples, questionnaires) of a whole study with known effects,
for benchmarks and demos of the analysis; no simulator involved.

Effects built in (multiplying each subject's unassisted episode time): policy-zero x0.90, own
policy x0.80, post-training x0.93 (the subjects learn the task); training epochs speed up from
x1.10 to x0.85.
"""

from __future__ import annotations

from dataclasses import dataclass
from datetime import UTC, datetime, timedelta
from typing import Any

import numpy as np
import pandas as pd

from tahsc.vocabulary import SAMPLE_VALUE_COLUMNS, Outcome, Samples


@dataclass(frozen=True)
class SyntheticDesign:
    """Size and effects of the synthetic study."""

    n_subjects: int = 6
    """Subjects S00, S01, ..."""
    pre_epochs: int = 3
    """Epochs per condition in the pre-training tests (and in the post-training tests)."""
    training_epochs: int = 15
    """Training epochs (phase 'train')."""
    test_every: int = 5
    """A testing epoch after every this many training epochs."""
    familiarization_epochs: int = 0
    """Unassisted familiarization epochs (not analysed)."""
    samples_per_episode: int = 300
    """Samples per episode (the control rate follows from the duration)."""
    episode_time_s: float = 2.2
    """Median unassisted episode duration of a subject."""
    effect: tuple[tuple[str, float], ...] = (("none", 1.0), ("policy-zero", 0.90), ("own", 0.80))
    """Time multiplier per condition."""
    post_learning: float = 0.93
    """Time multiplier of the post-training stage."""
    failure_rate: float = 0.03
    """Probability that an episode fails (and is repeated)."""
    seed: int = 0


def _trajectory(
    n: int, duration: float, direction: int, wobble: float, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Minimum-jerk path over an obstacle between (0, 0, 0) and (150, 0, 0) mm."""
    t = np.linspace(0.0, duration, n)
    tau = t / duration
    s = 10 * tau**3 - 15 * tau**4 + 6 * tau**5
    if direction < 0:
        s = 1.0 - s
    tremor = rng.uniform(0.2, 0.6) * np.sin(2 * np.pi * rng.uniform(3, 6) * t + rng.uniform(0, 2 * np.pi))
    pos = np.stack([150.0 * s, wobble * np.sin(2 * np.pi * s) + tremor, 40.0 * np.sin(np.pi * s)], axis=1)
    vel = np.gradient(pos, t, axis=0)
    return t, pos, vel


def synthetic_study(design: SyntheticDesign = SyntheticDesign()) -> tuple[pd.DataFrame, pd.DataFrame, pd.DataFrame]:
    """``(episodes, samples, questionnaires)`` in the schema of docs/data-tables.md."""
    rng = np.random.default_rng(design.seed)
    effect = dict(design.effect)
    episodes: list[dict[str, Any]] = []
    chunks: list[dict[str, np.ndarray]] = []
    questionnaires: list[dict[str, Any]] = []
    episode_id = 0
    clock = datetime(2025, 1, 6, 9, 0, tzinfo=UTC)

    for i in range(design.n_subjects):
        subject = f"S{i:02d}"
        base = design.episode_time_s * float(np.exp(rng.normal(0, 0.15)))
        wobble = float(rng.uniform(2, 10))
        gain = float(rng.uniform(0.3, 0.6))
        order = ["none", "policy-zero"] if i % 2 == 0 else ["policy-zero", "none"]
        post_order = ["none", "own"] if i % 2 == 0 else ["own", "none"]
        plan: list[tuple[str, int, str, int, str, float]] = []
        for e in range(1, design.familiarization_epochs + 1):
            plan.append(("familiarization", 0, "none", e, "test", 1.1))
        for block, condition in enumerate(order):
            for e in range(1, design.pre_epochs + 1):
                plan.append(("pre", block, condition, e, "test", effect[condition]))
        for e in range(1, design.training_epochs + 1):
            progress = (e - 1) / max(design.training_epochs - 1, 1)
            plan.append(("training", 0, "own", e, "train", 1.10 - 0.25 * progress))
            if e % design.test_every == 0:
                plan.append(("training", 0, "own", e, "test", 1.05 - 0.25 * progress))
        for block, condition in enumerate(post_order):
            for e in range(1, design.pre_epochs + 1):
                plan.append(("post", block, condition, e, "test", effect[condition] * design.post_learning))
        for stage, block, condition, epoch, phase, factor in plan:
            for episode in (0, 1):
                direction = 1 if episode == 0 else -1
                while True:
                    failed = rng.random() < design.failure_rate
                    duration = base * factor * float(np.exp(rng.normal(0, 0.06)))
                    if failed:
                        duration *= 0.5
                    n = design.samples_per_episode
                    t, pos, vel = _trajectory(n, duration, direction, wobble, rng)
                    speed = np.linalg.norm(vel, axis=1, keepdims=True)
                    unit = np.divide(vel, speed, out=np.zeros_like(vel), where=speed > 0)
                    if condition == "none":
                        force = np.zeros_like(vel)
                    else:
                        magnitude = gain * (0.8 if condition == "own" else 1.0)
                        noise = 0.08 if condition == "own" else 0.2
                        force = magnitude * unit + rng.normal(0, noise, vel.shape)
                    f_mag = np.linalg.norm(force, axis=1)
                    reward = -0.3 * f_mag - 0.08 * (1.0 + factor)
                    outcome = (
                        Outcome.FAILED
                        if failed
                        else (Outcome.SUCCESSFUL if rng.random() > 0.05 else Outcome.UNSUCCESSFUL)
                    )
                    if not failed:
                        reward[-1] += 10.0 if outcome == Outcome.SUCCESSFUL else -10.0
                    episode_id += 1
                    clock += timedelta(seconds=duration + 2.0)
                    episodes.append(
                        {
                            "study": "synthetic",
                            "subject": subject,
                            "session": 1,
                            "stage": stage,
                            "block": block,
                            "condition": condition,
                            "epoch": epoch,
                            "phase": phase,
                            "episode": episode,
                            "episode_id": episode_id,
                            "direction": direction,
                            "outcome": outcome.value,
                            "timeout": False,
                            "duration_s": duration,
                            "reward": float(reward.sum()),
                            "mean_speed": float(speed.mean()),
                            "mean_force": float(f_mag.mean()),
                            "policy_id": ""
                            if condition == "none"
                            else ("P-zero" if condition == "policy-zero" else f"P-{subject}"),
                            "x_mm_s": 120.0,
                            "started_at": clock.isoformat(),
                            "task_image": "",
                        }
                    )
                    manip = pos * 1.2 + np.array([200.0, 0.0, -30.0])
                    values = np.empty((n, len(SAMPLE_VALUE_COLUMNS)))
                    values[:, Samples.TIME] = t
                    values[:, Samples.HAPTIC_POS] = pos
                    values[:, Samples.HAPTIC_VEL] = vel
                    values[:, Samples.FORCE] = force
                    values[:, Samples.MANIP_POS] = manip
                    values[:, Samples.REWARD] = reward
                    chunks.append(
                        {
                            "episode_id": np.full(n, episode_id),
                            "step": np.arange(n),
                            **dict(zip(SAMPLE_VALUE_COLUMNS, values.T)),
                        }
                    )
                    if not failed:
                        break
        for stage, conditions in (("pre", order), ("post", post_order)):
            for condition in conditions:
                scales = np.clip(rng.normal(45 * effect[condition], 10, 6), 0, 100)
                names = ["mental", "physical", "temporal", "performance", "effort", "frustration"]
                row = {"subject": subject, "stage": stage, "condition": condition, **dict(zip(names, scales.round(1)))}
                row["raw_tlx"] = float(np.mean(scales.round(1)))
                questionnaires.append(row)

    samples = pd.DataFrame({k: np.concatenate([c[k] for c in chunks]) for k in chunks[0]})
    return pd.DataFrame(episodes), samples, pd.DataFrame(questionnaires)
