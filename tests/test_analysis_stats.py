"""The stats table against direct scipy / statsmodels calls on the same data."""

from __future__ import annotations

import gc
import re

import numpy as np
import pandas as pd
import pytest
import statsmodels.formula.api as smf
from scipy import stats
from statsmodels.stats.anova import AnovaRM
from statsmodels.stats.multitest import multipletests

from tahsc.analysis.checks import interval_disagreements
from tahsc.analysis.holm import holm
from tahsc.analysis.metrics import episode_metrics, epoch_metrics
from tahsc.analysis.rules import StatsRules
from tahsc.analysis.stats import stats_table
from tahsc.analysis.within import NO_WITHIN_EFFECT_SIZE

try:
    from test_analysis_synth import make_questionnaires, make_study
except ImportError:  # pragma: no cover
    from tests.test_analysis_synth import make_questionnaires, make_study

REQUIRED = [
    "measure",
    "scope",
    "contrast",
    "test",
    "statistic",
    "df",
    "p",
    "p_adj",
    "effect_size",
    "effect_size_name",
    "ci_low",
    "ci_high",
    "n_a",
    "n_b",
    "note",
]
PRIMARY = "post:own vs post:none"
PAPER = "post:own vs pre:policy-zero"


@pytest.fixture(scope="module")
def study():
    episodes, samples = make_study(6)
    questionnaires = make_questionnaires(6)
    epochs = epoch_metrics(episodes, episode_metrics(samples))
    table = stats_table(episodes, samples, questionnaires=questionnaires)
    return episodes, samples, questionnaires, epochs, table


def _cell(epochs, subject, stage, condition, measure="time_per_epoch_s"):
    sel = epochs[(epochs["subject"] == subject) & (epochs["stage"] == stage) & (epochs["condition"] == condition)]
    return sel[measure].dropna().to_numpy(float)


def _means(epochs, stage, condition, measure="time_per_epoch_s"):
    sel = epochs[(epochs["stage"] == stage) & (epochs["condition"] == condition)]
    return sel.groupby("subject")[measure].mean().sort_index()


def _row(table, **where):
    sel = table
    for k, v in where.items():
        sel = sel[sel[k].str.startswith(v)] if k == "test" else sel[sel[k] == v]
    assert len(sel) == 1, (where, len(sel))
    return sel.iloc[0]


def test_columns_and_contrasts(study):
    *_, table = study
    assert set(REQUIRED) <= set(table.columns)
    assert {"primary", "paper", "secondary", "model"} <= set(table["role"])
    assert (
        _row(table, measure="time_per_epoch_s", scope="group", contrast=PRIMARY, test="paired t")["role"] == "primary"
    )
    assert _row(table, measure="time_per_epoch_s", scope="group", contrast=PAPER, test="paired t")["role"] == "paper"
    force = table[table["measure"] == "mean_force_n"]
    assert not force["contrast"].str.contains(":none").any()  # no force without assistance
    assert set(table["scope"]) == {"group", "S00", "S01", "S02", "S03", "S04", "S05"}


def _nct_interval(t, df, scale, level=0.95):
    """The noncentral-t CI of t / scale, recomputed here by bisection on the CDF (independent
    of analysis.intervals' bracketing and brentq)."""
    alpha = 1 - level

    def root(target):
        lo, hi = t - 60.0, t + 60.0
        for _ in range(200):
            mid = (lo + hi) / 2
            if stats.nct.cdf(t, df, mid) > target:
                lo = mid
            else:
                hi = mid
        return (lo + hi) / 2

    return root(1 - alpha / 2) / scale, root(alpha / 2) / scale


