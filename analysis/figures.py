"""Figures from the tidy tables: the paper's "Results for the different subjects", learning
curves with 95% CI bands, per-subject distributions per condition, and one episode's trajectory
with the assistive force drawn along the path.

Also the group-level figures: cell means with 95% CIs and one thin line per subject joining that
subject's cells (`fig_group_cells`), and the within-subject differences as ratios with their CIs
(`fig_differences`).

Every function returns a `matplotlib.figure.Figure` built without pyplot (no global state, any
backend; saving uses Agg). Time is on the log scale in every figure (geometric means, CIs
back-transformed, log axes), as in every test. The paper's stage convention is kept as marker
fill: open = pre-training, small = training, filled = post-training; colours mark the condition.
No line joins different subjects.
"""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np
import pandas as pd
from matplotlib import ticker
from matplotlib.axes import Axes
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Patch
from matplotlib.typing import LineStyleType
from scipy import stats

from tahsc.analysis.design import CONDITION_LABELS, FORCE, SPEED, STAGE_LABELS, TIME, Measure, cell_label, cell_name
from tahsc.analysis.learning import learning_curve_summary, learning_curves
from tahsc.vocabulary import SAMPLE_VALUE_COLUMNS, Samples

POSITION_COLUMNS: list[str] = list(SAMPLE_VALUE_COLUMNS[Samples.HAPTIC_POS])
FORCE_COLUMNS: list[str] = list(SAMPLE_VALUE_COLUMNS[Samples.FORCE])

STAGE_LINESTYLES: dict[str, LineStyleType] = {"pre": "--", "training": ":", "post": "-"}
"""The paper's convention (box edges of the distribution figure)."""
STAGE_FILL: dict[str, str] = {"pre": "none", "training": "full", "post": "full"}
"""Marker fill per stage in the per-subject figure: open = pre-training."""
CONDITION_COLORS: dict[str, str] = {"none": "#444444", "policy-zero": "#0072B2", "own": "#D55E00"}
"""Okabe-Ito colours (colour-blind safe)."""
CONDITION_MARKERS: dict[str, str] = {"none": "o", "policy-zero": "s", "own": "^"}
TRAINING_COLOR, TESTING_COLOR = "#C0392B", "#1F4E9C"
"""The paper's learning curves: red = training, blue = testing."""

SUBJECT_SERIES: tuple[tuple[str, str], ...] = (
    ("pre", "none"),
    ("pre", "policy-zero"),
    ("training", "own"),
    ("post", "none"),
    ("post", "policy-zero"),
    ("post", "own"),
)
"""Series of the "Results for the different subjects" figure, in legend order; a series without
data is not drawn. The training series is the training-phase epochs of the policy training."""

RC = {
    "font.size": 9,
    "axes.titlesize": 10,
    "axes.labelsize": 9,
    "legend.fontsize": 8,
    "xtick.labelsize": 8,
    "ytick.labelsize": 8,
}


def _style(ax: Axes) -> None:
    ax.spines["top"].set_visible(False)
    ax.spines["right"].set_visible(False)
    ax.grid(True, color="#DDDDDD", linewidth=0.6)
    ax.set_axisbelow(True)
    ax.tick_params(labelsize=RC["xtick.labelsize"])


def log_axis(ax: Axes, axis: str = "y") -> None:
    """A log scale with plain-number ticks (2, 3, 5 s, not 2 x 10^0)."""
    (ax.set_yscale if axis == "y" else ax.set_xscale)("log")
    target = ax.yaxis if axis == "y" else ax.xaxis
    target.set_major_locator(ticker.LogLocator(base=10, subs=(1.0, 1.5, 2.0, 2.5, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0)))
    target.set_major_formatter(ticker.FuncFormatter(lambda v, _: f"{v:g}"))
    target.set_minor_locator(ticker.NullLocator())


def _empty(fig: Figure, text: str) -> Figure:
    ax = fig.add_subplot(111)
    ax.axis("off")
    ax.text(0.5, 0.5, text, ha="center", va="center", fontsize=10, color="#666666")
    return fig


