"""Measures per episode (from the samples) and per epoch (from the episodes).

An **epoch** is the two episodes (there and back) of one subject/session/stage/block/condition/
epoch/phase. Failed episodes (ball dropped; repeated by the protocol) are kept in the store but
never counted here: the epoch's time is the sum of its two non-failed episodes' durations.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from tahsc.analysis.design import STAGES
from tahsc.analysis.smoothness import log_dimensionless_jerk, sparc
from tahsc.vocabulary import SAMPLE_VALUE_COLUMNS, Outcome, Samples

EPOCH_KEY: list[str] = ["subject", "session", "stage", "block", "condition", "epoch", "phase"]
"""The columns that identify one epoch."""

POSITION = list(SAMPLE_VALUE_COLUMNS[Samples.HAPTIC_POS])
VELOCITY = list(SAMPLE_VALUE_COLUMNS[Samples.HAPTIC_VEL])
FORCE = list(SAMPLE_VALUE_COLUMNS[Samples.FORCE])

EPISODE_METRIC_COLUMNS: list[str] = [
    "episode_id",
    "n_samples",
    "duration_s",
    "sampling_rate_hz",
    "mean_speed_mm_s",
    "peak_speed_mm_s",
    "mean_force_n",
    "peak_force_n",
    "path_length_mm",
    "straight_line_mm",
    "path_efficiency",
    "sparc",
    "ldlj",
    "force_velocity_angle_deg",
    "opposing_share",
    "reward_sum",
]
"""Columns of `episode_metrics`."""

_WEIGHTED = ["mean_speed_mm_s", "mean_force_n", "force_velocity_angle_deg", "opposing_share"]
_AVERAGED = ["path_efficiency", "sparc", "ldlj"]
_SUMMED = ["path_length_mm"]

_EPISODE_DEFAULTS: dict[str, object] = {
    "study": "",
    "session": 1,
    "block": 0,
    "phase": "test",
    "episode": 0,
    "timeout": False,
    "reward": np.nan,
    "mean_speed": np.nan,
    "mean_force": np.nan,
    "policy_id": "",
    "started_at": "",
    "outcome": Outcome.SUCCESSFUL.value,
    "task_image": "",
}


def episode_metrics(
    samples: pd.DataFrame, *, force_threshold_n: float = 0.01, speed_threshold_mm_s: float = 1.0
) -> pd.DataFrame:
    """One row per ``episode_id`` with the measures computed from its samples.

    samples: the tidy samples table (docs/data-tables.md).
    force_threshold_n, speed_threshold_mm_s: below these the angle between force and velocity is
        undefined; such samples are left out of the user-assistance agreement measures.

    Returns columns (`EPISODE_METRIC_COLUMNS`): ``duration_s`` (last minus first sample time),
    ``sampling_rate_hz`` (from the median step), ``mean_speed_mm_s`` / ``peak_speed_mm_s`` (|v_H|),
    ``mean_force_n`` / ``peak_force_n`` (|f_H|), ``path_length_mm`` (haptic tip path),
    ``straight_line_mm`` (first to last point), ``path_efficiency`` (straight / path, 1 = straight),
    ``sparc``, ``ldlj`` (smoothness, larger = smoother), ``force_velocity_angle_deg`` (mean angle
    between f_H and v_H), ``opposing_share`` (share of samples with f_H . v_H < 0, the assistance
    opposing the motion), ``reward_sum`` (sum of step rewards). Agreement measures are NaN when
    no force is rendered (condition 'none').

    >>> s = pd.DataFrame({"episode_id": 1, "step": range(3), "time_s": [0, .01, .02],
    ...     "haptic_x_mm": [0, 1, 2], "haptic_y_mm": 0, "haptic_z_mm": 0,
    ...     "haptic_vx_mm_s": 100., "haptic_vy_mm_s": 0, "haptic_vz_mm_s": 0,
    ...     "force_x_n": .5, "force_y_n": 0, "force_z_n": 0, "reward": -1.})
    >>> episode_metrics(s)[["path_length_mm", "mean_force_n", "opposing_share"]].iloc[0].tolist()
    [2.0, 0.5, 0.0]
    """
    if samples is None or len(samples) == 0:
        return pd.DataFrame({c: pd.Series(dtype=float) for c in EPISODE_METRIC_COLUMNS})
    s = samples.sort_values(["episode_id", "step"], kind="stable")
    ids = s["episode_id"].to_numpy()
    boundaries = np.flatnonzero(np.diff(ids)) + 1
    starts = np.concatenate([[0], boundaries])
    ends = np.concatenate([boundaries, [len(s)]])
    pos = s[POSITION].to_numpy(float)
    vel = s[VELOCITY].to_numpy(float)
    force = s[FORCE].to_numpy(float) if all(c in s for c in FORCE) else np.zeros_like(vel)
    time = s["time_s"].to_numpy(float)
    reward = s["reward"].to_numpy(float) if "reward" in s else np.full(len(s), np.nan)
    speed = np.linalg.norm(vel, axis=1)
    force_mag = np.linalg.norm(force, axis=1)
    dot = np.einsum("ij,ij->i", force, vel)
    active = (force_mag > force_threshold_n) & (speed > speed_threshold_mm_s)
    with np.errstate(invalid="ignore", divide="ignore"):
        cos_beta = np.clip(dot / (force_mag * speed), -1.0, 1.0)
    beta_deg = np.degrees(np.arccos(cos_beta))

    rows = []
    for lo, hi in zip(starts, ends):
        t = time[lo:hi]
        n = hi - lo
        dt = float(np.median(np.diff(t))) if n > 1 else float("nan")
        fs = 1.0 / dt if dt > 0 else float("nan")
        p = pos[lo:hi]
        path = float(np.sum(np.linalg.norm(np.diff(p, axis=0), axis=1))) if n > 1 else 0.0
        straight = float(np.linalg.norm(p[-1] - p[0]))
        act = active[lo:hi]
        rows.append(
            {
                "episode_id": ids[lo],
                "n_samples": n,
                "duration_s": float(t[-1] - t[0]) if n > 1 else 0.0,
                "sampling_rate_hz": fs,
                "mean_speed_mm_s": float(speed[lo:hi].mean()),
                "peak_speed_mm_s": float(speed[lo:hi].max()),
                "mean_force_n": float(force_mag[lo:hi].mean()),
                "peak_force_n": float(force_mag[lo:hi].max()),
                "path_length_mm": path,
                "straight_line_mm": straight,
                "path_efficiency": straight / path if path > 0 else float("nan"),
                "sparc": sparc(speed[lo:hi], fs) if np.isfinite(fs) else float("nan"),
                "ldlj": log_dimensionless_jerk(vel[lo:hi], fs) if np.isfinite(fs) else float("nan"),
                "force_velocity_angle_deg": float(beta_deg[lo:hi][act].mean()) if act.any() else float("nan"),
                "opposing_share": float((dot[lo:hi][act] < 0).mean()) if act.any() else float("nan"),
                "reward_sum": float(np.nansum(reward[lo:hi])),
            }
        )
    return pd.DataFrame(rows, columns=EPISODE_METRIC_COLUMNS)


def normalise_episodes(episodes: pd.DataFrame) -> pd.DataFrame:
    """A copy of the episodes table with the optional columns filled with their defaults and the
    types the analysis expects (so thin exports still analyse)."""
    eps = episodes.copy()
    for column, default in _EPISODE_DEFAULTS.items():
        if column not in eps:
            eps[column] = default
    eps["subject"] = eps["subject"].astype(str)
    eps["stage"] = eps["stage"].astype(str)
    eps["condition"] = eps["condition"].astype(str)
    eps["phase"] = eps["phase"].astype(str)
    eps["outcome"] = eps["outcome"].astype(str)
    eps["policy_id"] = eps["policy_id"].fillna("").astype(str)
    for column in ("session", "block", "epoch", "episode"):
        eps[column] = pd.to_numeric(eps[column]).astype(int)
    for column in ("duration_s", "reward", "mean_speed", "mean_force"):
        eps[column] = pd.to_numeric(eps[column], errors="coerce").astype(float)
    return eps


def epoch_metrics(episodes: pd.DataFrame, metrics: pd.DataFrame | None = None) -> pd.DataFrame:
    """One row per epoch (`EPOCH_KEY`), from the non-failed episodes.

    episodes: the tidy episodes table.
    metrics: optional `episode_metrics(samples)`; its sample-derived measures are joined on
        ``episode_id`` (speed and force then come from the samples, not the table's
        ``mean_speed``/``mean_force``).

    Columns: `EPOCH_KEY`, ``study``, ``policy_id``, ``started_at`` (first episode),
    ``n_episodes`` (non-failed), ``n_failed``, ``n_timeouts``, ``complete`` (one non-failed episode
    in each direction), ``time_per_epoch_s`` (sum of the two durations; NaN when incomplete),
    ``reward`` (epoch return, sum of the two; NaN when incomplete), ``success_rate`` (share of
    non-failed episodes that were successful), ``mean_speed_mm_s``, ``mean_force_n``,
    ``opposing_share``, ``force_velocity_angle_deg`` (duration-weighted over the two episodes),
    ``path_efficiency``, ``sparc``, ``ldlj`` (mean of the two), ``path_length_mm`` (sum).
    """
    columns = [
        *EPOCH_KEY,
        "study",
        "policy_id",
        "started_at",
        "n_episodes",
        "n_failed",
        "n_timeouts",
        "complete",
        "time_per_epoch_s",
        "reward",
        "success_rate",
        *_WEIGHTED,
        *_AVERAGED,
        *_SUMMED,
    ]
    if episodes is None or len(episodes) == 0:
        return pd.DataFrame(columns=columns)
    eps = normalise_episodes(episodes)
    eps["mean_speed_mm_s"] = eps["mean_speed"]
    eps["mean_force_n"] = eps["mean_force"]
    if metrics is not None and len(metrics):
        derived = [c for c in (*_WEIGHTED, *_AVERAGED, *_SUMMED) if c in metrics]
        eps = eps.drop(columns=[c for c in derived if c in eps])
        eps = eps.merge(metrics[["episode_id", *derived]], on="episode_id", how="left")
    for column in (*_WEIGHTED, *_AVERAGED, *_SUMMED):
        if column not in eps:
            eps[column] = np.nan

    failed = eps["outcome"] == Outcome.FAILED
    n_failed = eps[failed].groupby(EPOCH_KEY, dropna=False).size().rename("n_failed")
    valid = eps[~failed].sort_values("episode_id", kind="stable")
    # a store should hold one non-failed episode per epoch and direction; keep the last if not
    valid = valid.drop_duplicates([*EPOCH_KEY, "episode"], keep="last").copy()
    if valid.empty:
        return pd.DataFrame(columns=columns)

    weight = valid["duration_s"].clip(lower=0).fillna(0.0)
    for column in _WEIGHTED:
        present = valid[column].notna()
        valid[f"{column}__wx"] = (valid[column] * weight).where(present, 0.0)
        valid[f"{column}__w"] = weight.where(present, 0.0)
    valid["__successful"] = (valid["outcome"] == Outcome.SUCCESSFUL).astype(float)
    valid["__timeout"] = valid["timeout"].astype(bool).astype(int)

    grouped = valid.groupby(EPOCH_KEY, dropna=False, sort=False)
    agg = {
        "study": ("study", "first"),
        "policy_id": ("policy_id", "first"),
        "started_at": ("started_at", "min"),
        "n_episodes": ("episode_id", "size"),
        "n_directions": ("episode", "nunique"),
        "n_timeouts": ("__timeout", "sum"),
        "duration_sum": ("duration_s", "sum"),
        "reward_sum": ("reward", lambda r: r.sum(min_count=len(r))),
        "success_rate": ("__successful", "mean"),
        **{c: (c, "mean") for c in _AVERAGED},
        **{c: (c, lambda x: x.sum(min_count=1)) for c in _SUMMED},
        **{f"{c}__wx": (f"{c}__wx", "sum") for c in _WEIGHTED},
        **{f"{c}__w": (f"{c}__w", "sum") for c in _WEIGHTED},
    }
    out = grouped.agg(**agg).reset_index()
    out = out.merge(n_failed.reset_index(), on=EPOCH_KEY, how="left")
    out["n_failed"] = out["n_failed"].fillna(0).astype(int)
    out["complete"] = out["n_directions"] >= 2
    out["time_per_epoch_s"] = out["duration_sum"].where(out["complete"])
    out["reward"] = out["reward_sum"].where(out["complete"])
    for column in _WEIGHTED:
        w = out[f"{column}__w"]
        out[column] = (out[f"{column}__wx"] / w).where(w > 0)
    stage_order = {s: i for i, s in enumerate(STAGES)}
    out["__stage_order"] = out["stage"].map(stage_order).fillna(len(STAGES))
    out = out.sort_values(["subject", "session", "__stage_order", "block", "epoch", "phase"], kind="stable")
    return out[columns].reset_index(drop=True)


def subject_summary(epochs: pd.DataFrame, measures: list[str] | None = None, *, ci_level: float = 0.95) -> pd.DataFrame:
    """Per-subject descriptives: one row per subject, stage, condition, phase and measure.

    epochs: `epoch_metrics` output.
    measures: epoch columns to summarise (default: time, speed, force, success rate).

    Columns: ``subject, stage, condition, phase, measure, n, mean, sd, median, ci_low, ci_high``;
    the CI is the t interval of the mean over epochs (NaN for n < 2, sd NaN for n < 2).
    """
    from scipy import stats

    measures = measures or ["time_per_epoch_s", "mean_speed_mm_s", "mean_force_n", "success_rate"]
    keys = ["subject", "stage", "condition", "phase"]
    cols = [*keys, "measure", "n", "mean", "sd", "median", "ci_low", "ci_high"]
    if epochs is None or len(epochs) == 0:
        return pd.DataFrame(columns=cols)
    long = epochs.melt(
        id_vars=keys, value_vars=[m for m in measures if m in epochs], var_name="measure", value_name="value"
    ).dropna(subset=["value"])
    if long.empty:
        return pd.DataFrame(columns=cols)
    g = long.groupby([*keys, "measure"], sort=False)["value"]
    out = g.agg(n="size", mean="mean", sd="std", median="median").reset_index()
    sem = out["sd"] / np.sqrt(out["n"])
    tcrit = stats.t.ppf(0.5 + ci_level / 2, np.maximum(out["n"] - 1, 1))
    half = np.where(out["n"] >= 2, tcrit * sem, np.nan)
    out["ci_low"] = out["mean"] - half
    out["ci_high"] = out["mean"] + half
    return out[cols]