def test_within_subject_student_t_on_log_time_with_the_ratio_and_no_standardized_effect(study):
    *_, epochs, table = study
    a, b = _cell(epochs, "S01", "post", "own"), _cell(epochs, "S01", "post", "none")
    row = _row(table, measure="time_per_epoch_s", scope="S01", contrast=PRIMARY, test="Student")
    la, lb = np.log(a), np.log(b)
    ref = stats.ttest_ind(la, lb, equal_var=True)
    assert row["test"] == "Student t (log)" and row["family"].startswith("descriptive | ")
    assert row["statistic"] == pytest.approx(ref.statistic)
    assert row["df"] == len(a) + len(b) - 2 and row["p"] == pytest.approx(ref.pvalue)
    ratio = np.exp(la.mean() - lb.mean())
    ci = ref.confidence_interval(0.95)
    assert row["estimate"] == pytest.approx(ratio)
    assert (row["ci_low"], row["ci_high"]) == pytest.approx((np.exp(ci.low), np.exp(ci.high)))
    assert (row["n_a"], row["n_b"], row["n"]) == (5, 5, 10)
    # no standardized effect within one subject: its unit would be the epoch-to-epoch SD
    assert np.isnan(row["effect_size"]) and np.isnan(row["effect_ci_low"])
    assert row["effect_size_name"] == NO_WITHIN_EFFECT_SIZE
    assert " g = " not in row["apa"] and "ratio = " in row["apa"]


def test_no_standardized_effect_size_within_a_subject(study):
    *_, table = study
    within = table[table["level"] == "subject"]
    student = within[within["test"].str.startswith("Student")]
    assert len(student) > 50
    assert student["effect_size"].isna().all() and student["effect_ci_low"].isna().all()
    assert student["effect_ci_high"].isna().all()
    assert (student["effect_size_name"] == NO_WITHIN_EFFECT_SIZE).all()
    assert not table["effect_size_name"].str.startswith("Hedges").any()
    # the unit-ful estimate and the rank-biserial r stay
    ran = student[np.isfinite(student["p"])]
    assert np.isfinite(ran["ci_low"]).all() and np.isfinite(ran["estimate"]).all()
    mwu = within[within["test"].str.startswith("Mann-Whitney") & np.isfinite(within["p"])]
    assert len(mwu) and mwu["effect_size"].between(-1, 1).all()
    # standardized effects stay across subjects, with their noncentral-t CI
    group_t = table[(table["level"] == "group") & table["test"].str.startswith("paired t") & np.isfinite(table["p"])]
    assert len(group_t) and group_t["effect_size_name"].str.startswith("d_z").all()
    assert np.isfinite(group_t["effect_ci_low"]).all()


def test_every_interval_agrees_with_its_test(study):
    *_, table = study
    ran = table[np.isfinite(table["p"]) & np.isfinite(table["effect_ci_low"])]
    assert len(ran) >= 10 and (ran["level"] == "group").all()  # d_z: across subjects only
    excludes_zero = (ran["effect_ci_low"] > 0) | (ran["effect_ci_high"] < 0)
    np.testing.assert_array_equal(excludes_zero.to_numpy(), (ran["p"] < 0.05).to_numpy())
    assert (np.sign(ran["effect_ci_low"] + ran["effect_ci_high"]) == np.sign(ran["statistic"])).all()
    with_ci = table[np.isfinite(table["p"]) & np.isfinite(table["ci_low"])]
    assert len(with_ci) > 50
    ratios = with_ci[with_ci["estimate_name"].str.startswith("ratio")]
    assert (ratios["level"] == "subject").any() and (ratios["level"] == "group").any()
    excludes_one = (ratios["ci_low"] > 1) | (ratios["ci_high"] < 1)
    np.testing.assert_array_equal(excludes_one.to_numpy(), (ratios["p"] < 0.05).to_numpy())
    assert interval_disagreements(table, 0.05) == []


def test_intervals_do_not_resample(study):
    episodes, *_ = study
    first = stats_table(episodes, measures=["time_per_epoch_s"])
    other = stats_table(episodes, measures=["time_per_epoch_s"], rules=StatsRules(seed=7))
    pd.testing.assert_series_equal(first["effect_ci_low"], other["effect_ci_low"])
    assert not first["ci_name"].str.contains("bootstrap").any()