def _mean_ci(values: np.ndarray, level: float = 0.95, *, log: bool = False) -> tuple[float, float, float]:
    """Mean and t-based CI; with ``log=True`` the geometric mean and the back-transformed CI of
    the mean log value (non-positive values dropped)."""
    values = values[np.isfinite(values)]
    if log:
        values = np.log(values[values > 0])
    if values.size == 0:
        return np.nan, np.nan, np.nan
    mean = float(values.mean())
    if values.size < 2:
        return (float(np.exp(mean)) if log else mean), np.nan, np.nan
    half = float(stats.t.ppf(0.5 + level / 2, values.size - 1) * stats.sem(values))
    if log:
        return float(np.exp(mean)), float(np.exp(mean - half)), float(np.exp(mean + half))
    return mean, mean - half, mean + half


def series_table(epochs: pd.DataFrame, measure: str, *, log: bool = False) -> pd.DataFrame:
    """The data of one panel of `fig_subject_results`: per subject and series, the mean of
    `measure` over the epochs with its 95% CI (``log=True``: the geometric mean and the
    back-transformed CI). Columns ``subject, stage, condition, n, mean, ci_low, ci_high``."""
    rows = []
    if epochs is None or len(epochs) == 0 or measure not in epochs:
        return pd.DataFrame(columns=["subject", "stage", "condition", "n", "mean", "ci_low", "ci_high"])
    for (subject, stage, condition), group in epochs.groupby(["subject", "stage", "condition"]):
        if (stage, condition) not in SUBJECT_SERIES:
            continue
        if stage == "training":
            group = group[group["phase"] == "train"]
        values = group[measure].to_numpy(dtype=float)
        mean, low, high = _mean_ci(values, log=log)
        rows.append(
            {
                "subject": subject,
                "stage": stage,
                "condition": condition,
                "n": int(np.isfinite(values).sum()),
                "mean": mean,
                "ci_low": low,
                "ci_high": high,
            }
        )
    return pd.DataFrame(rows, columns=["subject", "stage", "condition", "n", "mean", "ci_low", "ci_high"])


