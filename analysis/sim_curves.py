"""The simulation study's learning curves (the paper's simulation figure): reward and time per
epoch, mean and 95% CI over seeds, training and testing, with the unassisted baseline."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
import pandas as pd
from matplotlib.figure import Figure
from scipy import stats


def curve_summary(curves: pd.DataFrame) -> pd.DataFrame:
    """Mean and 95% t-interval over seeds per (phase, epoch) for reward and time_s.

    Returns columns: phase, epoch, n_seeds, reward_mean, reward_ci_low, reward_ci_high,
    time_s_mean, time_s_ci_low, time_s_ci_high, timeouts.
    """
    out = []
    for (phase, epoch), g in curves.groupby(["phase", "epoch"], sort=True):
        row = {"phase": phase, "epoch": int(epoch), "n_seeds": len(g), "timeouts": int(g["timeouts"].sum())}
        for col in ("reward", "time_s"):
            v = g[col].to_numpy(dtype=float)
            m = float(v.mean())
            if len(v) > 1 and v.std(ddof=1) > 0:
                h = float(stats.t.ppf(0.975, len(v) - 1) * v.std(ddof=1) / np.sqrt(len(v)))
            else:
                h = 0.0
            row.update({f"{col}_mean": m, f"{col}_ci_low": m - h, f"{col}_ci_high": m + h})
        out.append(row)
    return pd.DataFrame(out)


def plot_learning_curves(
    curves: pd.DataFrame, unassisted_time_s: float | None = None, unassisted_reward: float | None = None
) -> Figure:
    """Two panels, reward and time per epoch; training (line) and testing (markers), 95% CI bands."""
    s = curve_summary(curves)
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8), constrained_layout=True)
    for ax, col, label, base in (
        (axes[0], "reward", "Return per epoch", unassisted_reward),
        (axes[1], "time_s", "Time per epoch (s)", unassisted_time_s),
    ):
        for phase, style in (("train", dict(color="C0", marker=None)), ("test", dict(color="C3", marker="o"))):
            g = s[s.phase == phase]
            if g.empty:
                continue
            ax.plot(g.epoch, g[f"{col}_mean"], label=f"{phase}ing (mean)", **style)
            ax.fill_between(
                g.epoch,
                g[f"{col}_ci_low"],
                g[f"{col}_ci_high"],
                color=style["color"],
                alpha=0.2,
                label=f"{phase}ing 95% CI",
            )
        if base is not None:
            ax.axhline(base, color="k", ls="--", lw=1, label="no assistance")
        ax.set_xlabel("Epoch")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    axes[1].legend(fontsize=8)
    n = curves["seed"].nunique()
    fig.suptitle(f"TAHSC in simulation: {n} seed{'s' if n != 1 else ''}")
    return fig
