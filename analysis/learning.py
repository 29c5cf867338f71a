"""Learning curves of the policy-training stage: reward and time per epoch, epoch by epoch, with
the testing epochs (no noise, no learning; after every 5 training epochs) marked."""

from __future__ import annotations

import numpy as np
import pandas as pd
from scipy import stats

CURVE_MEASURES = ("reward", "time_per_epoch_s")
LOG_MEASURES = ("time_per_epoch_s",)
"""Curve measures summarised on the log scale (geometric means)."""


def learning_curves(epochs: pd.DataFrame, *, stage: str = "training") -> pd.DataFrame:
    """One row per training-stage epoch of each subject.

    epochs: `analysis.metrics.epoch_metrics` output.

    Columns: ``subject, session, block, epoch, phase, is_test, reward`` (epoch return),
    ``time_per_epoch_s`` (NaN when the epoch is incomplete), ``study``.
    """
    cols = ["study", "subject", "session", "block", "epoch", "phase", "is_test", *CURVE_MEASURES]
    if epochs is None or len(epochs) == 0:
        return pd.DataFrame(columns=cols)
    curves = epochs[epochs["stage"] == stage].copy()
    curves["is_test"] = curves["phase"] == "test"
    return (
        curves[cols]
        .sort_values(["subject", "session", "block", "epoch", "is_test"], kind="stable")
        .reset_index(drop=True)
    )


def learning_curve_summary(curves: pd.DataFrame, *, unit: str = "subject", ci_level: float = 0.95) -> pd.DataFrame:
    """Mean curve over `unit` (subjects, or seeds/runs) with a t-based CI per epoch and phase.
    Time per epoch is summarised on the log scale, like every time analysis: its ``mean`` is the
    geometric mean over units and its CI the back-transformed t interval of the mean log time.

    Columns: ``epoch, phase, measure, n, mean, ci_low, ci_high`` (CI NaN where n < 2).
    """
    cols = ["epoch", "phase", "measure", "n", "mean", "ci_low", "ci_high"]
    if curves is None or len(curves) == 0:
        return pd.DataFrame(columns=cols)
    # a unit with several training blocks/sessions contributes its mean per epoch
    per_unit = curves.groupby([unit, "epoch", "phase"])[list(CURVE_MEASURES)].mean().reset_index()
    long = per_unit.melt(
        id_vars=[unit, "epoch", "phase"], value_vars=list(CURVE_MEASURES), var_name="measure", value_name="value"
    ).dropna(subset=["value"])
    if long.empty:
        return pd.DataFrame(columns=cols)
    logged = long["measure"].isin(LOG_MEASURES)
    long = long[~logged | (long["value"] > 0)].copy()
    logged = long["measure"].isin(LOG_MEASURES)
    long.loc[logged, "value"] = np.log(long.loc[logged, "value"].to_numpy(float))
    out = long.groupby(["epoch", "phase", "measure"])["value"].agg(n="size", mean="mean", sd="std").reset_index()
    tcrit = stats.t.ppf(0.5 + ci_level / 2, np.maximum(out["n"] - 1, 1))
    half = np.where(out["n"] >= 2, tcrit * out["sd"] / np.sqrt(out["n"]), np.nan)
    out["ci_low"] = out["mean"] - half
    out["ci_high"] = out["mean"] + half
    back = out["measure"].isin(LOG_MEASURES)
    for column in ("mean", "ci_low", "ci_high"):
        out.loc[back, column] = np.exp(out.loc[back, column].to_numpy(float))
    return out[cols].sort_values(["measure", "phase", "epoch"]).reset_index(drop=True)
