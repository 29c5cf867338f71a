"""analysis.null_band: the band of type-I rates an exact paired t shows on one finite pool, and
its place in `tahsc study power`'s printout at spread 0 (docs/power.md, "Reading the rate at
spread 0")."""

import numpy as np
import pandas as pd
import pytest

from tahsc.analysis.design import PERSONALIZATION_CONTRAST
from tahsc.analysis.group import paired_t_row
from tahsc.analysis.null_band import (
    NULL_BAND_COLUMNS,
    _holds,
    draw_distinct,
    drawn_t_rate,
    null_band,
    sign_flip_rates,
)
from tahsc.analysis.primary import PRIMARY_MEASURE
from tahsc.analysis.rules import StatsRules
from tahsc.protocol.power import PoolFacts, PowerResult
from tahsc.study.power_cmds import describe


def test_the_band_runs_the_planned_paired_t_on_distinct_subjects():
    values = np.random.default_rng(4).normal(0.3, 1.0, 10)
    draws = draw_distinct(np.random.default_rng(7), 10, 4, 60)
    assert all(len(set(row)) == 4 for row in draws)  # no subject twice in a study
    # the planned test's own row on the same studies (a - b = the difference, b = 0)
    p = [
        paired_t_row(values[row], np.zeros(4), PRIMARY_MEASURE, PERSONALIZATION_CONTRAST, StatsRules())["p"]
        for row in draws
    ]
    expected = float(np.mean(np.array(p) < 0.05))
    assert 0 < expected < 1
    assert drawn_t_rate(values, 4, 60, np.random.default_rng(7), 0.05) == pytest.approx(expected)


def test_equal_differences_count_as_not_significant():
    assert drawn_t_rate(np.full(8, 0.2), 3, 50, np.random.default_rng(0), 0.05) == 0.0


def test_on_a_large_pool_the_band_is_narrow_and_holds_alpha():
    band = null_band(240, [3, 8], simulations=500, pools=120, seed=1)
    assert list(band.columns) == NULL_BAND_COLUMNS
    for _, row in band.iterrows():
        assert row["band_low"] < 0.05 < row["band_high"]
        assert 0.04 <= row["band_median"] <= 0.06  # a one-sided or wrong-df t would be far off
        assert row["band_high"] - row["band_low"] < 0.075


def test_when_studies_take_half_the_pool_the_rate_is_the_pools_luck():
    band = null_band(24, [3, 12], simulations=500, pools=200, seed=2).set_index("n")
    # N = 12 of 24: most pools give a rate well below alpha, a few far above it
    assert band.loc[12, "band_median"] < 0.035
    assert band.loc[12, "band_low"] < 0.01 and band.loc[12, "band_high"] > 0.15
    # N = 3 of 24 is close to independent studies
    assert 0.035 < band.loc[3, "band_median"] < 0.06
    assert band.loc[12, "band_high"] - band.loc[12, "band_low"] > band.loc[3, "band_high"] - band.loc[3, "band_low"]


def test_the_band_is_reproducible_and_refuses_a_study_larger_than_the_pool():
    a = null_band(12, [3], simulations=100, pools=20, seed=3)
    pd.testing.assert_frame_equal(a, null_band(12, [3], simulations=100, pools=20, seed=3))
    with pytest.raises(ValueError, match="pool of 4 cannot hold a study of 6"):
        null_band(4, [6])


def test_random_signs_take_the_pools_luck_away_and_keep_its_shape():
    rng = np.random.default_rng(5)
    # a pool whose mean sits off 0: as drawn, far more than alpha of the studies are significant
    lucky = rng.normal(0.0, 1.0, 240)
    lucky = (lucky - lucky.mean()) / lucky.std(ddof=1) + 0.4
    assert drawn_t_rate(lucky, 12, 2000, np.random.default_rng(0), 0.05) > 0.2
    normal = sign_flip_rates(lucky, [3, 12], simulations=4000, seed=0)
    assert np.all(np.abs(normal - 0.05) < 0.015)  # normal sizes: near alpha at every N
    # a scale mixture (most differences tiny, a quarter large): the t is conservative
    mixture = np.r_[rng.normal(0.0, 0.02, 180), rng.normal(0.0, 0.4, 60)]
    heavy = sign_flip_rates(mixture, [3, 12], simulations=4000, seed=0)
    assert np.all(heavy < 0.03) and np.all(heavy < normal - 0.015)