def fig_subject_results(epochs: pd.DataFrame, measures: tuple[Measure, ...] = (TIME, SPEED, FORCE)) -> Figure:
    """The paper's figure "Results for the different subjects": one panel per measure ((a) time
    per epoch, (b) mean speed, (c) mean force), x = subject, one marker series per
    stage/condition (open = pre-training, small = training, filled = post-training; markers
    only: subjects are not a series, so no line joins them), error bars = 95% CI over the
    subject's epochs. Time: geometric means on a log axis. Force panels leave out the
    unassisted series (no force is rendered).

    Each data series carries ``gid = "<stage>:<condition>"`` and a legend label.
    """
    if epochs is None or len(epochs) == 0:
        return _empty(Figure(figsize=(7, 3), layout="constrained"), "no epochs to plot")
    subjects = sorted(epochs["subject"].unique())
    x = np.arange(len(subjects))
    if len(subjects) <= 8:  # the paper's layout: panels side by side
        fig = Figure(figsize=(3.2 * len(measures) + 0.4, 3.4), layout="constrained")
        axes = fig.subplots(1, len(measures), squeeze=False)[0]
    else:  # many subjects: stacked panels, wide enough for every subject's label
        fig = Figure(figsize=(max(7.0, 0.34 * len(subjects) + 1.5), 2.5 * len(measures) + 0.7), layout="constrained")
        axes = fig.subplots(len(measures), 1, squeeze=False)[:, 0]
    handles: dict[str, Line2D] = {}
    for k, (ax, measure) in enumerate(zip(axes, measures)):
        table = series_table(epochs, measure.name, log=measure.log)
        present = [
            s for s in SUBJECT_SERIES if not table[(table["stage"] == s[0]) & (table["condition"] == s[1])].empty
        ]
        if measure.assisted_only:
            present = [s for s in present if s[1] != "none"]
        offsets = np.linspace(-0.18, 0.18, max(len(present), 1))
        for offset, (stage, condition) in zip(offsets, present):
            sel = table[(table["stage"] == stage) & (table["condition"] == condition)]
            sel = sel.set_index("subject").reindex(subjects)
            color = CONDITION_COLORS.get(condition, "black")
            xs = x + (offset if len(present) > 1 else 0.0)
            (line,) = ax.plot(
                xs,
                sel["mean"].to_numpy(float),
                linestyle="none",
                color=color,
                marker=CONDITION_MARKERS.get(condition, "o"),
                markersize=3.5 if stage == "training" else 5.5,
                fillstyle=STAGE_FILL.get(stage, "full"),
                markeredgewidth=1.2,
                label=cell_label((stage, condition)),
                gid=cell_name((stage, condition)),
            )
            low, high = sel["ci_low"].to_numpy(float), sel["ci_high"].to_numpy(float)
            mean = sel["mean"].to_numpy(float)
            ok = np.isfinite(low) & np.isfinite(high)
            if ok.any():
                ax.errorbar(
                    xs[ok],
                    mean[ok],
                    yerr=[mean[ok] - low[ok], high[ok] - mean[ok]],
                    fmt="none",
                    ecolor=color,
                    elinewidth=0.8,
                    capsize=2,
                    alpha=0.6,
                )
            handles.setdefault(line.get_label(), line)
        ax.set_xticks(x, subjects)
        ax.set_xlim(-0.5, len(subjects) - 0.5)
        ax.set_xlabel("Subject")
        ax.set_ylabel(measure.label_with_unit + (", log scale" if measure.log else ""))
        if measure.log:
            log_axis(ax)
        ax.set_title(f"({chr(ord('a') + k)}) {measure.label}", loc="left")
        _style(ax)
    order = [cell_label(s) for s in SUBJECT_SERIES if cell_label(s) in handles]
    fig.legend(
        [handles[o] for o in order],
        order,
        loc="outside lower center",
        ncol=min(len(order), 3),
        frameon=False,
        fontsize=RC["legend.fontsize"],
    )
    return fig


def fig_learning_curves(epochs: pd.DataFrame, *, unit: str = "subject", title: str | None = None) -> Figure:
    """Learning curves of the training stage as in the paper: (a) epoch reward and (b) time per
    epoch, mean over `unit` (subjects, or seeds/runs) with a 95% CI band; red = training epochs,
    blue = testing epochs (marked with dots)."""
    fig = Figure(figsize=(7.0, 3.0), layout="constrained")
    curves = learning_curves(epochs)
    summary = learning_curve_summary(curves, unit=unit)
    if summary.empty:
        return _empty(fig, "no training-stage epochs to plot")
    axes = fig.subplots(1, 2)
    for k, (ax, measure, ylabel) in enumerate(
        zip(axes, ("reward", "time_per_epoch_s"), ("Mean reward", "Time per epoch (s), log scale"))
    ):
        for phase, color, label, marker in (
            ("train", TRAINING_COLOR, "Training", None),
            ("test", TESTING_COLOR, "Testing", "o"),
        ):
            sel = summary[(summary["measure"] == measure) & (summary["phase"] == phase)]
            if sel.empty:
                continue
            ax.plot(
                sel["epoch"],
                sel["mean"],
                color=color,
                linewidth=1.4,
                marker=marker,
                markersize=4,
                label=label,
                gid=f"{measure}:{phase}",
            )
            ok = sel["ci_low"].notna()
            if ok.any():
                ax.fill_between(
                    sel["epoch"][ok], sel["ci_low"][ok], sel["ci_high"][ok], color=color, alpha=0.2, linewidth=0
                )
        n_units = curves[unit].nunique()
        ax.set_xlabel("Epochs")
        ax.set_ylabel(ylabel)
        if measure == "time_per_epoch_s":
            log_axis(ax)
        ax.set_title(
            f"({chr(ord('a') + k)}) {'Epoch rewards' if k == 0 else 'Time per epoch'} (n = {n_units})", loc="left"
        )
        ax.legend(frameon=False, loc="lower right" if k == 0 else "upper right")
        _style(ax)
    if title:
        fig.suptitle(title)
    return fig