def test_within_subject_exact_mann_whitney(study):
    *_, epochs, table = study
    a, b = _cell(epochs, "S02", "pre", "policy-zero"), _cell(epochs, "S02", "pre", "none")
    row = _row(
        table, measure="time_per_epoch_s", scope="S02", contrast="pre:policy-zero vs pre:none", test="Mann-Whitney"
    )
    ref = stats.mannwhitneyu(a, b, method="exact")
    assert row["test"] == "Mann-Whitney U (exact)"
    assert row["statistic"] == ref.statistic and row["p"] == pytest.approx(ref.pvalue)
    assert row["effect_size"] == pytest.approx(2 * ref.statistic / (len(a) * len(b)) - 1)


def test_group_paired_t_on_log_time_with_dz_ci_and_ratio(study):
    *_, epochs, table = study
    log_epochs = epochs.assign(log_t=np.log(epochs["time_per_epoch_s"]))
    a = _means(log_epochs, "post", "own", "log_t")
    b = _means(log_epochs, "post", "none", "log_t")
    row = _row(table, measure="time_per_epoch_s", scope="group", contrast=PRIMARY, test="paired t")
    ref = stats.ttest_rel(a, b)
    ci = ref.confidence_interval(0.95)
    diff = a - b
    assert row["test"] == "paired t (log)"
    assert row["statistic"] == pytest.approx(ref.statistic)
    assert row["df"] == 5 and row["p"] == pytest.approx(ref.pvalue)
    assert row["effect_size"] == pytest.approx(diff.mean() / diff.std(ddof=1))
    low, high = _nct_interval(ref.statistic, 5, np.sqrt(6))
    assert (row["effect_ci_low"], row["effect_ci_high"]) == pytest.approx((low, high), abs=1e-6)
    assert row["estimate"] == pytest.approx(np.exp(diff.mean()))
    assert (row["ci_low"], row["ci_high"]) == pytest.approx((np.exp(ci.low), np.exp(ci.high)))
    assert row["mean_a"] == pytest.approx(np.exp(a.mean()))
    assert "ratio" in row["ci_name"]
    assert row["estimate"] < 1 and row["p"] < 0.05  # the own policy is faster (known effect)
    assert re.fullmatch(
        r"t\(5\) = -\d+\.\d\d, p [<=] \.\d{3}, d_z = -\d+\.\d\d, "
        r"95% CI \[-\d+\.\d\d, -\d+\.\d\d\], ratio = 0\.\d{3}, "
        r"95% CI \[0\.\d{3}, 0\.\d{3}\]",
        row["apa"],
    )


def test_speed_stays_in_its_unit(study):
    *_, epochs, table = study
    a = _means(epochs, "post", "own", "mean_speed_mm_s")
    b = _means(epochs, "post", "none", "mean_speed_mm_s")
    row = _row(table, measure="mean_speed_mm_s", scope="group", contrast=PRIMARY, test="paired t")
    assert row["test"] == "paired t"
    assert row["estimate"] == pytest.approx((a - b).mean())
    assert "(mm/s)" in row["ci_name"]
    assert (f"difference = {(a - b).mean():.2f}, 95% CI [{row['ci_low']:.2f}, {row['ci_high']:.2f}]") in row["apa"]


def test_group_exact_wilcoxon_at_n6(study):
    *_, epochs, table = study
    a, b = _means(epochs, "post", "own", "mean_speed_mm_s"), _means(epochs, "post", "none", "mean_speed_mm_s")
    row = _row(table, measure="mean_speed_mm_s", scope="group", contrast=PRIMARY, test="Wilcoxon")
    ref = stats.wilcoxon(a - b, method="exact")
    assert row["test"] == "Wilcoxon signed-rank (exact)"
    assert row["statistic"] == ref.statistic and row["p"] == pytest.approx(ref.pvalue)
    assert row["p"] == pytest.approx(2 / 2**6)  # all six subjects faster: the exact floor


