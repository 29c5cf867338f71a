"""Thin or odd data: explicit "not enough data" rows, never an exception or a meaningless p."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from tahsc.analysis.report import build_report
from tahsc.analysis.stats import stats_table

try:
    from test_analysis_synth import make_study
except ImportError:  # pragma: no cover
    from tests.test_analysis_synth import make_study

PRIMARY = "post:own vs post:none"
NOT_ENOUGH = "not enough data: "


def _consistent(table):
    """Every NaN p is explained by a note, and every row without such a note has a real p."""
    assert len(table)
    no_p = ~np.isfinite(table["p"].astype(float))
    assert table.loc[no_p, "note"].str.startswith(NOT_ENOUGH).all()
    assert np.isfinite(table.loc[~table["note"].str.startswith(NOT_ENOUGH), "p"]).all()
    assert table.loc[no_p, "apa"].str.startswith(NOT_ENOUGH).all()


@pytest.fixture(scope="module")
def small():
    return make_study(3, epochs_per_cell=4, training_epochs=5, n_samples=20)


def test_one_subject_only(small):
    episodes, _ = small
    table = stats_table(episodes[episodes["subject"] == "S00"], measures=["time_per_epoch_s"])
    _consistent(table)
    group = table[table["scope"] == "group"]
    t = group[(group["contrast"] == PRIMARY) & (group["test"] == "paired t (log)")].iloc[0]
    assert t["note"] == "not enough data: N=1 < 3 needed"
    assert t["family"].startswith("primary | ")
    within = table[(table["scope"] == "S00") & table["test"].str.startswith("Student")]
    assert np.isfinite(within["p"]).all() and np.isfinite(within["ci_low"]).all()
    assert within["effect_ci_low"].isna().all()  # no standardized effect within a subject
    mixed = table[table["test"] == "MixedLM"]
    assert mixed["note"].tolist() == ["not enough data: N=1 subjects < 3 needed"]


def test_two_subjects_wilcoxon_note(small):
    episodes, _ = small
    table = stats_table(episodes[episodes["subject"] != "S02"], measures=["time_per_epoch_s"])
    wil = table[
        (table["scope"] == "group") & (table["contrast"] == PRIMARY) & table["test"].str.startswith("Wilcoxon")
    ].iloc[0]
    assert wil["note"] == "not enough data: N=2 < 6 needed" and np.isnan(wil["p"])
    _consistent(table)


def test_subject_with_one_epoch_and_a_missing_stage(small):
    episodes, _ = small
    one_epoch = (
        (episodes["subject"] == "S01")
        & (episodes["stage"] == "post")
        & (episodes["condition"] == "own")
        & (episodes["epoch"] > 1)
    )
    no_post = (episodes["subject"] == "S02") & (episodes["stage"] == "post")
    table = stats_table(episodes[~one_epoch & ~no_post], measures=["time_per_epoch_s", "mean_speed_mm_s"])
    _consistent(table)
    s1 = table[(table["scope"] == "S01") & (table["contrast"] == PRIMARY)]
    student = s1[s1["test"].str.startswith("Student")].iloc[0]
    assert student["note"] == "not enough data: n_a=1, n_b=4 epochs (< 2 in a cell)"
    assert np.isnan(student["effect_ci_low"]) and np.isnan(student["effect_ci_high"])
    mwu = s1[s1["test"].str.startswith("Mann")].iloc[0]
    assert mwu["note"].startswith("not enough data: n_a=1, n_b=4: the smallest exact")
    s2 = table[(table["scope"] == "S02") & (table["contrast"] == PRIMARY)]
    assert s2["note"].str.contains("n_a=0, n_b=0").all()
    # S00 still has everything
    s0 = table[(table["scope"] == "S00") & (table["contrast"] == PRIMARY)]
    assert np.isfinite(s0["p"]).all()


def test_all_equal_times():
    episodes, _ = make_study(6, epochs_per_cell=3, training_epochs=5, n_samples=10)
    flat = episodes.assign(duration_s=1.5)
    table = stats_table(flat, measures=["time_per_epoch_s"])
    _consistent(table)
    student = table[table["test"].str.startswith("Student")]
    zero = "not enough data: zero variance in both cells (all values equal)"
    assert (student["note"] == zero).all()
    paired = table[(table["test"] == "paired t (log)")]
    assert paired["note"].str.contains("zero variance").all()
    for model in ("RM-ANOVA", "MixedLM"):  # six subjects: enough, but nothing varies
        notes = table.loc[table["test"] == model, "note"]
        assert len(notes) == 1 and notes.str.contains("zero variance").all()
    for check in ("period (paired t, log)", "carryover (Student t, log)"):
        notes = table.loc[table["test"] == check, "note"]
        assert len(notes) and notes.str.startswith(NOT_ENOUGH).all()


def test_empty_and_training_only_tables(small):
    episodes, _ = small
    assert stats_table(episodes.iloc[:0]).empty
    training = stats_table(episodes[episodes["stage"] == "training"])
    assert training.empty and "p_adj" in training.columns


def test_anova_runs_at_three_subjects_and_notes_below(small):
    episodes, _ = small
    three = stats_table(episodes, measures=["time_per_epoch_s"])
    anova = three[three["test"] == "RM-ANOVA"]
    assert len(anova) == 3 and np.isfinite(anova["p"]).all()
    assert set(zip(anova["df"], anova["df2"])) == {(1.0, 2.0)}
    two = stats_table(episodes[episodes["subject"] != "S02"], measures=["time_per_epoch_s"])
    row = two[two["test"] == "RM-ANOVA"]
    assert row["note"].tolist() == ["not enough data: N=2 subjects with all four cells < 3 needed"]
    _consistent(two)


def test_report_on_thin_data(small, tmp_path):
    episodes, samples = small
    one = episodes[episodes["subject"] == "S00"]
    one = one[~((one["stage"] == "post") & (one["condition"] == "own") & (one["epoch"] > 1))]
    paths = build_report(one, samples[samples["episode_id"].isin(one["episode_id"])], tmp_path, dpi=50)
    html = paths["html"].read_text()
    assert "not enough data: N=1 &lt; 3 needed" in html
    assert "One subject only" in html
    assert paths["pdf"].read_bytes().startswith(b"%PDF")
    # no samples, no training stage: still a report
    paths = build_report(episodes[episodes["stage"] != "training"], None, tmp_path / "nos", dpi=50)
    assert paths["html"].exists() and "figure_trajectory" not in paths


def test_tables_read_back_from_csv(small, tmp_path):
    episodes, _ = small
    episodes.to_csv(tmp_path / "episodes.csv", index=False)
    again = pd.read_csv(tmp_path / "episodes.csv")  # policy_id '' comes back as NaN
    direct = stats_table(episodes, measures=["time_per_epoch_s"])
    via_csv = stats_table(again, measures=["time_per_epoch_s"])
    np.testing.assert_allclose(direct["p"], via_csv["p"], equal_nan=True)