def fig_learning_curves_by_subject(epochs: pd.DataFrame, measure: str = "reward", *, ncols: int = 4) -> Figure:
    """One panel per subject: `measure` ('reward' or 'time_per_epoch_s') per training epoch
    (line), testing epochs marked with dots."""
    curves = learning_curves(epochs)
    if curves.empty:
        return _empty(Figure(figsize=(6, 2)), "no training-stage epochs to plot")
    subjects = sorted(curves["subject"].unique())
    ncols = max(1, min(ncols, len(subjects)))
    nrows = int(np.ceil(len(subjects) / ncols))
    # a fixed grid (not constrained layout): with 20+ panels the layout solver dominates the time
    height = 1.9 * nrows + 0.8
    fig = Figure(figsize=(2.3 * ncols + 0.6, height))
    axes = fig.subplots(
        nrows,
        ncols,
        squeeze=False,
        sharex=True,
        gridspec_kw=dict(
            left=0.55 / (2.3 * ncols + 0.6) + 0.06,
            right=0.98,
            bottom=0.55 / height,
            top=1 - 0.55 / height,
            hspace=0.45,
            wspace=0.3,
        ),
    ).ravel()
    ylabel = "Epoch reward" if measure == "reward" else "Time per epoch (s), log scale"
    for ax, subject in zip(axes, subjects):
        sel = curves[curves["subject"] == subject]
        sel = sel.groupby(["epoch", "phase"])[measure].mean().reset_index()
        train, test = sel[sel["phase"] == "train"], sel[sel["phase"] == "test"]
        ax.plot(
            train["epoch"],
            train[measure],
            color=TRAINING_COLOR,
            linewidth=1.2,
            label="Training",
            gid=f"{subject}:train",
        )
        ax.plot(
            test["epoch"],
            test[measure],
            color=TESTING_COLOR,
            linestyle="none",
            marker="o",
            markersize=4,
            label="Testing",
            gid=f"{subject}:test",
        )
        ax.set_title(subject, loc="left")
        if measure == "time_per_epoch_s":
            log_axis(ax)
        _style(ax)
    for ax in axes[: len(subjects)]:
        ax.tick_params(labelbottom=True)
    for ax in axes[len(subjects) :]:
        ax.axis("off")
    fig.supxlabel("Epochs", fontsize=RC["axes.labelsize"])
    fig.supylabel(ylabel, fontsize=RC["axes.labelsize"])
    handles = [
        Line2D([], [], color=TRAINING_COLOR, label="Training"),
        Line2D([], [], color=TESTING_COLOR, marker="o", linestyle="none", label="Testing"),
    ]
    fig.legend(handles=handles, loc="upper right", ncol=2, frameon=False)
    return fig


