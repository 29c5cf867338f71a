"""A small generator of tidy tables with known effects, shared by the analysis tests (and its own
schema test). Independent of `analysis.synthetic` on purpose: the tests' expectations must not
come from the code under test.

Known effects on each episode's duration: policy-zero x0.85, own x0.70, post-training x0.90,
epoch noise lognormal sigma 0.04; speed follows from a fixed 150 mm path.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

SUBJECTS = [f"S{i:02d}" for i in range(6)]
EFFECT = {"none": 1.0, "policy-zero": 0.85, "own": 0.70}
POST_LEARNING = 0.90

EPISODE_COLUMNS = [
    "study",
    "subject",
    "session",
    "stage",
    "block",
    "condition",
    "epoch",
    "phase",
    "episode",
    "episode_id",
    "direction",
    "outcome",
    "timeout",
    "duration_s",
    "reward",
    "mean_speed",
    "mean_force",
    "policy_id",
    "x_mm_s",
    "started_at",
    "task_image",
]
SAMPLE_COLUMNS = [
    "episode_id",
    "step",
    "time_s",
    "haptic_x_mm",
    "haptic_y_mm",
    "haptic_z_mm",
    "haptic_vx_mm_s",
    "haptic_vy_mm_s",
    "haptic_vz_mm_s",
    "force_x_n",
    "force_y_n",
    "force_z_n",
    "manip_x_mm",
    "manip_y_mm",
    "manip_z_mm",
    "reward",
]


def make_study(
    n_subjects: int = 6,
    *,
    epochs_per_cell: int = 5,
    training_epochs: int = 10,
    n_samples: int = 60,
    seed: int = 1,
    fail_every: int = 17,
) -> tuple[pd.DataFrame, pd.DataFrame]:
    """Episodes and samples of `n_subjects` subjects through pre / training / post.

    Every `fail_every`-th episode fails once and is repeated (0: no failures).
    """
    rng = np.random.default_rng(seed)
    episodes, samples = [], []
    episode_id = 0
    for i in range(n_subjects):
        subject = f"S{i:02d}"
        base = 2.0 * np.exp(rng.normal(0, 0.1))
        plan = []
        for block, condition in enumerate(["none", "policy-zero"]):
            plan += [("pre", block, condition, e, "test", EFFECT[condition]) for e in range(1, epochs_per_cell + 1)]
        for e in range(1, training_epochs + 1):
            plan.append(("training", 0, "own", e, "train", 1.0 - 0.02 * e))
            if e % 5 == 0:
                plan.append(("training", 0, "own", e, "test", 0.95 - 0.02 * e))
        for block, condition in enumerate(["own", "none"]):
            plan += [
                ("post", block, condition, e, "test", EFFECT[condition] * POST_LEARNING)
                for e in range(1, epochs_per_cell + 1)
            ]
        for stage, block, condition, epoch, phase, factor in plan:
            for episode in (0, 1):
                attempts = [True, False] if fail_every and (episode_id + 1) % fail_every == 0 else [False]
                for failed in attempts:
                    episode_id += 1
                    duration = base * factor * float(np.exp(rng.normal(0, 0.04)))
                    duration = duration * 0.4 if failed else duration
                    t = np.linspace(0, duration, n_samples)
                    tau = t / duration
                    s = 10 * tau**3 - 15 * tau**4 + 6 * tau**5
                    s = s if episode == 0 else 1 - s
                    pos = np.stack([150 * s, 3 * np.sin(2 * np.pi * s), 40 * np.sin(np.pi * s)], 1)
                    vel = np.gradient(pos, t, axis=0)
                    speed = np.linalg.norm(vel, axis=1, keepdims=True)
                    unit = np.divide(vel, speed, out=np.zeros_like(vel), where=speed > 0)
                    gain = {"none": 0.0, "policy-zero": 0.5, "own": 0.3}[condition]
                    force = gain * unit
                    reward = -0.5 * np.linalg.norm(force, axis=1) - 0.1
                    outcome = "failed" if failed else "successful"
                    if not failed:
                        reward[-1] += 10
                    episodes.append(
                        dict(
                            study="test",
                            subject=subject,
                            session=1,
                            stage=stage,
                            block=block,
                            condition=condition,
                            epoch=epoch,
                            phase=phase,
                            episode=episode,
                            episode_id=episode_id,
                            direction=1 if episode == 0 else -1,
                            outcome=outcome,
                            timeout=False,
                            duration_s=duration,
                            reward=float(reward.sum()),
                            mean_speed=float(speed.mean()),
                            mean_force=float(np.linalg.norm(force, axis=1).mean()),
                            policy_id="" if condition == "none" else f"P-{condition}-{subject}",
                            x_mm_s=150.0,
                            started_at=f"2025-01-01T10:{episode_id // 60 % 60:02d}:{episode_id % 60:02d}Z",
                            task_image="",
                        )
                    )
                    samples.append(
                        pd.DataFrame(
                            {
                                "episode_id": episode_id,
                                "step": np.arange(n_samples),
                                "time_s": t,
                                "haptic_x_mm": pos[:, 0],
                                "haptic_y_mm": pos[:, 1],
                                "haptic_z_mm": pos[:, 2],
                                "haptic_vx_mm_s": vel[:, 0],
                                "haptic_vy_mm_s": vel[:, 1],
                                "haptic_vz_mm_s": vel[:, 2],
                                "force_x_n": force[:, 0],
                                "force_y_n": force[:, 1],
                                "force_z_n": force[:, 2],
                                "manip_x_mm": pos[:, 0] + 200,
                                "manip_y_mm": pos[:, 1],
                                "manip_z_mm": pos[:, 2] - 30,
                                "reward": reward,
                            }
                        )
                    )
    return pd.DataFrame(episodes, columns=EPISODE_COLUMNS), pd.concat(samples, ignore_index=True)


def make_questionnaires(n_subjects: int = 6, seed: int = 2) -> pd.DataFrame:
    """NASA-TLX rows: own policy lowers the workload by about 15 points."""
    rng = np.random.default_rng(seed)
    rows = []
    for i in range(n_subjects):
        for stage, conditions in (("pre", ["none", "policy-zero"]), ("post", ["none", "own"])):
            for condition in conditions:
                shift = {"none": 0, "policy-zero": -6, "own": -15}[condition]
                scales = np.clip(50 + shift + rng.normal(0, 4, 6), 0, 100)
                row = dict(
                    subject=f"S{i:02d}",
                    stage=stage,
                    condition=condition,
                    **dict(zip(["mental", "physical", "temporal", "performance", "effort", "frustration"], scales)),
                )
                row["raw_tlx"] = float(scales.mean())
                rows.append(row)
    return pd.DataFrame(rows)


def test_generator_matches_the_documented_schema():
    episodes, samples = make_study(2, epochs_per_cell=2, training_epochs=5, n_samples=20)
    assert list(episodes.columns) == EPISODE_COLUMNS
    assert list(samples.columns) == SAMPLE_COLUMNS
    assert set(samples["episode_id"]) == set(episodes["episode_id"])
    assert (episodes["outcome"] == "failed").any()
    assert set(episodes["stage"]) == {"pre", "training", "post"}
