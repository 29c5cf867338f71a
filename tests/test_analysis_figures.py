"""Figures show the right series, in the paper's line styles, with the right data."""

from __future__ import annotations

import numpy as np
import pytest
from matplotlib.collections import PolyCollection
from matplotlib.figure import Figure
from matplotlib.quiver import Quiver
from scipy import stats

from tahsc.analysis.design import FORCE, TIME
from tahsc.analysis.figures import (
    fig_condition_distributions,
    fig_differences,
    fig_group_cells,
    fig_learning_curves,
    fig_learning_curves_by_subject,
    fig_subject_results,
    fig_trajectory,
    save_figures,
)
from tahsc.analysis.metrics import episode_metrics, epoch_metrics
from tahsc.analysis.stats import stats_table

try:
    from test_analysis_synth import make_study
except ImportError:  # pragma: no cover
    from tests.test_analysis_synth import make_study


@pytest.fixture(scope="module")
def data():
    episodes, samples = make_study(3, epochs_per_cell=3, training_epochs=10, n_samples=30)
    return episodes, samples, epoch_metrics(episodes, episode_metrics(samples))


def _lines(ax):
    return {line.get_gid(): line for line in ax.lines if line.get_gid()}


def test_subject_results_series_and_styles(data):
    episodes, _, epochs = data
    fig = fig_subject_results(epochs)
    assert isinstance(fig, Figure)
    time_ax, speed_ax, force_ax = fig.axes[:3]
    assert time_ax.get_title(loc="left").startswith("(a) Time per epoch")
    assert speed_ax.get_title(loc="left").startswith("(b)")
    assert force_ax.get_title(loc="left").startswith("(c)")
    lines = _lines(time_ax)
    assert set(lines) == {"pre:none", "pre:policy-zero", "training:own", "post:none", "post:own"}
    # subjects are not a series: markers only, no line joins two subjects
    assert all(line.get_linestyle() == "None" for line in lines.values())
    assert lines["pre:none"].get_fillstyle() == "none"  # open = pre-training
    assert lines["post:own"].get_fillstyle() == "full"
    assert lines["post:own"].get_label() == "post-training, own policy"
    assert [t.get_text() for t in time_ax.get_xticklabels()] == ["S00", "S01", "S02"]
    assert time_ax.get_yscale() == "log" and speed_ax.get_yscale() == "linear"
    # the y values are each subject's geometric mean time per epoch, from the episodes directly
    ok = episodes[(episodes["outcome"] != "failed") & (episodes["stage"] == "post") & (episodes["condition"] == "own")]
    per_epoch = ok.groupby(["subject", "block", "epoch"])["duration_s"].sum()
    expected = np.exp(np.log(per_epoch).groupby("subject").mean())
    np.testing.assert_allclose(lines["post:own"].get_ydata(), expected.to_numpy())
    # no force without assistance: the force panel has only the assisted series
    assert set(_lines(force_ax)) == {"pre:policy-zero", "training:own", "post:own"}
    assert "Mean force (N)" == force_ax.get_ylabel()
    legend = fig.legends[0]
    assert "pre-training, no assistance" in [t.get_text() for t in legend.get_texts()]


def test_group_cells_pairs_each_subject_and_shows_the_group_ci(data):
    _, _, epochs = data
    fig = fig_group_cells(epochs)
    time_ax = fig.axes[0]
    lines = _lines(time_ax)
    subject_lines = {g: line for g, line in lines.items() if g.startswith("subject:")}
    assert set(subject_lines) == {f"subject:S0{i}:{s}" for i in range(3) for s in ("pre", "post")}
    # one thin line per subject and stage joins that subject's two cells of the stage
    assert all(len(line.get_xdata()) == 2 for line in subject_lines.values())
    ticks = [t.get_text() for t in time_ax.get_xticklabels()]
    assert ticks == ["pre\nnone", "pre\npolicy-zero", "post\nnone", "post\nown"]
    log_t = np.log(
        epochs[(epochs["stage"] == "post") & (epochs["condition"] == "own")]
        .groupby("subject")["time_per_epoch_s"]
        .apply(lambda v: np.exp(np.log(v).mean()))
    )
    mean = float(lines["group:post:own"].get_ydata()[0])
    assert mean == pytest.approx(np.exp(log_t.mean()))
    low, high = stats.t.interval(0.95, 2, loc=log_t.mean(), scale=stats.sem(log_t))
    bars = [c for c in time_ax.collections if c.get_segments()]
    tops = {round(float(seg[:, 1].max()), 9) for c in bars for seg in c.get_segments()}
    assert round(float(np.exp(high)), 9) in tops
    assert time_ax.get_yscale() == "log"
    force_ticks = [t.get_text() for t in fig.axes[2].get_xticklabels()]
    assert "pre\nnone" not in force_ticks