def fig_condition_distributions(epochs: pd.DataFrame, measure: Measure = TIME) -> Figure:
    """Per subject, a box plot with the epochs as points for each test cell (pre/post x
    condition); box edges dashed for pre-training, solid for post-training."""
    fig = Figure(figsize=(7.0, 3.2), layout="constrained")
    if epochs is None or len(epochs) == 0 or measure.name not in epochs:
        return _empty(fig, "no epochs to plot")
    data = epochs[epochs["stage"].isin(["pre", "post"])].dropna(subset=[measure.name])
    if measure.assisted_only:
        data = data[data["condition"] != "none"]
    if data.empty:
        return _empty(fig, f"no pre/post-training epochs with {measure.label.lower()}")
    cells = [
        c
        for c in (("pre", "none"), ("pre", "policy-zero"), ("post", "none"), ("post", "policy-zero"), ("post", "own"))
        if ((data["stage"] == c[0]) & (data["condition"] == c[1])).any()
    ]
    subjects = sorted(data["subject"].unique())
    ax = fig.add_subplot(111)
    width = 0.8 / len(cells)
    rng = np.random.default_rng(0)
    grouped = {key: g[measure.name].to_numpy(float) for key, g in data.groupby(["subject", "stage", "condition"])}
    for j, (stage, condition) in enumerate(cells):
        color = CONDITION_COLORS.get(condition, "black")
        found = [
            (i, grouped[(s, stage, condition)]) for i, s in enumerate(subjects) if (s, stage, condition) in grouped
        ]
        positions = [i - 0.4 + width * (j + 0.5) for i, _ in found]
        box = ax.boxplot(
            [v for _, v in found],
            positions=positions,
            widths=width * 0.8,
            patch_artist=True,
            showfliers=False,
            manage_ticks=False,
        )
        for patch in box["boxes"]:
            patch.set(facecolor=color, alpha=0.25, edgecolor=color, linestyle=STAGE_LINESTYLES[stage], linewidth=1.1)
        for part in ("whiskers", "caps", "medians"):
            for line in box[part]:
                line.set(color=color, linewidth=1.0)
        xs = np.concatenate(
            [
                np.full(v.size, p) + rng.uniform(-width * 0.25, width * 0.25, v.size)
                for p, (_, v) in zip(positions, found)
            ]
        )
        ys = np.concatenate([v for _, v in found])
        ax.plot(
            xs,
            ys,
            linestyle="none",
            marker=CONDITION_MARKERS[condition],
            markersize=3,
            color=color,
            alpha=0.8,
            gid=cell_name((stage, condition)),
            label=cell_label((stage, condition)),
        )
    ax.set_xticks(np.arange(len(subjects)), subjects)
    ax.set_xlim(-0.6, len(subjects) - 0.4)
    ax.set_xlabel("Subject")
    ax.set_ylabel(measure.label_with_unit + (", log scale" if measure.log else ""))
    if measure.log:
        log_axis(ax)
    ax.set_title(f"{measure.label} per subject and condition (points = epochs)", loc="left")
    handles = [
        Patch(
            facecolor=CONDITION_COLORS[c],
            alpha=0.35,
            edgecolor=CONDITION_COLORS[c],
            linestyle=STAGE_LINESTYLES[s],
            label=cell_label((s, c)),
        )
        for s, c in cells
    ]
    fig.legend(
        handles=handles,
        frameon=False,
        ncol=min(3, len(handles)),
        loc="outside lower center",
        fontsize=RC["legend.fontsize"],
    )
    _style(ax)
    return fig


TEST_CELLS: tuple[tuple[str, str], ...] = (
    ("pre", "none"),
    ("pre", "policy-zero"),
    ("post", "none"),
    ("post", "policy-zero"),
    ("post", "own"),
)
"""The test-stage cells in the order of the group figure's x axis."""


def group_cell_table(epochs: pd.DataFrame, measure: Measure, level: float = 0.95) -> tuple[pd.DataFrame, pd.DataFrame]:
    """The data of one panel of `fig_group_cells`: ``(subjects, groups)``.

    subjects: per subject and test cell, the subject's value (columns ``subject, stage,
        condition, value``): the mean over its epochs, or for log measures the geometric mean.
    groups: per cell, the mean over subjects with its t-based CI (columns ``stage, condition, n,
        mean, ci_low, ci_high``); for log measures the geometric mean of the subjects' values
        and the back-transformed CI, as in the group paired tests.
    """
    scols = ["subject", "stage", "condition", "value"]
    gcols = ["stage", "condition", "n", "mean", "ci_low", "ci_high"]
    if epochs is None or len(epochs) == 0 or measure.name not in epochs:
        return pd.DataFrame(columns=scols), pd.DataFrame(columns=gcols)
    data = epochs[epochs["stage"].isin(["pre", "post"])].dropna(subset=[measure.name])
    if measure.assisted_only:
        data = data[data["condition"] != "none"]
    if measure.log:
        data = data[data[measure.name] > 0]
    values = data[measure.name].to_numpy(float)
    data = data.assign(v=np.log(values) if measure.log else values)
    per_subject = data.groupby(["subject", "stage", "condition"])["v"].mean().reset_index()
    groups = []
    for cell in TEST_CELLS:
        sel = per_subject[(per_subject["stage"] == cell[0]) & (per_subject["condition"] == cell[1])]["v"].to_numpy(
            float
        )
        if sel.size == 0:
            continue
        mean, low, high = _mean_ci(np.exp(sel) if measure.log else sel, level, log=measure.log)
        groups.append(
            {"stage": cell[0], "condition": cell[1], "n": int(sel.size), "mean": mean, "ci_low": low, "ci_high": high}
        )
    per_subject["value"] = np.exp(per_subject["v"]) if measure.log else per_subject["v"]
    return per_subject[scols], pd.DataFrame(groups, columns=gcols)


