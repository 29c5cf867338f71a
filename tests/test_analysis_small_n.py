"""The group-level models at the paper's N = 3, recomputed here from their definitions: the
one-way RM-ANOVA over three post-test conditions from its sums of squares, the mixed model with
statsmodels' formula written out, the d_z interval by bisection on scipy's noncentral t."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
import statsmodels.formula.api as smf
from scipy import stats

from tahsc.analysis.checks import interval_disagreements
from tahsc.analysis.metrics import epoch_metrics
from tahsc.analysis.stats import stats_table

try:
    from test_analysis_synth import make_study
except ImportError:  # pragma: no cover
    from tests.test_analysis_synth import make_study


def _with_post_policy_zero(episodes: pd.DataFrame, factor: float = 0.8, seed: int = 5) -> pd.DataFrame:
    """A third post-test block (policy-zero) after the two of `make_study`: the post:none
    episodes again, faster by `factor` with their own noise and new ids."""
    rng = np.random.default_rng(seed)
    extra = episodes[(episodes["stage"] == "post") & (episodes["condition"] == "none")].copy()
    extra["condition"] = "policy-zero"
    extra["block"] = 2
    extra["duration_s"] = extra["duration_s"] * factor * np.exp(rng.normal(0, 0.05, len(extra)))
    extra["episode_id"] = extra["episode_id"] + int(episodes["episode_id"].max())
    return pd.concat([episodes, extra], ignore_index=True)


@pytest.fixture(scope="module")
def three():
    episodes, _ = make_study(3, epochs_per_cell=3, training_epochs=5, n_samples=10)
    episodes = _with_post_policy_zero(episodes)
    table = stats_table(episodes, measures=["time_per_epoch_s"])
    return episodes, epoch_metrics(episodes), table


def test_one_way_rm_anova_over_three_post_conditions_at_n3(three):
    _, epochs, table = three
    post = epochs[epochs["stage"] == "post"].assign(y=lambda d: np.log(d["time_per_epoch_s"]))
    y = post.groupby(["subject", "condition"])["y"].mean().unstack()  # N x k
    n, k = y.shape
    grand = y.to_numpy().mean()
    ss_cond = n * ((y.mean(axis=0) - grand) ** 2).sum()
    ss_subj = k * ((y.mean(axis=1) - grand) ** 2).sum()
    ss_error = ((y.to_numpy() - grand) ** 2).sum() - ss_cond - ss_subj
    df1, df2 = k - 1, (k - 1) * (n - 1)
    f = (ss_cond / df1) / (ss_error / df2)
    [row] = table[table["contrast"].str.startswith("post-test condition")].to_dict("records")
    assert (n, k) == (3, 3) and (row["df"], row["df2"]) == (2, 4)
    assert row["statistic"] == pytest.approx(f)
    assert row["p"] == pytest.approx(stats.f.sf(f, df1, df2))
    assert row["effect_size"] == pytest.approx(ss_cond / (ss_cond + ss_error))
    assert row["contrast"] == "post-test condition (none, own, policy-zero)"


@pytest.mark.filterwarnings("ignore::statsmodels.tools.sm_exceptions.ConvergenceWarning")
@pytest.mark.filterwarnings("ignore::UserWarning")
def test_mixed_model_at_n3_against_the_formula(three):
    episodes, _, table = three
    e = episodes.sort_values(["subject", "session", "episode_id"]).copy()
    e["practice"] = e.groupby(["subject", "session"]).cumcount()
    e = e[e["stage"].isin(["pre", "post"]) & (e["outcome"] != "failed")].copy()
    e["y"] = np.log(e["duration_s"])
    e["back"] = (e["direction"] == -1).astype(float)
    # as in make_study, the block position is a function of condition and stage: left out
    fit = smf.mixedlm(
        "y ~ C(condition, Treatment('none')) + C(stage, Treatment('pre')) + practice + back", e, groups=e["subject"]
    ).fit(reml=True)
    mixed = table[table["test"] == "MixedLM"].set_index("contrast")
    for term, label in (
        ("C(condition, Treatment('none'))[T.own]", "condition: own vs none"),
        ("C(condition, Treatment('none'))[T.policy-zero]", "condition: policy-zero vs none"),
        ("practice", "practice (per episode within the session)"),
    ):
        row = mixed.loc[label]
        assert row["n"] == len(e)
        assert row["estimate"] == pytest.approx(fit.params[term], rel=1e-4, abs=1e-8)
        assert row["p"] == pytest.approx(fit.pvalues[term], rel=1e-3, abs=1e-12)
        low, high = fit.conf_int().loc[term]
        assert (row["ci_low"], row["ci_high"]) == pytest.approx((low, high), rel=1e-3, abs=1e-8)
    assert mixed["note"].str.contains("N=3 subjects: the between-subject variance rests").all()
    assert mixed["note"].str.contains("random intercept per subject").all()


def test_paired_dz_interval_at_n3_by_bisection(three):
    _, epochs, table = three
    y = np.log(epochs.set_index(["subject", "stage", "condition"])["time_per_epoch_s"])
    m = y.groupby(level=[0, 1, 2]).mean().unstack([1, 2])
    diff = (m[("post", "own")] - m[("post", "none")]).to_numpy()
    t = diff.mean() / (diff.std(ddof=1) / np.sqrt(3))

    def root(target):
        lo, hi = t - 200.0, t + 200.0
        for _ in range(200):
            mid = (lo + hi) / 2
            lo, hi = (mid, hi) if stats.nct.cdf(t, 2, mid) > target else (lo, mid)
        return (lo + hi) / 2

    [row] = table[(table["contrast"] == "post:own vs post:none") & (table["test"] == "paired t (log)")].to_dict(
        "records"
    )
    # with policy-zero in the post-test the primary contrast is own vs policy-zero
    assert row["family"] == "secondary | time_per_epoch_s | group | paired t"
    primary = table[table["family"].str.startswith("primary | ")]
    assert primary["contrast"].tolist() == ["post:own vs post:policy-zero"]
    assert row["effect_size"] == pytest.approx(diff.mean() / diff.std(ddof=1))
    assert (row["effect_ci_low"], row["effect_ci_high"]) == pytest.approx(
        (root(0.975) / np.sqrt(3), root(0.025) / np.sqrt(3)), abs=1e-6
    )
    assert interval_disagreements(table) == []
