"""analysis.checks on hand-written stats rows: each way a CI can disagree with its test is
caught, agreeing rows pass, and the largest standardized bound is found with its row."""

from __future__ import annotations

import math

import pandas as pd
import pytest
from scipy import stats

from tahsc.analysis.checks import interval_disagreements, largest_effect_bound, null_value
from tahsc.analysis.intervals import paired_dz_ci

NAN = math.nan


def _row(p, statistic, effect=(NAN, NAN), ci=(NAN, NAN), ci_name="95% CI of the mean difference (s)"):
    return {
        "p": p,
        "statistic": statistic,
        "effect_ci_low": effect[0],
        "effect_ci_high": effect[1],
        "ci_low": ci[0],
        "ci_high": ci[1],
        "ci_name": ci_name,
    }


def _table(*rows, index=None):
    return pd.DataFrame(list(rows), index=index)


def test_agreeing_rows_pass():
    # a real paired t on 4 subjects: its d_z CI and difference CI, computed as the table does
    d = [0.8, 1.1, 0.9, 1.3]
    res = stats.ttest_1samp(d, 0.0)
    ci = res.confidence_interval(0.95)
    low, high = paired_dz_ci(float(res.statistic), 4)
    table = _table(
        _row(float(res.pvalue), float(res.statistic), (low, high), (ci.low, ci.high)),
        _row(0.40, -0.9, (-2.1, 0.8), (0.7, 1.2), "95% CI of the ratio a / b"),
        _row(0.01, -3.0, ci=(0.6, 0.9), ci_name="95% CI of the ratio a / b"),
        _row(0.02, 2.4, ci=(0.01, 0.3), ci_name="95% CI of b (log scale)"),
        _row(NAN, NAN),  # not run: skipped
        _row(0.03, 12.0),  # a test without a CI (Wilcoxon, F)
    )
    assert res.pvalue < 0.05 and low > 0
    assert interval_disagreements(table) == []


def test_a_ci_excluding_the_null_while_p_is_not_significant():
    table = _table(_row(0.20, 1.4, effect=(0.3, 9.0)), index=["S01 force"])
    [found] = interval_disagreements(table)
    assert (found.index, found.which) == ("S01 force", "effect")
    assert "excludes 0 but p = 0.2 >= 0.05" in found.reason


def test_a_ratio_ci_including_one_while_p_is_significant():
    table = _table(_row(0.01, -3.1, ci=(0.5, 1.02), ci_name="95% CI of the ratio a / b"))
    [found] = interval_disagreements(table)
    assert found.which == "estimate" and "includes 1 but p = 0.01 < 0.05" in found.reason


def test_a_ratio_ci_judged_against_one_not_zero():
    # (0.5, 0.9) excludes 1 (faster) and 0: with p >= alpha only the ratio reading is wrong
    table = _table(_row(0.30, -1.0, ci=(0.5, 0.9), ci_name="95% CI of the ratio a / b"))
    assert len(interval_disagreements(table)) == 1
    assert null_value("95% CI of the ratio a / b") == 1.0
    assert null_value("95% CI of the mean difference (N)") == 0.0


def test_a_ci_on_the_other_side_of_the_statistic():
    table = _table(
        _row(0.001, -5.0, effect=(0.4, 3.0)), _row(0.001, 5.0, ci=(0.2, 0.8), ci_name="95% CI of the ratio a / b")
    )
    found = interval_disagreements(table)
    assert [f.index for f in found] == [0, 1]
    assert all("other side" in f.reason for f in found)


def test_alpha_is_the_callers():
    table = _table(_row(0.03, 2.3, effect=(-0.1, 2.0)))
    assert len(interval_disagreements(table, alpha=0.05)) == 1
    assert interval_disagreements(table, alpha=0.01) == []


def test_largest_bound_keeps_its_sign_and_row():
    table = _table(
        _row(0.1, 1.0, effect=(-3.0, 20.0)),
        _row(0.01, -4.0, effect=(-48.5, -2.0)),
        _row(NAN, NAN),
        index=["a", "b", "c"],
    )
    largest = largest_effect_bound(table)
    assert largest.value == pytest.approx(-48.5) and largest.index == "b"
    none = largest_effect_bound(_table(_row(0.2, 1.0, ci=(1.0, 2.0))))
    assert math.isnan(none.value) and none.index is None
    assert math.isnan(largest_effect_bound(pd.DataFrame()).value)