def fig_group_cells(epochs: pd.DataFrame, measures: tuple[Measure, ...] = (TIME, SPEED, FORCE)) -> Figure:
    """Group-level results: per test cell (x), the mean over subjects with its 95% CI (large
    marker and error bar, coloured by condition) and one thin grey line per subject joining
    that subject's cells within a stage (the pairing the tests use). Time: geometric means on a
    log axis. Group markers carry ``gid = "group:<stage>:<condition>"``, subject lines
    ``gid = "subject:<code>:<stage>"``."""
    if epochs is None or len(epochs) == 0:
        return _empty(Figure(figsize=(7, 3), layout="constrained"), "no epochs to plot")
    fig = Figure(figsize=(3.3 * len(measures) + 0.4, 3.4), layout="constrained")
    axes = fig.subplots(1, len(measures), squeeze=False)[0]
    for k, (ax, measure) in enumerate(zip(axes, measures)):
        subjects, groups = group_cell_table(epochs, measure)
        cells = [(r.stage, r.condition) for r in groups.itertuples()]
        if not cells:
            ax.axis("off")
            ax.text(
                0.5,
                0.5,
                f"no test epochs with {measure.label.lower()}",
                ha="center",
                va="center",
                fontsize=9,
                color="#666666",
                transform=ax.transAxes,
            )
            continue
        x_of = {cell: i for i, cell in enumerate(cells)}
        for (subject, stage), sel in subjects.groupby(["subject", "stage"]):
            sel = sel[[(stage, c) in x_of for c in sel["condition"]]]
            sel = sel.assign(x=[x_of[(stage, c)] for c in sel["condition"]]).sort_values("x")
            ax.plot(
                sel["x"],
                sel["value"],
                color="#999999",
                linewidth=0.7,
                alpha=0.8,
                marker="o",
                markersize=2,
                gid=f"subject:{subject}:{stage}",
                zorder=1,
            )
        for r in groups.itertuples():
            color = CONDITION_COLORS.get(r.condition, "black")
            x = x_of[(r.stage, r.condition)]
            ax.plot(
                [x],
                [r.mean],
                linestyle="none",
                marker=CONDITION_MARKERS.get(r.condition, "o"),
                markersize=7,
                color=color,
                fillstyle=STAGE_FILL.get(r.stage, "full"),
                markeredgewidth=1.5,
                gid=f"group:{r.stage}:{r.condition}",
                zorder=3,
            )
            if np.isfinite(r.ci_low) and np.isfinite(r.ci_high):
                ax.errorbar(
                    [x],
                    [r.mean],
                    yerr=[[r.mean - r.ci_low], [r.ci_high - r.mean]],
                    fmt="none",
                    ecolor=color,
                    elinewidth=1.4,
                    capsize=3,
                    zorder=2,
                )
        ax.set_xticks(range(len(cells)), [f"{c[0]}\n{c[1]}" for c in cells])
        ax.set_xlim(-0.5, len(cells) - 0.5)
        ax.set_ylabel(measure.label_with_unit + (", log scale" if measure.log else ""))
        if measure.log:
            log_axis(ax)
        n = int(groups["n"].max())
        ax.set_title(f"({chr(ord('a') + k)}) {measure.label} (N = {n})", loc="left")
        _style(ax)
    return fig