def test_rm_anova_on_log_cell_means(study):
    *_, epochs, table = study
    cells = {
        ("pre", "none"): "none",
        ("pre", "policy-zero"): "assisted",
        ("post", "none"): "none",
        ("post", "own"): "assisted",
    }
    data = epochs[[c in cells for c in zip(epochs["stage"], epochs["condition"])]].copy()
    data["assistance"] = [cells[c] for c in zip(data["stage"], data["condition"])]
    data["y"] = np.log(data["time_per_epoch_s"])
    means = data.groupby(["subject", "stage", "assistance"])["y"].mean()
    anova = AnovaRM(means.reset_index(), "y", "subject", within=["stage", "assistance"]).fit().anova_table
    row = _row(table, measure="time_per_epoch_s", test="RM-ANOVA", contrast="stage x assistance")
    assert row["statistic"] == pytest.approx(anova.loc["stage:assistance", "F Value"])
    assert row["p"] == pytest.approx(anova.loc["stage:assistance", "Pr > F"])
    assert (row["df"], row["df2"]) == (1, 5)
    f = row["statistic"]
    assert row["effect_size"] == pytest.approx(f / (f + 5))


def test_rm_anova_at_three_subjects_against_the_sums_of_squares():
    """The 2 x 2 within ANOVA at N = 3 (df = 1, 2), written out: for a 2-level within factor,
    F = t^2 of the paired t on the subjects' factor contrasts."""
    episodes, samples = make_study(3, epochs_per_cell=3, training_epochs=5, n_samples=10)
    epochs = epoch_metrics(episodes)
    table = stats_table(episodes, measures=["time_per_epoch_s"], epochs=epochs)
    y = np.log(epochs.set_index(["subject", "stage", "condition"])["time_per_epoch_s"])
    m = y.groupby(level=[0, 1, 2]).mean().unstack([1, 2])
    pre_none, pre_pz = m[("pre", "none")], m[("pre", "policy-zero")]
    post_none, post_own = m[("post", "none")], m[("post", "own")]
    contrasts = {
        "stage (post vs pre)": (post_none + post_own) - (pre_none + pre_pz),
        "assistance (assisted vs none)": (pre_pz + post_own) - (pre_none + post_none),
        "stage x assistance": (post_own - post_none) - (pre_pz - pre_none),
    }
    for effect, c in contrasts.items():
        t = stats.ttest_1samp(c, 0.0)
        row = _row(table, test="RM-ANOVA", contrast=effect)
        assert (row["df"], row["df2"]) == (1, 2)
        assert row["statistic"] == pytest.approx(t.statistic**2)
        assert row["p"] == pytest.approx(t.pvalue)


@pytest.mark.filterwarnings("ignore::statsmodels.tools.sm_exceptions.ConvergenceWarning")
def test_mixed_model_on_log_episode_times(study):
    episodes, *_, table = study
    e = episodes.sort_values(["subject", "session", "episode_id"]).copy()
    e["practice"] = e.groupby(["subject", "session"]).cumcount()
    e = e[e["stage"].isin(["pre", "post"]) & (e["outcome"] != "failed")].copy()
    e["y"] = np.log(e["duration_s"])
    e["back"] = (e["direction"] == -1).astype(float)
    # make_study does not counterbalance: block position = policy-zero + post - own exactly,
    # so the block-order term is confounded and must be left out (and said so)
    fit = smf.mixedlm(
        "y ~ C(condition, Treatment('none')) + C(stage, Treatment('pre')) + practice + back", e, groups=e["subject"]
    ).fit(reml=True)
    term = "C(condition, Treatment('none'))[T.own]"
    row = _row(table, measure="time_per_epoch_s", test="MixedLM", contrast="condition: own vs none")
    assert row["n"] == len(e)
    assert row["estimate"] == pytest.approx(fit.params[term], rel=1e-4)
    assert row["p"] == pytest.approx(fit.pvalues[term], rel=1e-3, abs=1e-12)
    assert row["effect_size"] == pytest.approx(np.exp(fit.params[term]), rel=1e-4)
    assert "random intercept per subject" in row["note"]
    assert "block order left out: confounded" in row["note"]
    assert ("; converged" in row["note"]) == bool(fit.converged)
    terms = set(table.loc[table["test"] == "MixedLM", "contrast"])
    assert {
        "stage: post vs pre",
        "practice (per episode within the session)",
        "direction: back (-1) vs out (+1)",
    } <= terms