def _result(power: list[float], low: list[float], high: list[float]) -> PowerResult:
    n = [3, 6, 12]
    table = pd.DataFrame(
        {
            "n": n,
            "spread": 0.0,
            "contrast": PERSONALIZATION_CONTRAST.name,
            "test": "paired t (log)",
            "alpha": 0.05,
            "power": power,
            "ci_low": [p - 0.01 for p in power],
            "ci_high": [p + 0.01 for p in power],
            "simulations": 2000,
            "pool": 24,
        }
    )
    sensitivity = pd.DataFrame(
        {
            "spread": 0.0,
            "n": n,
            "d_z_80": [2.0, 1.4, 0.9],
            "pool_d_z": 0.0,
            "analytic_power": 0.05,
            "simulated_power": power,
            "null_band_low": low,
            "null_band_high": high,
            "null_ci_holds_alpha": [0.34, 0.23, 0.09],
            "null_ci_holds_alpha_every_n": 0.01,
            "null_sign_flip_rate": [0.021, 0.015, 0.012],
            "null_sign_flip_low": [0.021, 0.029, 0.040],
            "null_sign_flip_high": [0.098, 0.066, 0.061],
        }
    )
    smallest = pd.DataFrame(
        {"spread": [0.0], "n": [np.nan], "power": [np.nan], "ci_low": [np.nan], "ci_high": [np.nan]}
    )
    distinct = pd.DataFrame({"n": n, "simulations": 2000, "distinct": [2000, 2000, 2000], "spread": 0.0})
    return PowerResult(table, sensitivity, smallest, distinct, (PoolFacts(0.0, 24, 8, 0.0, 1.0, 1.0),), (), 1.0)


def test_the_printout_reads_the_null_rate_against_the_band():
    text = describe(_result([0.02, 0.006, 0.30], [0.017, 0.017, 0.005], [0.12, 0.18, 0.36]))
    rows = [line.split() for line in text.splitlines()]
    lines = {int(r[0]): line for r, line in zip(rows, text.splitlines()) if r and r[0].isdigit() and "." in r[1]}
    # band, verdict, an exact test's CI coverage, the random-sign rate, its band for normal sizes, verdict
    assert "[0.017, 0.120] inside" in lines[3]
    assert lines[3].split()[-5:] == ["34%", "0.021", "[0.021,", "0.098]", "inside"]
    assert "[0.017, 0.180] below" in lines[6]
    assert lines[6].split()[-5:] == ["23%", "0.015", "[0.029,", "0.066]", "below"]
    assert "[0.005, 0.360] inside" in lines[12]
    assert lines[12].split()[-5:] == ["9%", "0.012", "[0.040,", "0.061]", "below"]
    assert "null band is where 95% of pools of 24" in text
    assert "at every N at once on 1% of pools of 24" in text
    above = describe(_result([0.2, 0.05, 0.05], [0.017, 0.017, 0.005], [0.12, 0.18, 0.36]))
    assert "[0.017, 0.120] ABOVE" in above


def test_the_band_says_how_often_an_exact_tests_own_ci_holds_alpha():
    small = null_band(24, [3, 12], simulations=500, pools=200, seed=2).set_index("n")
    large = null_band(480, [3, 12], simulations=500, pools=200, seed=2).set_index("n")
    # with N = 12 of 24 the pool's luck swamps the draws' interval; on 480 it is nearly the R draws'
    assert small.loc[12, "ci_holds_alpha"] < 0.35 < 0.8 < large.loc[3, "ci_holds_alpha"]
    assert large.loc[12, "ci_holds_alpha"] > small.loc[12, "ci_holds_alpha"] + 0.4
    for band in (small, large):  # at every N at once is rarer than at any one N
        every = band["ci_holds_alpha_every_n"]
        assert every.nunique() == 1 and every.iloc[0] <= band["ci_holds_alpha"].min()
    # the share is the Clopper-Pearson interval's: a rate at alpha is held, one far off is not
    assert _holds(0.05, 500, 0.05) and not _holds(0.02, 2000, 0.05) and not _holds(0.08, 2000, 0.05)


def test_the_random_sign_band_holds_normal_sizes_and_not_a_scale_mixture():
    band = null_band(240, [3, 12], simulations=4000, pools=60, seed=1).set_index("n")
    rng = np.random.default_rng(5)
    normal = sign_flip_rates(rng.normal(0.0, 1.0, 240), [3, 12], simulations=4000, seed=0)
    mixture = np.r_[rng.normal(0.0, 0.02, 180), rng.normal(0.0, 0.4, 60)]
    heavy = sign_flip_rates(mixture, [3, 12], simulations=4000, seed=0)
    for j, n in enumerate([3, 12]):
        low, high = band.loc[n, "flip_low"], band.loc[n, "flip_high"]
        assert low < 0.05 < high and high - low < 0.04
        assert low <= normal[j] <= high
        assert heavy[j] < low