DIFFERENCE_CONTRASTS: tuple[str, ...] = (
    "post:own vs post:none",
    "post:own vs post:policy-zero",
    "post:own vs pre:policy-zero",
)
"""The within-subject differences drawn by `fig_differences`, when the data hold them."""


def fig_differences(
    table: pd.DataFrame, measure: Measure = TIME, contrasts: tuple[str, ...] = DIFFERENCE_CONTRASTS
) -> Figure:
    """Within-subject differences with their CIs, one panel per contrast (own - none, own -
    policy-zero), from the stats table itself: per subject the ratio of geometric means a / b
    over its epochs with the 95% CI of the within-subject t (small grey), and the group ratio
    with the 95% CI of the group paired t (large, black). Log axis; 1 = no difference; < 1 = a
    faster. Points carry ``gid = "<contrast>:<subject or group>"``."""
    fig = Figure(figsize=(7.0, 3.0), layout="constrained")
    if table is None or table.empty:
        return _empty(fig, "no tests to plot")
    rows = table[(table["measure"] == measure.name) & table["test"].str.startswith(("Student t", "paired t"))]
    present = [c for c in contrasts if c in set(rows["contrast"])]
    if not present:
        return _empty(fig, "no within-subject differences to plot")
    axes = fig.subplots(1, len(present), squeeze=False)[0]
    for ax, contrast in zip(axes, present):
        sel = rows[rows["contrast"] == contrast]
        within = sel[sel["level"] == "subject"].sort_values("scope")
        group = sel[sel["level"] == "group"]
        labels = list(within["scope"]) + ["group"]
        for i, r in enumerate(within.itertuples()):
            if not np.isfinite(r.estimate):
                continue
            ax.plot(
                [r.estimate],
                [i],
                marker="o",
                color="#777777",
                markersize=4,
                linestyle="none",
                gid=f"{contrast}:{r.scope}",
            )
            if np.isfinite(r.ci_low) and np.isfinite(r.ci_high):
                ax.plot([r.ci_low, r.ci_high], [i, i], color="#777777", linewidth=1.0)
        if len(group):
            g = group.iloc[0]
            y = len(within)
            if np.isfinite(g["estimate"]):
                ax.plot(
                    [g["estimate"]],
                    [y],
                    marker="D",
                    color="black",
                    markersize=6,
                    linestyle="none",
                    gid=f"{contrast}:group",
                )
            if np.isfinite(g["ci_low"]) and np.isfinite(g["ci_high"]):
                ax.plot([g["ci_low"], g["ci_high"]], [y, y], color="black", linewidth=2.0)
        ax.axvline(1.0 if measure.log else 0.0, color="#C0392B", linewidth=0.8, linestyle="--")
        if measure.log:
            log_axis(ax, "x")
        ax.set_yticks(range(len(labels)), labels)
        ax.set_ylim(-0.6, len(labels) - 0.4)
        ax.invert_yaxis()
        ax.set_xlabel("ratio a / b (log scale)" if measure.log else f"difference a - b ({measure.unit or 'unit'})")
        ax.set_title(contrast, loc="left", fontsize=RC["axes.titlesize"] - 1)
        _style(ax)
    return fig


def _pick_episode(samples: pd.DataFrame) -> int:
    force = np.linalg.norm(samples[FORCE_COLUMNS].to_numpy(float), axis=1)
    per_episode = pd.Series(force, index=samples["episode_id"].to_numpy()).groupby(level=0).max()
    assisted = per_episode[per_episode > 0]
    return int((assisted if len(assisted) else per_episode).index[0])