def test_differences_come_from_the_stats_table(data):
    episodes, _, epochs = data
    table = stats_table(episodes, measures=["time_per_epoch_s"], epochs=epochs)
    fig = fig_differences(table)
    ax = fig.axes[0]
    assert ax.get_title(loc="left") == "post:own vs post:none"
    row = table[
        (table["level"] == "group")
        & (table["contrast"] == "post:own vs post:none")
        & (table["test"] == "paired t (log)")
    ].iloc[0]
    assert _lines(ax)["post:own vs post:none:group"].get_xdata()[0] == pytest.approx(row["estimate"])
    s1 = table[
        (table["scope"] == "S01")
        & (table["contrast"] == "post:own vs post:none")
        & table["test"].str.startswith("Student")
    ].iloc[0]
    assert _lines(ax)["post:own vs post:none:S01"].get_xdata()[0] == pytest.approx(s1["estimate"])
    assert ax.get_xscale() == "log"


def test_learning_curves_with_bands(data):
    _, _, epochs = data
    fig = fig_learning_curves(epochs)
    reward_ax, time_ax = fig.axes[:2]
    lines = _lines(reward_ax)
    assert set(lines) == {"reward:train", "reward:test"}
    assert list(lines["reward:test"].get_xdata()) == [5, 10]
    assert lines["reward:test"].get_marker() == "o"
    assert list(lines["reward:train"].get_xdata()) == list(range(1, 11))
    bands = [c for c in reward_ax.collections if isinstance(c, PolyCollection)]
    assert len(bands) == 2  # a 95% CI band for training and for testing
    assert time_ax.get_xlabel() == "Epochs" and "time" in time_ax.get_ylabel().lower()
    by_subject = fig_learning_curves_by_subject(epochs, "time_per_epoch_s")
    titled = [ax for ax in by_subject.axes if ax.get_title(loc="left")]
    assert [ax.get_title(loc="left") for ax in titled] == ["S00", "S01", "S02"]
    assert _lines(titled[0])["S00:test"].get_linestyle() == "None"


def test_condition_distributions(data):
    _, _, epochs = data
    fig = fig_condition_distributions(epochs, TIME)
    gids = set(_lines(fig.axes[0]))
    assert gids == {"pre:none", "pre:policy-zero", "post:none", "post:own"}
    pre_boxes = [p for p in fig.axes[0].patches if p.get_linestyle() == "--"]
    assert len(pre_boxes) == 2 * 3  # two pre-training cells x three subjects, dashed
    assert "none" not in " ".join(_lines(fig_condition_distributions(epochs, FORCE).axes[0]))


def test_trajectory_draws_the_force_along_the_path(data):
    episodes, samples, _ = data
    assisted = episodes[episodes["condition"] == "own"]["episode_id"].iloc[0]
    fig = fig_trajectory(samples, int(assisted), episodes=episodes, plane=("x", "z"))
    ax = fig.axes[0]
    path = _lines(ax)["path"]
    s = samples[samples["episode_id"] == assisted]
    np.testing.assert_allclose(path.get_xdata(), s["haptic_x_mm"])
    np.testing.assert_allclose(path.get_ydata(), s["haptic_z_mm"])
    quivers = [c for c in ax.collections if isinstance(c, Quiver)]
    assert len(quivers) == 1 and len(quivers[0].U) == len(range(0, len(s), 10))
    assert ax.get_xlabel() == "x (mm)" and "own policy" in ax.get_title(loc="left")


def test_empty_inputs_give_a_figure_and_save(data, tmp_path):
    _, _, epochs = data
    figs = {
        "results": fig_subject_results(epochs.iloc[:0]),
        "learning": fig_learning_curves(epochs[epochs["stage"] != "training"]),
        "trajectory": fig_trajectory(None),
    }
    paths = save_figures(figs, tmp_path, formats=("png", "pdf"), dpi=60)
    assert all(p.read_bytes().startswith(b"\x89PNG") for p in paths.values())
    assert (tmp_path / "results.pdf").read_bytes().startswith(b"%PDF")