def test_mixed_model_that_cannot_be_fitted_is_a_note():
    episodes, _ = make_study(4, epochs_per_cell=3, training_epochs=5, n_samples=10)
    one_condition = episodes[episodes["condition"] == "none"]
    table = stats_table(one_condition, measures=["time_per_epoch_s"])
    row = _row(table, test="MixedLM")
    assert row["note"] == "not enough data: only one condition in the test stages"


def test_holm_matches_multipletests_per_family(study):
    *_, table = study
    checked = 0
    gc.freeze()  # multipletests calls gc.collect() each time: 0.17 s each over this module's data
    try:
        for _, family in table.groupby("family"):
            ran = family[np.isfinite(family["p"])]
            if len(ran) < 2:
                continue
            expected = multipletests(ran["p"].to_numpy(), method="holm")[1]
            np.testing.assert_allclose(ran["p_adj"].to_numpy(), expected, rtol=0, atol=1e-12)
            checked += 1
        # ties, ones, a single p and long families, against the library on random draws
        rng = np.random.default_rng(0)
        for m in [1, 2, 3, 7, 40]:
            for _ in range(25):
                p = rng.choice([0.001, 0.01, 0.02, 0.04, 0.3, 1.0], m) if m > 2 else rng.uniform(0, 1, m)
                p = np.where(rng.uniform(size=m) < 0.5, p, rng.uniform(0, 0.1, m))
                np.testing.assert_allclose(holm(p), multipletests(p, method="holm")[1], rtol=0, atol=1e-12)
    finally:
        gc.unfreeze()
    assert checked > 20
    primary = table[table["family"].str.startswith("primary")]
    assert len(primary) == 1 and primary.iloc[0]["contrast"] == PRIMARY
    assert primary.iloc[0]["p_adj"] == primary.iloc[0]["p"]
    group_time = table[(table["family"] == "secondary | time_per_epoch_s | group | paired t")]
    assert PAPER in set(group_time["contrast"]) and PRIMARY not in set(group_time["contrast"])
    tiers = {f.split(" | ")[0] for f in table["family"]}
    assert tiers == {"primary", "secondary", "model", "descriptive"}


def test_nasa_tlx_is_analysed_across_subjects(study):
    *_, questionnaires, _, table = study
    q = questionnaires.set_index(["subject", "stage", "condition"])["raw_tlx"]
    a = q.xs(("post", "own"), level=("stage", "condition")).sort_index()
    b = q.xs(("post", "none"), level=("stage", "condition")).sort_index()
    row = _row(table, measure="raw_tlx", scope="group", contrast=PRIMARY, test="paired t")
    assert row["p"] == pytest.approx(stats.ttest_rel(a, b).pvalue)
    assert not (table[table["measure"] == "raw_tlx"]["level"] == "subject").any()


def test_wilcoxon_needs_six_subjects(study):
    episodes, *_ = study
    five = episodes[episodes["subject"] != "S05"]
    table = stats_table(five, measures=["time_per_epoch_s"])
    wil = _row(table, scope="group", contrast=PRIMARY, test="Wilcoxon")
    assert np.isnan(wil["p"]) and wil["note"] == "not enough data: N=5 < 6 needed"
    assert wil["apa"] == wil["note"]
    assert np.isfinite(_row(table, scope="group", contrast=PRIMARY, test="paired t")["p"])
    mixed = table[table["test"] == "MixedLM"]
    assert np.isfinite(mixed["p"]).all()
    assert mixed["note"].str.contains("N=5 subjects: the between-subject variance rests").all()
    assert np.isfinite(_row(table, test="RM-ANOVA", contrast="stage x assistance")["p"])


def test_every_nan_p_is_explained(study):
    *_, table = study
    no_p = table[~np.isfinite(table["p"])]
    assert no_p["note"].str.startswith("not enough data: ").all()
    assert np.isfinite(table.loc[~table["note"].str.startswith("not enough"), "p"]).all()