def fig_trajectory(
    samples: pd.DataFrame,
    episode_id: int | None = None,
    *,
    every: int = 10,
    plane: tuple[str, str] | None = None,
    episodes: pd.DataFrame | None = None,
) -> Figure:
    """The haptic tip path of one episode with the assistive force drawn along it (quiver,
    coloured by |f|), like the paper's trajectory figure.

    samples: the samples table (may hold many episodes).
    episode_id: which episode (default: the first with a non-zero force).
    every: draw an arrow every this many samples.
    plane: the two axes to draw, e.g. ("x", "z"); default: the two with the largest range.
    episodes: optional episodes table, for the title (subject, stage, condition).
    """
    fig = Figure(figsize=(5.0, 3.8), layout="constrained")
    if samples is None or len(samples) == 0:
        return _empty(fig, "no samples to plot")
    if episode_id is None:
        episode_id = _pick_episode(samples)
    s = samples[samples["episode_id"] == episode_id].sort_values("step")
    if s.empty:
        return _empty(fig, f"episode {episode_id} has no samples")
    pos = s[POSITION_COLUMNS].to_numpy(float)
    force = s[FORCE_COLUMNS].to_numpy(float)
    axis_index = {"x": 0, "y": 1, "z": 2}
    if plane is None:
        ranges = np.ptp(pos, axis=0)
        first, second = sorted(np.argsort(ranges)[-2:])
        plane = ("xyz"[first], "xyz"[second])
    i, j = axis_index[plane[0]], axis_index[plane[1]]
    ax = fig.add_subplot(111)
    ax.plot(pos[:, i], pos[:, j], color="#333333", linewidth=1.3, label="haptic tip path", gid="path")
    ax.plot(pos[0, i], pos[0, j], marker="o", color="#2E7D32", linestyle="none", label="start")
    ax.plot(pos[-1, i], pos[-1, j], marker="X", color="#B71C1C", linestyle="none", label="end")
    k = slice(0, len(s), max(1, every))
    magnitude = np.linalg.norm(force, axis=1)
    if np.nanmax(magnitude) > 0:
        extent = max(float(np.ptp(pos[:, [i, j]], axis=0).max()), 1e-9)
        scale = float(np.nanmax(magnitude)) / (0.15 * extent)
        quiver = ax.quiver(
            pos[k, i],
            pos[k, j],
            force[k, i],
            force[k, j],
            magnitude[k],
            cmap="viridis",
            angles="xy",
            scale_units="xy",
            scale=scale,
            width=0.004,
            gid="force",
        )
        bar = fig.colorbar(quiver, ax=ax, shrink=0.85)
        bar.set_label("assistive force |f_H| (N)")
        reference = float(np.nanmax(magnitude))
        ax.quiverkey(
            quiver,
            0.06,
            0.93,
            reference,
            f"f_H = {reference:.2f} N",
            labelpos="E",
            coordinates="axes",
            fontproperties={"size": RC["legend.fontsize"]},
        )
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel(f"{plane[0]} (mm)")
    ax.set_ylabel(f"{plane[1]} (mm)")
    title = f"Episode {episode_id}"
    if episodes is not None and "episode_id" in episodes:
        row = episodes[episodes["episode_id"] == episode_id]
        if len(row):
            r = row.iloc[0]
            title += (
                f": {r['subject']}, {STAGE_LABELS.get(r['stage'], r['stage'])}, "
                f"{CONDITION_LABELS.get(r['condition'], r['condition'])}"
            )
    ax.set_title(title, loc="left")
    ax.legend(frameon=False, fontsize=RC["legend.fontsize"], loc="upper right")
    _style(ax)
    return fig


def figure_png(fig: Figure, dpi: int = 150) -> bytes:
    """The figure as PNG bytes (for embedding)."""
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=dpi)
    return buffer.getvalue()


def save_figure(fig: Figure, path: str | Path, *, dpi: int = 200) -> Path:
    """Save `fig` to `path` (format from the suffix: .png, .pdf, .svg); returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=dpi)
    return path


def save_figures(
    figures: dict[str, Figure], out_dir: str | Path, *, formats: tuple[str, ...] = ("png",), dpi: int = 200
) -> dict[str, Path]:
    """Save each figure as ``out_dir/<name>.<format>``; returns name -> path of the first format."""
    out: dict[str, Path] = {}
    for name, fig in figures.items():
        for k, fmt in enumerate(formats):
            path = save_figure(fig, Path(out_dir) / f"{name}.{fmt}", dpi=dpi)
            if k == 0:
                out[name] = path
    return out
