"""The primary contrast: which one, its planned test recomputed with scipy, and its own family;
the post-test ANOVA and the order checks of the designs it is chosen for."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
from scipy import stats
from statsmodels.stats.anova import AnovaRM

from tahsc.analysis.primary import primary_from_protocol, primary_test, resolve_primary, valid_primary_names
from tahsc.analysis.stats import stats_table
from tahsc.analysis.synthetic import SyntheticDesign, synthetic_study

PERSONAL = "post:own vs post:policy-zero"
VS_NONE = "post:own vs post:none"
FACTOR = {"none": 1.0, "policy-zero": 0.9, "own": 0.8}


def episodes_table(
    n_subjects: int, post: tuple[str, ...], *, epochs: int = 3, seed: int = 3, own_noise: float = 0.08
) -> pd.DataFrame:
    """A tidy episodes table: pre (none, policy-zero) and post (`post` conditions), `epochs`
    epochs per block, lognormal episode times; own policy x0.8 with a subject-level spread."""
    rng = np.random.default_rng(seed)
    rows, eid = [], 0
    for i in range(n_subjects):
        subject = f"S{i + 1:02d}"
        base = 2.0 * np.exp(rng.normal(0, 0.1))
        personal = np.exp(rng.normal(0, own_noise))
        for stage, conditions in (("pre", ("none", "policy-zero")), ("post", post)):
            for block, condition in enumerate(conditions):
                factor = FACTOR[condition] * (personal if condition == "own" else 1.0)
                for epoch in range(1, epochs + 1):
                    for episode, direction in ((0, 1), (1, -1)):
                        eid += 1
                        rows.append(
                            {
                                "study": "t",
                                "subject": subject,
                                "session": 1,
                                "stage": stage,
                                "block": block,
                                "condition": condition,
                                "epoch": epoch,
                                "phase": "test",
                                "episode": episode,
                                "episode_id": eid,
                                "direction": direction,
                                "outcome": "successful",
                                "timeout": False,
                                "duration_s": base * factor * np.exp(rng.normal(0, 0.05)),
                                "reward": -1.0,
                                "mean_speed": 100.0,
                                "mean_force": 0.3,
                                "policy_id": "",
                                "x_mm_s": 100.0,
                                "started_at": "",
                                "task_image": "",
                            }
                        )
    return pd.DataFrame(rows)


def log_cell_means(episodes: pd.DataFrame, stage: str, condition: str) -> pd.Series:
    sel = episodes[(episodes["stage"] == stage) & (episodes["condition"] == condition)]
    epoch_time = sel.groupby(["subject", "epoch"])["duration_s"].sum()
    return np.log(epoch_time).groupby(level="subject").mean().sort_index()


def test_default_primary_follows_the_design():
    paper = {("pre", "none"), ("pre", "policy-zero"), ("post", "none"), ("post", "own")}
    assert resolve_primary(paper).name == VS_NONE
    assert resolve_primary(paper | {("post", "policy-zero")}).name == PERSONAL
    chosen = resolve_primary(paper, "post:own   vs pre:policy-zero")
    assert chosen.name == "post:own vs pre:policy-zero" and chosen.role == "primary"


def test_an_undeclared_contrast_is_refused_naming_the_valid_ones():
    with pytest.raises(ValueError) as err:
        resolve_primary(set(), "own vs none")
    message = str(err.value)
    assert "'own vs none'" in message and "not a planned contrast" in message
    assert all(name in message for name in valid_primary_names())
    assert PERSONAL in valid_primary_names() and VS_NONE in valid_primary_names()


def test_primary_from_protocol_text():
    assert primary_from_protocol('name = "x"\n[analysis]\nprimary = "post:own vs post:none"\n') == VS_NONE
    assert primary_from_protocol('name = "x"\n') is None
    assert primary_from_protocol("Free text.\n\nNot TOML at all: [") is None
    assert primary_from_protocol({"analysis": {"primary": PERSONAL}}) == PERSONAL
    assert primary_from_protocol(None) is None


def test_primary_test_is_the_paired_t_on_log_time_recomputed():
    episodes = episodes_table(5, ("none", "policy-zero", "own"))
    row = primary_test(episodes)
    a = log_cell_means(episodes, "post", "own")
    b = log_cell_means(episodes, "post", "policy-zero")
    ref = stats.ttest_rel(a, b)
    ci = ref.confidence_interval(0.95)
    assert row["contrast"] == PERSONAL and row["test"] == "paired t (log)"
    assert row["n"] == 5 and row["df"] == 4
    assert row["statistic"] == pytest.approx(ref.statistic)
    assert row["p"] == pytest.approx(ref.pvalue) and row["p_adj"] == row["p"]
    assert row["estimate"] == pytest.approx(np.exp((a - b).mean()))
    assert (row["ci_low"], row["ci_high"]) == pytest.approx((np.exp(ci.low), np.exp(ci.high)))
    assert row["family"].startswith("primary | ")
    assert row["estimate"] < 1  # own x0.8 against policy-zero x0.9: faster


def test_primary_test_is_the_row_stats_csv_holds_and_its_own_family():
    episodes = episodes_table(4, ("none", "policy-zero", "own"))
    table = stats_table(episodes)
    first = table.iloc[0]
    row = primary_test(episodes)
    assert first["contrast"] == PERSONAL and first["role"] == "primary"
    for key in (
        "test",
        "statistic",
        "df",
        "p",
        "p_adj",
        "estimate",
        "ci_low",
        "ci_high",
        "effect_size",
        "effect_ci_low",
        "effect_ci_high",
        "n",
        "apa",
        "family",
    ):
        assert first[key] == pytest.approx(row[key]) if isinstance(row[key], float) else first[key] == row[key], key
    family = table[table["family"] == first["family"]]
    assert len(family) == 1  # adjusted on its own
    secondary = table[table["family"] == "secondary | time_per_epoch_s | group | paired t"]
    assert VS_NONE in set(secondary["contrast"]) and PERSONAL not in set(secondary["contrast"])


def test_declared_primary_without_its_cells_is_a_not_enough_data_row():
    episodes = episodes_table(4, ("none", "own"))
    row = primary_test(episodes, primary=PERSONAL)
    assert row["contrast"] == PERSONAL and np.isnan(row["p"])
    assert row["note"].startswith("not enough data: ")
    table = stats_table(episodes, primary=PERSONAL, measures=["time_per_epoch_s"])
    assert table.iloc[0]["contrast"] == PERSONAL and np.isnan(table.iloc[0]["p"])


def test_thin_primary_gives_a_note_not_an_exception():
    row = primary_test(episodes_table(2, ("none", "own")))
    assert row["contrast"] == VS_NONE and np.isnan(row["p"])
    assert row["note"] == "not enough data: N=2 < 3 needed" and row["apa"] == row["note"]
    empty = primary_test(episodes_table(0, ("none", "own")))
    assert empty["n"] == 0 and np.isnan(empty["p"])


def test_one_way_anova_over_the_post_test_conditions():
    episodes = episodes_table(4, ("none", "policy-zero", "own"))
    table = stats_table(episodes, measures=["time_per_epoch_s"])
    row = table[table["contrast"] == "post-test condition (none, own, policy-zero)"].iloc[0]
    post = episodes[episodes["stage"] == "post"]
    epoch_time = post.groupby(["subject", "condition", "epoch"])["duration_s"].sum()
    means = np.log(epoch_time).groupby(level=["subject", "condition"]).mean().rename("y")
    ref = AnovaRM(means.reset_index(), "y", "subject", within=["condition"]).fit().anova_table
    assert (row["df"], row["df2"]) == (2, 6)
    assert row["statistic"] == pytest.approx(ref.loc["condition", "F Value"])
    assert row["p"] == pytest.approx(ref.loc["condition", "Pr > F"])


def test_period_and_carryover_checks_recomputed():
    episodes, _, _ = synthetic_study(SyntheticDesign(n_subjects=4, samples_per_episode=20))
    table = stats_table(episodes, measures=["time_per_epoch_s"])
    ok = episodes[(episodes["outcome"] != "failed") & (episodes["stage"] == "post")]
    epoch_time = ok.groupby(["subject", "block", "epoch"])["duration_s"].sum()
    per_block = np.log(epoch_time).groupby(level=["subject", "block"]).mean().unstack()
    period = table[table["contrast"] == "period, post: last block vs first block"].iloc[0]
    ref = stats.ttest_rel(per_block[1], per_block[0])
    assert period["statistic"] == pytest.approx(ref.statistic)
    assert period["p"] == pytest.approx(ref.pvalue)
    assert period["estimate"] == pytest.approx(np.exp((per_block[1] - per_block[0]).mean()))
    # synthetic_study alternates the order: S00, S02 none first; S01, S03 own first
    totals = per_block.sum(axis=1)
    ref = stats.ttest_ind(totals[["S00", "S02"]], totals[["S01", "S03"]], equal_var=True)
    carry = table[table["contrast"].str.startswith("carryover, post")].iloc[0]
    assert carry["contrast"].endswith("(none, own vs own, none)")
    assert carry["statistic"] == pytest.approx(ref.statistic)
    assert carry["p"] == pytest.approx(ref.pvalue) and carry["df"] == 2
